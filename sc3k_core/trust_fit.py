"""Fitting the trust gate on held-out views (sc3k-eval --fit-trust): the calibration of the
pose confidence (trust.TrustModel) and the node's min_pose_confidence, chosen so that at most
`max_risk` % of the published poses are more than 10 degrees off (modulo the object's own
symmetry) on every evaluated condition.

The views are the evaluation's own (evaluate.condition_views: the same seeds and protocols),
through the node's pipeline (evaluate.view_estimates); the result is written into a copy of
the checkpoint's metadata, never over its weights.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import metrics
from .evaluate import (Condition, EvalObject, condition_views, view_errors_sym,
                       view_estimates)
from .trust import TrustModel

# Thresholds tried for the gate, finest where the published poses' risk is decided.
THRESHOLDS = tuple(np.round(np.concatenate([np.arange(0.5, 0.9, 0.05),
                                            np.arange(0.9, 0.99, 0.01),
                                            np.arange(0.99, 0.9991, 0.001)]), 4))
WITHIN_DEG = 10.0


class TrustSamples(NamedTuple):
    features: np.ndarray  # (V, 3)
    errors: np.ndarray  # (V,) degrees, modulo symmetry
    condition: np.ndarray  # (V,) condition name of each view


class TrustFit(NamedTuple):
    model: TrustModel
    min_pose_confidence: float  # the lowest threshold meeting max_risk on every condition
    table: dict  # condition -> {threshold: risk_coverage} at the chosen threshold and 0


def collect(est, objects: list[EvalObject], conditions: list[Condition], n_views: int,
            seed: int, up_axis: int = 1) -> TrustSamples:
    """Trust features and pose errors of every view of every condition."""
    feats, errors, names = [], [], []
    for cond in conditions:
        views, R = condition_views(objects, cond, n_views, seed, up_axis)
        answers = view_estimates(est, views, cond.decimation,
                                 R[:, :, up_axis] if cond.up_prior else None, axes=False)
        R = R.reshape(len(objects), n_views, 3, 3)
        feats.append(answers.trust_features)
        errors.append(view_errors_sym(answers, R, objects))
        names += [cond.name] * len(views)
    return TrustSamples(np.concatenate(feats), np.concatenate(errors), np.array(names))


def fit(samples: TrustSamples, max_risk: float = 1.0, fitted_on: str = "") -> TrustFit:
    """The calibration and the lowest threshold whose risk is at most max_risk % on every
    condition (conditions where nothing passes count as met: everything is withheld)."""
    model = TrustModel.fit(samples.features, samples.errors <= WITHIN_DEG, fitted_on=fitted_on)
    p = model.probability(samples.features)
    chosen = THRESHOLDS[-1]
    for th in THRESHOLDS:
        if all(metrics.risk_coverage(samples.errors[samples.condition == c],
                                     p[samples.condition == c], th)["risk"] <= max_risk
               for c in np.unique(samples.condition)):
            chosen = th
            break
    table = {c: {f"{t:g}": metrics.risk_coverage(samples.errors[samples.condition == c],
                                                 p[samples.condition == c], t)
                 for t in (0.0, chosen)} for c in np.unique(samples.condition)}
    return TrustFit(model, float(chosen), table)
