import numpy as np
import torch

from sc3k_core.geometry import random_rotations
from sc3k_core.training.losses import (consistency_loss, overlap_loss, pose_loss, separation_loss,
                                       shape_loss, volume_loss)


def _rot(n, seed=0):
    return torch.from_numpy(random_rotations(n, "so3", np.random.default_rng(seed))).float()


def test_mutual_losses_zero_for_equivariant_keypoints():
    k = torch.randn(4, 10, 3)
    Ra, Rb = _rot(4, 0), _rot(4, 1)
    ka, kb = k @ Ra.transpose(1, 2), k @ Rb.transpose(1, 2)
    assert float(consistency_loss(ka, kb, Ra, Rb)) < 1e-10
    assert float(pose_loss(ka, kb, Ra, Rb)) < 1e-3


def test_mutual_losses_positive_for_inconsistent_keypoints():
    k = torch.randn(4, 10, 3)
    Ra, Rb = _rot(4, 0), _rot(4, 1)
    ka = k @ Ra.transpose(1, 2)
    kb = k.flip(1) @ Rb.transpose(1, 2)  # same set, different order
    assert float(consistency_loss(ka, kb, Ra, Rb)) > 0.1
    assert float(pose_loss(ka, kb, Ra, Rb)) > 0.1


def test_shape_loss_zero_on_the_cloud_and_distance_off_it():
    pc = torch.randn(2, 100, 3)
    assert float(shape_loss(pc[:, :10], pc)) < 1e-5
    single = torch.zeros(1, 1, 3)
    kp = torch.tensor([[[0.0, 0.0, 2.0]]])
    assert abs(float(shape_loss(kp, single)) - 2.0) < 1e-5


def test_separation_matches_hand_computed_values():
    kp = torch.tensor([[[0.0, 0, 0], [0.3, 0, 0], [1.0, 0, 0]]])
    # nearest neighbours: 0.3, 0.3, 0.7 -> mean 13/30
    assert abs(float(separation_loss(kp)) - 30.0 / 13.0) < 1e-4
    same = torch.zeros(1, 3, 3)
    assert abs(float(separation_loss(same, 0.01)) - 100.0) < 1e-3


def test_volume_and_overlap():
    pc = torch.tensor([[[0.0, 0, 0], [1.0, 2.0, 3.0]]])
    assert float(volume_loss(pc, pc)) == 0.0
    assert float(volume_loss(torch.zeros(1, 2, 3), pc)) > 0.5
    far = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0]]])
    assert float(overlap_loss(far, 0.05)) == 0.0
    close = torch.tensor([[[0.0, 0, 0], [0.01, 0, 0]]])
    # two ordered pairs, hinge (0.05 - 0.01) / 0.05 = 0.8 each, over K^2 = 4 (paper eq. 4)
    assert abs(float(overlap_loss(close, 0.05)) - 0.4) < 1e-4
    # K = 10 with one close pair: 1.6 / 100, not 1.6 / 10
    ten = torch.cat([close, torch.arange(2, 10.0)[None, :, None] * torch.tensor([1.0, 0, 0])], 1)
    assert abs(float(overlap_loss(ten, 0.05)) - 0.016) < 1e-5


def test_gradients_finite_on_degenerate_keypoints():
    pc = torch.randn(2, 50, 3)
    Ra, Rb = _rot(2, 3), _rot(2, 4)
    for kp0 in (torch.zeros(2, 10, 3),
                torch.linspace(0, 1, 10)[None, :, None].expand(2, 10, 3).clone()):
        kp = kp0.clone().requires_grad_(True)
        ka, kb = kp @ Ra.transpose(1, 2), kp @ Rb.transpose(1, 2)
        total = (separation_loss(kp) + shape_loss(kp, pc) + volume_loss(kp, pc)
                 + overlap_loss(kp) + consistency_loss(ka, kb, Ra, Rb) + pose_loss(ka, kb, Ra, Rb))
        total.backward()
        assert torch.isfinite(total)
        assert torch.isfinite(kp.grad).all()


def test_pair_loss_is_sc3k_plus_the_weighted_frame_cross_entropy():
    from sc3k_core.config import Config
    from sc3k_core.inference.model import ModelOutput
    from sc3k_core.training.losses import pair_loss, sc3k_loss
    gen = torch.Generator().manual_seed(0)
    Ra, Rb = _rot(2, 5), _rot(2, 6)
    k = torch.randn(2, 10, 3, generator=gen)
    pc = torch.randn(2, 64, 3, generator=gen)

    def output(R, logits, target):
        return ModelOutput(k @ R.transpose(1, 2), torch.zeros(2, 10, 64), pc, k, logits, target)
    cfg = Config()
    plain = sc3k_loss(k, pc, k, pc, k @ Ra.transpose(1, 2), k @ Rb.transpose(1, 2), Ra, Rb,
                      cfg.loss)
    no_head = pair_loss(output(Ra, None, None), output(Rb, None, None), Ra, Rb, cfg)
    assert float(no_head.total) == float(plain.total) and "frame" not in no_head.terms
    # uniform scores over the 24 candidates: cross-entropy log(24) per view
    flat = torch.zeros(2, 24)
    target = torch.tensor([3, 17])
    cfg.loss.w_frame = 0.5
    loss = pair_loss(output(Ra, flat, target), output(Rb, flat, target), Ra, Rb, cfg)
    assert abs(float(loss.terms["frame"]) - 2 * np.log(24)) < 1e-5
    assert abs(float(loss.total) - float(plain.total) - 0.5 * 2 * np.log(24)) < 1e-4
