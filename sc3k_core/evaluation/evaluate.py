"""Evaluation of a checkpoint (docs/ARCHITECTURE.md, Evaluation): canonical inputs, the
`upright` and `so3` rotation protocols, the deployment protocols (`table`, partial `so3`) and
robustness sweeps.

Every condition runs the node's own pipeline: each perturbed, rotated view (raw points, any
size) goes through ``KeypointEstimator.estimate_many`` (the node's decimation and
normalisation, one batched forward), and its keypoints come back in the view's frame. The
metrics compare them, rotated back, with the object's clean canonical cloud in its unit sphere
(centred, radius 1): that cloud is the reference for inclusivity, coverage and DAS, the source
of every view, and the only input of the self-symmetry test (never the model).

A condition may give the estimator the views' gravity "up" (`_up` conditions: the same views
as the condition without it, the canonicaliser then searches yaw only). Every condition also
reports how well the estimator's own ambiguity signals (near-symmetry axes of the observed
cloud, low frame confidence) mark the pairs whose strict pose is off by a discrete flip.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import itertools
import sys
from typing import NamedTuple
import zlib

import numpy as np
from tqdm import tqdm

from sc3k_core.data.readers import CloudRecord
from sc3k_core.data.views import add_noise, any_view, dense_resample, random_subset, table_view
from sc3k_core.evaluation import metrics
from sc3k_core.geometry import random_rotations, rotation_angle_deg
from sc3k_core.inference.estimator import KeypointEstimator
from sc3k_core.preprocess import decimate, DECIMATION_METHODS, prepare_cloud, strided_indices
from sc3k_core.symmetry import AXIS_TURNS, self_symmetries
from sc3k_core.turns import group_indices, TURNS


NOISE_LEVELS = (0.0, 0.02, 0.04, 0.06)
DECIMATION_LEVELS = (2048, 1024, 512, 256, 128, 64)
# The dense sweep: each test cloud resampled to this many points (jitter in unit-sphere units)
# and brought back to the model's size by each decimation method -- the quality check behind
# the choice of the node's default sampler.
DENSE_POINTS, DENSE_JITTER = 50_000, 0.003
SWEEPS = ("noise", "decimation", "partial", "dense")
PROTOCOLS = ("none", "upright", "so3", "table")
# Protocols where the object stands upright, so its canonical up is a gravity direction a robot
# knows; under `so3` the object's own up is not gravity, so a prior there would be a leak.
UP_PROTOCOLS = ("none", "upright", "table")
# A view whose frame confidence is below this is marked ambiguous. Chosen on the val split
# (docs/RESULTS.md, The ambiguity report): the lowest of MARKING_SWEEP at which the marks catch
# 90 % of the strict flips of both noisy conditions; a pick task reading the node's confidence
# uses the same cut.
CONFIDENCE_THRESHOLD = 0.7
# Also reported per condition ("marking_sweep"): how many flips each confidence threshold
# would mark, and at what share of the pairs; a pick task chooses its threshold from it.
MARKING_SWEEP = (0.5, 0.6, 0.7, 0.8, 0.9)
# Pose-confidence thresholds whose risk (published poses > 10 degrees off, modulo symmetry) and
# coverage (share published) every condition reports: the trust gate's risk-coverage curve.
TRUST_SWEEP = (0.0, 0.5, 0.7, 0.8, 0.85, 0.9, 0.93, 0.95, 0.97, 0.98, 0.99, 0.995)
# The risk a pick task is promised (% of published poses > 10 degrees off): the default of
# sc3k-eval --max-risk, at which the best reachable coverage is reported.
GATE_RISK_PCT = 1.0
BATCH = 32  # views per batched forward
# A model whose keypoints collapsed must never read as a perfect one (ME 0, pose error 0):
# below these the condition is flagged. Object radius is 1; a bathtub's keypoints sit ~1 apart.
MIN_SPREAD = 0.05  # median pairwise keypoint distance, object radii
MIN_COVERAGE = 10.0  # %


@dataclass(frozen=True)
class Condition:
    """One evaluated condition: how each view of an object is made.

    Order per view: resample -> FPS decimation -> pose (+ visibility when partial) -> random
    subset -> noise. Lengths are in object radii (the reference cloud has radius 1)."""

    protocol: str = "so3"  # none | upright | so3 | table
    partial: bool = False  # single view, hidden point removal from the protocol's camera
    noise: float = 0.0  # Gaussian sigma
    subset: int = 0  # keep a random subset of this many points (0: all)
    resample: int = 0  # a fresh resampling of the surface per view, this many points (0: off)
    fps_points: int = 0  # FPS decimation of the object first (the decimation sweep; 0: off)
    decimation: str = ""  # the estimator's decimation for this condition ("": its own)
    label: str = ""  # a fixed name (the original sweeps keep their results.json keys)
    up_prior: bool = False  # give the estimator each view's true up direction

    def __post_init__(self):
        if self.up_prior and self.protocol not in UP_PROTOCOLS:
            raise ValueError(f"condition '{self.name}': an up prior needs an upright object "
                             f"(protocol {'|'.join(UP_PROTOCOLS)}), not {self.protocol}")

    @property
    def name(self) -> str:
        if self.label:
            return self.label
        parts = [self.protocol, "partial" if self.partial else "whole"]
        parts += [f"n{self.noise:g}"] if self.noise else []
        parts += [f"p{self.subset}"] if self.subset else []
        parts += [f"r{self.resample}"] if self.resample else []
        parts += ["up"] if self.up_prior else []
        return "_".join(parts)

    @property
    def view_name(self) -> str:
        """The name that seeds the views: the up prior changes the answer, never the views, so
        `table_partial_n0.005_up` sees exactly the views of `table_partial_n0.005`."""
        return dataclasses.replace(self, up_prior=False).name


def parse_condition(name: str) -> Condition:
    """Inverse of Condition.name for the named scheme:
    <protocol>_<whole|partial>[_n<sigma>][_p<points>][_r<points>][_up], e.g.
    table_partial_n0.005, so3_whole_n0.01_p1024, table_partial_n0.005_up. Raises ValueError
    naming the bad part (or an up prior on a protocol without gravity)."""
    parts = name.split("_")
    if len(parts) < 2 or parts[0] not in PROTOCOLS or parts[1] not in ("whole", "partial"):
        raise ValueError(f"condition '{name}': expected <{'|'.join(PROTOCOLS)}>_<whole|partial>"
                         "[_n<sigma>][_p<points>][_r<points>][_up]")
    up_prior = parts[-1] == "up"
    parts = parts[:-1] if up_prior else parts
    fields = {"n": ("noise", float), "p": ("subset", int), "r": ("resample", int)}
    values: dict = {}
    for part in parts[2:]:
        key, conv = fields.get(part[:1], (None, None))
        try:
            if key is None or key in values:
                raise ValueError
            values[key] = conv(part[1:])
            if values[key] < 0:
                raise ValueError
        except ValueError:
            raise ValueError(f"condition '{name}': bad part '{part}'") from None
    return Condition(parts[0], parts[1] == "partial", up_prior=up_prior, **values)


# The deployment rows: what a robot's camera delivers; the `_up` row is the table row's views
# with the gravity direction a robot knows given to the estimator.
DEPLOYMENT = ("so3_whole", "so3_whole_n0.01_p1024", "table_partial_n0.005",
              "table_partial_n0.005_up", "so3_partial_n0.005")


def standard_conditions() -> list[tuple[Condition, int]]:
    """The original rows (results.json names kept): (condition, views per object; 0 = the
    run's --rotations)."""
    return [(Condition("none", label="canonical"), 1), (Condition("upright", label="upright"), 0),
            (Condition("so3", label="so3"), 0)]


def sweep_conditions(sweeps: tuple = ()) -> list[tuple[Condition, int]]:
    """The robustness sweeps (so3 protocol), original names: (condition, 0)."""
    jobs = []
    if "noise" in sweeps:
        jobs += [(Condition(noise=s, label=f"so3_noise_{s:g}"), 0) for s in NOISE_LEVELS]
    if "decimation" in sweeps:
        jobs += [(Condition(fps_points=n, label=f"so3_points_{n}"), 0) for n in DECIMATION_LEVELS]
    if "partial" in sweeps:
        jobs += [(Condition(partial=True, label="so3_partial"), 0)]
    if "dense" in sweeps:
        # A fresh resampling per view, so ME here also measures stability across sensor-like
        # resamplings of the same object, not only across rotations.
        jobs += [(Condition(resample=DENSE_POINTS, decimation=m, label=f"so3_dense_{m}"), 0)
                 for m in DECIMATION_METHODS]
    return jobs


class EvalObject(NamedTuple):
    """One object of the evaluation set, all in its canonical unit sphere."""

    name: str
    cloud: np.ndarray  # (N, 3) float32 clean canonical cloud, centred, radius 1
    annotations: np.ndarray  # (A, 3) annotated keypoints, same frame (A = 0: none)
    semantic_ids: np.ndarray  # (A,)
    turns: np.ndarray  # (S, 3, 3) self-symmetry turns of the cloud (symmetry.self_symmetries)


def prepare_objects(records: list[CloudRecord], seed: int = 0) -> list[EvalObject]:
    """Records (raw points, any frame) -> EvalObjects: normalised by preprocess.prepare_cloud,
    the same normalisation the estimator applies. Each object's symmetry test draws from its
    own stream (seed, name), so an object's symmetries do not depend on which others are
    evaluated (--limit)."""
    out = []
    for rec in records:
        rng = condition_seed(seed, rec.name)
        prepared = prepare_cloud(rec.points)
        norm = prepared.normalization
        has_ann = rec.keypoints is not None and len(rec.keypoints) > 0
        anns = norm.apply(rec.keypoints) if has_ann else np.zeros((0, 3), np.float32)
        ids = rec.semantic_ids if has_ann and rec.semantic_ids is not None \
            else np.zeros(len(anns), np.int64)
        out.append(EvalObject(rec.name, prepared.points, anns, ids,
                              self_symmetries(prepared.points, rng=rng)))
    return out


def make_view(cloud: np.ndarray, cond: Condition, rng: np.random.Generator, rotation: np.ndarray,
              up_axis: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """One view of a canonical cloud (N, 3) under cond -> (view (M, 3) float32, R (3, 3)) with
    the view in a frame where the object is turned by R (view ~ object @ R.T). rotation (3, 3)
    is the protocol's draw (ignored by `table`, which draws its own camera and yaw). For an
    upright protocol the view's gravity up is R[:, up_axis] (what an up prior is given)."""
    pts = cloud
    if cond.resample:
        pts = dense_resample(pts, cond.resample, DENSE_JITTER, rng)
    if cond.fps_points:
        pts = decimate(pts, cond.fps_points, "fps", rng)
    if cond.protocol == "table":
        view, R = table_view(pts, rng, up_axis, cond.partial)
    else:
        view, R = any_view(pts, rotation, rng, cond.partial), rotation
    view = random_subset(view, cond.subset, rng)
    return add_noise(view, cond.noise, rng), R


class ViewAnswers(NamedTuple):
    """The estimator's answers for V views."""

    keypoints: np.ndarray  # (V, K, 3) float64, each in its view's frame
    confidence: np.ndarray  # (V,) Estimate.confidence
    symmetry_axes: np.ndarray  # (V,) int, len(est.symmetry_axes(...)) (0 when not asked)
    rotations: np.ndarray | None = None  # (V, 3, 3) the poses' R (against the checkpoint's)
    pose_confidence: np.ndarray | None = None  # (V,) Estimate.pose_confidence
    signals: object = None  # trust.Signals of the estimates
    translations: np.ndarray | None = None  # (V, 3) the poses' t (the object's origin)


def view_estimates(est: KeypointEstimator, views: list[np.ndarray], decimation: str = "",
                   ups: np.ndarray | None = None, axes: bool = True) -> ViewAnswers:
    """The node's answer for raw views [(M_v, 3)] (estimate_many: its decimation,
    normalisation and model), BATCH views per forward. decimation: the estimator's decimation
    for these views ("" = its current setting); ups: None or (V, 3) gravity up of each view in
    its frame; axes: also run est.symmetry_axes on each view."""
    from sc3k_core.inference.trust import Signals
    saved = est.settings
    found = []
    try:
        if decimation:
            est.configure(decimation=decimation)
        for k in range(0, len(views), BATCH):
            # prepared once, so symmetry_axes sees exactly the cloud the estimate came from
            prepared = [est.prepare(v) for v in views[k:k + BATCH]]
            up = None if ups is None else np.asarray(ups)[k:k + BATCH]
            for p, e in zip(prepared, est.estimate_many(prepared, up=up)):
                found.append((e, len(est.symmetry_axes(e, p)) if axes else 0))
    finally:
        est.set_settings(saved)  # immutable settings: swapping the object back restores them
    es = [e for e, _ in found]
    poses = [est.poses.object_pose(e) for e in es]
    return ViewAnswers(np.stack([e.keypoints for e in es]),
                       np.array([e.confidence for e in es], np.float64),
                       np.array([n for _, n in found]), np.stack([p.R for p in poses]),
                       np.array([e.pose_confidence for e in es], np.float64), Signals.of(es),
                       np.stack([p.t for p in poses]))


def condition_seed(seed: int, name: str) -> np.random.Generator:
    """A condition's random stream depends on its name, not on which other conditions run."""
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def condition_views(objects: list[EvalObject], cond: Condition, n_views: int, seed: int,
                    up_axis: int = 1) -> tuple[list[np.ndarray], np.ndarray]:
    """The views of a condition: n_views per object, object-major -> (views [(M, 3)] of
    length O * n_views, R (O * n_views, 3, 3) with view ~ object @ R.T). Seeded by
    cond.view_name, so an up-prior condition gets its twin's views."""
    rng = condition_seed(seed, cond.view_name)
    draws = random_rotations(len(objects) * n_views, cond.protocol if cond.protocol != "table"
                             else "none", rng, up_axis)
    views, R = [], np.empty((len(objects) * n_views, 3, 3))
    for v, (obj, _) in enumerate(itertools.product(objects, range(n_views))):
        view, R[v] = make_view(obj.cloud, cond, rng, draws[v], up_axis)
        views.append(view)
    return views, R


def run_condition(est: KeypointEstimator, objects: list[EvalObject], cond: Condition,
                  n_views: int, seed: int, up_axis: int = 1,
                  confidence_threshold: float = CONFIDENCE_THRESHOLD,
                  offset: np.ndarray | None = None) -> dict:
    """Metrics of one condition over n_views views per object (see the module docstring).
    With cond.up_prior each view's true up, R[:, up_axis], goes to the estimator. offset
    (3, 3): the model's frame against the dataset's (frame_offset; a model trained on
    unaligned clouds learns a frame of its own): the per-view errors read the truth in it."""
    n_obj = len(objects)
    views, R = condition_views(objects, cond, n_views, seed, up_axis)
    answers = view_estimates(est, views, cond.decimation,
                             R[:, :, up_axis] if cond.up_prior else None)
    kp = answers.keypoints.reshape(n_obj, n_views, -1, 3)
    marked = ambiguous_views(answers, confidence_threshold)
    R = R.reshape(n_obj, n_views, 3, 3)
    back = np.einsum("ijkc,ijcd->ijkd", kp, R)  # rotated back to the object frame: k @ R
    out = surface_metrics(back, objects)
    out.update({"objects": n_obj, "rotations_per_object": n_views,
                "points_per_view_mean": float(np.mean([len(v) for v in views])),
                **view_marking(answers, confidence_threshold)})
    if n_views > 1:
        sweep = {th: ambiguous_views(answers, th).reshape(n_obj, n_views)
                 for th in MARKING_SWEEP}
        out.update(pair_metrics(kp, R, objects, marked.reshape(n_obj, n_views), sweep,
                                answers.rotations.reshape(n_obj, n_views, 3, 3)))
    out.update(view_pose_metrics(answers, R, objects,
                                 est.threshold_for(up_prior=bool(cond.up_prior)),
                                 est.turns_for(up_prior=bool(cond.up_prior)), offset))
    out.update(degeneracy(back, out))
    return out


def view_turn_errors(answers: ViewAnswers, R: np.ndarray, objects: list[EvalObject],
                     offset: np.ndarray | None = None) -> np.ndarray:
    """(V, 4) each view's absolute pose error (degrees) modulo its object's self-symmetry,
    against the truth turned by turns.TURNS[m]: column 0 is the error itself, column m the
    error were the object turned 180 degrees about its axis m. The promise of a group of
    declared turns reads the smallest of its columns (promise_errors). R: (O, V', 3, 3) the
    views' true rotations."""
    n_views = R.shape[1]
    sym = metrics.with_identity([o.turns for o in objects for _ in range(n_views)])
    truth = R.reshape(-1, 3, 3)
    G = np.eye(3) if offset is None else np.asarray(offset, np.float64)
    return np.array([[min(float(rotation_angle_deg(p, t @ S @ G @ T)) for S in ts)
                      for T in TURNS] for p, t, ts in zip(answers.rotations, truth, sym)])


def view_errors_sym(answers: ViewAnswers, R: np.ndarray, objects: list[EvalObject]
                    ) -> np.ndarray:
    """(V,) each view's absolute pose error (degrees) modulo its object's self-symmetry: the
    pose (against the checkpoint's reference, in the canonical object frame) against the
    view's true rotation R (O, V', 3, 3) -- strict front / back."""
    return view_turn_errors(answers, R, objects)[:, 0]


def promise_errors(turn_errors: np.ndarray, turns: tuple) -> np.ndarray:
    """(V,) the errors (view_turn_errors (V, 4)) modulo the group the named turns generate:
    what the promise of a pose declaring those turns reads."""
    return np.asarray(turn_errors)[:, list(group_indices(turns))].min(1)


def view_pose_metrics(answers: ViewAnswers, R: np.ndarray, objects: list[EvalObject],
                      default_threshold: float | None = None, turns: tuple = (),
                      offset: np.ndarray | None = None) -> dict:
    """Per-view pose errors, strict front / back (modulo the object's own symmetry: `_sym`)
    and modulo the promise's turns too (`_promise`), the trust gate's risk and coverage
    (metrics.risk_coverage, on the promise) over TRUST_SWEEP thresholds of the pose
    confidence and at default_threshold (the checkpoint's own, what the node's default gate
    applies) as "trust_default" when given, the share of its published poses off by a
    declared turn only, and the field's metrics (field_metrics)."""
    turn_errors = view_turn_errors(answers, R, objects, offset)
    errors, strict = promise_errors(turn_errors, turns), turn_errors[:, 0]
    out = {"promise_turns": "".join(turns),
           "view_error_median_deg_sym": float(np.median(strict)),
           "view_within_10_sym": 100.0 * float(np.mean(strict <= metrics.PROMISE_DEG)),
           "view_flip_rate_sym": 100.0 * float(np.mean(strict > metrics.FLIP_DEG)),
           "view_error_median_deg_promise": float(np.median(errors)),
           "view_within_10_promise": 100.0 * float(np.mean(errors <= metrics.PROMISE_DEG)),
           "view_flip_rate_promise": 100.0 * float(np.mean(errors > metrics.FLIP_DEG)),
           "pose_confidence_median": float(np.median(answers.pose_confidence))}
    out["trust_sweep"] = {f"{th:g}": metrics.risk_coverage(errors, answers.pose_confidence, th)
                          for th in TRUST_SWEEP}
    if default_threshold is not None:
        published = answers.pose_confidence >= default_threshold
        out["trust_default"] = {"threshold": float(default_threshold), **metrics.risk_coverage(
            errors, answers.pose_confidence, default_threshold),
            "strict_risk": metrics.risk_coverage(strict, answers.pose_confidence,
                                                 default_threshold)["risk"],
            "turned_only": 100.0 * float(np.mean((strict > metrics.PROMISE_DEG)[published] &
                                                 (errors <= metrics.PROMISE_DEG)[published]))
            if published.any() else 0.0}
    out["trust_best"] = best_gate_coverage(errors, answers, turns)
    out.update(field_metrics(answers, R, objects, turns, errors, offset))
    return out


# BOP's MSSD recall averages the recall over these thresholds (shares of the diameter)
MSSD_THRESHOLDS = tuple(np.round(np.arange(0.05, 0.51, 0.05), 2))
ADDS_THRESHOLD = 0.1  # ADD-S: mean closest-point distance under 0.1 of the diameter
FIELD_POINTS = 256  # object points the distance metrics use


def field_metrics(answers: ViewAnswers, R: np.ndarray, objects: list[EvalObject],
                  turns: tuple, promise: np.ndarray, offset: np.ndarray | None = None) -> dict:
    """The field's pose metrics of the published poses (rigid: R and t against the truth's
    rotation and the object's centre, its true size), so our table reads next to the
    category-level literature. BOP's MSSD recall (Hodan et al., ECCV 2020 challenge): the
    maximum distance of the object's points under the two poses, the smallest over its
    symmetries (here the object's own and the declared turns), recall averaged over
    MSSD_THRESHOLDS of the diameter. NOCS-style shares (Wang et al., CVPR 2019) within 5 and
    10 degrees, the declared turn forgiven as NOCS forgives a phone's (the promise's errors).
    ADD-S under 0.1 of the diameter (Hinterstoisser et al., ACCV 2012; symmetric: the mean
    closest-point distance)."""
    from scipy.spatial import cKDTree
    n_views = R.shape[1]
    truth = R.reshape(-1, 3, 3)
    group = TURNS[list(group_indices(turns))]
    G = np.eye(3) if offset is None else np.asarray(offset, np.float64)
    mssd, adds = [], []
    for o, obj in enumerate(objects):
        pts = obj.cloud[strided_indices(len(obj.cloud), FIELD_POINTS)].astype(np.float64)
        diameter = max(metrics.diameter(obj.cloud), 1e-9)
        tree = cKDTree(pts)
        # the object's points in the model's frame are pts @ G (G: the frame offset)
        syms = [S @ G @ T for S in metrics.with_identity([obj.turns])[0] for T in group]
        for v in range(o * n_views, (o + 1) * n_views):
            est_pts = pts @ G @ answers.rotations[v].T + answers.translations[v]
            mssd.append(min(float(np.linalg.norm(est_pts - pts @ G @ (truth[v] @ S).T,
                                                 axis=1).max()) for S in syms) / diameter)
            # the estimated points in the object's frame, nearest true point
            adds.append(float(tree.query(est_pts @ truth[v])[0].mean()) / diameter)
    mssd, adds = np.array(mssd), np.array(adds)
    return {"bop_mssd_recall": 100.0 * float(np.mean([np.mean(mssd < t)
                                                     for t in MSSD_THRESHOLDS])),
            "nocs_5deg": 100.0 * float(np.mean(promise <= 5.0)),
            "nocs_10deg": 100.0 * float(np.mean(promise <= 10.0)),
            "adds_01d": 100.0 * float(np.mean(adds < ADDS_THRESHOLD))}


def best_gate_coverage(errors: np.ndarray, answers: ViewAnswers, turns: tuple = ()) -> dict:
    """What a gate could publish at GATE_RISK_PCT % risk on these views with the threshold
    chosen on them (metrics.best_coverage, an upper bound): on the calibrated pose confidence
    and on each raw signal alone (read modulo the promise's turns, as the gate reads them),
    so a shortfall reads as the signals' (no calibration of them can do better) or the
    calibration's. errors: (V,) degrees off the promise. A raw signal's "threshold" is on its
    trust feature's scale (logit, minus the log residual)."""
    out = {"max_risk": GATE_RISK_PCT,
           "pose_confidence": metrics.best_coverage(errors, answers.pose_confidence,
                                                    GATE_RISK_PCT)}
    if answers.signals is not None:
        f = answers.signals.features(turns)
        # trust.FEATURES: higher class confidence and proposal mass, lower residual = trusted
        for name, score in (("frame_confidence", f[:, 0]), ("proposal_mass", f[:, 1]),
                            ("keypoint_residual", -f[:, 2])):
            out[name] = metrics.best_coverage(errors, score, GATE_RISK_PCT)
    return out


def ambiguous_views(answers: ViewAnswers, confidence_threshold: float) -> np.ndarray:
    """(V,) bool: the views the estimator itself marks ambiguous, from what a deployed node
    has (no ground truth): the observed cloud has a near-symmetry axis, or the frame scorer
    put less than confidence_threshold of its probability near the chosen frame."""
    return (answers.symmetry_axes > 0) | (answers.confidence < confidence_threshold)


def view_marking(answers: ViewAnswers, confidence_threshold: float) -> dict:
    """Share of the V views marked ambiguous (%), by cause, and the median frame confidence:
    the base rate that flips_marked_pct must beat (marking every view marks every flip)."""
    return {"marked_pct": 100.0 * float(np.mean(ambiguous_views(answers,
                                                                confidence_threshold))),
            "symmetric_pct": 100.0 * float(np.mean(answers.symmetry_axes > 0)),
            "low_confidence_pct": 100.0 * float(np.mean(answers.confidence
                                                        < confidence_threshold)),
            "confidence_median": float(np.median(answers.confidence))}


def surface_metrics(back: np.ndarray, objects: list[EvalObject]) -> dict:
    """Inclusivity, coverage, DAS of keypoints back (O, V, K, 3) in each object's frame."""
    n_views = back.shape[1]
    per_view = [(metrics.inclusivity(kp, o.cloud, 0.05), metrics.inclusivity(kp, o.cloud, 0.1),
                 metrics.coverage(kp, o.cloud)) for o, views in zip(objects, back) for kp in views]
    inc05, inc10, cov = np.mean(per_view, axis=0)
    out = {"inclusivity_0.05": float(inc05), "inclusivity_0.1": float(inc10),
           "coverage": float(cov)}
    if any(len(o.annotations) for o in objects):
        # DAS per view index, averaged: each index gives one labelling of every instance.
        anns, ids = [o.annotations for o in objects], [o.semantic_ids for o in objects]
        scores = [metrics.das(list(back[:, j]), anns, ids) for j in range(n_views)]
        out.update({f"das_{k}": float(np.mean([s[k] for s in scores]))
                    for k in ("forward", "backward", "das")})
    return out


def pair_metrics(kp: np.ndarray, R: np.ndarray, objects: list[EvalObject],
                 marked: np.ndarray | None = None, sweep: dict | None = None,
                 poses: np.ndarray | None = None) -> dict:
    """ME and pose error over all view pairs of each object, strict and modulo the object's
    self-symmetries; with marked (O, V) bool (ambiguous_views) also how many strict flips fall
    on a marked pair, and with sweep (threshold -> (O, V) bool) the same per confidence
    threshold ("marking_sweep"). kp: (O, V, K, 3) in the view frames; R: (O, V, 3, 3).
    poses: (O, V, 3, 3) the published poses' rotations: the pose errors are then theirs
    (P_b P_a^T, what a robot acts on) and the keypoint Procrustes errors (SC3K's, the
    paper's metric) are kept with a "kp_" prefix; None: the keypoints' only."""
    pairs = list(itertools.combinations(range(kp.shape[1]), 2))
    a_idx, b_idx = (list(t) for t in zip(*pairs))
    K = kp.shape[2]
    ka, kb = kp[:, a_idx].reshape(-1, K, 3), kp[:, b_idx].reshape(-1, K, 3)
    Ra, Rb = R[:, a_idx].reshape(-1, 3, 3), R[:, b_idx].reshape(-1, 3, 3)
    turns = metrics.with_identity([o.turns for o in objects for _ in pairs])
    me = metrics.matching_errors(ka, kb, Ra, Rb)
    me_sym = metrics.sym_matching_errors(ka, kb, Ra, Rb, turns)
    out = {"me_mean": float(me.mean()), "me_std": float(me.std()),
           "me_mean_sym": float(me_sym.mean()), "me_std_sym": float(me_sym.std())}
    kp_strict = metrics.pose_errors_deg(ka, kb, Ra, Rb)
    kp_sym = metrics.sym_pose_errors_deg(ka, kb, Ra, Rb, turns)
    strict, sym = kp_strict, kp_sym
    if poses is not None:
        Pa, Pb = poses[:, a_idx].reshape(-1, 3, 3), poses[:, b_idx].reshape(-1, 3, 3)
        rel = Pb @ np.swapaxes(Pa, 1, 2)
        strict = metrics.rotation_angles_deg(rel, Rb @ np.swapaxes(Ra, 1, 2))
        sym = metrics.sym_relative_errors_deg(rel, Ra, Rb, turns)
        out.update({f"kp_{k}": v for k, v in metrics.pose_error_summary(kp_strict).items()})
        out.update({f"kp_{k}": v for k, v in
                    metrics.pose_error_summary(kp_sym, "_sym").items()})
    out.update(metrics.pose_error_summary(strict))

    def marking(m: np.ndarray) -> dict:  # per-view marks (O, V) -> flip_marking of the pairs
        return metrics.flip_marking(strict, m[:, a_idx].reshape(-1), m[:, b_idx].reshape(-1))

    if marked is not None:
        out.update(marking(marked))
    if sweep:
        out["marking_sweep"] = {f"{th:g}": marking(m) for th, m in sweep.items()}
    out.update(metrics.pose_error_summary(sym, "_sym"))
    out["pairs"] = len(ka)
    out["objects_with_symmetry"] = int(sum(len(o.turns) > 0 for o in objects))
    return out


def degeneracy(back: np.ndarray, summary: dict) -> dict:
    """{"keypoint_spread", "degenerate", "warnings"} for keypoints back (O, V, K, 3): collapsed
    (median pairwise distance under MIN_SPREAD), non-finite, or no coverage."""
    flat = back.reshape(-1, *back.shape[2:])
    finite = bool(np.isfinite(flat).all())
    spread = float(np.median(metrics.keypoint_spread(flat))) if finite else float("nan")
    warnings = []
    if not finite:
        warnings.append("non-finite keypoints")
    elif spread < MIN_SPREAD:
        warnings.append(f"keypoints collapsed: median pairwise distance {spread:.4f} < "
                        f"{MIN_SPREAD} object radii")
    if summary["coverage"] < MIN_COVERAGE:
        warnings.append(f"coverage {summary['coverage']:.1f} % < {MIN_COVERAGE:g} %")
    return {"keypoint_spread": spread, "degenerate": bool(warnings), "warnings": warnings}


def evaluate(est: KeypointEstimator, objects: list[EvalObject], rotations: int = 4,
             sweeps: tuple = (), seed: int = 0, up_axis: int = 1, progress: bool = True,
             conditions: list[Condition] | None = None,
             confidence_threshold: float = CONFIDENCE_THRESHOLD,
             offset: np.ndarray | None = None) -> dict:
    """name -> metrics for each condition: the standard ones (+ sweeps) when `conditions` is
    None, else those conditions (+ sweeps). objects: prepare_objects(records); rotations:
    views per object (canonical: 1); confidence_threshold: below it a view is marked
    ambiguous (ambiguous_views)."""
    jobs = standard_conditions() if conditions is None else [(c, 0) for c in conditions]
    jobs += sweep_conditions(sweeps)
    names = [c.name for c, _ in jobs]
    if len(set(names)) != len(names):
        raise ValueError(f"a condition is listed twice: {', '.join(names)}")
    results = {}
    for cond, n_views in tqdm(jobs, desc="evaluating", disable=not progress):
        results[cond.name] = run_condition(est, objects, cond, n_views or rotations, seed,
                                           up_axis, confidence_threshold, offset)
    return results


def symmetry_census(objects: list[EvalObject]) -> dict:
    """How many objects have each axis turn as a self-symmetry (the report's top level)."""
    counts = {f"turn_{axis}": int(sum(any(np.allclose(S, AXIS_TURNS[k]) for S in o.turns)
                                      for o in objects)) for k, axis in enumerate("xyz")}
    return {"objects": len(objects), **counts}


def data_up_axis(est) -> int:
    """The evaluation data's up axis (KeypointNet's y): the checkpoint's augment.up_axis, the
    up of the clouds it trained on. Not model.up_axis: a model trained on unaligned clouds has
    a frame of its own, with its own up (model.up_axis, model.up_sign)."""
    return int(est.meta.get("config", {}).get("augment", {}).get("up_axis", 1))


def warn_degenerate(results: dict, prog: str = "sc3k-eval") -> list[str]:
    """Print one stderr line per degenerate condition; returns the messages (for results.json,
    without the program prefix)."""
    messages = [f"{name}: degenerate keypoints ({'; '.join(r['warnings'])}); its ME, pose and "
                "DAS figures say nothing" for name, r in results.items() if r.get("degenerate")]
    for message in messages:
        print(f"{prog}: warning: {message}", file=sys.stderr)
    return messages


COLUMNS = [("inclusivity_0.05", "Inc@0.05"), ("inclusivity_0.1", "Inc@0.1"), ("coverage", "Cov"),
           ("das_das", "DAS"), ("das_forward", "DAS fwd"), ("das_backward", "DAS bwd"),
           ("me_mean", "ME"), ("me_std", "ME std"), ("me_mean_sym", "ME sym"),
           ("pose_err_mean_deg", "pose mean (deg)"), ("pose_err_median_deg", "pose median (deg)"),
           ("pose_err_median_deg_sym", "pose median sym"), ("flip_rate", "flip %"),
           ("flip_rate_sym", "flip % sym"), ("within_10", "<=10 deg %"),
           ("within_10_sym", "<=10 deg % sym"), ("flips_marked_pct", "flips marked %"),
           ("marked_pct", "marked %"), ("confidence_median", "conf median")]


def markdown_table(results: dict) -> str:
    """One row per condition; degenerate conditions are marked in their name cell."""
    lines = ["| condition | " + " | ".join(c for _, c in COLUMNS) + " |",
             "|---|" + "---|" * len(COLUMNS)]
    for name, r in results.items():
        cells = []
        for key, _ in COLUMNS:
            v = r.get(key)
            digits = 3 if key.startswith("me") else 2
            cells.append("-" if v is None else f"{v:.{digits}f}")
        flag = " **DEGENERATE**" if r.get("degenerate") else ""
        lines.append(f"| {name}{flag} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def streams_table(streams: dict) -> str:
    """stream_eval's conditions, tracked beside untracked (errors modulo symmetry; the
    turntable rows: strict relative errors after lock-in and frame-to-frame jumps), and what
    the default gate publishes of the tracked poses."""
    lines = ["| stream condition | tracked: flips % / within 10 % / median deg | untracked: "
             "flips % / within 10 % / median deg | tracked jump p95 deg | tracked, default "
             "gate: published % / off the promise (turntables: flips beyond a declared "
             "turn) |", "|---|---|---|---|---|"]
    for name, r in streams.items():
        cells = []
        for key in ("tracked", "untracked"):
            t = r[key]
            if "flips_sym" in t:
                cells.append(f"{t['flips_sym']:.1f} / {t['within_10_sym']:.1f} / "
                             f"{t['median_deg_sym']:.2f}")
            else:
                flips = 100.0 * t["flips"] / max(t["frames_evaluated"], 1)
                cells.append(f"{flips:.1f} / {t.get('within_10_pct', float('nan')):.1f} / "
                             f"{t.get('median_error_deg', float('nan')):.2f} (strict)")
        jump = r["tracked"].get("jump_p95_deg")
        shown = r["tracked"].get("published_pct")
        # a turntable's truth is relative to its first frame after lock-in: its promise is read
        # as flips beyond a declared turn, not as 10 degrees from an absolute truth
        t = r["tracked"]
        off = t.get("published_flips_promise", t.get("published_off_promise"))
        gate = "-" if shown is None else f"{shown:.1f} / {off}"
        lines.append(f"| {name} | {cells[0]} | {cells[1]} | "
                     f"{'-' if jump is None else f'{jump:.2f}'} | {gate} |")
    return "\n".join(lines)


def frame_offset(est: KeypointEstimator, objects: list[EvalObject], seed: int = 0,
                 n_views: int = 4, inlier_deg: float = 15.0) -> tuple[np.ndarray, float]:
    """The rotation G between the dataset's canonical frame and the frame a model learned
    (a model trained on unaligned clouds has a frame of its own): its poses read R S G T for
    a view turned by R, S one of the object's own symmetries, T a declared turn. Fitted on
    these objects' whole clean views (another split than the one evaluated): the candidate
    R^T P with the most views within inlier_deg, then the mean of its inliers brought back to
    a rotation -> (G (3, 3), the share of views it explains)."""
    from msg_tools.rotation import nearest_rotations
    cond = parse_condition("so3_whole")
    views, R = condition_views(objects, cond, n_views, seed)
    answers = view_estimates(est, views, axes=False)
    group = TURNS[list(group_indices(est.symmetric_turns))]
    sym = metrics.with_identity([o.turns for o in objects for _ in range(n_views)])
    P = answers.rotations

    def explained(G):  # per view: (error, the S and T that give it)
        out = []
        for p, r, ss in zip(P, R, sym):
            out.append(min(((float(rotation_angle_deg(p, r @ S @ G @ T)), S, T)
                            for S in ss for T in group), key=lambda e: e[0]))
        return out
    candidates = [r.T @ p for r, p in zip(R, P)][:: max(1, len(P) // 64)]
    best = max(candidates, key=lambda G: sum(e <= inlier_deg for e, _, _ in explained(G)))
    fits = explained(best)
    inliers = [S.T @ r.T @ p @ T.T for (e, S, T), r, p in zip(fits, R, P) if e <= inlier_deg]
    G = nearest_rotations(np.mean(inliers, 0)) if inliers else best
    return G, float(np.mean([e <= inlier_deg for e, _, _ in explained(G)]))
