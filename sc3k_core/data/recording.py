"""What a robot records, made from an aligned set of clouds: segmented single-view clouds of
each object in whatever pose it lay, in the camera's frame, at metric scale, and a ROS 2 bag
of them (mcap, a sensor_msgs/PointCloud2 topic), as `ros2 bag record` would write it.

Each view of an object (`record_views`):
- a partial view by hidden point removal from a camera `table` (the object upright, the
  camera 15-75 degrees above the horizon at a uniform azimuth) or from `any` direction, 3
  object radii away (data.views: the deployment protocols);
- the object's size drawn once per object (its radius uniform in `radius_m`, metres), a
  random subset of the visible points and Gaussian noise (`noise` object radii);
- the cloud in a random camera frame: a uniform rotation of the whole view, and the object
  1-2.5 m in front of the camera at a random offset, so nothing in the coordinates says where
  up or the object's front is;
- optionally `track` views in a row along a short turntable track (the object turning
  `track_deg` a frame in front of the same camera): a stream a tracker would see.

The truth (each view's object rotation, radius and offset) is returned beside the views, and
`write_bag` can write it next to the bag as JSON for measuring a pseudo-alignment; nothing that
trains from a recording reads it.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from sc3k_core.data.views import (add_noise, CAMERA_DISTANCE, hidden_point_removal, random_subset,
                                  table_camera)
from sc3k_core.geometry import axis_rotation, random_rotations


KINDS = ("table", "any")


class RecordedView(NamedTuple):
    """One recorded cloud and the truth behind it."""

    points: np.ndarray  # (M, 3) float32, metres, the camera's (random) frame
    source: str  # the object it shows (the aligned set's record name)
    kind: str  # table | any
    rotation: np.ndarray  # (3, 3) R: points ~ radius * canonical @ R.T + offset
    radius: float  # metres: the object's unit-sphere radius
    offset: np.ndarray  # (3,) metres: where the object's centre is
    track: int  # the track it belongs to (views of one track share a camera)


def _camera_view(unit: np.ndarray, kind: str, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """A partial view of a canonical unit cloud (N, 3), object-centred -> (view (M, 3) in the
    camera's optical frame about the object's centre, R (3, 3): view ~ unit[visible] @ R.T)."""
    if kind == "table":
        yaw = axis_rotation(rng.uniform(0.0, 2.0 * np.pi), 1)[0]
        camera, R_cam = table_camera(rng, 1)
        world = unit.astype(np.float64) @ yaw.T
        seen = world[hidden_point_removal(world, camera)]
        return seen @ R_cam.T, R_cam @ yaw
    R = random_rotations(1, "so3", rng)[0]
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    turned = unit.astype(np.float64) @ R.T
    return turned[hidden_point_removal(turned, CAMERA_DISTANCE * direction)], R


def record_views(clouds: list[tuple[str, np.ndarray]], rng: np.random.Generator,
                 views_per_object: int = 2, kinds: tuple = KINDS, table_share: float = 0.7,
                 radius_m: tuple = (0.15, 0.5), points: int = 1500, noise: float = 0.005,
                 track: int = 1, track_deg: float = 2.0) -> list[RecordedView]:
    """Views of each (name, canonical cloud (N, 3)): views_per_object tracks of `track` views
    each (track 1: independent views); a track is a table view with probability table_share
    when both kinds are asked for. See the module docstring."""
    out, tracks = [], 0
    for name, cloud in clouds:
        unit = np.asarray(cloud, np.float64)
        unit = unit - unit.mean(0)
        unit /= max(np.linalg.norm(unit, axis=1).max(), 1e-9)
        radius = float(rng.uniform(*radius_m))
        for _ in range(views_per_object):
            kind = kinds[0] if len(kinds) == 1 else \
                ("table" if rng.random() < table_share else "any")
            frame = random_rotations(1, "so3", rng)[0]  # the camera frame the cloud is in
            offset = frame @ np.array([0.0, 0.0, rng.uniform(1.0, 2.5)]) + \
                rng.uniform(-0.3, 0.3, 3)
            step = axis_rotation(np.radians(track_deg), 1)[0]  # the turntable, about up
            for k in range(track):
                turned = unit @ np.linalg.matrix_power(step, k).T
                # one camera for a track's frames: the same draw for each
                view, R = _camera_view(turned, kind, np.random.default_rng(
                    [tracks, KINDS.index(kind)]) if track > 1 else rng)
                R = R @ np.linalg.matrix_power(step, k)
                pts = add_noise(random_subset(view, points, rng).astype(np.float32), noise, rng)
                pts = (pts.astype(np.float64) * radius) @ frame.T + offset
                out.append(RecordedView(pts.astype(np.float32), name, kind, frame @ R,
                                        radius, offset, tracks))
            tracks += 1
    return out


def write_bag(path: str | Path, views: list[RecordedView],
              topic: str = "/segmentation/object_cloud",
              frame_id: str = "camera_depth_optical_frame", rate_hz: float = 10.0,
              truth: bool = True) -> Path:
    """The views as a rosbag2 (mcap) with one PointCloud2 topic (x, y, z float32), one message
    per view at rate_hz, stamped from 0; with truth, <bag>/truth.json beside it (each
    message's source object, kind, rotation, radius, offset and track). -> the bag folder."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    ts = get_typestore(Stores.ROS2_JAZZY)
    path = Path(path)
    PointCloud2, PointField = ts.types["sensor_msgs/msg/PointCloud2"], \
        ts.types["sensor_msgs/msg/PointField"]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, n in enumerate("xyz")]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection(topic, PointCloud2.__msgtype__, typestore=ts)
        for i, v in enumerate(views):
            ns = int(round(1e9 * i / rate_hz))
            data = np.ascontiguousarray(v.points, "<f4")
            msg = PointCloud2(header=Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9),
                                            frame_id=frame_id),
                              height=1, width=len(data), fields=fields, is_bigendian=False,
                              point_step=12, row_step=12 * len(data),
                              data=data.view(np.uint8).reshape(-1), is_dense=True)
            writer.write(conn, ns, ts.serialize_cdr(msg, PointCloud2.__msgtype__))
    if truth:
        (path / "truth.json").write_text(json.dumps([
            {"index": i, "source": v.source, "kind": v.kind, "track": v.track,
             "rotation": np.round(v.rotation, 8).tolist(), "radius": v.radius,
             "offset": np.round(v.offset, 6).tolist()} for i, v in enumerate(views)]))
    return path


def read_truth(bag: str | Path) -> list[dict]:
    """A generated bag's truth.json (write_bag), rotations as arrays."""
    rows = json.loads((Path(bag) / "truth.json").read_text())
    for r in rows:
        r["rotation"] = np.asarray(r["rotation"], np.float64)
        r["offset"] = np.asarray(r["offset"], np.float64)
    return rows


def main(argv=None) -> int:
    """python -m sc3k_core.data.recording: a recording of a KeypointNet category's splits."""
    import argparse

    from sc3k_core.data.readers import read_keypointnet
    from sc3k_core.preprocess import normalization_of
    ap = argparse.ArgumentParser(prog="python -m sc3k_core.data.recording",
                                 description="Write what a robot records of an aligned set: "
                                 "partial views in random camera frames, metric, as an mcap "
                                 "bag with one PointCloud2 topic (truth.json beside it).")
    ap.add_argument("--data", default="../shared/data/keypointnet", help="KeypointNet root")
    ap.add_argument("--category", default="bathtub")
    ap.add_argument("--splits", default="train,val", help="comma list of splits to record")
    ap.add_argument("--views", type=int, default=2, help="tracks (views) per object")
    ap.add_argument("--track", type=int, default=1, help="views per track (turntable frames)")
    ap.add_argument("--table-share", type=float, default=0.7, help="share of table views "
                    "(the rest from any direction)")
    ap.add_argument("--points", type=int, default=1500)
    ap.add_argument("--noise", type=float, default=0.005, help="object radii")
    ap.add_argument("--limit", type=int, default=0, help="objects per split (0: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--topic", default="/segmentation/object_cloud")
    ap.add_argument("--out", required=True, help="the bag folder to write (must not exist)")
    args = ap.parse_args(argv)
    clouds = []
    for split in (s for s in args.splits.split(",") if s):
        for rec in read_keypointnet(args.data, args.category, split, args.limit):
            clouds.append((rec.name, normalization_of(rec.points).apply(rec.points)))
    views = record_views(clouds, np.random.default_rng(args.seed), args.views,
                         table_share=args.table_share, points=args.points, noise=args.noise,
                         track=args.track)
    bag = write_bag(args.out, views, args.topic)
    print(f"wrote {bag}: {len(views)} clouds of {len(clouds)} objects on {args.topic}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
