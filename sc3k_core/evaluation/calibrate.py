"""The gate every model carries: the turns it declares, read from its training clouds, and the
trust calibration of its promise, fitted on its own val split (docs/ARCHITECTURE.md, "The
promise and the trust gate").

A training run ends here (trainer.finalise), and `sc3k-eval --fit-trust` runs the same steps
on any checkpoint (an older one gets its declaration from the training data it names). A model
whose frame is its own (trained on unaligned clouds) has no val cloud with a pose in that
frame: its gate is fitted without labels, on views scored against the model's own placement
of the cloud they were drawn from (self_truth.py). The result is written into the
checkpoint's metadata, its weights untouched, atomically.
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

from sc3k_core.checkpoint import content_meta
from sc3k_core.config import Config
from sc3k_core.data.readers import CloudRecord, prepare_clouds
from sc3k_core.evaluation.evaluate import (data_up_axis, DEPLOYMENT, parse_condition,
                                           prepare_objects)
from sc3k_core.evaluation.self_truth import placed_records, PLACED_UP_AXIS
from sc3k_core.evaluation.trust_fit import collect, fit, TrustFit
from sc3k_core.inference.estimator import UP_UNKNOWN
from sc3k_core.inference.model_io import load_model, save_model
from sc3k_core.inference.trust import LABEL_FREE
from sc3k_core.preprocess import InputError
from sc3k_core.symmetry import symmetry_masks
from sc3k_core.turns import declare, DECLARE_POINTS, DeclaredSymmetry, group_key


GATE_VIEWS = 4  # views per val object and deployment condition
GATE_SEED = 0


class GateFit(NamedTuple):
    symmetry: DeclaredSymmetry
    trust: TrustFit | None  # None: no val clouds with a known pose to fit on
    lines: list  # what was fitted, one line each, for the user


def declaration(train_records: list[CloudRecord], seed: int, source: str) -> DeclaredSymmetry:
    """The declared turns of the clouds training saw, each in its canonical frame at
    turns.DECLARE_POINTS points (whatever the model's input size)."""
    clouds = prepare_clouds(train_records, DECLARE_POINTS, seed)
    return declare(symmetry_masks(clouds, seed), source)


def fit_gate(est, val_records: list[CloudRecord], symmetry: DeclaredSymmetry,
             max_risk: float = 1.0, n_views: int = GATE_VIEWS, seed: int = GATE_SEED,
             how: str = "", conditions: list | None = None, weights=None,
             label_free: bool = False) -> GateFit:
    """The declaration set on the estimator (its promise is then modulo those turns) and
    every group's trust calibration on the val records' views of `conditions` (default: the
    deployment conditions). weights: a trust.TrustGate whose calibrations are kept, only the
    thresholds chosen here (the transfer of a calibration to another model). label_free: the
    records have no pose in the model's frame (a model of unaligned clouds): each view is
    scored against the model's own placement of its record (self_truth.placed_records), and
    without a known up the table conditions, which stand the object on it, are left out."""
    est.symmetry = symmetry
    lines = [f"declared turns: {symmetry.summary()}"]
    if not val_records:
        what = "no held-out cloud" if label_free else "no val views with a true pose"
        lines.append(f"trust gate: {what}, none fitted (every pose is published with its "
                     "alternatives)")
        return GateFit(symmetry, None, lines)
    conditions = conditions or [parse_condition(n) for n in DEPLOYMENT]
    if label_free:
        records, offset = placed_records(est, val_records)
        up_axis = PLACED_UP_AXIS
        if not est.model.knows_up:
            conditions = [c for c in conditions if c.protocol != "table"]
            if not conditions:
                raise InputError("the model's frame has no known up: a table view cannot "
                                 "stand on it; give a condition of another protocol")
        how = (f"{LABEL_FREE} (each view against the model's pose of the cloud it was drawn "
               f"from): {how}")
    else:
        records, offset, up_axis = val_records, None, data_up_axis(est)
    objects = prepare_objects(records, seed)
    samples = collect(est, objects, conditions, n_views, seed, up_axis, offset)
    fitted_on = (f"{how}{len(objects)} objects x {n_views} views, conditions "
                 f"{', '.join(c.name for c in conditions)}, seed {seed}")
    if weights is not None:
        fitted_on += f"; calibrations kept from {weights.fitted_on}"
    result = fit(samples, max_risk, fitted_on, weights)
    if label_free:
        lines.append(f"trust gate without labels: each view of {len(objects)} held-out clouds "
                     "scored against the model's own pose of the cloud it was drawn from "
                     "(agreement, not truth: a wrong pose of a whole cloud goes unseen)")
    lines += _gate_lines(est, result, max_risk, len(objects),
                         "held-out clouds" if label_free else "val objects")
    return GateFit(symmetry, result, lines)


def _gate_lines(est, result: TrustFit, max_risk: float, n_objects: int,
                what: str = "val objects") -> list:
    """What the fitted gate of the estimator's declaration gives: its thresholds and, per
    condition, the coverage and risk at them. With a gravity prior the promise keeps only
    the declared turn about up (KeypointEstimator.declared_turns): that group's threshold
    and rows are the ones the node reads with up_axis."""
    key = group_key(est.declared_turns())
    key_up = group_key(est.declared_turns(upright=est.prior_stands_upright))
    chosen, chosen_up = result.gate.for_group(key), result.gate.for_group(key_up)
    modulo = "" if key_up == key else f" modulo {key_up or 'no turn'}"
    up = "" if chosen_up.threshold_up is None else \
        f", {chosen_up.threshold_up:g} with a gravity prior (up_axis){modulo}" + \
        ("" if est.model.knows_up else f" (not used: {UP_UNKNOWN})")
    lines = [f"trust gate: min_pose_confidence {chosen.threshold:g}{up} (at most "
             f"{max_risk:g} % of the published poses off the promise on every condition of "
             f"{n_objects} {what})"]
    for cond, rows in result.tables[key].items():
        with_up = parse_condition(cond).up_prior and key_up != key
        rows = result.tables[key_up][cond] if with_up else rows
        cells = "; ".join(f"threshold {t}: published {r['coverage']:.1f} %, risk "
                          f"{r['risk']:.2f} %" for t, r in rows.items())
        lines.append(f"  {cond}{modulo if with_up else ''}: {cells}")
    return lines


def write_gate(source: str | Path, target: str | Path, gate: GateFit,
               icp_iters: int | None = None) -> None:
    """The checkpoint at `source` with the gate in its metadata, written to `target` (may be
    the same file: the write is atomic). icp_iters: the ICP steps the gate was fitted with,
    kept in the config (None: unchanged)."""
    loaded = load_model(source)
    meta = content_meta(loaded.meta)
    if icp_iters is not None:
        meta["config"]["model"]["icp_iters"] = int(icp_iters)
    meta["symmetry"] = gate.symmetry.to_meta()
    if gate.trust is not None:
        meta["trust"] = gate.trust.gate.to_meta()
    else:
        meta.pop("trust", None)
    save_model(target, loaded.model, Config.from_dict(meta["config"]), loaded.reference, meta)
