"""Inference: everything one forward pass needs, from a prepared cloud to keypoints, a pose
and its calibrated confidence (the estimator and its parts). Never imports training,
evaluation or benchmark code.
"""
