"""Along a camera stream: the frame-decision filter (filter) and the node's message steps
(pipeline: estimate, gate, track, teach, hypotheses).
"""
