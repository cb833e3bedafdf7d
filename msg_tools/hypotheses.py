"""The pose_hypotheses topic: each object's published pose and its declared alternatives, with
their probabilities, as one sensor_msgs/PointCloud2 table per processed cloud (the input's
header).

Why a PointCloud2: the message packages this package depends on (common_interfaces) have no
"poses with probabilities" type; PointCloud2 is their typed table (named fields, any
datatype, one header), readable with sensor_msgs_py.point_cloud2.read_points or `hypotheses_of`
below, and RViz draws its x, y, z.

One row per hypothesis, objects in the order of `keypoints` (ascending instance id):
  x, y, z (float32)           the object's origin (the same for all its rows: a turn is about it)
  qx, qy, qz, qw (float64)    the hypothesis' orientation in the input frame
  probability (float32)       the probability the node gives it, given that the promise holds:
                              the rows of one object sum to 1 (frame scorer, or tracking)
  confidence (float32)        the object's calibrated pose confidence: the probability that
                              the promise holds (what the trust gate read)
  instance (uint32)           the instance id (0 in single-object mode)
  hypothesis (uint32)         0: the pose as published on pose / poses; 1, 2, 3: alternatives
  turn (uint32)               0 none; 1, 2, 3: turned 180 degrees about the object's own x, y, z
  published (uint32)          1: the pose was published; 0: the trust gate withheld it
"""
from __future__ import annotations

import numpy as np
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from .builders import xyz_to_cloud
from .cloud_decode import cloud_layout, read_field
from .rotation import matrix_to_quaternion, quaternion_to_matrix


FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw", "probability", "confidence", "instance",
          "hypothesis", "turn", "published")


def hypotheses_to_cloud(rows: list, header: Header) -> PointCloud2:
    """[(instance, hypothesis, turn, R (3, 3), t (3,), probability, confidence, published),
    ...] -> the pose_hypotheses PointCloud2 (FIELDS, as the module docstring describes). No
    rows: a valid empty cloud with the same fields."""
    n = len(rows)
    quats = np.array([matrix_to_quaternion(r[3]) for r in rows], np.float64).reshape(n, 4)
    t = np.array([r[4] for r in rows], np.float64).reshape(n, 3)

    def col(k: int, dtype) -> np.ndarray:
        return np.array([r[k] for r in rows], dtype).reshape(n)
    return xyz_to_cloud(t, header, fields={
        "qx": quats[:, 1], "qy": quats[:, 2], "qz": quats[:, 3], "qw": quats[:, 0],
        "probability": col(5, np.float32), "confidence": col(6, np.float32),
        "instance": col(0, np.uint32), "hypothesis": col(1, np.uint32),
        "turn": col(2, np.uint32), "published": col(7, np.uint32)})


def hypotheses_of(msg) -> list[dict]:
    """A pose_hypotheses PointCloud2 -> one dict per row: instance, hypothesis, turn,
    probability, confidence, published (bool), R (3, 3), t (3,); an empty table (no object in
    the message) is []. CloudFormatError for a cloud without these fields."""
    if int(msg.width) * int(msg.height) == 0:
        return []
    layout = cloud_layout(msg)
    cols = {name: read_field(layout, name) for name in FIELDS}
    out = []
    for i in range(layout.height * layout.width):
        q = np.array([cols["qw"][i], cols["qx"][i], cols["qy"][i], cols["qz"][i]], np.float64)
        out.append({"instance": int(cols["instance"][i]),
                    "hypothesis": int(cols["hypothesis"][i]), "turn": int(cols["turn"][i]),
                    "probability": float(cols["probability"][i]),
                    "confidence": float(cols["confidence"][i]),
                    "published": bool(cols["published"][i]), "R": quaternion_to_matrix(q),
                    "t": np.array([cols[a][i] for a in "xyz"], np.float64)})
    return out
