"""numpy -> ROS messages: keypoint clouds, poses, RViz markers, and xyz clouds for tests/demo."""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from .colors import keypoint_rgba
from .rotation import matrix_to_quaternion

KEYPOINT_DTYPE = np.dtype({"names": ["x", "y", "z", "id"], "formats": ["<f4", "<f4", "<f4", "<u4"],
                           "offsets": [0, 4, 8, 12], "itemsize": 16})


def keypoints_to_cloud(keypoints: np.ndarray, header: Header) -> PointCloud2:
    """(K, 3) keypoints -> PointCloud2 with x, y, z (float32) and id (uint32), in order."""
    kp = np.asarray(keypoints, np.float64).reshape(-1, 3)
    arr = np.zeros(len(kp), KEYPOINT_DTYPE)
    arr["x"], arr["y"], arr["z"] = kp[:, 0], kp[:, 1], kp[:, 2]
    arr["id"] = np.arange(len(kp), dtype=np.uint32)
    fields = [PointField(name=n, offset=o, datatype=d, count=1)
              for n, o, d in (("x", 0, PointField.FLOAT32), ("y", 4, PointField.FLOAT32),
                              ("z", 8, PointField.FLOAT32), ("id", 12, PointField.UINT32))]
    return PointCloud2(header=header, height=1, width=len(kp), fields=fields, is_bigendian=False,
                       point_step=KEYPOINT_DTYPE.itemsize,
                       row_step=KEYPOINT_DTYPE.itemsize * len(kp), data=arr.tobytes(),
                       is_dense=True)


def xyz_to_cloud(points: np.ndarray, header: Header, extra: dict | None = None) -> PointCloud2:
    """(N, 3) points -> PointCloud2 with float32 x, y, z (+ optional float32 fields by name)."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    names = ["x", "y", "z"] + list(extra or {})
    dtype = np.dtype({"names": names, "formats": ["<f4"] * len(names),
                      "offsets": [4 * i for i in range(len(names))], "itemsize": 4 * len(names)})
    arr = np.zeros(len(pts), dtype)
    arr["x"], arr["y"], arr["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    for name, values in (extra or {}).items():
        arr[name] = values
    fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, n in enumerate(names)]
    return PointCloud2(header=header, height=1, width=len(pts), fields=fields, is_bigendian=False,
                       point_step=dtype.itemsize, row_step=dtype.itemsize * len(pts),
                       data=arr.tobytes(), is_dense=bool(np.isfinite(pts).all()))


def pose_to_msg(R: np.ndarray, t: np.ndarray, header: Header) -> PoseStamped:
    """Rotation (3, 3) + translation (3,) -> PoseStamped (normalised quaternion)."""
    msg = PoseStamped(header=header)
    w, x, y, z = matrix_to_quaternion(R)
    msg.pose.orientation.w, msg.pose.orientation.x = float(w), float(x)
    msg.pose.orientation.y, msg.pose.orientation.z = float(y), float(z)
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in t)
    return msg


def keypoints_to_markers(keypoints: np.ndarray, header: Header, diameter: float = 0.02,
                         labels: bool = True, ns: str = "sc3k_keypoints") -> MarkerArray:
    """One sphere per keypoint, coloured by id (stable across frames), optional text labels."""
    out = MarkerArray()
    for k, p in enumerate(np.asarray(keypoints, np.float64).reshape(-1, 3)):
        r, g, b, a = keypoint_rgba(k, len(keypoints))
        sphere = Marker(header=header, ns=ns, id=k, type=Marker.SPHERE, action=Marker.ADD)
        sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z = (float(v)
                                                                                 for v in p)
        sphere.pose.orientation.w = 1.0
        sphere.scale.x = sphere.scale.y = sphere.scale.z = float(diameter)
        sphere.color.r, sphere.color.g, sphere.color.b, sphere.color.a = r, g, b, a
        out.markers.append(sphere)
        if labels:
            text = Marker(header=header, ns=ns + "_labels", id=k, type=Marker.TEXT_VIEW_FACING,
                          action=Marker.ADD, text=str(k))
            text.pose.position.x, text.pose.position.y = float(p[0]), float(p[1])
            text.pose.position.z = float(p[2]) + float(diameter)
            text.pose.orientation.w = 1.0
            text.scale.z = float(diameter)
            text.color.r = text.color.g = text.color.b = text.color.a = 1.0
            out.markers.append(text)
    return out
