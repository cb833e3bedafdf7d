"""Whether a pose is fit to act on: a calibrated pose confidence.

The estimator's raw signals say different things: the frame scorer's probabilities of the
pose and its 180-degree turns (a discrete error), the grid proposal's mass near them (how
sure the proposal was of the region the frame lies in; a spread over far frames is doubt),
the residual of the reference keypoints on the estimate (a layout that is off). None of them
is a probability that the pose is right. `TrustModel` maps them to one: a logistic regression
of "the pose keeps its promise" -- within 10 degrees of the truth, modulo the object's own
symmetry and the turns the promise declares -- fitted on the val split's deployment views
(trust_fit.py: at the end of every training run, or sc3k-eval --fit-trust), stored in the
checkpoint's metadata, so the node's `min_pose_confidence` gate reads a calibrated number.

The promise depends on the declared turns (turns.py): modulo the turn about up, a bathtub's
front / back swap is no error. So the features are read modulo the group of those turns
(FEATURES): the scorer's probability of the pose's class (the pose and its declared
alternatives) and the proposal's mass within CLASS_MASS_DEG of any frame of that class. A
declared alternative is then no doubt about the promise (measured: the bathtubs' proposal
splits its mass between a frame and its turn about up, and only read modulo that turn does
its mass tell a good frame from a bad one: docs/RESULTS.md, "The trust gate").
`TrustGate` keeps one calibration and threshold per group (turns.GROUP_KEYS: none, x, y, z,
all three), all fitted on the same views, so a node that overrides the model's declaration
(`symmetric_turns`) still reads a calibrated confidence.

A hand-written logistic regression (4 weights, Newton steps with a small ridge): a library
for it would be the project's only use of one.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from sc3k_core.turns import group_indices


FEATURES = ("logit_class_confidence", "logit_class_proposal_mass", "log_residual")
# sc3k_ros 0.11 and older calibrated the strict promise on the chosen frame alone (the frame
# confidence and the proposal's mass within 15 degrees of the frame): such a checkpoint's
# calibration still reads, as the empty group's
LEGACY_FEATURES = ("logit_frame_confidence", "logit_proposal_mass", "log_residual")
_EPS = 1e-4


def _logit(p) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), _EPS, 1.0 - _EPS)
    return np.log(p / (1.0 - p))


class Signals(NamedTuple):
    """The raw trust signals of V estimates (estimator.Estimate fields)."""

    turn_probs: np.ndarray  # (V, 4) the scorer's probability of the pose turned by TURNS[m]
    turn_mass: np.ndarray  # (V, 4) the proposal's mass within CLASS_MASS_DEG of those frames
    frame_confidence: np.ndarray  # (V,) the chosen frame's probability (strict)
    proposal_mass: np.ndarray  # (V,) the proposal's mass within 15 degrees of the frame
    residual: np.ndarray  # (V,) the keypoint alignment residual (unit-sphere units)

    @classmethod
    def of(cls, estimates: list) -> "Signals":
        """The signals of estimator.Estimates (no scorer: the pose is certain of itself)."""
        one = np.eye(4)[0]
        return cls(np.array([one if e.turn_probs is None else e.turn_probs for e in estimates],
                            np.float64).reshape(-1, 4),
                   np.array([one if e.proposal_turn_mass is None else e.proposal_turn_mass
                             for e in estimates], np.float64).reshape(-1, 4),
                   np.array([e.confidence for e in estimates], np.float64),
                   np.array([e.proposal_mass for e in estimates], np.float64),
                   np.array([e.pose.residual for e in estimates], np.float64))

    def features(self, turns, names: tuple = FEATURES) -> np.ndarray:
        """(V, F) the named features, read modulo the group the turns generate."""
        g = list(group_indices(turns))
        table = {"logit_class_confidence": lambda: _logit(self.turn_probs[:, g].sum(1)),
                 "logit_class_proposal_mass": lambda: _logit(self.turn_mass[:, g].sum(1)),
                 "logit_frame_confidence": lambda: _logit(self.frame_confidence),
                 "logit_proposal_mass": lambda: _logit(self.proposal_mass),
                 "log_residual": lambda: np.log(np.maximum(self.residual, 1e-6))}
        return np.stack([table[n]() for n in names], -1)


@dataclass(frozen=True)
class TrustModel:
    weights: tuple  # one per feature
    bias: float
    fitted_on: str = ""  # what the fit saw (split, conditions, views), for the metadata
    features: tuple = FEATURES  # the feature names the weights belong to

    def probability(self, x: np.ndarray) -> np.ndarray:
        """P(pose keeps its promise) of features x (..., F)."""
        z = np.asarray(x, np.float64) @ np.asarray(self.weights, np.float64) + self.bias
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50.0, 50.0)))

    def of(self, signals: Signals, turns) -> np.ndarray:
        """(V,) the calibrated confidence of the signals' estimates, the promise modulo turns."""
        return self.probability(signals.features(turns, self.features))

    def to_meta(self) -> dict:
        return {"features": list(self.features), "weights": [float(w) for w in self.weights],
                "bias": float(self.bias), "fitted_on": self.fitted_on}

    @classmethod
    def from_meta(cls, meta: dict | None) -> "TrustModel | None":
        """The stored trust model, or None when it has none (or an unknown feature set)."""
        names = tuple((meta or {}).get("features", ()))
        if names not in (FEATURES, LEGACY_FEATURES) or len(meta.get("weights", ())) != len(names):
            return None
        return cls(tuple(float(w) for w in meta["weights"]), float(meta["bias"]),
                   str(meta.get("fitted_on", "")), names)

    @classmethod
    def fit(cls, x: np.ndarray, correct: np.ndarray, ridge: float = 1e-3, steps: int = 50,
            fitted_on: str = "", features: tuple = FEATURES) -> "TrustModel":
        """Logistic regression of correct (V,) bool on features x (V, F)."""
        X = np.concatenate([np.asarray(x, np.float64), np.ones((len(x), 1))], 1)
        y = np.asarray(correct, np.float64)
        w = np.zeros(X.shape[1])
        reg = ridge * np.eye(X.shape[1])
        reg[-1, -1] = 0.0  # the bias is not shrunk
        for _ in range(steps):
            p = 1.0 / (1.0 + np.exp(-np.clip(X @ w, -50.0, 50.0)))
            grad = X.T @ (p - y) + reg @ w
            hess = (X * (p * (1 - p))[:, None]).T @ X + reg + 1e-9 * np.eye(len(w))
            step = np.linalg.solve(hess, grad)
            w -= step
            if np.abs(step).max() < 1e-9:
                break
        return cls(tuple(w[:-1]), float(w[-1]), fitted_on, tuple(features))


class Calibration(NamedTuple):
    """One group's calibration and the min_pose_confidence fitted with it: one threshold for
    clouds without a gravity prior, where an object may lie any way up and the views from any
    direction set it, and one for clouds with one (EstimatorSettings.up: the object stands
    upright and only its yaw is searched), fitted on the views with that prior alone."""

    model: TrustModel
    threshold: float
    threshold_up: float | None = None  # None: not fitted (sc3k_ros 0.19 and older): threshold

    def threshold_given(self, up_prior: bool) -> float:
        """The min_pose_confidence of clouds with (True) or without a gravity prior."""
        return self.threshold if not up_prior or self.threshold_up is None else self.threshold_up


# How a gate fitted without labels names what it was fitted on (TrustGate.fitted_on)
LABEL_FREE = "label-free"


@dataclass(frozen=True)
class TrustGate:
    """The checkpoint's calibrations, one per group of declared turns (turns.group_key)."""

    calibrations: dict  # group key -> Calibration
    max_risk_pct: float = 1.0
    fitted_on: str = ""

    @property
    def label_free(self) -> bool:
        """Fitted without labels: each view against the model's own pose of the cloud it was
        drawn from (evaluation/self_truth.py), not against a true pose."""
        return self.fitted_on.startswith(LABEL_FREE)

    def for_group(self, key: str) -> Calibration | None:
        """The calibration of the promise modulo this group; None when it was not fitted."""
        return self.calibrations.get(key)

    def to_meta(self) -> dict:
        def entry(c: Calibration) -> dict:
            out = dict(c.model.to_meta(), min_pose_confidence=c.threshold)
            if c.threshold_up is not None:
                out["min_pose_confidence_up"] = c.threshold_up
            return out
        return {"max_risk_pct": float(self.max_risk_pct), "fitted_on": self.fitted_on,
                "calibrations": {k: entry(c) for k, c in self.calibrations.items()}}

    @classmethod
    def from_meta(cls, meta: dict | None) -> "TrustGate | None":
        """The checkpoint's gate; None without one. A checkpoint of the single-calibration
        format (sc3k_ros 0.11 and older) calibrated the strict promise: its one calibration
        is the empty group's."""
        if not meta:
            return None
        entries = meta.get("calibrations", {"": meta} if "weights" in meta else {})
        calibrations = {}
        for key, entry in entries.items():
            model = TrustModel.from_meta(entry)
            if model is not None and (key == "" or model.features == FEATURES):
                up = entry.get("min_pose_confidence_up")
                calibrations[str(key)] = Calibration(
                    model, float(entry.get("min_pose_confidence", 0.0)),
                    None if up is None else float(up))
        return cls(calibrations, float(meta.get("max_risk_pct", 1.0)),
                   str(meta.get("fitted_on", ""))) if calibrations else None
