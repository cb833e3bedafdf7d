"""The README's main job: run keypoint_node on the bundled model and sample clouds.

Starts the real node as its own process (own ROS_DOMAIN_ID, localhost discovery), publishes
each bundled sample cloud rotated, translated, noisy and decimated, prints the keypoints and
poses that come back, compares each pose with the transform that was applied, and saves a
picture (keypoints coloured by id over the cloud).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

SAMPLES = Path(__file__).resolve().parent / "samples"


def _angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    from sc3k_core.geometry import rotation_angle_deg
    return float(rotation_angle_deg(R1 @ R2.T))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="sc3k-demo", description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="", help="checkpoint (default: bundled model)")
    ap.add_argument("--samples", default=str(SAMPLES), help="folder of .pcd/.ply/.npy clouds")
    ap.add_argument("--noise", type=float, default=0.005, help="noise sigma (object units)")
    ap.add_argument("--points", type=int, default=1500, help="decimate each cloud to this")
    ap.add_argument("--out", default="out/demo", help="folder for demo.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=60.0)
    return ap.parse_args(argv)


def ask(live, pts: np.ndarray, frame: str, timeout: float):
    """One cloud to the node -> (keypoints (K, 3), pose rotation (3, 3), round trip ms).
    Re-sent every 0.5 s: the demo uses the node's default best-effort input."""
    from msg_tools.builders import xyz_to_cloud
    from msg_tools.cloud_decode import cloud_to_xyz
    from sc3k_ros.harness import pose_matrix
    c = live.client
    answer = c.exchange(xyz_to_cloud(pts.astype(np.float32), c.header(frame)),
                        ("keypoints", "pose"), timeout, resend_every=0.5)
    if answer is None:
        raise RuntimeError(f"no answer from keypoint_node for {frame}")
    c.forget(frame)
    return (cloud_to_xyz(answer.messages["keypoints"]).xyz,
            pose_matrix(answer.messages["pose"])[0], 1e3 * answer.latency_s)


def play(live, records, args) -> list[tuple]:
    """Each sample as is and moved (rotated, translated, noisy, decimated): the pose of the
    untouched canonical cloud is the baseline; the moved copy's pose must differ from it by
    the applied transform. -> rows (name, points, pose error deg, round trip ms, normalised
    cloud, normalised keypoints)."""
    from sc3k_core.geometry import random_rotations
    from sc3k_core.preprocess import decimate, normalization_of
    rng = np.random.default_rng(args.seed)
    rows = []
    for i, rec in enumerate(records):
        R = random_rotations(1, "so3", rng)[0]
        t = rng.uniform(-1.0, 1.0, 3)
        moved = decimate(rec.points, min(args.points, len(rec.points)), "random", rng)
        moved = moved @ R.T + t + rng.normal(0, args.noise, moved.shape)
        _, R_canon, _ = ask(live, rec.points, f"sample{i}_canonical", args.timeout)
        kp_moved, R_moved, latency = ask(live, moved, f"sample{i}_moved", args.timeout)
        err = _angle_deg(R_moved @ R_canon.T, R)
        print(f"\n{rec.name}: {len(moved)} points, rotated + translated + noise "
              f"{args.noise}; pose error vs applied rotation {err:.2f} deg; "
              f"round trip {latency:.0f} ms")
        print("  keypoints (id: x y z, sensor frame):")
        for k, p in enumerate(kp_moved):
            print(f"    {k}: {p[0]: .4f} {p[1]: .4f} {p[2]: .4f}")
        norm = normalization_of(moved)
        rows.append((rec.name, len(moved), err, latency, norm.apply(moved), norm.apply(kp_moved)))
    return rows


def main(argv=None) -> int:
    args = parse_args(argv)
    from sc3k_core.data import DataError, read_folder
    from sc3k_core.plots import plot_keypoints
    from sc3k_ros.harness import LiveNode, shutdown_ros
    try:
        records = read_folder(args.samples)
    except DataError as exc:
        print(f"sc3k-demo: error: {exc}", file=sys.stderr)
        return 2
    params = {"publish_markers": False, **({"model_path": args.model} if args.model else {})}
    try:
        # The node's own log lines go to this terminal (capture=False): its error line is
        # what a user needs when start-up fails.
        with LiveNode(params, reliable_input=False, client_name="sc3k_demo_player",
                      capture=False, startup_timeout=args.timeout) as live:
            rows = play(live, records, args)
    except RuntimeError as exc:
        print(f"sc3k-demo: error: {exc}", file=sys.stderr)
        return 1
    finally:
        shutdown_ros()
    out = plot_keypoints([r[4] for r in rows], [r[5] for r in rows],
                         [f"{r[0]} ({r[2]:.1f} deg)" for r in rows],
                         Path(args.out) / "demo.png", up_axis=-1)
    print("\n| sample | points | pose error (deg) | round trip (ms) |\n|---|---|---|---|")
    for name, n, err, lat, _, _ in rows:
        print(f"| {name} | {n} | {err:.2f} | {lat:.0f} |")
    print(f"\nmedian pose error {np.median([r[2] for r in rows]):.2f} deg; picture: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
