"""Self-symmetry detection (sc3k_core.symmetry) on real KeypointNet fixture clouds: a cloud made
exactly symmetric by construction, a real near-symmetric bathtub and a real asymmetric one."""
import numpy as np
import pytest

from conftest import KEYPOINTNET
from sc3k_core.data.readers import read_keypointnet
from sc3k_core.geometry import random_rotations
from sc3k_core.preprocess import normalize
from sc3k_core.symmetry import (AXIS_TURNS, self_symmetries,
                                symmetric_nn_distance, turn_ratios)


X_TURN, Y_TURN, Z_TURN = AXIS_TURNS
ASYMMETRIC = "259a1fec7969d3e3501f3c19b1676682"  # train fixture: no axis turn maps it onto itself


def _cloud(name: str | None = None, split: str = "test") -> np.ndarray:
    recs = read_keypointnet(KEYPOINTNET, "bathtub", split)
    rec = next(r for r in recs if name in (None, r.name))
    return normalize(rec.points)[0].astype(np.float64)


def _made_symmetric(points: np.ndarray, turn: np.ndarray, rng) -> np.ndarray:
    """The x > 0 half of a real cloud plus that half turned: a surface exactly symmetric under
    `turn`. Each side keeps an independent half of the points, so the turned cloud is another
    sample of the same surface, not the same points (as with a real scan)."""
    half = points[points[:, 0] > 0]
    perm = rng.permutation(len(half))
    side_a, side_b = half[perm[: len(half) // 2]], half[perm[len(half) // 2:]]
    return np.concatenate([side_a, side_b @ turn.T])


def _ratio(points, turn, rng) -> float:
    """d(a, S b) / d(a, b) for one turn S (symmetry.turn_ratios of one)."""
    return float(turn_ratios(points, np.asarray(turn)[None], rng)[0])


def test_axis_turns_are_the_180_degree_turns_about_x_y_z():
    for k, S in enumerate(AXIS_TURNS):
        assert np.allclose(S @ S, np.eye(3)) and np.isclose(np.linalg.det(S), 1.0)
        assert S[k, k] == 1 and np.trace(S) == -1  # fixes axis k, angle 180 degrees


def test_symmetric_nn_distance_known_value():
    # a unit grid against itself shifted by 0.1 along x: every nearest neighbour is 0.1 away
    g = np.stack(np.meshgrid(*[np.arange(4.0)] * 3), -1).reshape(-1, 3)
    assert symmetric_nn_distance(g, g + [0.1, 0, 0]) == pytest.approx(0.1)
    # one-sided distances differ; the symmetric one averages them: a -> b 0, b -> a (0 + 3)/2
    a, b = np.zeros((1, 3)), np.array([[0, 0, 0], [3.0, 0, 0]])
    assert symmetric_nn_distance(a, b) == pytest.approx(0.5 * (0.0 + 1.5))


def test_constructed_symmetric_cloud_has_exactly_that_symmetry():
    rng = np.random.default_rng(0)
    sym = _made_symmetric(_cloud(), Y_TURN, rng)
    ratios = turn_ratios(sym, AXIS_TURNS, np.random.default_rng(1))
    assert ratios[1] < 1.2  # the turn of the construction: as close as the sampling floor
    assert ratios[0] > 1.5 and ratios[2] > 1.5  # upside down: not the same object
    found = self_symmetries(sym, rng=np.random.default_rng(2))
    assert found.shape == (1, 3, 3) and np.array_equal(found[0], Y_TURN)
    # the same construction about z is found about z (the turn is not hard-wired to y)
    found_z = self_symmetries(_made_symmetric(_cloud(), Z_TURN, rng), rng=rng)
    assert len(found_z) == 1 and np.array_equal(found_z[0], Z_TURN)


def test_real_bathtubs_near_symmetric_and_asymmetric():
    # a real test bathtub: front/back turn about y (up) is a self-symmetry, upside down is not
    tub = _cloud("ace556a5c45fcccc1c17aef130ed6213")
    assert [np.array_equal(S, Y_TURN) for S in self_symmetries(tub)] == [True]
    # a real asymmetric one, and half a bathtub: no axis turn at all
    assert len(self_symmetries(_cloud(ASYMMETRIC, "train"))) == 0
    half = tub[tub[:, 0] > 0]
    assert _ratio(half, Y_TURN, np.random.default_rng(0)) > 1.5
    assert len(self_symmetries(half)) == 0


def test_ratio_is_about_the_centroid_and_frame_independent():
    """The turn acts about the centroid (points @ S.T after centring): shifting the cloud, or
    rotating the cloud by Q together with the turn (Q S Q^T), leaves the ratio unchanged."""
    tub = _cloud(ASYMMETRIC, "train")
    r0 = _ratio(tub, Y_TURN, np.random.default_rng(5))
    assert _ratio(tub + [3.0, -2.0, 7.0], Y_TURN, np.random.default_rng(5)) \
        == pytest.approx(r0, rel=1e-6)
    Q = random_rotations(1, "so3", np.random.default_rng(6))[0]
    assert _ratio(tub @ Q.T, Q @ Y_TURN @ Q.T, np.random.default_rng(5)) \
        == pytest.approx(r0, rel=1e-6)
    assert _ratio(tub, np.eye(3), np.random.default_rng(5)) == pytest.approx(1.0)


def test_bad_clouds_are_refused():
    with pytest.raises(ValueError):
        _ratio(np.zeros((3, 3)), Y_TURN, np.random.default_rng(0))
    with pytest.raises(ValueError):
        _ratio(np.ones((100, 3)), Y_TURN, np.random.default_rng(0))


def test_turn_ratios_equal_one_distance_per_turn():
    """turn_ratios' two-tree form (a's neighbours in S b found as a @ S in b) gives the
    numbers of symmetric_nn_distance computed turn by turn, also for general rotations."""
    cloud = _cloud()
    turns = np.concatenate([AXIS_TURNS, random_rotations(2, "so3", np.random.default_rng(4))])
    got = turn_ratios(cloud, turns, np.random.default_rng(5))
    perm = np.random.default_rng(5).permutation(len(cloud))
    centred = cloud - cloud.mean(0)
    a, b = centred[perm[: len(cloud) // 2]], centred[perm[len(cloud) // 2:]]
    floor = symmetric_nn_distance(a, b)
    expected = [symmetric_nn_distance(a, b @ S.T) / floor for S in turns]
    np.testing.assert_allclose(got, expected, rtol=1e-12)
