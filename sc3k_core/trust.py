"""Whether a pose is fit to act on: a calibrated pose confidence.

The estimator's raw signals say different things: the frame confidence is the frame scorer's
probability of the chosen frame against its 180-degree turns (a discrete error), the proposal
mass how concentrated the grid proposal was near that frame (a spread of plausible frames),
the residual how well the reference keypoints fit the estimate (a layout that is off). None of
them is a probability that the pose is right. `TrustModel` maps them to one: a logistic
regression of "the pose is within 10 degrees of the truth, modulo the object's own
symmetry" fitted on the val split's deployment views (sc3k-eval --fit-trust), stored in the
checkpoint's metadata, so the node's `min_pose_confidence` gate reads a calibrated number.

A hand-written logistic regression (4 weights, Newton steps with a small ridge): a library
for it would be the project's only use of one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FEATURES = ("logit_frame_confidence", "logit_proposal_mass", "log_residual")
_EPS = 1e-4


def _logit(p) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), _EPS, 1.0 - _EPS)
    return np.log(p / (1.0 - p))


def features(confidence, proposal_mass, residual) -> np.ndarray:
    """(V, 3) trust features of V estimates (or (3,) of one)."""
    c, m, r = np.broadcast_arrays(np.asarray(confidence, np.float64),
                                  np.asarray(proposal_mass, np.float64),
                                  np.asarray(residual, np.float64))
    return np.stack([_logit(c), _logit(m), np.log(np.maximum(r, 1e-6))], -1)


@dataclass(frozen=True)
class TrustModel:
    weights: tuple  # one per FEATURES
    bias: float
    fitted_on: str = ""  # what the fit saw (split, conditions, views), for the metadata

    def probability(self, x: np.ndarray) -> np.ndarray:
        """P(pose within 10 degrees, modulo symmetry) of features x (..., 3)."""
        z = np.asarray(x, np.float64) @ np.asarray(self.weights, np.float64) + self.bias
        return 1.0 / (1.0 + np.exp(-np.clip(z, -50.0, 50.0)))

    def to_meta(self) -> dict:
        return {"features": list(FEATURES), "weights": [float(w) for w in self.weights],
                "bias": float(self.bias), "fitted_on": self.fitted_on}

    @classmethod
    def from_meta(cls, meta: dict | None) -> "TrustModel | None":
        """The checkpoint's trust model, or None when it has none (or another feature set)."""
        if not meta or list(meta.get("features", [])) != list(FEATURES):
            return None
        return cls(tuple(float(w) for w in meta["weights"]), float(meta["bias"]),
                   str(meta.get("fitted_on", "")))

    @classmethod
    def fit(cls, x: np.ndarray, correct: np.ndarray, ridge: float = 1e-3, steps: int = 50,
            fitted_on: str = "") -> "TrustModel":
        """Logistic regression of correct (V,) bool on features x (V, 3)."""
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
        return cls(tuple(w[:-1]), float(w[-1]), fitted_on)
