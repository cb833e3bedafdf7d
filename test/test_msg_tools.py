"""msg_tools: PointCloud2 decoding for every datatype and layout, against bytes built
independently with struct; validation errors; message builders."""
import math
import struct

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from msg_tools.builders import keypoints_to_cloud, keypoints_to_markers, pose_to_msg, xyz_to_cloud
from msg_tools.cloud_decode import CloudFormatError, cloud_to_xyz
from msg_tools.rotation import matrix_to_quaternion, quaternion_to_matrix

STRUCT = {PointField.INT8: "b", PointField.UINT8: "B", PointField.INT16: "h",
          PointField.UINT16: "H", PointField.INT32: "i", PointField.UINT32: "I",
          PointField.FLOAT32: "f", PointField.FLOAT64: "d"}
SIZE = {k: struct.calcsize(v) for k, v in STRUCT.items()}


def build_cloud(points, datatype=PointField.FLOAT32, order=("x", "y", "z"), pad=0, count=1,
                bigendian=False, height=1, row_pad=0, extra_field=True):
    """Bytes assembled field by field with struct.pack (independent of msg_tools)."""
    size = SIZE[datatype]
    fields, offset = [], 0
    layout = []
    if extra_field:  # an intensity field first, so x is not at offset 0
        fields.append(PointField(name="intensity", offset=0, datatype=PointField.FLOAT32,
                                 count=1))
        layout.append(("intensity", 0, "f", 1))
        offset = 4
    for name in order:
        fields.append(PointField(name=name, offset=offset, datatype=datatype, count=count))
        layout.append((name, offset, STRUCT[datatype], count))
        offset += size * count
    point_step = offset + pad
    n = len(points)
    width = n // height
    row_step = width * point_step + row_pad
    endian = ">" if bigendian else "<"
    data = bytearray(row_step * height)
    for i, p in enumerate(points):
        r, c = divmod(i, width)
        base = r * row_step + c * point_step
        values = {"x": p[0], "y": p[1], "z": p[2], "intensity": 7.0}
        for name, off, code, cnt in layout:
            for k in range(cnt):
                v = values[name] if k == 0 else 0
                if code in "fd":
                    struct.pack_into(endian + code, data, base + off + k * struct.calcsize(code),
                                     float(v))
                else:
                    struct.pack_into(endian + code, data, base + off + k * struct.calcsize(code),
                                     int(v))
    return PointCloud2(header=Header(frame_id="cam"), height=height, width=width, fields=fields,
                       is_bigendian=bigendian, point_step=point_step, row_step=row_step,
                       data=bytes(data), is_dense=False)


@pytest.mark.parametrize("datatype", list(STRUCT))
@pytest.mark.parametrize("bigendian", [False, True])
def test_every_datatype_and_endianness(datatype, bigendian):
    pts = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9], [10, 11, 12]], np.float64)
    if datatype in (PointField.INT8, PointField.INT16, PointField.INT32):
        pts = pts * np.array([1, -1, 1])
    msg = build_cloud(pts, datatype, bigendian=bigendian)
    out = cloud_to_xyz(msg)
    assert out.xyz.dtype == np.float32 and out.xyz.shape == (4, 3)
    np.testing.assert_array_equal(out.xyz, pts.astype(np.float32))
    assert out.field_names == ("intensity", "x", "y", "z")


@pytest.mark.parametrize("order", [("x", "y", "z"), ("z", "x", "y"), ("y", "z", "x")])
@pytest.mark.parametrize("pad,count", [(0, 1), (5, 1), (3, 2), (8, 3)])
def test_field_order_padding_and_count(order, pad, count):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(10, 3)).astype(np.float32)
    out = cloud_to_xyz(build_cloud(pts, PointField.FLOAT64, order, pad=pad, count=count))
    np.testing.assert_allclose(out.xyz, pts, rtol=1e-6)


def test_organized_cloud_with_row_padding_and_nan_holes():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(12, 3)).astype(np.float32)
    pts[[2, 7]] = np.nan
    pts[5, 1] = np.inf
    msg = build_cloud(pts, height=3, row_pad=6)
    msg.is_dense = True  # lies: NaNs are removed whatever it says
    out = cloud_to_xyz(msg)
    keep = np.isfinite(pts).all(1)
    np.testing.assert_array_equal(out.xyz, pts[keep])
    assert out.num_points == 12


def test_validation_errors():
    good = build_cloud(np.ones((4, 3)))
    cases = {}
    m = build_cloud(np.ones((4, 3)), order=("x", "y"))
    cases["missing field 'z'"] = m
    m = build_cloud(np.ones((4, 3)))
    m.fields[1].datatype = 42
    cases["unknown datatype"] = m
    m = build_cloud(np.ones((4, 3)))
    m.fields[3].offset = m.point_step - 2
    cases["beyond point_step"] = m
    m = build_cloud(np.ones((4, 3)))
    m.data = bytes(m.data)[:-1]
    cases["data length"] = m
    m = build_cloud(np.ones((4, 3)))
    m.row_step = m.point_step * m.width - 1
    cases["row_step"] = m
    m = build_cloud(np.ones((4, 3)))
    m.fields[2].name = "x"
    cases["duplicate field"] = m
    m = build_cloud(np.ones((4, 3)))
    m.width, m.height = 0, 1
    cases["empty"] = m
    for expected, msg in cases.items():
        with pytest.raises(CloudFormatError, match=expected):
            cloud_to_xyz(msg)
    with pytest.raises(CloudFormatError, match="max_points"):
        cloud_to_xyz(good, max_points=3)
    assert cloud_to_xyz(good).xyz.shape == (4, 3)


def test_huge_header_is_rejected_before_any_allocation():
    m = build_cloud(np.ones((4, 3)))
    m.width, m.height = 2 ** 31, 2 ** 31  # 4.6e18 points claimed over 64 bytes of data
    m.row_step = m.width * m.point_step
    with pytest.raises(CloudFormatError, match="data length"):
        cloud_to_xyz(m)


def test_keypoint_cloud_builder_round_trip():
    kp = np.arange(30, dtype=np.float64).reshape(10, 3) / 7.0
    header = Header(frame_id="camera_optical")
    header.stamp.sec, header.stamp.nanosec = 12, 345
    msg = keypoints_to_cloud(kp, header)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "id"]
    assert msg.fields[3].datatype == PointField.UINT32
    assert msg.header.frame_id == "camera_optical" and msg.header.stamp.nanosec == 345
    np.testing.assert_allclose(cloud_to_xyz(msg).xyz, kp.astype(np.float32))
    ids = [struct.unpack_from("<I", bytes(msg.data), 16 * i + 12)[0] for i in range(10)]
    assert ids == list(range(10))


def test_xyz_cloud_builder_round_trip():
    pts = np.random.default_rng(2).normal(size=(100, 3)).astype(np.float32)
    msg = xyz_to_cloud(pts, Header(frame_id="f"), {"intensity": np.arange(100)})
    out = cloud_to_xyz(msg)
    np.testing.assert_array_equal(out.xyz, pts)
    assert out.field_names == ("x", "y", "z", "intensity")


def test_pose_builder_quaternion_normalised_and_correct():
    from sc3k_core.geometry import random_rotations  # test-only use of the core
    for R in random_rotations(20, "so3", np.random.default_rng(3)):
        q = matrix_to_quaternion(R)
        assert math.isclose(np.linalg.norm(q), 1.0, rel_tol=1e-12)
        np.testing.assert_allclose(quaternion_to_matrix(q), R, atol=1e-9)
        msg = pose_to_msg(R, np.array([1.0, 2.0, 3.0]), Header(frame_id="a"))
        o = msg.pose.orientation
        assert math.isclose(o.w ** 2 + o.x ** 2 + o.y ** 2 + o.z ** 2, 1.0, rel_tol=1e-9)
        assert msg.pose.position.z == 3.0
    for R in (np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0])):
        np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(R)), R, atol=1e-9)


def test_markers_one_stable_colour_per_id():
    kp = np.random.default_rng(4).normal(size=(10, 3))
    a = keypoints_to_markers(kp, Header(frame_id="f"))
    b = keypoints_to_markers(kp + 1.0, Header(frame_id="f"))
    spheres_a = [m for m in a.markers if m.ns == "sc3k_keypoints"]
    spheres_b = [m for m in b.markers if m.ns == "sc3k_keypoints"]
    assert [m.id for m in spheres_a] == list(range(10))
    colours = {(m.color.r, m.color.g, m.color.b) for m in spheres_a}
    assert len(colours) == 10
    assert [(m.color.r, m.color.g) for m in spheres_a] == [(m.color.r, m.color.g)
                                                            for m in spheres_b]
    assert len(a.markers) == 20  # spheres + text labels
    assert len(keypoints_to_markers(kp, Header(), labels=False).markers) == 10
