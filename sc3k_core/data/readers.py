"""Readers for training / evaluation data: KeypointNet layout, a folder of clouds, ROS 2 bags.

Maintained libraries do the parsing: pypcd4 (PCD), plyfile (PLY), numpy (NPY), rosbags
(sqlite3 and mcap bags). Every reader returns ``CloudRecord``s with (N, 3) float32 points.
"""
from __future__ import annotations

from dataclasses import dataclass, field
import json
from pathlib import Path

import numpy as np

from sc3k_core.preprocess import finite_points, model_input, prepare_cloud


CLOUD_SUFFIXES = (".pcd", ".ply", ".npy")


class DataError(ValueError):
    """Data that cannot be read; the message names the file and the problem."""


@dataclass
class CloudRecord:
    name: str  # model id, file stem or "topic@index"
    points: np.ndarray  # (N, 3) float32
    keypoints: np.ndarray | None = None  # (A, 3) annotated keypoints (evaluation only)
    semantic_ids: np.ndarray | None = None  # (A,) int
    meta: dict = field(default_factory=dict)


def read_cloud_file(path: str | Path) -> np.ndarray:
    """One .pcd / .ply / .npy file -> (N, 3) float32 finite points."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such file")
    try:
        if p.suffix == ".pcd":
            from pypcd4 import PointCloud
            pts = PointCloud.from_path(p).numpy(("x", "y", "z"))
        elif p.suffix == ".ply":
            from plyfile import PlyData
            vertex = PlyData.read(str(p))["vertex"]
            pts = np.stack([vertex["x"], vertex["y"], vertex["z"]], 1)
        elif p.suffix == ".npy":
            pts = np.load(p, allow_pickle=False)
        else:
            raise DataError(f"{p}: unsupported cloud format (use {', '.join(CLOUD_SUFFIXES)})")
    except DataError:
        raise
    except Exception as exc:  # the readers raise many types; the user needs file + reason
        raise DataError(f"{p}: cannot read cloud: {exc}") from None
    try:
        return finite_points(pts)
    except ValueError as exc:
        raise DataError(f"{p}: {exc}") from None


def read_split(root: Path, split: str) -> list[tuple[str, str]]:
    path = root / "splits" / f"{split}.txt"
    if not path.is_file():
        raise DataError(f"{path}: split file not found")
    out = []
    for line in path.read_text().split():
        class_id, _, model_id = line.partition("-")
        out.append((class_id, model_id))
    return out


def read_keypointnet(root: str | Path, category: str, split: str,
                     limit: int = 0) -> list[CloudRecord]:
    """KeypointNet layout (see shared/data/keypointnet/README.md) -> records of one category
    and split ("train", "val", "test" or "all"), with annotations attached (used for evaluation
    only, never for training)."""
    root = Path(root)
    ann_path = root / "annotations" / f"{category}.json"
    if not ann_path.is_file():
        raise DataError(f"{ann_path}: annotation file not found (category '{category}')")
    try:
        annotations = {a["model_id"]: a for a in json.loads(ann_path.read_text())}
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{ann_path}: malformed annotations: {exc}") from None
    class_ids = {a["class_id"] for a in annotations.values()}
    records = []
    entries = ([e for name in ("train", "val", "test") for e in read_split(root, name)]
               if split == "all" else read_split(root, split))
    for class_id, model_id in entries:
        if class_id not in class_ids or model_id not in annotations:
            continue
        pts = read_cloud_file(root / "pcds" / class_id / f"{model_id}.pcd")
        kps = annotations[model_id].get("keypoints", [])
        records.append(CloudRecord(
            name=model_id, points=pts,
            keypoints=np.array([k["xyz"] for k in kps], np.float32).reshape(-1, 3),
            semantic_ids=np.array([k["semantic_id"] for k in kps], np.int64),
            meta={"class_id": class_id, "category": category}))
        if limit and len(records) >= limit:
            break
    if not records:
        raise DataError(f"{root}: no '{category}' clouds in split '{split}'")
    return records


def read_folder(root: str | Path, limit: int = 0) -> list[CloudRecord]:
    """Every .pcd / .ply / .npy file under root (sorted), as records."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: not a folder")
    files = sorted(p for p in root.rglob("*") if p.suffix in CLOUD_SUFFIXES)
    if not files:
        raise DataError(f"{root}: no {', '.join(CLOUD_SUFFIXES)} files")
    files = files[:limit] if limit else files
    return [CloudRecord(str(p.relative_to(root)), read_cloud_file(p)) for p in files]


def read_bag(path: str | Path, topic: str = "", limit: int = 0) -> list[CloudRecord]:
    """PointCloud2 messages of one topic of a ROS 2 bag (sqlite3 or mcap) via rosbags."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_typestore, Stores

    from msg_tools.cloud_decode import cloud_to_xyz, CloudFormatError

    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such bag")
    records = []
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            conns = [c for c in reader.connections if c.msgtype == "sensor_msgs/msg/PointCloud2"
                     and (not topic or c.topic == topic)]
            if not conns:
                raise DataError(f"{path}: no PointCloud2 topic{f' {topic!r}' if topic else ''}")
            for i, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
                msg = reader.deserialize(raw, conn.msgtype)
                try:
                    pts = cloud_to_xyz(msg).xyz
                except CloudFormatError as exc:
                    raise DataError(f"{path}: message {i} on {conn.topic}: {exc}") from None
                stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
                records.append(CloudRecord(f"{conn.topic}@{i}", pts,
                                           meta={"stamp": stamp,
                                                 "frame_id": msg.header.frame_id}))
                if limit and len(records) >= limit:
                    break
    except DataError:
        raise
    except Exception as exc:
        raise DataError(f"{path}: cannot read bag: {exc}") from None
    return records


def held_out_count(count: int, val_fraction: float) -> int:
    """How many of a folder's or a bag's `count` clouds held_out holds out first: at least
    one, none of a single cloud (it is used for both training and validation)."""
    return max(1, int(round(count * val_fraction))) if count > 1 else 0


def held_out(records: list[CloudRecord], val_fraction: float
             ) -> tuple[list[CloudRecord], list[CloudRecord], str]:
    """A folder's or a bag's clouds, which have no split files: the first val_fraction of them
    (in their order: a recording's earliest messages) held out -> (train, val, how)."""
    n_val = held_out_count(len(records), val_fraction)
    if not n_val:
        return records, records, "a single cloud, used for both training and validation"
    return records[n_val:], records[:n_val], \
        f"the first {n_val} of {len(records)} held out, data.val_fraction={val_fraction}"


def split_records(data, limit_train: int = 0, limit_val: int = 0
                  ) -> tuple[list[CloudRecord], list[CloudRecord], str]:
    """The train and val records of a data config (config.DataConfig) as training reads them
    -> (train, val, how: one line for the summary): KeypointNet's split files, or a folder's
    or a bag's first data.val_fraction held out; limit_*: the first N of each (0: all)."""
    limits = "".join(f", train.{k}={v}" for k, v in (("max_train_samples", limit_train),
                                                     ("max_val_samples", limit_val)) if v)
    if data.source == "keypointnet":
        train = load_records(data.source, data.root, data.train_split, data.category,
                             limit=limit_train)
        val = load_records(data.source, data.root, data.val_split, data.category,
                           limit=limit_val)
        return train, val, f"keypointnet {data.category}, splits {data.train_split}/" \
            f"{data.val_split}{limits}"
    train, val, how = held_out(load_records(data.source, data.root, topic=data.bag_topic),
                               data.val_fraction)
    return train[:limit_train or None], val[:limit_val or None], \
        f"{data.source} {data.root}: {how}{limits}"


def source_of(root: str | Path) -> str:
    """What kind of data a path holds: "keypointnet" (annotations/ and splits/), "bag" (a
    rosbag2 folder with metadata.yaml, or an .mcap / .db3 file) or "folder" (of clouds)."""
    p = Path(root).expanduser()
    if p.is_dir() and (p / "splits").is_dir() and (p / "pcds").is_dir():
        return "keypointnet"
    if p.suffix in (".mcap", ".db3") or (p.is_dir() and (p / "metadata.yaml").is_file()):
        return "bag"
    return "folder"


def load_records(source: str, root: str, split: str = "train", category: str = "bathtub",
                 topic: str = "", limit: int = 0) -> list[CloudRecord]:
    """Records of a data source; root may start with ~ (a config value is not shell-expanded)."""
    root = str(Path(root).expanduser())
    if source == "keypointnet":
        return read_keypointnet(root, category, split, limit)
    if source == "folder":
        return read_folder(root, limit)
    if source == "bag":
        return read_bag(root, topic, limit)
    raise DataError(f"unknown data source '{source}'")


def prepare_clouds(records: list[CloudRecord], num_points: int, seed: int) -> np.ndarray:
    """Records -> (R, num_points, 3) float32 clouds: the model-input path (finite points,
    centred in their unit sphere, then FPS-decimated), as training sees them."""
    rng = np.random.default_rng(seed)
    return np.stack([model_input(prepare_cloud(rec.points), num_points, "fps", rng).points
                     for rec in records])
