"""Evaluation metrics of SC3K (DESIGN.md s.6). Inputs are numpy arrays in the normalised frame
(cloud centred, unit sphere) unless stated; percentages are 0-100."""
from __future__ import annotations

import itertools

import numpy as np
import torch
from scipy.spatial import cKDTree

from .geometry import geodesic_angle, procrustes


def inclusivity(kp: np.ndarray, pc: np.ndarray, tau: float) -> float:
    """% of keypoints (K, 3) whose nearest cloud point (N, 3) is closer than tau."""
    d, _ = cKDTree(pc).query(kp)
    return 100.0 * float(np.mean(d < tau))


def bbox_diagonal(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(0) - points.min(0)))


def coverage(kp: np.ndarray, pc: np.ndarray) -> float:
    """100 (1 - |vol(PCD) - vol(KP)| / vol(PCD)), vol = bounding-box diagonal; 0 when
    vol(KP) > 2 vol(PCD)."""
    v_pc, v_kp = bbox_diagonal(pc), bbox_diagonal(kp)
    if v_pc <= 0 or v_kp > 2 * v_pc:
        return 0.0
    return max(0.0, 100.0 * (1.0 - abs(v_pc - v_kp) / v_pc))


def das(pred: list[np.ndarray], annotated: list[np.ndarray], semantic_ids: list[np.ndarray]
        ) -> dict:
    """Dual alignment score (Skeleton Merger's definition).

    pred: per instance (K, 3) predicted keypoints in keypoint order; annotated: per instance
    (A_i, 3) human keypoints with semantic_ids (A_i,), same frame as pred.
    forward: label each predicted keypoint by the semantic id of its nearest annotated keypoint;
    mean over instance pairs of the fraction of keypoint indices with equal labels.
    backward: for each annotated keypoint the index of its nearest predicted keypoint; per
    semantic id, mean over the pairs of instances that both have it of [indices equal]; mean
    over ids. Returns {"forward", "backward", "das"} in %.
    """
    valid = [i for i, a in enumerate(annotated) if len(a)]
    labels, back = [], []
    for i in valid:
        _, nearest_ann = cKDTree(annotated[i]).query(pred[i])
        labels.append(semantic_ids[i][nearest_ann])
        _, nearest_pred = cKDTree(pred[i]).query(annotated[i])
        back.append(dict(zip(semantic_ids[i].tolist(), nearest_pred.tolist())))
    fwd = [float(np.mean(a == b)) for a, b in itertools.combinations(labels, 2)]
    per_id = {}
    for a, b in itertools.combinations(back, 2):
        for sid in set(a) & set(b):
            per_id.setdefault(sid, []).append(float(a[sid] == b[sid]))
    forward = 100.0 * float(np.mean(fwd)) if fwd else float("nan")
    backward = 100.0 * float(np.mean([np.mean(v) for v in per_id.values()])) if per_id \
        else float("nan")
    return {"forward": forward, "backward": backward, "das": (forward + backward) / 2.0}


def matching_errors(kp_a: np.ndarray, kp_b: np.ndarray, R_a: np.ndarray, R_b: np.ndarray
                    ) -> np.ndarray:
    """||R_a^-1 k^a_i - R_b^-1 k^b_i|| for pairs: (P, K, 3), (P, 3, 3) -> (P, K)."""
    return np.linalg.norm(kp_a @ R_a - kp_b @ R_b, axis=-1)


def pose_errors_deg(kp_a: np.ndarray, kp_b: np.ndarray, R_a: np.ndarray, R_b: np.ndarray
                    ) -> np.ndarray:
    """Geodesic angle (degrees) between the Procrustes rotation k^a -> k^b and the true
    R_b R_a^T, (P,)."""
    R_est = procrustes(torch.from_numpy(kp_a).double(), torch.from_numpy(kp_b).double()).R
    R_true = torch.from_numpy(R_b @ np.swapaxes(R_a, 1, 2)).double()
    return np.rad2deg(geodesic_angle(R_est, R_true).numpy())
