"""The frames an unaligned run trains on, against a generated recording's truth.

A user's recording has no truth, but one made by the project's generator
(sc3k_core.data.recording) keeps each view's true rotation in truth.json beside the bag. This
module measures the pseudo-alignment against it: the consensus' frame of each training view
(training/consensus.py) and the frame after the cross-fit's 180-degree turns
(training/crossfit.py, kept in the run's crossfit_turns.npz), or a fresh consensus per seed.
A run with train.relabel_at trains its last part on its own relabelled frames, which this does
not read (relabel_frames.npz).

A frame is only defined up to one rotation shared by all views (the consensus names its own
axes), so each view's frame is compared with its truth through the shared offset most views
agree with (within 10 degrees); a view is right strictly, modulo the turn about the object's
up, or modulo every turn (turns.TURNS, composed on the object's own axes: the generator
records aligned KeypointNet clouds, whose up is y). What it measures is in docs/RESULTS.md
("Your own objects").
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sc3k_core.geometry import rotation_angle_deg
from sc3k_core.turns import TURNS

WITHIN_DEG = 10.0
UP_TURN = 2  # index into TURNS: the turn about y, the recorded objects' up


def agreement(frames: np.ndarray, truth: np.ndarray, kinds: np.ndarray) -> dict[str, dict]:
    """Shares of views (%) whose frame agrees with the truth, per view kind and "all".

    frames (V, 3, 3): cloud @ frames[v] is view v in the shared frame; truth (V, 3, 3): the
    generator's rotation of view v (its cloud is the object's @ truth[v]^T); kinds (V,): each
    view's kind ("table", "any"). -> {kind: {"views", "strict", "up", "every"}}: the share
    within WITHIN_DEG of the shared offset strictly, modulo the turn about up, and modulo
    every turn.
    """
    # offsets (V, 3, 3): the object's frame -> the shared frame, one per view
    offsets = np.einsum("vji,vjk->vik", np.asarray(truth, np.float64),
                        np.asarray(frames, np.float64))
    counts = [(rotation_angle_deg(offsets, o[None]) < WITHIN_DEG).sum() for o in offsets]
    shared = offsets[int(np.argmax(counts))]
    errors = np.stack([rotation_angle_deg(offsets, (T @ shared)[None]) for T in TURNS])
    right = {"strict": errors[0] < WITHIN_DEG,
             "up": np.minimum(errors[0], errors[UP_TURN]) < WITHIN_DEG,
             "every": errors.min(0) < WITHIN_DEG}
    kinds = np.asarray(kinds)
    out = {}
    for kind in ["all"] + sorted(set(kinds.tolist())):
        m = np.ones(len(kinds), bool) if kind == "all" else kinds == kind
        out[kind] = {"views": int(m.sum()),
                     **{k: float(100 * v[m].mean()) if m.any() else float("nan")
                        for k, v in right.items()}}
    return out


def run_frames(run: str | Path, views: int) -> tuple[int, np.ndarray, np.ndarray]:
    """A cross-fitted run's training-view frames, for a bag of `views` messages -> (the index
    of its first training view, consensus frames (R, 3, 3), frames after the turns (R, 3, 3)).
    The run held out the bag's first data.val_fraction (readers.held_out, read from the
    run's checkpoint); its training views follow in message order. Raises FileNotFoundError
    or ValueError when the run or its turns do not fit the bag."""
    from sc3k_core.checkpoint import load_checkpoint
    from sc3k_core.data.readers import held_out_count
    from sc3k_core.training.crossfit import TURNS_FILE
    folder = Path(run)
    path, saved = folder / TURNS_FILE, folder / "last.safetensors"
    for needed in (path, saved):
        if not needed.is_file():
            raise FileNotFoundError(f"{needed}: not found (a run of an unaligned recording "
                                    "with the cross-fit keeps its turns and last checkpoint "
                                    "there)")
    config = load_checkpoint(saved)[1]["config"]
    n_val = held_out_count(views, config["data"]["val_fraction"])
    with np.load(path) as f:
        turned, turns = f["rotations"], f["train"]
    limited = bool(config["train"].get("max_train_samples"))
    if n_val + len(turned) > views or (not limited and n_val + len(turned) != views):
        raise ValueError(f"{run}: {len(turned)} training views after {n_val} held out, but "
                         f"the bag has {views} (a run of another recording?)")
    # a turn is its own inverse: the consensus' frame is the turned one turned back
    return n_val, turned @ TURNS[turns], turned


def line(name: str, shares: dict[str, dict]) -> str:
    """One line of shares: strict / modulo up / modulo every turn, per kind."""
    return f"{name}: " + "; ".join(
        f"{kind} ({s['views']}) {s['strict']:.1f} / {s['up']:.1f} / {s['every']:.1f}"
        for kind, s in shares.items())


def main(argv=None) -> int:
    """python -m sc3k_core.training.frame_truth: a run's frames, or fresh consensus frames,
    against a generated bag's truth.json."""
    ap = argparse.ArgumentParser(
        prog="python -m sc3k_core.training.frame_truth",
        description="The frames an unaligned run trains on against a generated recording's "
        "truth.json: within 10 degrees strictly / modulo the turn about up / modulo every "
        "turn, per view kind.")
    ap.add_argument("--bag", required=True, help="a bag written by sc3k_core.data.recording")
    ap.add_argument("--topic", default="/segmentation/object_cloud")
    ap.add_argument("--run", action="append", default=[],
                    help="a run folder with crossfit_turns.npz (repeatable)")
    ap.add_argument("--seeds", default="", help="comma list: a fresh consensus per seed over "
                    "the bag's views after the first --held")
    ap.add_argument("--held", type=int, default=0,
                    help="for --seeds: views left out first (a run holds out its val split)")
    ap.add_argument("--seen-side", action="store_true", help="train.consensus_seen_side")
    ap.add_argument("--points", type=int, default=1024, help="points per cloud for --seeds")
    args = ap.parse_args(argv)
    if not (Path(args.bag) / "truth.json").is_file():
        ap.error(f"{args.bag}: no truth.json (only a recording made by "
                 "sc3k_core.data.recording has one)")
    if args.points < 16:
        ap.error("--points must be at least 16")
    if not args.run and not args.seeds:
        ap.error("nothing to measure: give --run and/or --seeds")
    try:
        seeds = [int(v) for v in args.seeds.split(",")] if args.seeds else []
        if any(v < 0 for v in seeds):
            raise ValueError
    except ValueError:
        ap.error(f"--seeds {args.seeds!r}: a comma list of integers of at least 0")
    from sc3k_core.data.readers import DataError
    from sc3k_core.data.recording import read_truth
    try:
        truth = read_truth(args.bag)
        rotations = np.stack([t["rotation"] for t in truth]).reshape(len(truth), 3, 3)
        kinds = np.array([t["kind"] for t in truth])
    except (KeyError, TypeError, ValueError) as e:
        ap.error(f"{args.bag}/truth.json: not a generated recording's truth ({e})")
    if seeds and not 0 <= args.held <= len(truth) - 2:
        ap.error(f"--held {args.held}: the bag has {len(truth)} views (a consensus needs 2)")
    try:
        for run in args.run:
            first, consensus, turned = run_frames(run, len(truth))
            part = slice(first, first + len(turned))
            print(line(f"{run} consensus", agreement(consensus, rotations[part], kinds[part])))
            print(line(f"{run} after the cross-fit's turns",
                       agreement(turned, rotations[part], kinds[part])))
        if seeds:
            _fresh(args, seeds, rotations[args.held:], kinds[args.held:])
    except (DataError, OSError, KeyError, ValueError) as e:
        ap.error(str(e))
    return 0


def _fresh(args, seeds: list[int], rotations: np.ndarray, kinds: np.ndarray) -> None:
    """A fresh consensus per seed over the bag's views after the held-out ones (their true
    rotations (V, 3, 3) and kinds (V,)), with its median fit (the only figure a user has).
    The clouds are sampled once, at --points with seed 0, so the seeds differ in the
    consensus alone (a run samples its clouds at model.num_points with train.seed: its own
    frames are --run's)."""
    import torch

    from sc3k_core.data.readers import load_records, prepare_clouds
    from sc3k_core.training.consensus import consensus_frames
    from sc3k_core.training.trainer import _cameras
    torch.set_num_threads(1)
    records = load_records("bag", args.bag, topic=args.topic)[args.held:]
    if len(records) != len(rotations):
        raise ValueError(f"{args.bag}: {len(records) + args.held} messages on {args.topic}, "
                         f"its truth.json has {len(rotations) + args.held} views")
    clouds, cameras = prepare_clouds(records, args.points, 0), _cameras(records)
    for seed in seeds:
        found = consensus_frames(clouds, seed, cameras=cameras, seen_side=args.seen_side)
        print(line(f"seed {seed}, median fit {np.median(found.fit):.4f}",
                   agreement(found.rotations, rotations, kinds)), flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
