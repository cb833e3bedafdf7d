"""numpy -> ROS messages: keypoint clouds, poses (with covariance), RViz markers, and xyz clouds
for tests/demo."""
from __future__ import annotations

from geometry_msgs.msg import Pose, PoseArray, PoseStamped, PoseWithCovarianceStamped
import numpy as np
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from .colors import keypoint_rgba
from .rotation import matrix_to_quaternion


KEYPOINT_DTYPE = np.dtype({"names": ["x", "y", "z", "id"], "formats": ["<f4", "<f4", "<f4", "<u4"],
                           "offsets": [0, 4, 8, 12], "itemsize": 16})
INSTANCE_KEYPOINT_DTYPE = np.dtype({"names": ["x", "y", "z", "id", "instance"],
                                    "formats": ["<f4", "<f4", "<f4", "<u4", "<u4"],
                                    "offsets": [0, 4, 8, 12, 16], "itemsize": 20})
_KEYPOINT_FIELDS = (("x", 0, PointField.FLOAT32), ("y", 4, PointField.FLOAT32),
                    ("z", 8, PointField.FLOAT32), ("id", 12, PointField.UINT32),
                    ("instance", 16, PointField.UINT32))


def _keypoint_cloud(arr: np.ndarray, header: Header) -> PointCloud2:
    names = arr.dtype.names
    fields = [PointField(name=n, offset=o, datatype=d, count=1)
              for n, o, d in _KEYPOINT_FIELDS if n in names]
    return PointCloud2(header=header, height=1, width=len(arr), fields=fields,
                       is_bigendian=False, point_step=arr.dtype.itemsize,
                       row_step=arr.dtype.itemsize * len(arr), data=arr.tobytes(),
                       is_dense=True)


def keypoints_to_cloud(keypoints: np.ndarray, header: Header) -> PointCloud2:
    """(K, 3) keypoints -> PointCloud2 with x, y, z (float32) and id (uint32), in order."""
    kp = np.asarray(keypoints, np.float64).reshape(-1, 3)
    arr = np.zeros(len(kp), KEYPOINT_DTYPE)
    arr["x"], arr["y"], arr["z"] = kp[:, 0], kp[:, 1], kp[:, 2]
    arr["id"] = np.arange(len(kp), dtype=np.uint32)
    return _keypoint_cloud(arr, header)


def _per_instance(keypoints, m: int) -> np.ndarray:
    """keypoints as (m, K, 3); an empty input is (m, 0, 3), never a reshape error."""
    kp = np.asarray(keypoints, np.float64)
    return kp.reshape(m, -1, 3) if kp.size else np.zeros((m, 0, 3))


def instance_keypoints_to_cloud(keypoints: np.ndarray, instances, header: Header) -> PointCloud2:
    """(M, K, 3) keypoints of M instances -> PointCloud2 with x, y, z (float32), id and
    instance (uint32): instance by instance in the given order, keypoint ids 0..K-1 in each.
    M = 0 gives a valid empty cloud (width 0) with the same fields."""
    inst = np.asarray(instances, np.int64).reshape(-1)
    kp = _per_instance(keypoints, len(inst))
    k = kp.shape[1]
    arr = np.zeros(len(inst) * k, INSTANCE_KEYPOINT_DTYPE)
    flat = kp.reshape(-1, 3)
    arr["x"], arr["y"], arr["z"] = flat[:, 0], flat[:, 1], flat[:, 2]
    arr["id"] = np.tile(np.arange(k, dtype=np.uint32), len(inst))
    arr["instance"] = np.repeat(inst, k).astype(np.uint32)
    return _keypoint_cloud(arr, header)


# numpy dtype -> PointField datatype; int64 / uint64 (numpy's default integers) have no
# PointField type and are narrowed to 32 bits when every value fits (checked).
_DTYPE_TO_POINTFIELD = {"i1": PointField.INT8, "u1": PointField.UINT8, "i2": PointField.INT16,
                        "u2": PointField.UINT16, "i4": PointField.INT32, "u4": PointField.UINT32,
                        "f4": PointField.FLOAT32, "f8": PointField.FLOAT64, "b1": PointField.UINT8}
_NARROW = {"i8": np.int32, "u8": np.uint32}


def _field_column(name: str, values, n: int) -> np.ndarray:
    """(n,) little-endian column for one extra field; ValueError when it cannot be encoded."""
    col = np.asarray(values).reshape(-1)
    if len(col) != n:
        raise ValueError(f"field '{name}' has {len(col)} values for {n} points")
    code = col.dtype.kind + str(col.dtype.itemsize)
    if code in _NARROW:
        info = np.iinfo(_NARROW[code])
        if len(col) and (col.min() < info.min or col.max() > info.max):
            raise ValueError(f"field '{name}': {col.dtype} values do not fit in "
                             f"{np.dtype(_NARROW[code])} (PointField has no 64-bit integers)")
        col = col.astype(_NARROW[code])
        code = col.dtype.kind + str(col.dtype.itemsize)
    if code not in _DTYPE_TO_POINTFIELD:
        raise ValueError(f"field '{name}': no PointField datatype for {col.dtype}")
    return col.astype(col.dtype.newbyteorder("<"), copy=False)


def xyz_to_cloud(points: np.ndarray, header: Header, extra: dict | None = None,
                 fields: dict | None = None) -> PointCloud2:
    """(N, 3) points -> PointCloud2 with float32 x, y, z, then optional extra fields.

    extra: name -> (N,) values, stored as float32. fields: name -> (N,) numpy array stored in
    its own datatype (int8 ... float64; int64 / uint64 narrowed to 32 bits when the values fit,
    bool as uint8), e.g. fields={"label": instance_ids}. Each field is aligned to its size."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    columns = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    columns.update({name: np.asarray(v, np.float32).reshape(-1)
                    for name, v in (extra or {}).items()})
    columns.update({name: _field_column(name, v, len(pts)) for name, v in (fields or {}).items()})
    names, formats, offsets, offset = [], [], [], 0
    for name, col in columns.items():
        if len(col) != len(pts):
            raise ValueError(f"field '{name}' has {len(col)} values for {len(pts)} points")
        size = col.dtype.itemsize
        offset = -(-offset // size) * size  # natural alignment
        names.append(name)
        formats.append(col.dtype.newbyteorder("<"))
        offsets.append(offset)
        offset += size
    step = -(-offset // 4) * 4
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    arr = np.zeros(len(pts), dtype)
    for name, col in columns.items():
        arr[name] = col
    msg_fields = [PointField(name=n, offset=o, datatype=_DTYPE_TO_POINTFIELD[
        columns[n].dtype.kind + str(columns[n].dtype.itemsize)], count=1)
        for n, o in zip(names, offsets)]
    return PointCloud2(header=header, height=1, width=len(pts), fields=msg_fields,
                       is_bigendian=False, point_step=step, row_step=step * len(pts),
                       data=arr.tobytes(), is_dense=bool(np.isfinite(pts).all()))


def _pose(R: np.ndarray, t: np.ndarray) -> Pose:
    """Rotation (3, 3) + translation (3,) -> geometry_msgs/Pose (normalised quaternion)."""
    pose = Pose()
    w, x, y, z = matrix_to_quaternion(R)
    pose.orientation.w, pose.orientation.x = float(w), float(x)
    pose.orientation.y, pose.orientation.z = float(y), float(z)
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in t)
    return pose


def pose_to_msg(R: np.ndarray, t: np.ndarray, header: Header) -> PoseStamped:
    """Rotation (3, 3) + translation (3,) -> PoseStamped (normalised quaternion)."""
    return PoseStamped(header=header, pose=_pose(R, t))


def pose_with_covariance_to_msg(R: np.ndarray, t: np.ndarray, covariance: np.ndarray,
                                header: Header) -> PoseWithCovarianceStamped:
    """Rotation (3, 3) + translation (3,) + covariance (6, 6), row-major (x, y, z, rotation
    about X, Y, Z) -> PoseWithCovarianceStamped. ValueError for a covariance that is not 6 x 6
    and finite (the message would silently carry garbage otherwise)."""
    cov = np.asarray(covariance, np.float64)
    if cov.shape != (6, 6) or not np.isfinite(cov).all():
        raise ValueError(f"covariance must be a finite 6 x 6 matrix, got shape {cov.shape}")
    msg = PoseWithCovarianceStamped(header=header)
    msg.pose.pose = _pose(R, t)
    msg.pose.covariance = [float(v) for v in cov.reshape(-1)]
    return msg


def poses_to_array(poses: list, header: Header) -> PoseArray:
    """[(R, t), ...] -> geometry_msgs/PoseArray in the given order (one header for all)."""
    return PoseArray(header=header, poses=[_pose(R, t) for R, t in poses])


def keypoints_to_markers(keypoints: np.ndarray, header: Header, diameter: float = 0.02,
                         labels: bool = True, ns: str = "sc3k_keypoints",
                         text_prefix: str = "") -> MarkerArray:
    """One sphere per keypoint, coloured by id (stable across frames), optional text labels
    (text_prefix + id)."""
    out = MarkerArray()
    for k, p in enumerate(np.asarray(keypoints, np.float64).reshape(-1, 3)):
        r, g, b, a = keypoint_rgba(k, len(keypoints))
        sphere = Marker(header=header, ns=ns, id=k, type=Marker.SPHERE, action=Marker.ADD)
        position = sphere.pose.position
        position.x, position.y, position.z = (float(v) for v in p)
        sphere.pose.orientation.w = 1.0
        sphere.scale.x = sphere.scale.y = sphere.scale.z = float(diameter)
        sphere.color.r, sphere.color.g, sphere.color.b, sphere.color.a = r, g, b, a
        out.markers.append(sphere)
        if labels:
            text = Marker(header=header, ns=ns + "_labels", id=k, type=Marker.TEXT_VIEW_FACING,
                          action=Marker.ADD, text=f"{text_prefix}{k}")
            text.pose.position.x, text.pose.position.y = float(p[0]), float(p[1])
            text.pose.position.z = float(p[2]) + float(diameter)
            text.pose.orientation.w = 1.0
            text.scale.z = float(diameter)
            text.color.r = text.color.g = text.color.b = text.color.a = 1.0
            out.markers.append(text)
    return out


def instance_markers(keypoints: np.ndarray, instances, header: Header,
                     diameter: float = 0.02) -> MarkerArray:
    """Markers for (M, K, 3) keypoints of M instances: a DELETEALL first (objects that left the
    view disappear in RViz), then each instance's spheres and "instance:id" labels in its own
    namespace "sc3k_keypoints/<instance>", coloured by keypoint id as in the single-object
    case."""
    out = MarkerArray(markers=[Marker(header=header, action=Marker.DELETEALL)])
    inst = np.asarray(instances, np.int64).reshape(-1)
    kp = _per_instance(keypoints, len(inst))
    for i, points in zip(inst, kp):
        out.markers.extend(keypoints_to_markers(points, header, diameter,
                                                ns=f"sc3k_keypoints/{i}",
                                                text_prefix=f"{i}:").markers)
    return out
