"""Cross-fitted turns (training/crossfit.py): the turn each view's pose is nearest to, the
turn two models' frames differ by, and the consensus template rebuilt from turned clouds of
the real recording fixture (test/fixtures/recording, made by the generator from the real
KeypointNet bathtubs of test/fixtures/keypointnet)."""
import numpy as np
import pytest
import torch

from conftest import FIXTURES
from sc3k_core.data.readers import prepare_clouds, read_bag
from sc3k_core.geometry import axis_rotation, random_rotations
from sc3k_core.training.consensus import Consensus, rebuilt
from sc3k_core.training.crossfit import frame_offset, halves, nearest_turns
from sc3k_core.turns import TURNS

pytestmark = pytest.mark.timeout(300)
BAG = FIXTURES / "recording" / "bathtubs"
TOPIC = "/segmentation/object_cloud"


def _near(turn: np.ndarray, degrees: float, rng) -> np.ndarray:
    """The turn composed with a rotation of `degrees` about a random axis."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    a = np.radians(degrees)
    return turn @ (np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k)


def test_each_pose_goes_to_the_nearest_turn_of_the_declared_group():
    """Poses up to 60 degrees off a turn go to that turn among all four; among the identity
    and the turn about y alone, a pose near the identity or that turn goes to it."""
    rng = np.random.default_rng(0)
    truth = rng.integers(0, 4, 200)
    poses = np.stack([_near(TURNS[k], rng.uniform(0, 60), rng) for k in truth])
    np.testing.assert_array_equal(nearest_turns(poses, (0, 1, 2, 3)), truth)
    two = truth[np.isin(truth, (0, 2))]
    np.testing.assert_array_equal(nearest_turns(poses[np.isin(truth, (0, 2))], (0, 2)), two)
    # the direction of composition does not matter: a turn is its own inverse
    np.testing.assert_array_equal(nearest_turns(poses.transpose(0, 2, 1), (0, 1, 2, 3)), truth)


def test_the_frame_offset_of_two_models_is_their_commonest_difference():
    """Two models whose frames differ by the turn about z (TURNS[3]) agree on it for the
    views where both are right; where one errs the difference is another turn."""
    rng = np.random.default_rng(1)
    first = rng.integers(0, 4, 100)
    second = np.bitwise_xor(first, 3)
    wrong = rng.random(100) < 0.3
    second[wrong] = rng.integers(0, 4, wrong.sum())
    offset, share = frame_offset(first, second)
    assert offset == 3 and share == pytest.approx(np.mean(np.bitwise_xor(first, second) == 3))
    assert 0.6 < share < 1.0
    # TURNS[i] @ TURNS[j] == TURNS[i ^ j]: the XOR is the composition of the two turns
    np.testing.assert_allclose(TURNS[first[0]] @ TURNS[3], TURNS[first[0] ^ 3])


def test_the_halves_are_contiguous_in_message_order():
    a, b = halves(7)
    np.testing.assert_array_equal(a, [0, 1, 2])
    np.testing.assert_array_equal(b, [3, 4, 5, 6])


def test_the_template_rebuilt_from_turned_clouds_turns_with_them():
    """Clouds of the recording given to a consensus whose rotations are known (each cloud
    turned by a random rotation R, the consensus rotation R^T): the template rebuilt with
    every cloud turned further by the turn about x is the template rebuilt with no turn,
    turned by it (within a few hundredths of a radius), and each rotation is the consensus'
    times the turn."""
    from sc3k_core.symmetry import symmetric_nn_distance
    clouds = prepare_clouds(read_bag(BAG, TOPIC, limit=8), 512, 0)
    R = random_rotations(len(clouds), rng=np.random.default_rng(2))
    own = np.einsum("vnj,vkj->vnk", clouds, R)  # cloud @ R^T: each in a frame of its own
    template = np.concatenate([c[:128] for c in clouds]).astype(np.float32)
    found = Consensus(R.astype(np.float64), template, np.zeros(len(clouds)), 1,
                      np.zeros_like(template))
    plain = rebuilt(own, found, np.broadcast_to(np.eye(3), R.shape).copy(), 0)
    turned = rebuilt(own, found, np.broadcast_to(TURNS[1], R.shape).copy(), 0)
    np.testing.assert_allclose(turned.rotations, R @ TURNS[1], atol=1e-12)
    near = symmetric_nn_distance(turned.template, plain.template @ TURNS[1])
    assert near < 0.05  # 0.038: ICP onto the old template moves each cloud a little
    # the check can fail: the rebuilt template unturned, or turned about another axis, is
    # two to three times further (0.105, 0.114)
    for other in (plain.template, plain.template @ axis_rotation(np.pi / 2, 1)[0]):
        assert symmetric_nn_distance(turned.template, other) > 2 * near


def _twin_views(records, rng, count: int):
    """Decimated rows (2 count, n, 6) of a real bathtub made exactly symmetric about y (its
    points and their y-turned copies), seen from `count` cameras and each one's twin turned
    about y."""
    from sc3k_core.data.views import hidden_point_removal
    from sc3k_core.training.consensus import _decimated
    pts = records[0].points
    pts = (pts - pts.mean(0)) / np.linalg.norm(pts - pts.mean(0), axis=1).max()
    shape = np.concatenate([pts, pts @ TURNS[2]])
    cams = rng.normal(size=(count, 3))
    cams = 3.0 * cams / np.linalg.norm(cams, axis=1, keepdims=True)
    cams = np.concatenate([cams, cams @ TURNS[2]])
    views = np.stack([rng.permutation(shape[hidden_point_removal(shape, c)])[:512]
                      for c in cams])
    return _decimated(views, rng, cams)


def _twin_template_and_views(records):
    """(template rows (m, 6) from 32 cameras' _twin_views, rows (16, n, 6) of 8 others): the
    template from other views than those tested, since a view's own points in it would fit
    it better where it is than turned."""
    from sc3k_core.training.consensus import _template_of
    rng = np.random.default_rng(3)
    template = _template_of(_twin_views(records, rng, 32).reshape(-1, 6), rng)
    return template, _twin_views(records, rng, 8)


def test_a_view_fits_as_well_turned_only_where_the_shape_is_symmetric(bathtub_records):
    """A real bathtub made exactly symmetric about y, seen by cameras around it and by each
    one's twin turned about y (_twin_views): every view fits the template of other such views
    as well turned about y, and few fit it turned about x or z (a tub is open on one side
    only)."""
    from sc3k_core.training.consensus import turn_masks
    template, views = _twin_template_and_views(bathtub_records)
    masks = turn_masks(views, template)
    assert masks.shape == (16, 3)
    assert masks[:, 1].all() and masks[:, [0, 2]].mean() < 0.25, masks  # measured: 0


@pytest.mark.parametrize("tolerate", [True, False])
def test_the_turns_a_view_fits_as_well_are_left_open_in_the_losses(bathtub_records, tmp_path,
                                                                   tolerate):
    """train.tolerate_view_turns=true joins each view's turn masks against the consensus
    template to its own symmetry masks (the frame losses accept a frame those make
    equivalent); off (the default), or for pca_learned, whose frame head reads no masks, the
    losses keep the views' own and nothing is measured before the declaration."""
    from sc3k_core.config import load_config
    from sc3k_core.training.trainer import tolerate_view_turns, TrainingRun
    template, placed = _twin_template_and_views(bathtub_records)
    found = Consensus(np.repeat(np.eye(3)[None], 16, 0), template[:, :3].numpy(),
                      np.zeros(16), 1, template[:, 3:].numpy(), placed)
    own = np.zeros((16, 3), bool)
    own[0, 2] = True  # a view's own symmetry stays whatever the masks say

    def tolerated(options):
        cfg = load_config(None, [f"train.out_dir={tmp_path}"] + options)
        run = TrainingRun(cfg, torch.device("cpu"), show_progress=False, consensus=found)
        run.train_sym = own.copy()
        tolerate_view_turns(run)
        return run

    run = tolerated(["train.tolerate_view_turns=true"] if tolerate else [])
    if tolerate:
        assert run.view_masks[:, 1].all() and run.view_masks[:, [0, 2]].mean() < 0.25
        np.testing.assert_array_equal(run.train_sym, own | run.view_masks)
        assert run.train_sym[:, 1].all() and run.train_sym[0, 2]
    else:
        assert run.view_masks is None
        np.testing.assert_array_equal(run.train_sym, own)
    # pca_learned's frame head reads no symmetry masks: the option leaves it as it was
    run = tolerated(["train.tolerate_view_turns=true", "model.canonicalizer=pca_learned"])
    assert run.view_masks is None
    np.testing.assert_array_equal(run.train_sym, own)


def test_turns_the_halves_chose_differently_are_declared_with_the_shapes():
    """The halves' choices differ by the turn about x on 2 of 10 views (after their frames
    are joined) and by z on none: x is declared beside the shape's own y, and said."""
    from sc3k_core.training.crossfit import declaration_with_halves, disagreement_by_turn
    from sc3k_core.turns import declare
    first = np.array([0, 0, 1, 2, 3, 0, 1, 2, 3, 0])
    second = np.bitwise_xor(first, 2)  # the second model's frame is off by the y turn
    second[[1, 4]] ^= 1  # ... and it chose the x-turned pose of two views
    offset, share = frame_offset(first, second)
    assert offset == 2 and share == pytest.approx(0.8)
    split = disagreement_by_turn(first, second, offset)
    np.testing.assert_allclose(split, [0.2, 0.0, 0.0])
    shape = declare(np.array([[False, True, False]] * 4), "the views")
    both = declaration_with_halves(shape, split)
    assert both.turns == ("x", "y") and both.shares == shape.shares
    assert "chose differently by x 20.0 %, y 0.0 %, z 0.0 %" in both.source
    assert declaration_with_halves(shape, None) == shape
    assert declaration_with_halves(shape, np.array([0.04, 0.0, 0.0])).turns == ("y",)
