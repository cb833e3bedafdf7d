"""The README's main job: run keypoint_node on the bundled model and sample clouds.

Starts the real node as its own process (own ROS_DOMAIN_ID, localhost discovery), publishes
each bundled sample cloud rotated, translated, noisy and decimated, prints the keypoints and
poses that come back, compares each pose with the transform that was applied, and saves a
picture (keypoints coloured by id over the cloud).
"""
from __future__ import annotations

import argparse
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SAMPLES = Path(__file__).resolve().parent / "samples"


def _angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    c = (np.trace(R1 @ R2.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="sc3k-demo", description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="", help="checkpoint (default: bundled model)")
    ap.add_argument("--samples", default=str(SAMPLES), help="folder of .pcd/.ply/.npy clouds")
    ap.add_argument("--noise", type=float, default=0.005, help="noise sigma (object units)")
    ap.add_argument("--points", type=int, default=1500, help="decimate each cloud to this")
    ap.add_argument("--out", default="out/demo", help="folder for demo.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args(argv)

    os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 200)))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    from msg_tools.builders import xyz_to_cloud
    from msg_tools.cloud_decode import cloud_to_xyz
    from msg_tools.rotation import quaternion_to_matrix
    from sc3k_core.data import DataError, read_folder
    from sc3k_core.geometry import random_rotations
    from sc3k_core.plots import plot_keypoints
    from sc3k_core.preprocess import decimate, normalization_of

    try:
        records = read_folder(args.samples)
    except DataError as exc:
        print(f"sc3k-demo: error: {exc}", file=sys.stderr)
        return 2
    node_cmd = [sys.executable, "-m", "sc3k_ros.keypoint_node", "--ros-args",
                "-p", "publish_markers:=false"]
    if args.model:
        node_cmd += ["-p", f"model_path:={args.model}"]
    node_proc = subprocess.Popen(node_cmd)
    rclpy.init()
    client = Node("sc3k_demo_player")
    inbox: dict = {}
    client.create_subscription(PointCloud2, "keypoints",
                               lambda m: inbox.setdefault(m.header.frame_id, {}).update(kp=m), 10)
    client.create_subscription(PoseStamped, "pose",
                               lambda m: inbox.setdefault(m.header.frame_id, {}).update(pose=m), 10)
    pub = client.create_publisher(PointCloud2, "cloud_in", qos_profile_sensor_data)
    rng = np.random.default_rng(args.seed)
    rows, clouds, kps, titles = [], [], [], []
    code = 0
    try:
        # The pose of the untouched canonical cloud is the baseline; each perturbed copy's pose
        # must differ from it by the applied transform.
        for i, rec in enumerate(records):
            R = random_rotations(1, "so3", rng)[0]
            t = rng.uniform(-1.0, 1.0, 3)
            moved = decimate(rec.points, min(args.points, len(rec.points)), "random", rng)
            moved = moved @ R.T + t + rng.normal(0, args.noise, moved.shape)
            results = {}
            for tag, pts in (("canonical", rec.points), ("moved", moved)):
                frame = f"sample{i}_{tag}"
                deadline = time.monotonic() + args.timeout
                while frame not in inbox or len(inbox[frame]) < 2:
                    if node_proc.poll() is not None:
                        raise RuntimeError(f"keypoint_node exited with code {node_proc.returncode}")
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"no answer from keypoint_node for {frame}")
                    header = Header(frame_id=frame)
                    header.stamp = client.get_clock().now().to_msg()
                    sent = time.perf_counter()
                    pub.publish(xyz_to_cloud(pts.astype(np.float32), header))
                    end = time.monotonic() + 0.5
                    while time.monotonic() < end and (frame not in inbox or len(inbox[frame]) < 2):
                        rclpy.spin_once(client, timeout_sec=0.05)
                got = inbox[frame]
                o = got["pose"].pose.orientation
                results[tag] = (cloud_to_xyz(got["kp"]).xyz,
                                quaternion_to_matrix([o.w, o.x, o.y, o.z]),
                                1e3 * (time.perf_counter() - sent))
            kp_moved, R_moved, latency = results["moved"]
            R_canon = results["canonical"][1]
            err = _angle_deg(R_moved @ R_canon.T, R)
            rows.append((rec.name, len(moved), err, latency))
            print(f"\n{rec.name}: {len(moved)} points, rotated + translated + noise "
                  f"{args.noise}; pose error vs applied rotation {err:.2f} deg; "
                  f"round trip {latency:.0f} ms")
            print("  keypoints (id: x y z, sensor frame):")
            for k, p in enumerate(kp_moved):
                print(f"    {k}: {p[0]: .4f} {p[1]: .4f} {p[2]: .4f}")
            norm = normalization_of(moved)
            clouds.append(norm.apply(moved))
            kps.append(norm.apply(kp_moved))
            titles.append(f"{rec.name} ({err:.1f} deg)")
        out = plot_keypoints(clouds, kps, titles, Path(args.out) / "demo.png", up_axis=-1)
        print("\n| sample | points | pose error (deg) | round trip (ms) |\n|---|---|---|---|")
        for name, n, err, lat in rows:
            print(f"| {name} | {n} | {err:.2f} | {lat:.0f} |")
        print(f"\nmedian pose error {np.median([r[2] for r in rows]):.2f} deg; picture: {out}")
    except RuntimeError as exc:
        print(f"sc3k-demo: error: {exc}", file=sys.stderr)
        code = 1
    finally:
        node_proc.send_signal(signal.SIGINT)
        try:
            node_proc.wait(10)
        except subprocess.TimeoutExpired:
            node_proc.kill()
        client.destroy_node()
        rclpy.shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
