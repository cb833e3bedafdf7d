import numpy as np
import pytest

from sc3k_core.evaluation import metrics
from sc3k_core.geometry import random_rotations


def test_coverage_hand_checked():
    rng = np.random.default_rng(0)
    pc = rng.uniform(-1, 1, (500, 3))
    assert metrics.coverage(pc, pc) == 100.0
    assert metrics.coverage(pc * 2.0 + 1e-3, pc) == 0.0  # twice the diagonal (and a bit)
    assert abs(metrics.coverage(pc * 0.5, pc) - 50.0) < 1e-9


def test_inclusivity_hand_checked():
    rng = np.random.default_rng(1)
    pc = rng.normal(size=(300, 3))
    assert metrics.inclusivity(pc[:10], pc, 0.05) == 100.0
    off = np.concatenate([pc[:5], pc[:5] + 10.0])
    assert metrics.inclusivity(off, pc, 0.1) == 50.0


def test_das_identical_is_100_and_random_permutation_is_low():
    rng = np.random.default_rng(2)
    anns = [rng.normal(size=(10, 3)) for _ in range(12)]
    ids = [np.arange(10) for _ in range(12)]
    perfect = metrics.das([a.copy() for a in anns], anns, ids)
    assert perfect["das"] == 100.0
    shuffled = [a[rng.permutation(10)] for a in anns]
    low = metrics.das(shuffled, anns, ids)
    assert low["das"] < 30.0


def test_matching_and_pose_errors_zero_for_equivariant_keypoints():
    rng = np.random.default_rng(3)
    k = rng.normal(size=(5, 10, 3))
    Ra, Rb = random_rotations(5, "so3", rng), random_rotations(5, "so3", rng)
    ka, kb = k @ np.swapaxes(Ra, 1, 2), k @ np.swapaxes(Rb, 1, 2)
    assert metrics.matching_errors(ka, kb, Ra, Rb).max() < 1e-10
    assert metrics.pose_errors_deg(ka, kb, Ra, Rb).max() < 1e-3
    assert metrics.pose_errors_deg(ka, ka, Ra, Rb).min() > 1.0


def _turned_pairs(n: int, seed: int):
    """Keypoints q (K, 3) seen in views a and b where the model took view b for the object
    turned by S = 180 degrees about y (a self-symmetry): k^a = R_a q, k^b = R_b S q."""
    from sc3k_core.symmetry import AXIS_TURNS
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 10, 3))
    Ra, Rb = random_rotations(n, "so3", rng), random_rotations(n, "so3", rng)
    S = AXIS_TURNS[1]
    return q @ np.swapaxes(Ra, 1, 2), q @ S.T @ np.swapaxes(Rb, 1, 2), Ra, Rb, S


def test_sym_pose_and_matching_errors_forgive_exactly_the_object_symmetry():
    from sc3k_core.symmetry import AXIS_TURNS
    ka, kb, Ra, Rb, S = _turned_pairs(6, 4)
    strict = metrics.pose_errors_deg(ka, kb, Ra, Rb)
    assert np.allclose(strict, 180.0, atol=1e-4)  # a 180-degree turn is the error
    with_s = metrics.with_identity([S[None]] * 6)
    assert metrics.sym_pose_errors_deg(ka, kb, Ra, Rb, with_s).max() < 1e-3
    assert metrics.sym_matching_errors(ka, kb, Ra, Rb, with_s).max() < 1e-9
    assert metrics.matching_errors(ka, kb, Ra, Rb).mean() > 0.5
    # a turn the object does not have (x) forgives nothing; no turns at all = strict
    only_x = metrics.with_identity([AXIS_TURNS[:1]] * 6)
    assert np.allclose(metrics.sym_pose_errors_deg(ka, kb, Ra, Rb, only_x), strict, atol=1e-6)
    none = metrics.with_identity([np.zeros((0, 3, 3))] * 6)
    assert none.shape == (6, 1, 3, 3)
    np.testing.assert_allclose(metrics.sym_matching_errors(ka, kb, Ra, Rb, none),
                               metrics.matching_errors(ka, kb, Ra, Rb))


def test_sym_error_never_exceeds_strict_and_padding_is_harmless():
    from sc3k_core.symmetry import AXIS_TURNS
    rng = np.random.default_rng(7)
    ka, kb = rng.normal(size=(20, 10, 3)), rng.normal(size=(20, 10, 3))
    Ra, Rb = random_rotations(20, "so3", rng), random_rotations(20, "so3", rng)
    turns = metrics.with_identity([AXIS_TURNS[: p % 4] for p in range(20)])  # 0-3 turns each
    assert turns.shape == (20, 4, 3, 3) and np.allclose(turns[:, 0], np.eye(3))
    assert np.allclose(turns[4, 1:], np.eye(3))  # object 4 has no turn: padded with I
    sym = metrics.sym_pose_errors_deg(ka, kb, Ra, Rb, turns)
    assert np.all(sym <= metrics.pose_errors_deg(ka, kb, Ra, Rb) + 1e-9)


def test_pose_error_summary_known_values():
    s = metrics.pose_error_summary(np.array([1.0, 7.0, 15.0, 95.0, 179.0]), "_sym")
    assert s == pytest.approx({"pose_err_mean_deg_sym": 59.4, "pose_err_median_deg_sym": 15.0,
                               "flip_rate_sym": 40.0, "within_5_sym": 20.0,
                               "within_10_sym": 40.0, "within_20_sym": 60.0})
    assert metrics.pose_error_summary(np.array([90.0, 10.0]))["flip_rate"] == 0.0  # > 90 only
    assert metrics.pose_error_summary(np.array([90.0, 10.0]))["within_10"] == 50.0  # <= 10


def test_flip_marking_hand_checked():
    errors = np.array([10.0, 95.0, 170.0, 120.0, 5.0, 91.0, 90.0])
    a = np.array([0, 1, 0, 0, 1, 0, 1], bool)
    b = np.array([0, 0, 0, 1, 0, 0, 0], bool)
    # flips (> 90): pairs 1, 2, 3, 5 (90 itself is not one); marked by either view: 1 (a), 3 (b)
    out = metrics.flip_marking(errors, a, b)
    assert out["flips"] == 4 and out["flips_marked_pct"] == 50.0
    assert out["pairs_marked_pct"] == pytest.approx(100.0 * 4 / 7)  # pairs 1, 3, 4, 6
    assert metrics.flip_marking(errors, a | b, a | b)["flips_marked_pct"] == 50.0
    assert metrics.flip_marking(errors, np.ones(7, bool), b)["flips_marked_pct"] == 100.0
    no_flips = metrics.flip_marking(np.array([1.0, 80.0]), np.ones(2, bool), np.zeros(2, bool))
    assert no_flips == {"flips": 0, "flips_marked_pct": None, "pairs_marked_pct": 100.0}


def test_keypoint_spread_known_values():
    tri = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0]])  # side 1
    collapsed = np.full((10, 3), 0.3)
    line = np.array([[0, 0, 0], [2.0, 0, 0]])
    assert metrics.keypoint_spread(np.stack([tri, tri * 3])) == pytest.approx([1.0, 3.0])
    assert metrics.keypoint_spread(collapsed[None]) == pytest.approx([0.0])
    assert metrics.keypoint_spread(line[None]) == pytest.approx([2.0])


def test_best_coverage_hand_checked():
    """The largest published set at <= max_risk %, cut only between different scores."""
    errors = np.array([1, 2, 50, 3, 4, 120, 5, 6], float)  # two views > 10 degrees off
    score = np.array([.9, .8, .7, .6, .5, .4, .3, .2])
    # by score: ok ok BAD ok ok BAD ok ok -> risk after each: 0 0 33 25 20 33 29 25 %
    assert metrics.best_coverage(errors, score, 25.0) == {
        "coverage": 100.0, "risk": 25.0, "published": 8, "threshold": 0.2}
    assert metrics.best_coverage(errors, score, 20.0) == {
        "coverage": 62.5, "risk": 20.0, "published": 5, "threshold": 0.5}
    assert metrics.best_coverage(errors, score, 1.0)["published"] == 2
    # a tie: views of one score are published together, so the bad one takes its twin along
    tied = np.array([.9, .7, .7, .6, .5, .4, .3, .2])
    assert metrics.best_coverage(errors, tied, 1.0)["published"] == 1
    # the best-scored view is wrong: nothing can be published at 1 %
    assert metrics.best_coverage(errors, -score, 1.0)["published"] == 2  # the two 0.2/0.3 ok
    assert metrics.best_coverage(errors[[2, 0]], np.array([1.0, 0.5]), 1.0) == {
        "coverage": 0.0, "risk": 0.0, "published": 0, "threshold": None}
    # it is the upper bound of the sweep at the same risk: no threshold publishes more
    rng = np.random.default_rng(0)
    e, c = rng.uniform(0, 30, 200), rng.random(200)
    best = metrics.best_coverage(e, c, 50.0)
    assert all(metrics.risk_coverage(e, c, t)["coverage"] <= best["coverage"]
               for t in np.linspace(0, 1, 101) if metrics.risk_coverage(e, c, t)["risk"] <= 50)
    assert metrics.risk_coverage(e, c, best["threshold"])["coverage"] == best["coverage"]
