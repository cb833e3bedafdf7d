"""sc3k-eval: arguments, the estimator with the node's settings, the conditions, and the three
jobs (the evaluation proper; --ceiling; --fit-trust). User mistakes raise InputError (one
line, sc3k_core.cli.run_cli)."""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
from pathlib import Path
import sys

from sc3k_core.cli import run_cli
from sc3k_core.device import cpu_description
from sc3k_core.preprocess import InputError


DEFAULT_CEILING_CONDITIONS = ("so3_partial_n0.005", "table_partial_n0.005",
                              "so3_whole_n0.01_p1024")


def parser() -> argparse.ArgumentParser:
    from sc3k_core.evaluation.evaluate import CONFIDENCE_THRESHOLD
    ap = argparse.ArgumentParser(prog="sc3k-eval", description="Evaluate a checkpoint. Every "
                                 "condition runs the node's own pipeline (estimator defaults).")
    ap.add_argument("--model", default=None, help="checkpoint (default: bundled model)")
    ap.add_argument("--data", default="../shared/data/keypointnet", help="dataset root, folder "
                    "of clouds or bag")
    ap.add_argument("--source", default="auto", choices=["auto", "keypointnet", "folder", "bag"],
                    help="auto: a KeypointNet root (annotations/, splits/), a ROS 2 bag (a "
                    "folder with metadata.yaml, or an .mcap / .db3 file) or a folder of clouds")
    ap.add_argument("--category", default="bathtub")
    ap.add_argument("--split", default="test", help="train, val, test or all")
    ap.add_argument("--topic", "--data-topic", dest="topic", default="",
                    help="bag topic (PointCloud2); default: the bag's only one")
    ap.add_argument("--limit", type=int, default=0, help="evaluate the first N clouds only")
    ap.add_argument("--rotations", type=int, default=4, help="views per object and condition")
    ap.add_argument("--sweeps", default="",
                    help="comma list: noise,decimation,partial,dense (or all)")
    ap.add_argument("--conditions", default="", help="comma list instead of the standard "
                    "canonical/upright/so3 rows: names <none|upright|so3|table>_<whole|partial>"
                    "[_n<sigma>][_p<points>][_r<points>][_up] (e.g. table_partial_n0.005; _up: "
                    "the estimator gets each view's true up, none/upright/table only) or "
                    "'deployment' (what a robot's camera delivers: whole clean and noisy, "
                    "partial table views with and without the up prior, partial views from "
                    "any direction)")
    ap.add_argument("--confidence-threshold", type=float, default=CONFIDENCE_THRESHOLD,
                    help="a view whose frame confidence is below this counts as marked "
                    "ambiguous (flips marked %%; default chosen on the val split)")
    _condition_flags(ap)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--device", default="cpu")
    _estimator_flags(ap)
    _job_flags(ap)
    ap.add_argument("--out", default="out/eval", help="folder for results.json and pictures")
    ap.add_argument("--pictures", type=int, default=4, help="objects drawn in keypoints.png")
    ap.add_argument("--quiet", action="store_true")
    return ap


def _condition_flags(ap) -> None:
    cond = ap.add_argument_group("one condition by flags (added to --conditions)")
    cond.add_argument("--protocol", choices=["none", "upright", "so3", "table"])
    cond.add_argument("--partial", action="store_true", help="single view, hidden points removed")
    cond.add_argument("--noise", type=float, default=0.0, help="Gaussian sigma, object radii")
    cond.add_argument("--subset", type=int, default=0, help="random subset of this many points")
    cond.add_argument("--resample", type=int, nargs="?", const=50_000, default=0,
                      help="fresh resampling per view to this many points (default 50000)")
    cond.add_argument("--up-prior", action="store_true", help="give the estimator each view's "
                      "true up direction (protocols none, upright, table)")


def _estimator_flags(ap) -> None:
    from sc3k_core.inference.settings import EstimatorSettings, POSE_ROTATIONS
    est = ap.add_argument_group("the node's estimator settings")
    est.add_argument("--num-points", type=int, default=EstimatorSettings.num_points,
                     help="points fed to the network per cloud (the node's num_points; 0: the "
                     "model's own)")
    est.add_argument("--precision", default=EstimatorSettings.precision,
                     help="float32 or bfloat16 (the node's precision parameter)")
    est.add_argument("--decimation", default=EstimatorSettings.decimation,
                     help="the node's decimation parameter: fps, random_fps, voxel_fps or random")
    est.add_argument("--frame-rescore", type=int, default=EstimatorSettings.frame_rescore,
                     help="best candidate frames re-rated over interleaved subsets of all the "
                     "points (the node's frame_rescore; 0: off)")
    est.add_argument("--pose-rotation", default=EstimatorSettings.pose_rotation,
                     help=f"the node's pose_rotation: {', '.join(POSE_ROTATIONS)}")
    est.add_argument("--symmetric-turns", default=None, metavar="TURNS", help="the turns "
                     "the promise is modulo (the node's symmetric_turns): e.g. y, xyz, or "
                     "'none' for the strict promise; default: the model's declaration")
    est.add_argument("--icp-iters", type=int, default=-1, help="ICP refinement steps of the "
                     "canonical frame (a checkpoint's inference choice, kept in the "
                     "checkpoint --fit-trust writes; -1: the checkpoint's own)")


def _job_flags(ap) -> None:
    from sc3k_core.evaluation.evaluate import GATE_RISK_PCT
    job = ap.add_argument_group("other jobs and conditions")
    job.add_argument("--ceiling", action="store_true", help="measure the frame hypothesis "
                     "families' ceilings instead (sc3k_core.evaluation.ceiling; default "
                     "conditions: partial "
                     "any viewpoint, partial table, noisy whole) and write ceiling.json")
    job.add_argument("--streams", action="store_true", help="add the stream conditions "
                     "(sc3k_core.evaluation.stream_eval: re-oriented objects at 1, 5, 15 Hz, "
                     "many objects "
                     "with shuffled ids, turntables), tracked and untracked")
    job.add_argument("--tracking", action="append", default=[], metavar="NAME=VALUE",
                     help="--streams: a tracker setting of the tracked side (a field of "
                     "sc3k_core.tracking.filter.TrackerSettings, e.g. motion_check=0 or "
                     "noise_deg=10); repeatable; default: the node's tracker")
    job.add_argument("--fit-trust", default="", metavar="OUT.safetensors",
                     help="fit the gate on these views (use --split val) and write the "
                     "checkpoint with it to OUT: the turns the data's train split declares and, "
                     "for each group of turns, the calibrated pose confidence and the "
                     "min_pose_confidence meeting --max-risk on every condition (default "
                     "conditions: deployment); what every training run does at its end. On a "
                     "bag or a folder, or for a model of unaligned clouds: without labels, "
                     "each view against the model's own pose of the cloud it was drawn from "
                     "(a recording's held-out part), keeping the checkpoint's declared turns")
    job.add_argument("--frame-offset", default="", metavar="SPLIT",
                     help="a model trained on unaligned clouds learns a frame of its own: fit "
                     "its rotation against the dataset's canonical frame on this split's whole "
                     "clean views (e.g. val) and read each view's truth in it (the pairs of "
                     "views need none)")
    job.add_argument("--trust-weights", default="", metavar="CKPT",
                     help="--fit-trust: keep this checkpoint's calibrations and choose only "
                     "the thresholds on these views (how a calibration transfers to another "
                     "model or category)")
    job.add_argument("--max-risk", type=float, default=GATE_RISK_PCT,
                     help="--fit-trust: the most published poses off the promise (more "
                     "than 10 degrees off modulo symmetry and the declared turns), in %%")


def conditions_of(args) -> list | None:
    """The conditions asked for (None: the standard rows); InputError on a bad name."""
    from sc3k_core.evaluation.evaluate import Condition, DEPLOYMENT, parse_condition
    names = [n for n in args.conditions.split(",") if n]
    names = [m for n in names for m in (DEPLOYMENT if n == "deployment" else (n,))]
    try:
        conds = [parse_condition(n) for n in names]
        if args.protocol:
            conds.append(Condition(args.protocol, args.partial, args.noise, args.subset,
                                   args.resample, up_prior=args.up_prior))
        elif args.up_prior:
            raise ValueError("--up-prior belongs to the --protocol condition; name other "
                             "conditions with an _up suffix")
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if any(c.noise < 0 or c.subset < 0 or c.resample < 0 for c in conds):
        raise InputError("--noise, --subset and --resample must be >= 0")
    return conds or None


def _checked_args(argv):
    from sc3k_core.evaluation.evaluate import SWEEPS
    args = parser().parse_args(argv)
    if args.rotations < 2:
        raise InputError("--rotations must be >= 2 (matching and pose errors need pairs)")
    if not 0.0 <= args.confidence_threshold <= 1.0:
        raise InputError("--confidence-threshold must be in [0, 1]")
    args.sweep_list = SWEEPS if args.sweeps == "all" else tuple(
        s for s in args.sweeps.split(",") if s)
    unknown = set(args.sweep_list) - set(SWEEPS)
    if unknown:
        raise InputError(f"unknown sweep(s): {', '.join(sorted(unknown))}")
    args.condition_list = conditions_of(args)
    if args.source == "auto":
        from sc3k_core.data.readers import source_of
        args.source = source_of(args.data)
    args.tracking_settings = tracking_of(args.tracking)
    return args


def tracking_of(pairs: list) -> object:
    """--tracking NAME=VALUE pairs -> the stream evaluation's TrackerSettings (the node's,
    with those fields changed); InputError naming a bad pair."""
    import math

    from sc3k_core.evaluation.stream_eval import NODE_TRACKING
    fields = {f.name: f.type for f in dataclasses.fields(NODE_TRACKING)}
    changes = {}
    for pair in pairs:
        name, _, value = pair.partition("=")
        if name not in fields or not value:
            raise InputError(f"--tracking {pair}: expected NAME=VALUE with NAME one of "
                             f"{', '.join(fields)}")
        try:
            number = float(value)
        except ValueError:
            raise InputError(f"--tracking {pair}: '{value}' is not a number") from None
        if not math.isfinite(number) or number < 0:
            raise InputError(f"--tracking {pair}: must be a finite number >= 0")
        changes[name] = int(number) if fields[name] in (int, "int") else number
    return dataclasses.replace(NODE_TRACKING, **changes)


def _estimator(args):
    """The checkpoint's estimator with the node settings given on the command line."""
    from sc3k_core.inference.estimator import KeypointEstimator
    from sc3k_core.inference.settings import SettingsError
    est = KeypointEstimator.from_checkpoint(args.model, device=args.device)
    try:
        turns = None if args.symmetric_turns is None else \
            () if args.symmetric_turns.lower() == "none" else tuple(args.symmetric_turns)
        est.configure(num_points=args.num_points, precision=args.precision,
                      decimation=args.decimation, frame_rescore=args.frame_rescore,
                      pose_rotation=args.pose_rotation, symmetric_turns=turns)
    except SettingsError as exc:
        raise InputError(f"--num-points / --precision / --decimation / --frame-rescore / "
                         f"--pose-rotation / --symmetric-turns: {exc}") from None
    if args.icp_iters >= 0:  # the model config's field, read on every forward
        if args.icp_iters > 50:
            raise InputError("--icp-iters must be in [0, 50]")
        est.model.cfg.icp_iters = args.icp_iters
    if est.precision.fell_back:  # said once, before the run (and kept in results.json)
        print(f"sc3k-eval: warning: {est.precision.message()}", file=sys.stderr)
    return est


def run_eval(argv) -> int:
    from sc3k_core.data.readers import load_records
    from sc3k_core.evaluation.evaluate import data_up_axis, prepare_objects
    args = _checked_args(argv)
    est = _estimator(args)
    records = load_records(args.source, args.data, args.split, args.category, args.topic,
                           args.limit)
    up_axis = data_up_axis(est)
    if args.fit_trust:
        return fit_trust_job(args, est, records)
    if args.source in ("folder", "bag") and not args.ceiling:
        return recording_job(args, est, records)
    objects = prepare_objects(records, args.seed)
    if args.ceiling:
        return ceiling_job(args, est, objects, up_axis)
    return evaluation_job(args, est, records, objects, up_axis)


def _frame_offset(args, est):
    """(G, share explained) fitted on --frame-offset's split of the same data."""
    from sc3k_core.data.readers import load_records
    from sc3k_core.evaluation.evaluate import frame_offset, prepare_objects
    fit_on = prepare_objects(load_records(args.source, args.data, args.frame_offset,
                                          args.category, args.topic), args.seed)
    G, share = frame_offset(est, fit_on, args.seed)
    if not args.quiet:
        print(f"sc3k-eval: the model's frame against the dataset's, fitted on the "
              f"{args.frame_offset} split: explains {100 * share:.1f} % of its whole views "
              "within 15 degrees", file=sys.stderr)
    return G, share


def recording_job(args, est, records) -> int:
    """A folder or a bag (a user's own recording): the label-free check of the held-out part
    (evaluation/recording.py), and with --streams the recording played as a stream."""
    from sc3k_core.config import Config
    from sc3k_core.evaluation import recording
    from sc3k_core.evaluation.report import promise_line
    cfg = Config.from_dict(est.meta.get("config"))
    held, how = recording.part(records, args.split, cfg.data.val_fraction)
    if not args.quiet:
        print(f"sc3k-eval: {len(held)} recorded clouds ({how}); every figure below needs no "
              "annotation or true pose", file=sys.stderr)
    results = recording.check(est, held, args.condition_list, args.rotations, args.seed,
                              args.sweep_list, progress=not args.quiet)
    stream = recording.stream_stability(est, held, args.tracking_settings) if args.streams \
        else None
    report = {"model": str(est.model_path), "model_sha256": sha256(est.model_path),
              "dataset": {"source": args.source, "root": args.data, "topic": args.topic,
                          "split": args.split, "clouds": len(held), "how": how},
              "rotations_per_object": args.rotations, "seed": args.seed,
              "machine": cpu_description(), "label_free": True,
              "not_measured": recording.MISSING, "results": results,
              "canonical_up": est.meta.get("canonical_up", ""),
              "promise": {"turns": list(est.turns_for(up_prior=False)),
                          "turns_up": list(est.turns_for(up_prior=True))}}
    if stream is not None:
        report["stream"] = stream
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(report, indent=2))
    promise = report["promise"]
    text = recording.table(results, stream, report["canonical_up"],
                           promise_line(promise["turns"], promise["turns_up"]))
    (out / "results.md").write_text(text + "\n")
    print(text)
    print(f"wrote {out / 'results.json'} and {out / 'results.md'}")
    return 0


def evaluation_job(args, est, records, objects, up_axis: int) -> int:
    from sc3k_core.evaluation.evaluate import evaluate, warn_degenerate
    from sc3k_core.inference.estimator import UP_UNKNOWN
    offset = _frame_offset(args, est) if args.frame_offset else None
    try:
        results = evaluate(est, objects, args.rotations, args.sweep_list, args.seed, up_axis,
                           progress=not args.quiet, conditions=args.condition_list,
                           confidence_threshold=args.confidence_threshold,
                           offset=None if offset is None else offset[0])
    except ValueError as exc:  # a condition listed twice
        raise InputError(str(exc)) from None
    warnings = warn_degenerate(results)
    if not est.model.knows_up and any(c.up_prior for c in args.condition_list or []):
        warnings.append(f"the conditions with a gravity prior ran without it: {UP_UNKNOWN}")
        print(f"sc3k-eval: warning: {warnings[-1]}", file=sys.stderr)
    streams = None
    if args.streams:
        from sc3k_core.evaluation.stream_eval import stream_conditions
        streams = stream_conditions(est, objects, args.seed, progress=lambda name: None if
                                    args.quiet else print(f"stream condition {name}",
                                                          file=sys.stderr),
                                    tracking=args.tracking_settings)
    report = _report(args, est, records, objects, up_axis, results, warnings, streams)
    if offset is not None:
        report["frame_offset"] = {"split": args.frame_offset,
                                  "rotation": offset[0].round(6).tolist(),
                                  "views_explained": offset[1]}
    _write(args, est, records, report, up_axis)
    return 0


def _report(args, est, records, objects, up_axis, results, warnings, streams) -> dict:
    from sc3k_core.evaluation.evaluate import symmetry_census
    meta_keys = ("config", "epoch", "data", "reference", "commands", "run_train_seconds")
    report = {"model": str(est.model_path), "model_sha256": sha256(est.model_path),
              "model_meta": {k: est.meta.get(k) for k in meta_keys},
              "dataset": {"source": args.source, "root": args.data, "category": args.category,
                          "split": args.split, "objects": len(records)},
              "rotations_per_object": args.rotations, "seed": args.seed,
              "estimator": dict(dataclasses.asdict(est.settings),
                                icp_iters=est.model.cfg.icp_iters),
              "precision": est.precision._asdict(), "machine": cpu_description(),
              "up_axis": up_axis, "confidence_threshold": args.confidence_threshold,
              "symmetries": symmetry_census(objects),
              "promise": {"turns": list(est.turns_for(up_prior=False)),
                          "turns_up": list(est.turns_for(up_prior=True)),
                          "declared": None if est.symmetry is None else est.symmetry.to_meta(),
                          "min_pose_confidence": est.threshold_for(up_prior=False),
                          "min_pose_confidence_up": est.threshold_for(up_prior=True),
                          "calibrated": est.calibration is not None},
              "degenerate": bool(warnings),
              "warnings": warnings, "results": results}
    if streams is not None:
        report["streams"] = streams
        report["tracking"] = dataclasses.asdict(args.tracking_settings)
    return report


def _write(args, est, records, report: dict, up_axis: int) -> None:
    from sc3k_core.evaluation.evaluate import markdown_table, streams_table
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(report, indent=2))
    table = markdown_table(report["results"])
    if "streams" in report:
        table += "\n\n" + streams_table(report["streams"])
    if est.precision.fell_back:
        table = f"Precision: {est.precision.message()}.\n\n{table}"
    (out / "results.md").write_text(table + "\n")
    print(table)
    _plots(est, records[:args.pictures], report["results"], args.sweep_list, out, up_axis)
    print(f"wrote {out / 'results.json'}, {out / 'results.md'} and pictures in {out}")


def ceiling_job(args, est, objects, up_axis: int) -> int:
    """--ceiling: the frame families' oracle (sc3k_core.evaluation.ceiling) -> OUT/ceiling.json
    + .md."""
    from sc3k_core.evaluation.ceiling import ceiling_table, family_ceilings
    from sc3k_core.evaluation.evaluate import parse_condition
    conds = args.condition_list or [parse_condition(n) for n in DEFAULT_CEILING_CONDITIONS]
    ceilings = family_ceilings(est.model.canonicalizer.template, objects, conds,
                               args.rotations, args.seed, up_axis=up_axis)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"model": str(est.model_path), "model_sha256": sha256(est.model_path),
              "dataset": {"category": args.category, "split": args.split,
                          "objects": len(objects)}, "rotations_per_object": args.rotations,
              "seed": args.seed, "machine": cpu_description(), "ceilings": ceilings}
    (out / "ceiling.json").write_text(json.dumps(report, indent=2))
    table = ceiling_table(ceilings)
    (out / "ceiling.md").write_text(table + "\n")
    print(table)
    return 0


def fit_trust_job(args, est, records) -> int:
    """--fit-trust: the gate (calibrate.py): the turns the model's training split declares
    (the same data's config train split) and every group's trust calibration on these views,
    written into a copy of the checkpoint (its weights unchanged). A model of unaligned clouds
    keeps the turns its run declared and gets a gate without labels (no cloud has a pose in
    its frame), on a recording's held-out part or on the split's clouds."""
    from sc3k_core.config import Config
    from sc3k_core.data.readers import split_records
    from sc3k_core.evaluation.calibrate import declaration, fit_gate, write_gate
    from sc3k_core.turns import DeclaredSymmetry
    cfg = Config.from_dict(est.meta.get("config"))
    # a recording is never aligned, and a model of unaligned clouds has a frame of its own:
    # no cloud there has a pose in the model's frame
    label_free = not cfg.data.is_aligned() or args.source in ("folder", "bag")
    how = f"{args.split} split of {args.category}, "
    if label_free:
        if not est.model.canonicalizes:
            raise InputError(f"--fit-trust: {est.model_path} has no frame of its own "
                             "(model.canonicalizer none): there is nothing to fit a gate on")
        symmetry = est.symmetry or DeclaredSymmetry(
            (), (0.0, 0.0, 0.0), 0, source="none: the checkpoint declares none")
        if args.source in ("folder", "bag"):
            from sc3k_core.evaluation import recording
            records, held = recording.part(records, args.split, cfg.data.val_fraction)
            how = f"{args.source} {args.data} ({held}): "
    else:
        # the clouds the model trained on, as training split them (train.max_train_samples;
        # a folder's or a bag's held-out part is not among them), read from this --data
        data = dataclasses.replace(cfg.data, source=args.source, root=args.data,
                                   category=args.category,
                                   bag_topic=args.topic or cfg.data.bag_topic)
        train, _, _ = split_records(data, cfg.train.max_train_samples)
        symmetry = declaration(train, cfg.train.seed, f"{len(train)} {cfg.data.train_split} "
                                                      f"clouds of {args.source} {args.category}")
    weights = None
    if args.trust_weights:
        from sc3k_core.checkpoint import load_checkpoint
        from sc3k_core.inference.trust import TrustGate
        weights = TrustGate.from_meta(load_checkpoint(args.trust_weights)[1].get("trust"))
        if weights is None:
            raise InputError(f"--trust-weights {args.trust_weights}: the checkpoint has no "
                             "trust calibration")
    gate = fit_gate(est, records, symmetry, args.max_risk, args.rotations, args.seed, how,
                    args.condition_list, weights, label_free=label_free)
    write_gate(est.model_path, args.fit_trust, gate, icp_iters=est.model.cfg.icp_iters)
    for line in gate.lines:
        print(line)
    print(f"wrote {args.fit_trust}")
    return 0


def sha256(path) -> str:
    """The checkpoint file's SHA-256: every committed figure names the model bytes it came
    from."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _plots(est, records, results: dict, sweeps: tuple, out: Path, up_axis: int) -> None:
    from sc3k_core.evaluation.evaluate import DECIMATION_LEVELS, NOISE_LEVELS
    from sc3k_core.evaluation.plots import plot_condition_bars, plot_curves, plot_keypoints
    _pictures(est, records, out, plot_keypoints, up_axis)
    if "noise" in sweeps:
        plot_curves(list(NOISE_LEVELS), _series(results, "so3_noise_", NOISE_LEVELS, "{:g}"),
                    "noise sigma", out / "robustness_noise.png", "so3 rotations + Gaussian noise")
    if "decimation" in sweeps:
        series = _series(results, "so3_points_", DECIMATION_LEVELS, "{}")
        plot_curves(list(DECIMATION_LEVELS), series, "points", out / "robustness_points.png",
                    "so3 rotations + FPS decimation", logx=True)
    paired = {name: r for name, r in results.items() if "flip_rate" in r}
    if paired:
        plot_condition_bars(paired, [("within_10", "<=10 deg"), ("within_10_sym", "<=10 deg sym"),
                                     ("flip_rate", "flip"), ("flip_rate_sym", "flip sym")],
                            out / "pose_conditions.png", "pose error per condition (% of pairs)")


def _series(results: dict, prefix: str, levels, fmt: str) -> dict:
    keys = [("inclusivity_0.1", "Inc@0.1"), ("coverage", "Cov"), ("das_das", "DAS"),
            ("me_mean", "ME"), ("pose_err_median_deg", "pose median (deg)"),
            ("flip_rate", "flip %"), ("within_10", "<=10 deg %"),
            ("within_10_sym", "<=10 deg % sym")]
    out = {}
    for key, label in keys:
        ys = [results.get(prefix + fmt.format(v), {}).get(key) for v in levels]
        if all(y is not None for y in ys):
            out[label] = ys
    return out


def _pictures(est, records, out: Path, plot_keypoints, up_axis: int = 1) -> None:
    import numpy as np

    from sc3k_core.preprocess import normalization_of
    clouds, kps, titles = [], [], []
    for rec in records:
        norm = normalization_of(rec.points)
        result = est(rec.points)
        clouds.append(norm.apply(rec.points))
        kps.append(norm.apply(result.keypoints))
        titles.append(rec.name[:12])
    if clouds:
        plot_keypoints(clouds, [np.asarray(k) for k in kps], titles, out / "keypoints.png",
                       up_axis)


def main(argv=None) -> int:
    return run_cli("sc3k-eval", run_eval, argv)
