"""The consensus frame of unaligned clouds (training/consensus.py): normals toward each cloud's
camera, and the frame it finds on the real recording fixture against the generator's truth.
The fixture: test/fixtures/recording (made by the generator from the real KeypointNet
bathtubs of test/fixtures/keypointnet)."""
import numpy as np
import pytest
import torch

from conftest import FIXTURES
from sc3k_core.data.readers import prepare_clouds, read_bag
from sc3k_core.data.recording import read_truth
from sc3k_core.data.views import hidden_point_removal
from sc3k_core.geometry import axis_rotation, rotation_angle_deg
from sc3k_core.preprocess import prepare_cloud
from sc3k_core.training.consensus import consensus_frames, oriented_normals, viewpoints

pytestmark = pytest.mark.timeout(600)
BAG = FIXTURES / "recording" / "bathtubs"
TOPIC = "/segmentation/object_cloud"


def _angles_deg(a: torch.Tensor, b: np.ndarray) -> np.ndarray:
    cos = (a.numpy() * b).sum(1) / np.linalg.norm(b, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def test_normals_lie_across_the_surface_and_face_the_camera():
    """On the seen part of a sphere the normal is the radius: outward for a camera outside,
    inward for a camera at the centre (a view of a bowl's inside). Only points seen edge-on,
    on the silhouette, may face either way."""
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(4000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    camera = np.array([0.0, 0.0, 3.0])
    seen = sphere[hidden_point_removal(sphere, camera)]
    assert 0.2 * len(sphere) < len(seen) < 0.6 * len(sphere)
    pts = torch.from_numpy(seen[::10])
    outward = oriented_normals(pts, torch.from_numpy(seen), torch.from_numpy(camera))
    assert torch.allclose(outward.norm(dim=1), torch.ones(len(pts), dtype=pts.dtype))
    err = _angles_deg(outward, pts.numpy())
    assert np.median(err) < 3.0 and np.percentile(err, 95) < 15.0 and np.mean(err > 90) < 0.05
    inward = oriented_normals(pts, torch.from_numpy(seen), torch.zeros(3, dtype=pts.dtype))
    assert np.median(_angles_deg(inward, -pts.numpy())) < 3.0


def test_viewpoints_put_the_sensor_origin_in_each_clouds_unit_sphere():
    records = read_bag(BAG, TOPIC, limit=3)
    norms = [prepare_cloud(r.points).normalization for r in records]
    cams = viewpoints(norms)
    assert cams.shape == (3, 3)
    for cam, n in zip(cams, norms):
        np.testing.assert_allclose(cam, n.apply(np.zeros((1, 3)))[0], atol=1e-5)
        assert np.linalg.norm(cam) > 1.5  # the camera is 1-2.5 m away, the part < 0.5 m


def test_the_consensus_frame_of_the_recording_matches_the_truth_modulo_turns():
    """The 48 views of the fixture bag (12 bathtubs, table and any-direction views, random
    camera frames) get one frame: each view's consensus rotation against its true rotation
    agrees with the commonest one, modulo a 180-degree turn about one of the frame's axes,
    within 20 degrees for at least 3/4 of the views (normals toward the camera: 87.5 %, and
    89.6 % with the score's seen side; positions only, data.viewpoint none: 66.7 %)."""
    records, truth = read_bag(BAG, TOPIC), read_truth(BAG)
    clouds = prepare_clouds(records, 2048, 0)
    cams = viewpoints([prepare_cloud(r.points).normalization for r in records])
    for seen_side in (False, True):
        _check_against_truth(consensus_frames(clouds, 0, cameras=cams, seen_side=seen_side),
                             truth)


def _check_against_truth(found, truth):
    """Assert the consensus frame against the generator's truth, modulo the turns."""
    assert found.rotations.shape == (48, 3, 3) and found.normals.shape == found.template.shape
    # cloud @ R is in the consensus frame, truth: cloud ~ canonical @ T.T -> M = T.T @ R
    offsets = np.stack([t["rotation"].T @ R for t, R in zip(truth, found.rotations)])
    turns = np.concatenate([np.eye(3)[None]] + [axis_rotation(np.pi, a) for a in range(3)])

    def errors(G):
        return np.min([rotation_angle_deg(offsets, G @ T) for T in turns], axis=0)

    best = max((errors(G) for G in offsets), key=lambda e: np.mean(e <= 20.0))
    assert np.mean(best <= 20.0) >= 0.75, np.round(best, 1)


def test_without_a_viewpoint_the_consensus_compares_positions_only():
    """data.viewpoint none (clouds in another frame than the sensor's): no normals, and the
    frame is still found for every cloud, each a proper rotation."""
    records = read_bag(BAG, TOPIC, limit=8)
    found = consensus_frames(prepare_clouds(records, 512, 0), 0, rounds=1)
    assert not found.normals.any()
    np.testing.assert_allclose(np.linalg.det(found.rotations), 1.0, atol=1e-6)
    assert np.isfinite(found.fit).all() and found.template.shape == (6 * 128, 3)  # 0.8 of 8


def test_the_score_asks_for_the_side_of_the_template_the_camera_would_see(bathtub_records):
    """A real bathtub's template holds its side seen from above (the inside) and from below;
    a view from above, placed where it lies, covers the template's side a camera above would
    see and not the side one below would: with each placement's camera, the score asks the
    view for the side its camera sees, so the camera above scores it far better."""
    from sc3k_core.training.consensus import _score
    whole = prepare_clouds(bathtub_records[:1], 4096, 0)[0].astype(np.float64)
    above, below = np.array([0.0, 3.0, 0.0]), np.array([0.0, -3.0, 0.0])  # y is up

    def seen_rows(camera, stride):
        seen = torch.from_numpy(whole[hidden_point_removal(whole, camera)])
        pts = seen[::stride]
        return torch.cat([pts, oriented_normals(pts, seen, torch.from_numpy(camera))], 1)

    template = torch.cat([seen_rows(above, 2), seen_rows(below, 2)])
    view = seen_rows(above, 8)[None]  # (1, n, 6)
    cams = torch.from_numpy(np.stack([above, below]))
    score = _score(view.expand(2, -1, -1), template, cameras=cams)
    assert score[0] < 0.5 * score[1], score  # measured: 0.030 against 0.189
    # without cameras: the nearest half of all the template's points, either side
    blind = _score(view, template)
    assert torch.isfinite(blind).all() and blind[0] != score[0]
