"""Evaluation metrics of SC3K (docs/ARCHITECTURE.md, Evaluation). Inputs are numpy arrays in
the normalised frame (cloud centred, unit sphere) unless stated; percentages are 0-100."""
from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree
import torch

from sc3k_core.geometry import geodesic_angle, procrustes


def inclusivity(kp: np.ndarray, pc: np.ndarray, tau: float) -> float:
    """% of keypoints (K, 3) whose nearest cloud point (N, 3) is closer than tau."""
    d, _ = cKDTree(pc).query(kp)
    return 100.0 * float(np.mean(d < tau))


def bbox_diagonal(points: np.ndarray) -> float:
    return float(np.linalg.norm(points.max(0) - points.min(0)))


def diameter(points: np.ndarray) -> float:
    """The largest distance between two points of a cloud (N, 3): the object diameter BOP's
    thresholds are shares of (over the convex hull's vertices; all points when flat)."""
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import pdist
    pts = np.asarray(points, np.float64)
    try:
        pts = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):
        pass
    return float(pdist(pts).max()) if len(pts) > 1 else 0.0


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


def relative_rotations(kp_a: np.ndarray, kp_b: np.ndarray) -> np.ndarray:
    """Procrustes rotations taking keypoints k^a onto k^b: (P, K, 3) x 2 -> (P, 3, 3)."""
    return procrustes(torch.from_numpy(np.asarray(kp_a, np.float64)),
                      torch.from_numpy(np.asarray(kp_b, np.float64))).R.numpy()


def rotation_angles_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Geodesic angle (degrees) between rotations (..., 3, 3) -> (...)."""
    return np.rad2deg(geodesic_angle(torch.from_numpy(np.asarray(R1, np.float64)),
                                     torch.from_numpy(np.asarray(R2, np.float64))).numpy())


def pose_errors_deg(kp_a: np.ndarray, kp_b: np.ndarray, R_a: np.ndarray, R_b: np.ndarray
                    ) -> np.ndarray:
    """Geodesic angle (degrees) between the Procrustes rotation k^a -> k^b and the true
    R_b R_a^T, (P,)."""
    return rotation_angles_deg(relative_rotations(kp_a, kp_b), R_b @ np.swapaxes(R_a, 1, 2))


def with_identity(turns: list[np.ndarray]) -> np.ndarray:
    """Per pair the identity and that pair's self-symmetry turns, padded with identities to one
    length (a repeated identity changes no minimum): [(S_p, 3, 3)] -> (P, 1 + max S_p, 3, 3)."""
    width = 1 + max((len(t) for t in turns), default=0)
    out = np.repeat(np.eye(3)[None, None], len(turns), 0).repeat(width, 1)
    for p, t in enumerate(turns):
        out[p, 1:1 + len(t)] = t
    return out


def sym_pose_errors_deg(kp_a: np.ndarray, kp_b: np.ndarray, R_a: np.ndarray, R_b: np.ndarray,
                        turns: np.ndarray) -> np.ndarray:
    """Pose error modulo the object's self-symmetries (docs/ARCHITECTURE.md, Evaluation), (P,)
    degrees.

    turns: (P, T, 3, 3) from with_identity, in the object's canonical frame. If view b is taken
    for the object turned by S (S X = X, so the two views look the same), the keypoints give
    R_est = R_b S R_a^T; the error is the smallest angle to any of those."""
    return sym_relative_errors_deg(relative_rotations(kp_a, kp_b), R_a, R_b, turns)


def sym_relative_errors_deg(R_est: np.ndarray, R_a: np.ndarray, R_b: np.ndarray,
                            turns: np.ndarray) -> np.ndarray:
    """sym_pose_errors_deg of given relative rotations R_est (P, 3, 3) (e.g. of two published
    poses, P_b P_a^T) -> (P,) degrees."""
    candidates = np.einsum("pij,ptjk,plk->ptil", R_b, turns, R_a)  # R_b S R_a^T
    return rotation_angles_deg(R_est[:, None], candidates).min(1)


def sym_matching_errors(kp_a: np.ndarray, kp_b: np.ndarray, R_a: np.ndarray, R_b: np.ndarray,
                        turns: np.ndarray) -> np.ndarray:
    """Matching errors modulo self-symmetry, (P, K): per pair the turn S (of turns (P, T, 3, 3))
    with the smallest mean ||R_a^-1 k^a_i - S^-1 R_b^-1 k^b_i|| over the keypoints.

    Keypoints seen as those of the object turned by S are k^b = R_b S q, so S^-1 R_b^-1 k^b
    gives back q; rows: (k^b @ R_b) @ S."""
    q_a, q_b = kp_a @ R_a, kp_b @ R_b  # (P, K, 3) in the object frame
    err = np.linalg.norm(q_a[:, None] - np.einsum("pki,ptij->ptkj", q_b, turns), axis=-1)
    best = err.mean(2).argmin(1)  # (P,)
    return err[np.arange(len(err)), best]


FLIP_DEG = 90.0  # a pair further off than this has a discrete frame error (front/back, ...)
WITHIN_DEG = (5, 10, 20)
# A published pose's promise: within this many degrees of the truth (modulo the object's own
# symmetry and the declared turns); the trust gate's risk counts the poses beyond it.
PROMISE_DEG = 10.0


def pose_error_summary(errors_deg: np.ndarray, suffix: str = "") -> dict:
    """Mean, median, flip rate (% of pairs > 90 deg) and % within 5 / 10 / 20 deg of (P,)
    pose errors; keys end with suffix ("" strict, "_sym" modulo symmetry)."""
    e = np.asarray(errors_deg, np.float64)
    out = {f"pose_err_mean_deg{suffix}": float(e.mean()),
           f"pose_err_median_deg{suffix}": float(np.median(e)),
           f"flip_rate{suffix}": 100.0 * float(np.mean(e > FLIP_DEG))}
    out.update({f"within_{d}{suffix}": 100.0 * float(np.mean(e <= d)) for d in WITHIN_DEG})
    return out


def flip_marking(errors_deg: np.ndarray, marked_a: np.ndarray, marked_b: np.ndarray) -> dict:
    """How well per-view ambiguity marks predict discrete frame errors.

    errors_deg (P,): strict pose errors of view pairs; marked_a, marked_b (P,) bool: whether
    each pair's first / second view is marked ambiguous. A pair is marked when either view is
    (either estimate may be the flipped one). Returns "flips" (count of pairs > FLIP_DEG),
    "flips_marked_pct" (% of those that are marked; None without flips: no evidence either
    way) and "pairs_marked_pct" (% of all pairs marked: the share a blind marker of the same
    rate would catch)."""
    flips = np.asarray(errors_deg, np.float64) > FLIP_DEG
    pair_marked = np.asarray(marked_a, bool) | np.asarray(marked_b, bool)
    n = int(flips.sum())
    return {"flips": n,
            "flips_marked_pct": 100.0 * float(pair_marked[flips].mean()) if n else None,
            "pairs_marked_pct": 100.0 * float(pair_marked.mean()) if len(flips) else None}


def keypoint_spread(kp: np.ndarray) -> np.ndarray:
    """Median pairwise distance between the keypoints of each set, (V, K, 3) -> (V,); 0 for a
    set collapsed to one point (K < 2 gives 0 too: no spread to measure)."""
    kp = np.asarray(kp, np.float64)
    if kp.shape[1] < 2:
        return np.zeros(len(kp))
    i, j = np.triu_indices(kp.shape[1], 1)
    return np.median(np.linalg.norm(kp[:, i] - kp[:, j], axis=-1), axis=1)


def risk_coverage(errors_deg: np.ndarray, confidence: np.ndarray, threshold: float,
                  limit_deg: float = PROMISE_DEG) -> dict:
    """The trust gate at one threshold: views (errors (V,) degrees, confidence (V,)) with
    confidence >= threshold are published -> {"coverage": % published, "risk": % of the
    published more than limit_deg off (0 when none is published), "published": count}."""
    errors, conf = np.asarray(errors_deg, np.float64), np.asarray(confidence, np.float64)
    published = conf >= threshold
    n = int(published.sum())
    risk = 100.0 * float(np.mean(errors[published] > limit_deg)) if n else 0.0
    return {"coverage": 100.0 * n / max(len(errors), 1), "risk": risk, "published": n}


def best_coverage(errors_deg: np.ndarray, score: np.ndarray, max_risk: float = 1.0,
                  limit_deg: float = PROMISE_DEG) -> dict:
    """The most any threshold on score can publish at a risk of at most max_risk %, with the
    threshold chosen on these very views (errors (V,) degrees, score (V,), higher = more
    trusted): an upper bound for any calibration of that score, not a threshold to deploy.
    -> {"coverage": %, "risk": %, "published": count, "threshold": the score it takes (None
    when even the best-scored views exceed max_risk)}. Views of equal score are published
    together, as a gate would."""
    errors, score = np.asarray(errors_deg, np.float64), np.asarray(score, np.float64)
    order = np.argsort(-score, kind="stable")
    s, bad = score[order], errors[order] > limit_deg
    # a cut may only fall after the last view of a run of equal scores
    ends = np.flatnonzero(np.append(s[1:] != s[:-1], True)) if len(s) else np.zeros(0, int)
    risk = 100.0 * np.cumsum(bad)[ends] / (ends + 1)
    ok = np.flatnonzero(risk <= max_risk + 1e-9)
    if not len(ok):
        return {"coverage": 0.0, "risk": 0.0, "published": 0, "threshold": None}
    cut = ends[ok[-1]]
    return {"coverage": 100.0 * (cut + 1) / len(s), "risk": float(risk[ok[-1]]),
            "published": int(cut + 1), "threshold": float(s[cut])}
