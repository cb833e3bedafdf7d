"""The README's main job: run keypoint_node on the bundled model and sample clouds.

Starts the real node as its own process (own ROS_DOMAIN_ID, localhost discovery), publishes
each bundled sample cloud rotated, translated, noisy and decimated, three ways: whole, as a
single-view partial cloud of the object on a table, and as a partial view from any direction
(what one depth camera sees); prints the keypoints, whether the pose was published or
withheld by the trust gate with its pose confidence, the promise the node made (within 10
degrees modulo the model's declared turns), each declared alternative and its probability
(from `pose_hypotheses`), and whether the truth (the rotation applied to the canonical sample)
is the pose, an alternative, or neither; then plays a short turntable stream of partial views
with tracking off and on (published and withheld poses), and saves a picture (keypoints
coloured by id over the cloud).
"""
from __future__ import annotations

import argparse
from pathlib import Path
import sys

import numpy as np


SAMPLES = Path(__file__).resolve().parents[1] / "samples"
NODE = "/sc3k_demo/keypoint_node"
LOCK_IN = 16  # first turntable frame judged (the stream metrics' convention)


def _angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    from sc3k_core.geometry import rotation_angle_deg
    return float(rotation_angle_deg(R1 @ R2.T))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="sc3k-demo", description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="", help="checkpoint (default: bundled model)")
    ap.add_argument("--samples", default=str(SAMPLES), help="folder of .pcd/.ply/.npy clouds")
    ap.add_argument("--noise", type=float, default=0.005, help="noise sigma (object units)")
    ap.add_argument("--points", type=int, default=1500, help="decimate each cloud to this")
    ap.add_argument("--stream-frames", type=int, default=60,
                    help="turntable frames (0: no stream)")
    ap.add_argument("--out", default="out/demo", help="folder for demo.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=60.0)
    return ap.parse_args(argv)


def _axes_of(text: str) -> np.ndarray:
    """'x y z; x y z' (the node's /diagnostics) -> (M, 3); 'none' -> (0, 3)."""
    if not text or text == "none":
        return np.zeros((0, 3))
    return np.array([[float(v) for v in a.split()] for a in text.split(";")])


def ask(live, pts: np.ndarray, frame: str, timeout: float) -> dict:
    """One cloud to the node -> keypoints (K, 3), the pose rotation R (3, 3) (from
    pose_with_covariance, which carries a withheld pose too), whether `pose` published it,
    the hypotheses (pose_hypotheses rows: the pose and its declared alternatives), round trip
    ms, and the frame confidence, pose confidence, withheld reason and symmetry axes (M, 3)
    the node's /diagnostics report for that very message (matched by frame_id and stamp).
    Re-sent every 0.5 s: the demo uses the node's default best-effort input."""
    from msg_tools.builders import xyz_to_cloud
    from msg_tools.cloud_decode import cloud_to_xyz
    from msg_tools.hypotheses import hypotheses_of
    from sc3k_ros.tools.harness import pose_matrix
    c = live.client
    msg = xyz_to_cloud(pts.astype(np.float32), c.header(frame))
    answer = c.exchange(msg, ("keypoints", "pose_with_covariance", "pose_hypotheses"), timeout,
                        resend_every=0.5)
    if answer is None:
        raise RuntimeError(f"no answer from keypoint_node for {frame}")
    stamp = f"{msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d}"
    diag = c.diagnostics_when(lambda d: d.get("last_frame_id") == frame
                              and d.get("last_stamp") == stamp, timeout)
    published = c.wait_for(lambda: frame in c.poses, 0.5) if diag.get("last_withheld") == \
        "none" else False
    c.forget(frame)
    return {"keypoints": cloud_to_xyz(answer.messages["keypoints"]).xyz,
            "R": pose_matrix(answer.messages["pose_with_covariance"].pose)[0],
            "published": published, "ms": 1e3 * answer.latency_s,
            "hypotheses": hypotheses_of(answer.messages["pose_hypotheses"]),
            "turns": diag.get("symmetric_turns", "none"),
            "confidence": float(diag.get("last_confidence", "nan")),
            "pose_confidence": float(diag.get("last_pose_confidence", "nan")),
            "withheld": diag.get("last_withheld", "?"),
            "axes": _axes_of(diag.get("last_symmetry_axes", ""))}


def truth_errors(hypotheses: list, R_true: np.ndarray, own: np.ndarray) -> list[float]:
    """Each hypothesis' error (degrees) against the applied rotation R_true (3, 3), modulo the
    sample's own exact symmetry (own: (S, 3, 3) turns of its canonical cloud, identity
    included)."""
    return [min(_angle_deg(h["R"], R_true @ S) for S in own) for h in hypotheses]


def _views(rec, args, rng) -> dict:
    """The sample as a depth camera sees it: whole (rotated at random), a partial view of it
    standing on a table (the object upright, the camera 15-75 degrees above the horizon) and a
    partial view from any direction (hidden point removal), each translated, noisy and
    decimated. -> {view name: (points, the rotation applied to the canonical cloud)}."""
    from sc3k_core.data.views import any_view, table_view
    from sc3k_core.geometry import random_rotations
    from sc3k_core.preprocess import decimate, normalization_of
    norm = normalization_of(rec.points)
    unit = norm.apply(rec.points)
    R_any = random_rotations(2, "so3", rng)
    table, R_table = table_view(unit, rng, 1, partial=True)
    views = {"whole": (any_view(unit, R_any[0], rng, False), R_any[0]),
             "partial, table": (table, R_table),
             "partial, any viewpoint": (any_view(unit, R_any[1], rng, True), R_any[1])}
    out = {}
    for name, (pts, R) in views.items():
        pts = decimate(pts, min(args.points, len(pts)), "random", rng) * norm.scale
        t = rng.uniform(-1.0, 1.0, 3)
        out[name] = (pts + t + rng.normal(0, args.noise * norm.scale, pts.shape), R)
    return out


def play(live, records, args) -> list[dict]:
    """Each sample is a canonical KeypointNet cloud, so the rotation applied to make a view is
    the truth the bundled model's pose (against its canonical reference) is judged by. -> one
    row per (sample, view)."""
    from sc3k_core.preprocess import normalization_of
    from sc3k_core.symmetry import self_symmetries
    rng = np.random.default_rng(args.seed)
    rows = []
    for i, rec in enumerate(records):
        norm = normalization_of(rec.points)
        own = np.concatenate([np.eye(3)[None], self_symmetries(norm.apply(rec.points))])
        for k, (view, (pts, R)) in enumerate(_views(rec, args, rng).items()):
            got = ask(live, pts, f"sample{i}_view{k}", args.timeout)
            errors = truth_errors(got["hypotheses"], R, own)
            best = int(np.argmin(errors))
            view_norm = normalization_of(pts)
            rows.append(dict(got, name=rec.name, view=view, points=len(pts), errors=errors,
                             strict=errors[0], truth=best if errors[best] <= PROMISE_DEG else -1,
                             cloud=view_norm.apply(pts),
                             kp_norm=view_norm.apply(got["keypoints"])))
            _print_row(rows[-1], args.noise)
    return rows


PROMISE_DEG = 10.0  # the promise: within 10 degrees (sc3k_core.evaluation.metrics.PROMISE_DEG)
AXIS = {0: "", 1: "x", 2: "y", 3: "z"}


def _hypothesis_name(h: dict) -> str:
    return "the pose" if h["hypothesis"] == 0 else f"the pose turned about its {AXIS[h['turn']]}"


def _print_row(r: dict, noise: float) -> None:
    fate = "PUBLISHED on pose" if r["published"] else \
        f"WITHHELD ({r['withheld']}: on pose_with_covariance only, covariance inflated)"
    turns = r["turns"]
    promise = "within 10 deg of the truth, modulo the object's own symmetry" + (
        f" and the turn about {turns}" if turns != "none" else "")
    hyps = "; ".join(f"{_hypothesis_name(h)} {h['probability']:.2f}" for h in r["hypotheses"])
    if r["truth"] < 0:
        truth = f"neither ({min(r['errors']):.1f} deg off): the promise is broken"
    else:
        right = r["truth"]
        truth = f"{_hypothesis_name(r['hypotheses'][right])} ({r['errors'][right]:.1f} deg)"
    print(f"\n{r['name']} ({r['view']}): {r['points']} points, noise {noise} radii; {fate}, "
          f"pose confidence {r['pose_confidence']:.2f}; round trip {r['ms']:.0f} ms")
    print(f"  promise: {promise}")
    print(f"  hypotheses (probability): {hyps}")
    print(f"  truth: {truth}")
    print("  keypoints (id: x y z, sensor frame):")
    for k, p in enumerate(r["keypoints"]):
        print(f"    {k}: {p[0]: .4f} {p[1]: .4f} {p[2]: .4f}")


def turntable(live, rec, frames: int) -> dict:
    """A real object turning 1 degree per frame in front of a fixed camera, partial views at
    15 Hz, once with tracking off and once on (one frame_id each: a track is a camera's
    stream). -> {mode: stream metrics of the published poses (flips after lock-in, jump
    p95, ...), of every estimate (withheld ones included), answered, published}."""
    from sc3k_core.evaluation.streams import stream_pose_errors, turntable_views
    from sc3k_ros.tools.harness import pose_matrix, set_parameters, StampedInbox, stream_stamped
    c = live.client
    views = turntable_views(rec.points, frames, True, np.random.default_rng(1))
    inbox = StampedInbox(c, ("pose", "pose_with_covariance"))
    out = {}
    for mode in ("off", "on"):
        if not all(r.successful for r in set_parameters(c, NODE, {"tracking": mode == "on"})):
            raise RuntimeError("keypoint_node refused the tracking parameter")
        headers = stream_stamped(c, [v for v, _ in views], f"turntable_{mode}", 15.0, inbox,
                                 need=("pose_with_covariance",), lockstep=True,
                                 drain_timeout=2.0)
        c.spin(0.3)  # a published pose may arrive just after its covariance
        done = [k for k, h in enumerate(headers)
                if inbox.get("pose_with_covariance", h) is not None]
        pub = [k for k in done if inbox.get("pose", headers[k]) is not None]

        def metrics(frames_, topic):
            rotations = [pose_matrix(_pose_of(inbox.get(topic, headers[k])))[0]
                         for k in frames_]
            return stream_pose_errors(rotations, [views[k][1] for k in frames_], frames_,
                                      LOCK_IN)
        out[mode] = dict(metrics(pub, "pose"), every=metrics(done, "pose_with_covariance"),
                         answered=len(done), published=len(pub), sent=len(headers))
    return out


def _pose_of(msg):
    """The PoseStamped-like part of a PoseStamped or PoseWithCovarianceStamped."""
    return msg.pose if hasattr(msg.pose, "covariance") else msg


def _print_summary(rows: list, stream: dict | None, rec_name: str, picture: Path) -> None:
    print("\n| sample | view | points | published | pose confidence | alternatives | truth is "
          "| its error (deg) | round trip (ms) |\n|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        alts = ", ".join(f"{AXIS[h['turn']]} {h['probability']:.2f}"
                         for h in r["hypotheses"][1:]) or "none"
        right = r["truth"]
        truth = "neither" if right < 0 else "the pose" if right == 0 else \
            f"alternative {AXIS[r['hypotheses'][right]['turn']]}"
        print(f"| {r['name']} | {r['view']} | {r['points']} | "
              f"{'yes' if r['published'] else 'withheld'} | {r['pose_confidence']:.2f} | "
              f"{alts} | {truth} | {min(r['errors']):.1f} | {r['ms']:.0f} |")
    published = [r for r in rows if r["published"]]
    broken = sum(r["truth"] < 0 for r in published)
    print(f"\n{len(published)} of {len(rows)} sample views published, {broken} of them breaking "
          f"the promise; the truth was the pose itself for "
          f"{sum(r['truth'] == 0 for r in published)} and a declared alternative for "
          f"{sum(r['truth'] > 0 for r in published)}")
    for view in sorted({r["view"] for r in rows}):
        of = [r for r in rows if r["view"] == view]
        pub = [min(r["errors"]) for r in of if r["published"]]
        worst = f"worst published {max(pub):.1f} deg" if pub else "none published"
        print(f"{view}: {len(pub)} of {len(of)} published; modulo the promise, median "
              f"{np.median([min(r['errors']) for r in of]):.1f} deg over all, {worst}")
    if stream:
        print(f"\nturntable, {rec_name}: {stream['on']['sent']} partial views at 15 Hz, 1 "
              f"degree per frame; judged from frame {LOCK_IN} on")
        for mode in ("off", "on"):
            s, e = stream[mode], stream[mode]["every"]
            print(f"  tracking {mode:3}: answered {s['answered']}/{s['sent']}, published "
                  f"{s['published']}; published poses: front/back flips "
                  f"{s.get('flips', 'n/a')}, jump p95 {s.get('jump_p95_deg', float('nan')):.1f}"
                  f" deg, median error {s.get('median_error_deg', float('nan')):.1f} deg; "
                  f"every estimate: flips {e.get('flips', 'n/a')}")
    print(f"\npicture: {picture}")


def main(argv=None) -> int:
    args = parse_args(argv)
    from sc3k_core.data.readers import DataError, read_folder
    from sc3k_core.evaluation.plots import plot_keypoints
    from sc3k_ros.tools.harness import LiveNode, shutdown_ros
    try:
        records = read_folder(args.samples)
    except DataError as exc:
        print(f"sc3k-demo: error: {exc}", file=sys.stderr)
        return 2
    params = {"publish_markers": False, "diagnostics_period": 0.1,
              **({"model_path": args.model} if args.model else {})}
    try:
        # The node's own log lines go to this terminal (capture=False): its error line is
        # what a user needs when start-up fails.
        with LiveNode(params, reliable_input=False, client_name="sc3k_demo_player",
                      namespace="/sc3k_demo", capture=False,
                      startup_timeout=args.timeout) as live:
            rows = play(live, records, args)
            stream = turntable(live, records[0], args.stream_frames) \
                if args.stream_frames > LOCK_IN + 1 else None
    except RuntimeError as exc:
        print(f"sc3k-demo: error: {exc}", file=sys.stderr)
        return 1
    finally:
        shutdown_ros()
    out = plot_keypoints([r["cloud"] for r in rows], [r["kp_norm"] for r in rows],
                         [f"{r['name'][:8]} {r['view']} ({r['strict']:.1f} deg"
                          f"{'' if r['published'] else ', withheld'})" for r in rows],
                         Path(args.out) / "demo.png", up_axis=-1)
    _print_summary(rows, stream, records[0].name, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
