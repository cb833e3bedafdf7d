"""Fitting the trust gate on held-out views (the end of every training run, and sc3k-eval
--fit-trust): for each group of declared turns (turns.GROUP_KEYS), the calibration of the pose
confidence (trust.TrustModel of "within 10 degrees of the truth modulo the object's own
symmetry and the group's turns") and the node's min_pose_confidence, chosen so that at most
`max_risk` % of the published poses break that promise on every evaluated condition: one
threshold on the conditions without a gravity prior, another on those with one (the node
reads the second when `up_axis` is set: an upright object seen from a table is not a view from
below, and the views from any direction, the hardest, need not hold its threshold up).

The views are the evaluation's own (evaluate.condition_views: the same seeds and protocols),
through the node's pipeline (evaluate.view_estimates); one pass over them gives every group's
features and errors (a group changes the class confidence and the errors, not the views). The
result is written into a copy of the checkpoint's metadata, never over its weights.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sc3k_core.evaluation import metrics
from sc3k_core.evaluation.evaluate import (Condition, condition_views, EvalObject, view_estimates,
                                           view_turn_errors)
from sc3k_core.inference.trust import Calibration, FEATURES, Signals, TrustGate, TrustModel
from sc3k_core.turns import group_indices, GROUP_KEYS


# Thresholds tried for the gate, finest where the published poses' risk is decided.
THRESHOLDS = tuple(np.round(np.concatenate([np.arange(0.5, 0.9, 0.05),
                                            np.arange(0.9, 0.99, 0.01),
                                            np.arange(0.99, 0.9991, 0.001)]), 4))
WITHIN_DEG = metrics.PROMISE_DEG


class TrustSamples(NamedTuple):
    """The raw signals and errors of V views."""

    signals: Signals
    turn_errors: np.ndarray  # (V, 4) evaluate.view_turn_errors
    condition: np.ndarray  # (V,) condition name of each view
    up_prior: np.ndarray  # (V,) bool: the view's estimate had the gravity prior

    def group(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """(features (V, F), errors (V,)) of the promise modulo the group `key`."""
        return (self.signals.features(key),
                self.turn_errors[:, list(group_indices(key))].min(1))


def collect(est, objects: list[EvalObject], conditions: list[Condition], n_views: int,
            seed: int, up_axis: int = 1, offset: np.ndarray | None = None) -> TrustSamples:
    """The raw trust signals and per-turn pose errors of every view of every condition.
    offset: (3, 3) the objects' frame against the model's (evaluate.view_turn_errors; None:
    the same frame)."""
    signals, errors, names, up = [], [], [], []
    for cond in conditions:
        views, R = condition_views(objects, cond, n_views, seed, up_axis)
        answers = view_estimates(est, views, cond.decimation,
                                 R[:, :, up_axis] if cond.up_prior else None, axes=False)
        R = R.reshape(len(objects), n_views, 3, 3)
        signals.append(answers.signals)
        errors.append(view_turn_errors(answers, R, objects, offset))
        names += [cond.name] * len(views)
        up += [bool(cond.up_prior)] * len(views)
    joined = Signals(*(np.concatenate(parts) for parts in zip(*signals)))
    return TrustSamples(joined, np.concatenate(errors), np.array(names), np.array(up, bool))


def lowest_threshold(errors: np.ndarray, confidence: np.ndarray, condition: np.ndarray,
                     max_risk: float) -> float:
    """The lowest of THRESHOLDS whose risk is at most max_risk % on every condition
    (conditions where nothing passes count as met: everything is withheld); the highest
    when none meets it."""
    for th in THRESHOLDS:
        if all(metrics.risk_coverage(errors[condition == c], confidence[condition == c],
                                     th)["risk"] <= max_risk for c in np.unique(condition)):
            return float(th)
    return float(THRESHOLDS[-1])


def fit_group(samples: TrustSamples, key: str, max_risk: float, fitted_on: str = "",
              model: TrustModel | None = None) -> tuple[Calibration, dict]:
    """One group's calibration and thresholds -> (Calibration, {condition: {threshold:
    risk_coverage}} at 0 and at the threshold in effect for the condition). One calibration
    on every view; the threshold without a gravity prior is chosen on the views without one
    (on every view when all have it), the one with the prior on the views with it (None when
    there are none). model: weights to keep (fitted on other data: only the thresholds are
    chosen here); None: fitted on these samples."""
    x, errors = samples.group(key)
    if model is None:
        model = TrustModel.fit(x, errors <= WITHIN_DEG, fitted_on=fitted_on)
    p = model.probability(x)
    up = samples.up_prior

    def lowest(views):
        return lowest_threshold(errors[views], p[views], samples.condition[views], max_risk)
    chosen = Calibration(model, lowest(~up if (~up).any() else np.ones_like(up)),
                         lowest(up) if up.any() else None)
    table = {}
    for c in np.unique(samples.condition):
        views = samples.condition == c
        t = chosen.threshold_given(bool(up[views][0]))
        table[c] = {f"{th:g}": metrics.risk_coverage(errors[views], p[views], th)
                    for th in (0.0, t)}
    return chosen, table


class TrustFit(NamedTuple):
    gate: TrustGate
    tables: dict  # group key -> fit_group's table


def fit(samples: TrustSamples, max_risk: float = 1.0, fitted_on: str = "",
        weights: TrustGate | None = None) -> TrustFit:
    """Every group's calibration and threshold (turns.GROUP_KEYS), in one TrustGate.
    weights: another gate whose calibrations are kept (each group's threshold is still
    chosen on these samples): how a calibration fitted on one category transfers."""
    def kept(key):
        c = None if weights is None else weights.for_group(key)
        return None if c is None or c.model.features != FEATURES else c.model
    fits = {key: fit_group(samples, key, max_risk, fitted_on, kept(key)) for key in GROUP_KEYS}
    return TrustFit(TrustGate({k: c for k, (c, _) in fits.items()}, max_risk, fitted_on),
                    {k: t for k, (_, t) in fits.items()})
