import numpy as np

from sc3k_core import metrics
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
