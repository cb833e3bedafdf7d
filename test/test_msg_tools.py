"""msg_tools: PointCloud2 decoding for every datatype and layout, against bytes built
independently with struct; validation errors; message builders."""
import math
import struct

from geometry_msgs.msg import PoseArray
import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

from msg_tools.builders import (instance_keypoints_to_cloud, instance_markers, keypoints_to_cloud,
                                keypoints_to_markers, pose_to_msg, pose_with_covariance_to_msg,
                                poses_to_array, xyz_to_cloud)
from msg_tools.cloud_decode import cloud_to_xyz, CloudFormatError
from msg_tools.covariance import pose_covariance, RESIDUAL_FLOOR
from msg_tools.instances import check_labels, split_instances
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
    colours = [[(m.color.r, m.color.g) for m in s] for s in (spheres_a, spheres_b)]
    assert colours[0] == colours[1]
    assert len(a.markers) == 20  # spheres + text labels
    assert len(keypoints_to_markers(kp, Header(), labels=False).markers) == 10


NUMPY_OF = {PointField.INT8: np.int8, PointField.UINT8: np.uint8, PointField.INT16: np.int16,
            PointField.UINT16: np.uint16, PointField.INT32: np.int32,
            PointField.UINT32: np.uint32, PointField.FLOAT32: np.float32,
            PointField.FLOAT64: np.float64}


def labelled_cloud(points, labels, datatype, bigendian=False, label_first=True):
    """x, y, z float32 + a label of `datatype`, packed with struct (independent of msg_tools);
    the label before x (offset 0) or after z."""
    size = SIZE[datatype]
    label_off, xyz_off = (0, size) if label_first else (12, 0)
    point_step = size + 12 + 3  # 3 bytes of padding
    endian = ">" if bigendian else "<"
    data = bytearray(point_step * len(points))
    for i, (p, lab) in enumerate(zip(points, labels)):
        base = i * point_step
        struct.pack_into(endian + "fff", data, base + xyz_off, *map(float, p))
        code = STRUCT[datatype]
        struct.pack_into(endian + code, data, base + label_off,
                         float(lab) if code in "fd" else int(lab))
    fields = [PointField(name="label", offset=label_off, datatype=datatype, count=1)] + [
        PointField(name=n, offset=xyz_off + 4 * k, datatype=PointField.FLOAT32, count=1)
        for k, n in enumerate("xyz")]
    return PointCloud2(height=1, width=len(points), fields=fields, is_bigendian=bigendian,
                       point_step=point_step, row_step=point_step * len(points),
                       data=bytes(data), is_dense=False)


@pytest.mark.parametrize("datatype", list(STRUCT))
@pytest.mark.parametrize("bigendian", [False, True])
@pytest.mark.parametrize("label_first", [False, True])
def test_label_field_every_datatype_and_endianness(datatype, bigendian, label_first):
    pts = np.arange(15, dtype=np.float64).reshape(5, 3)
    pts[2, 1] = np.nan  # this point and its label are dropped together
    labels = [0, 3, 9, 100, 7]
    out = cloud_to_xyz(labelled_cloud(pts, labels, datatype, bigendian, label_first),
                       field="label")
    np.testing.assert_array_equal(out.xyz, pts[[0, 1, 3, 4]].astype(np.float32))
    assert out.values.dtype == np.dtype(NUMPY_OF[datatype])  # native byte order
    np.testing.assert_array_equal(out.values, [0, 3, 100, 7])


def test_label_field_errors_name_the_field():
    msg = labelled_cloud(np.ones((4, 3)), [1, 1, 1, 1], PointField.UINT32)
    with pytest.raises(CloudFormatError, match="missing instance field 'instance'"):
        cloud_to_xyz(msg, field="instance")
    msg.fields[0].count = 0
    with pytest.raises(CloudFormatError, match="instance field 'label' has count 0"):
        cloud_to_xyz(msg, field="label")
    msg = labelled_cloud(np.ones((4, 3)), [1, 1, 1, 1], PointField.FLOAT64, label_first=False)
    msg.fields[0].offset = msg.point_step - 4  # 8-byte label overruns the point
    with pytest.raises(CloudFormatError, match="field 'label' .* beyond point_step"):
        cloud_to_xyz(msg, field="label")
    with pytest.raises(CloudFormatError, match="field 'label'"):
        cloud_to_xyz(msg)  # every declared field is checked, read or not


def test_xyz_to_cloud_fields_keep_their_datatype():
    pts = np.random.default_rng(5).normal(size=(6, 3)).astype(np.float32)
    cases = {"i8": (np.array([-3, 1, 2, 3, 4, 5], np.int8), PointField.INT8),
             "u2": (np.arange(6, dtype=np.uint16), PointField.UINT16),
             "u4": (np.arange(6, dtype=np.uint32) * 1000, PointField.UINT32),
             "f8": (np.linspace(0, 1, 6), PointField.FLOAT64),
             "i64": (np.arange(6), PointField.INT32),  # numpy's default int, narrowed
             "flag": (np.array([1, 0, 1, 0, 1, 0], bool), PointField.UINT8)}
    msg = xyz_to_cloud(pts, Header(frame_id="f"), fields={k: v for k, (v, _) in cases.items()})
    by_name = {f.name: f for f in msg.fields}
    raw = bytes(msg.data)
    for name, (values, datatype) in cases.items():
        f = by_name[name]
        assert f.datatype == datatype and f.offset % SIZE[datatype] == 0
        got = [struct.unpack_from("<" + STRUCT[datatype], raw, i * msg.point_step + f.offset)[0]
               for i in range(6)]
        np.testing.assert_array_equal(got, values.astype(np.float64))
        np.testing.assert_array_equal(cloud_to_xyz(msg, field=name).values, values)
    np.testing.assert_array_equal(cloud_to_xyz(msg).xyz, pts)
    with pytest.raises(ValueError, match="do not fit"):
        xyz_to_cloud(pts, Header(), fields={"label": np.array([0, 1, 2, 3, 4, 2 ** 40])})
    with pytest.raises(ValueError, match="5 values for 6 points"):
        xyz_to_cloud(pts, Header(), fields={"label": np.arange(5, dtype=np.uint32)})


def test_check_labels_drops_unusable_values_and_counts_them():
    values = np.array([0, 1.0, 2.5, np.nan, -1.0, np.inf, 4294967295.0, 4294967296.0, 7.0])
    check = check_labels(values.astype(np.float64))
    assert check.ids.dtype == np.int64
    np.testing.assert_array_equal(check.ids, [0, 1, 4294967295, 7])
    np.testing.assert_array_equal(check.keep, [1, 1, 0, 0, 0, 0, 1, 0, 1])
    assert check.dropped == {"nonfinite": 2, "fractional": 1, "out_of_range": 2}
    ints = check_labels(np.array([-1, 0, 5, 127], np.int8))
    np.testing.assert_array_equal(ints.ids, [0, 5, 127])
    assert ints.dropped == {"nonfinite": 0, "fractional": 0, "out_of_range": 1}
    big = check_labels(np.array([4294967295, 0], np.uint32))
    np.testing.assert_array_equal(big.ids, [4294967295, 0])


def test_split_instances_skips_small_caps_by_size_and_sorts_by_id():
    ids = np.array([9] * 5 + [2] * 40 + [7] * 40 + [4] * 60 + [1] * 3 + [9] * 35)
    rng = np.random.default_rng(0)
    perm = rng.permutation(len(ids))
    shuffled = ids[perm]
    split = split_instances(shuffled, min_points=10, max_instances=3)
    # 1 (3 points) is small; of 9 (40), 2 (40), 7 (40), 4 (60) the cap keeps 4 and, among
    # the 40-point ties, the lower ids 2 and 7; output in ascending id.
    assert [i for i, _ in split.groups] == [2, 4, 7]
    assert split.skipped_small == 1 and split.skipped_cap == 1
    for instance, index in split.groups:
        assert (shuffled[index] == instance).all()
        assert len(index) == (ids == instance).sum()
        assert (np.diff(index) > 0).all()  # the cloud's own point order
    assert split_instances(np.zeros(0, np.int64), 10, 3) == ([], 0, 0)


def test_instance_keypoint_cloud_poses_and_markers():
    kp = np.arange(2 * 10 * 3, dtype=np.float64).reshape(2, 10, 3) / 9.0
    header = Header(frame_id="cam")
    msg = instance_keypoints_to_cloud(kp, [3, 4294967295], header)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "id", "instance"]
    assert msg.fields[4].datatype == PointField.UINT32 and msg.point_step == 20
    assert msg.width == 20 and msg.header.frame_id == "cam"
    rows = [struct.unpack_from("<fffII", bytes(msg.data), 20 * i) for i in range(20)]
    assert [r[3] for r in rows] == list(range(10)) * 2
    assert [r[4] for r in rows] == [3] * 10 + [4294967295] * 10
    np.testing.assert_allclose(cloud_to_xyz(msg).xyz, kp.reshape(-1, 3), rtol=1e-6)
    empty = instance_keypoints_to_cloud(np.zeros((0, 10, 3)), [], header)
    assert empty.width == 0 and len(empty.data) == 0 and len(empty.fields) == 5

    poses = poses_to_array([(np.eye(3), np.array([1.0, 2, 3])),
                            (np.diag([1.0, -1, -1]), np.zeros(3))], header)
    assert isinstance(poses, PoseArray) and poses.header.frame_id == "cam"
    assert poses.poses[0].position.z == 3.0 and poses.poses[0].orientation.w == 1.0
    assert abs(poses.poses[1].orientation.x) == 1.0

    markers = instance_markers(kp, [3, 8], header).markers
    assert markers[0].action == Marker.DELETEALL
    spheres = [m for m in markers[1:] if m.type == Marker.SPHERE]
    assert sorted({m.ns for m in spheres}) == ["sc3k_keypoints/3", "sc3k_keypoints/8"]
    assert len(spheres) == 20 and len(markers) == 41
    assert {m.text for m in markers if m.type == Marker.TEXT_VIEW_FACING} >= {"3:0", "8:9"}


def test_pose_covariance_formula_and_symmetry_axis():
    axis = np.array([0.0, 3.0, 4.0])  # not unit: normalised by the function
    cov = pose_covariance(0.02, 0.5, 0.8, [axis])
    assert cov.shape == (6, 6)
    np.testing.assert_allclose(cov, cov.T, atol=0)
    assert np.linalg.eigvalsh(cov).min() >= -1e-12
    np.testing.assert_allclose(np.diag(cov)[:3], (0.02 * 0.5) ** 2)
    iso = 0.02 ** 2 + (0.2 * math.pi / 2) ** 2
    a = axis / 5.0
    rot = cov[3:, 3:]
    np.testing.assert_allclose(a @ rot @ a, iso + math.pi ** 2)  # free about the axis
    perp = np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(perp @ rot @ perp, iso)
    assert not cov[:3, 3:].any() and not cov[3:, :3].any()


def test_pose_covariance_floor_confidence_clip_and_bad_values():
    tight = pose_covariance(0.0, 2.0, 1.0)  # perfect fit, sure frame: the floor, never 0
    np.testing.assert_allclose(np.diag(tight), [(RESIDUAL_FLOOR * 2.0) ** 2] * 3
                               + [RESIDUAL_FLOOR ** 2] * 3)
    unsure = pose_covariance(0.0, 1.0, -3.0)  # clipped to confidence 0: about 90 degrees
    np.testing.assert_allclose(unsure[3, 3], RESIDUAL_FLOOR ** 2 + (math.pi / 2) ** 2)
    three = pose_covariance(0.01, 1.0, 1.0, np.eye(3))
    np.testing.assert_allclose(np.diag(three)[3:], 1e-4 + math.pi ** 2)
    junk = pose_covariance(float("nan"), float("inf"), float("nan"),
                           [[0.0, 0.0, 0.0], [np.nan, 1.0, 0.0]])
    assert np.isfinite(junk).all() and np.linalg.eigvalsh(junk).min() > 0


def test_pose_with_covariance_builder():
    from sc3k_core.geometry import random_rotations  # test-only use of the core
    R = random_rotations(1, "so3", np.random.default_rng(4))[0]
    cov = pose_covariance(0.05, 1.0, 0.6, [R[:, 1]])
    msg = pose_with_covariance_to_msg(R, np.array([1.0, -2.0, 0.5]), cov, Header(frame_id="c"))
    assert msg.header.frame_id == "c"
    assert msg.pose.pose == pose_to_msg(R, np.array([1.0, -2.0, 0.5]), Header()).pose
    np.testing.assert_array_equal(np.array(msg.pose.covariance).reshape(6, 6), cov)
    with pytest.raises(ValueError, match="6 x 6"):
        pose_with_covariance_to_msg(R, np.zeros(3), np.eye(3), Header())
    with pytest.raises(ValueError, match="finite"):
        pose_with_covariance_to_msg(R, np.zeros(3), np.full((6, 6), np.nan), Header())


def test_pose_covariance_adds_each_alternatives_share_about_its_axis():
    """A declared alternative turned about axis a with probability p: p pi^2 about a, nothing
    perpendicular to it; a NaN probability reads as certain doubt (1), not as none."""
    base = pose_covariance(0.02, 0.5, 0.8)
    a = np.array([0.0, 2.0, 0.0])
    with_alt = pose_covariance(0.02, 0.5, 0.8, alternatives=[(a, 0.3)])
    np.testing.assert_allclose(with_alt - base, np.pi ** 2 * 0.3 * np.diag([0, 0, 0, 0, 1, 0]),
                               atol=1e-12)
    nan = pose_covariance(0.02, 0.5, 0.8, alternatives=[(a, float("nan"))])
    assert nan[4, 4] - base[4, 4] == pytest.approx(np.pi ** 2)


def test_pose_hypotheses_cloud_round_trip():
    """hypotheses_to_cloud and hypotheses_of are inverses: every field of every row, the
    orientation as the rotation it came from; an empty table is a valid cloud."""
    from msg_tools.hypotheses import FIELDS, hypotheses_of, hypotheses_to_cloud
    from sc3k_core.geometry import random_rotations
    R = random_rotations(3, "so3", np.random.default_rng(0))
    rows = [(7, 0, 0, R[0], [1.0, 2.0, 3.0], 0.75, 0.97, 1),
            (7, 1, 2, R[0] @ np.diag([-1.0, 1.0, -1.0]), [1.0, 2.0, 3.0], 0.25, 0.97, 1),
            (9, 0, 0, R[1], [-1.0, 0.5, 4.0], 1.0, 0.42, 0)]
    msg = hypotheses_to_cloud(rows, Header(frame_id="cam"))
    assert [f.name for f in msg.fields] == list(FIELDS) and msg.width == 3
    back = hypotheses_of(msg)
    for row, got in zip(rows, back):
        assert (got["instance"], got["hypothesis"], got["turn"]) == row[:3]
        np.testing.assert_allclose(got["R"], row[3], atol=1e-9)
        np.testing.assert_allclose(got["t"], row[4], atol=1e-6)
        assert got["probability"] == pytest.approx(row[5]) and got["confidence"] == \
            pytest.approx(row[6]) and got["published"] == bool(row[7])
    empty = hypotheses_to_cloud([], Header(frame_id="cam"))
    assert empty.width == 0 and hypotheses_of(empty) == []


def test_nearest_rotation_is_a_rotation_for_any_matrix():
    """The one nearest-rotation projection (the estimator's frames, tracking's averaged
    frames, quaternions): a proper rotation for a reflection, a rank-deficient matrix and the
    zero matrix, batched or not; a rotation stays itself."""
    from msg_tools.rotation import nearest_rotations
    from sc3k_core.geometry import random_rotations
    R = random_rotations(4, "so3", np.random.default_rng(1))
    np.testing.assert_allclose(nearest_rotations(R), R, atol=1e-12)
    odd = [np.diag([1.0, 1.0, -1.0]), np.diag([1.0, 0.0, 0.0]), np.zeros((3, 3)),
           np.outer([1.0, 2.0, 3.0], [0.5, -1.0, 2.0])]
    for M in odd + [np.stack(odd)]:
        out = nearest_rotations(M).reshape(-1, 3, 3)
        np.testing.assert_allclose(out @ out.transpose(0, 2, 1), np.broadcast_to(np.eye(3),
                                   out.shape), atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(out), 1.0, atol=1e-9)
