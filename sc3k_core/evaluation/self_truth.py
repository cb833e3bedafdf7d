"""The model's own frames as the truth: what a gate can be fitted on where no cloud has a
known pose (a model trained on a user's recording).

Each held-out recorded cloud, as it was recorded, is the richest view of its part the user
has. The model's pose of it places the cloud in the model's frame; the evaluation's
deployment views are then drawn from that placed cloud (turned, decimated, made noisy, cut
again as a table view or from any direction), and each view's pose is scored against the
placement it came from. What this measures is agreement: whether the pose of a poorer view
keeps the promise the pose of the whole recorded view makes. A placement that is itself
wrong is shared by every view drawn from it and cannot be seen (as no label-free figure can
see it); the views are cuts of partial clouds, harder than the node's input, so the risk read
on them is on the cautious side (docs/RESULTS.md, "A gate without labels").
"""
from __future__ import annotations

import numpy as np

from sc3k_core.data.readers import CloudRecord
from sc3k_core.evaluation.evaluate import view_estimates
from sc3k_core.geometry import axis_rotation
from sc3k_core.preprocess import InputError

# The up axis of the placed clouds: the evaluation's table views stand an object on +y
PLACED_UP_AXIS = 1


def up_to_y(axis: int, sign: int) -> np.ndarray:
    """(3, 3) the rotation F taking the signed axis (sign * e_axis) onto +y, the placed
    clouds' up; a turn about x for -y."""
    if axis == PLACED_UP_AXIS:
        return np.eye(3) if sign > 0 else np.diag([1.0, -1.0, -1.0])
    # +x onto +y is a quarter turn about z; +z onto +y a quarter turn back about x
    quarter = np.pi / 2 if axis == 0 else -np.pi / 2
    return axis_rotation(np.array([quarter * sign]), 2 if axis == 0 else 0)[0]


def placed_records(est, records: list[CloudRecord]) -> tuple[list[CloudRecord], np.ndarray]:
    """Each record's cloud in the model's frame, as the model places it (its pose of the
    cloud as recorded, no gravity prior), turned so the model's canonical up is +y when it
    has one -> (records, F (3, 3)): a view of a placed cloud turned by R keeps its promise
    when its pose is R S F T (evaluate.view_turn_errors with offset F; S a self-symmetry of
    the placed cloud, T a declared turn)."""
    if est.settings.pose_rotation != "frame":
        # a keypoint-fitted pose is against the reference keypoints' frame, where the
        # model's up is not its canonical axis
        raise InputError("a gate without labels places the clouds by the model's frame: "
                         "fit it with pose_rotation frame")
    cfg = est.model.cfg
    F = up_to_y(cfg.up_axis, cfg.up_sign) if est.model.knows_up else np.eye(3)
    # the node's answer for each cloud as recorded, in batches; rotations: cloud = R @ object
    poses = view_estimates(est, [r.points for r in records], axes=False).rotations
    placed = []
    for rec, R in zip(records, poses, strict=True):
        pts = np.asarray(rec.points, np.float64)
        placed.append(CloudRecord(rec.name, ((pts - pts.mean(0)) @ R @ F.T).astype(np.float32),
                                  meta=dict(rec.meta)))
    return placed, F
