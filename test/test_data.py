"""Readers on real data: KeypointNet fixture, a folder of PCD/PLY/NPY, ROS 2 bags (sqlite3 and
mcap) written with rosbags and read back."""
import numpy as np
import pytest

from conftest import KEYPOINTNET
from sc3k_core.data.readers import (DataError, read_bag, read_cloud_file, read_folder,
                                    read_keypointnet)
from sc3k_core.data.views import hidden_point_removal, single_view_partial
from sc3k_core.preprocess import (decimate, farthest_point_sample, finite_points, InputError,
                                  normalization_of, normalize)


def test_keypointnet_reader_matches_annotations(bathtub_records):
    assert len(bathtub_records) == 9
    for rec in bathtub_records:
        assert rec.points.shape == (2048, 3) and rec.points.dtype == np.float32
        assert len(rec.keypoints) == len(rec.semantic_ids) >= 8
        # KeypointNet's README: pcd[point_index] equals xyz within 1e-6
        d = np.linalg.norm(rec.points[:, None] - rec.keypoints[None], axis=2).min(0)
        assert d.max() < 1e-5


def test_keypointnet_reader_errors(tmp_path):
    with pytest.raises(DataError, match="annotation file not found"):
        read_keypointnet(KEYPOINTNET, "teapot", "test")
    with pytest.raises(DataError, match="split file not found"):
        read_keypointnet(KEYPOINTNET, "bathtub", "nosuchsplit")


def _real_cloud():
    return read_cloud_file(sorted((KEYPOINTNET / "pcds" / "02808440").glob("*.pcd"))[0])


def test_folder_of_pcd_ply_npy(tmp_path):
    from plyfile import PlyData, PlyElement
    from pypcd4 import PointCloud
    pts = _real_cloud()
    PointCloud.from_xyz_points(pts).save(tmp_path / "a.pcd")
    vertex = np.array([tuple(p) for p in pts], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(tmp_path / "b.ply"))
    with_nan = pts.copy()
    with_nan[:10] = np.nan
    np.save(tmp_path / "c.npy", with_nan)
    (tmp_path / "notes.txt").write_text("ignored")
    records = read_folder(tmp_path)
    assert [r.name for r in records] == ["a.pcd", "b.ply", "c.npy"]
    np.testing.assert_allclose(records[0].points, pts, atol=1e-6)
    np.testing.assert_allclose(records[1].points, pts)
    assert len(records[2].points) == len(pts) - 10


def test_folder_errors_name_the_file(tmp_path):
    (tmp_path / "broken.pcd").write_text("not a pcd")
    with pytest.raises(DataError, match="broken.pcd"):
        read_folder(tmp_path)
    with pytest.raises(DataError, match="not a folder"):
        read_folder(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no .pcd"):
        read_folder(tmp_path / "empty")


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_bag_round_trip(tmp_path, storage):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    ts = get_typestore(Stores.ROS2_JAZZY)
    PointCloud2 = ts.types["sensor_msgs/msg/PointCloud2"]
    PointField = ts.types["sensor_msgs/msg/PointField"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    pts = _real_cloud()
    clouds = [pts, pts[:1000] * 2.0, pts[::3] + 1.0]
    path = tmp_path / f"bag_{storage}"
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conn = writer.add_connection("/camera/object_cloud", PointCloud2.__msgtype__, typestore=ts)
        other = writer.add_connection("/other", PointCloud2.__msgtype__, typestore=ts)
        for i, c in enumerate(clouds):
            data = np.ascontiguousarray(c, np.float32).view(np.uint8).reshape(-1)
            fields = [PointField(name=n, offset=4 * k, datatype=7, count=1)
                      for k, n in enumerate("xyz")]
            msg = PointCloud2(header=Header(stamp=Time(sec=i, nanosec=0), frame_id="cam"),
                              height=1, width=len(c), fields=fields, is_bigendian=False,
                              point_step=12, row_step=12 * len(c), data=data, is_dense=True)
            writer.write(conn, i, ts.serialize_cdr(msg, PointCloud2.__msgtype__))
        writer.write(other, 99, ts.serialize_cdr(msg, PointCloud2.__msgtype__))
    records = read_bag(path, "/camera/object_cloud")
    assert len(records) == 3
    for rec, c in zip(records, clouds):
        np.testing.assert_array_equal(rec.points, c)
    assert len(read_bag(path)) == 4  # no topic: every PointCloud2 topic
    with pytest.raises(DataError, match="no PointCloud2 topic"):
        read_bag(path, "/missing")


def test_training_and_inference_feed_the_network_the_same_cloud(bathtub_records):
    """One path from a raw cloud to the model's input (preprocess.model_input): the trainer's
    prepared clouds are exactly what the estimator builds with the same decimation and rng
    seed, in any frame and units the cloud comes in."""
    from sc3k_core.data.readers import prepare_clouds
    from sc3k_core.inference.estimator import KeypointEstimator
    est = KeypointEstimator.from_checkpoint(device="cpu")
    est.configure(decimation="fps", seed=3)
    for rec in bathtub_records[:3]:
        train = prepare_clouds([rec], est.num_points, seed=3)[0]
        np.testing.assert_array_equal(train, est.model_input(est.prepare(rec.points)).points)
    moved = (bathtub_records[0].points.astype(np.float64) * 1e3 + 5e5).astype(np.float32)
    a = est.model_input(est.prepare(bathtub_records[0].points)).points
    b = est.model_input(est.prepare(moved)).points  # mm and 500 m away: the same input
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_farthest_point_sampling_spreads_points_more_than_a_random_subset():
    pts = _real_cloud()
    idx = farthest_point_sample(pts, 256)
    assert len(np.unique(idx)) == 256
    rand = pts[np.random.default_rng(0).choice(len(pts), 256, replace=False)]

    def spacing(p):
        d = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(len(p)) * 9
        return d.min()
    assert spacing(pts[idx]) > spacing(rand)


def test_farthest_point_sample_is_exact_at_every_tree_height():
    """Each pick is a point farthest from the picks before it (the greedy FPS property), for
    clouds on both sides of the 4,096 points where the bucket tree's height changes."""
    pts = _real_cloud().astype(np.float32)
    rng = np.random.default_rng(0)
    denser = pts[rng.choice(len(pts), 5000)] + rng.normal(0, 2e-3, (5000, 3)).astype(np.float32)
    for cloud in (pts, denser):
        idx = farthest_point_sample(cloud, 200)
        assert len(np.unique(idx)) == 200
        d = np.linalg.norm(cloud - cloud[idx[0]], axis=1)
        for k in idx[1:]:
            assert d[k] >= d.max() - 1e-6
            d = np.minimum(d, np.linalg.norm(cloud - cloud[k], axis=1))


def test_decimation_gives_the_requested_size_padding_with_existing_points():
    pts = _real_cloud()
    padded = decimate(pts[:100], 256)
    assert padded.shape == (256, 3)
    assert set(map(tuple, padded)) <= set(map(tuple, pts[:100]))
    big = np.random.default_rng(1).normal(size=(60000, 3)).astype(np.float32)
    for method in ("fps", "random_fps", "voxel_fps", "random"):
        out = decimate(big, 2048, method)
        assert out.shape == (2048, 3) and len(np.unique(out, axis=0)) == 2048, method


def test_normalisation_keeps_huge_coordinates_and_rejects_degenerate_clouds():
    pts = _real_cloud()
    norm = normalization_of(pts * 1e6 + 5e6)
    local = norm.apply(pts * 1e6 + 5e6)
    assert abs(np.linalg.norm(local, axis=1).max() - 1.0) < 1e-5
    np.testing.assert_allclose(norm.invert(local), pts * 1e6 + 5e6, rtol=1e-6)
    with pytest.raises(InputError, match="degenerate"):
        normalization_of(np.ones((10, 3)))
    with pytest.raises(InputError, match="empty"):
        normalization_of(np.zeros((0, 3), np.float32))
    assert finite_points(np.array([[1, 2, np.nan], [1, 2, 3]])).shape == (1, 3)


def test_float32_sensor_clouds_are_not_copied_and_normalize_matches_float64():
    pts = _real_cloud().astype(np.float32) * 1e3 + np.float32(2e5)  # mm, far from the origin
    assert np.shares_memory(finite_points(pts), pts)
    with_nan = pts.copy()
    with_nan[::7, 1] = np.nan
    assert len(finite_points(with_nan)) == len(pts) - len(pts[::7])
    local, norm = normalize(pts)
    ref = pts.astype(np.float64)
    centre = ref.mean(0)
    radius = np.linalg.norm(ref - centre, axis=1).max()
    np.testing.assert_allclose(norm.centre, centre, atol=0.02)  # float32 rounding at 2e5
    assert abs(norm.scale - radius) / radius < 1e-5
    np.testing.assert_allclose(local, norm.apply(pts), atol=1e-5)
    assert abs(np.linalg.norm(local, axis=1).max() - 1.0) < 1e-5


def test_single_view_partial_hides_the_far_side():
    pts = _real_cloud()
    pts = normalization_of(pts).apply(pts)
    part = single_view_partial(pts, np.random.default_rng(0))
    assert 0.1 * len(pts) < len(part) < 0.9 * len(pts)
    # a viewpoint on +x sees mostly the +x side
    seen = pts[hidden_point_removal(pts, np.array([3.0, 0, 0]))]
    assert seen[:, 0].mean() > pts[:, 0].mean()
