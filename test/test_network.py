"""The channel-last networks compute exactly what the classic (B, C, N) Conv1d layout computes,
in training (batch statistics, gradients) and in eval mode (BatchNorm folded), and the bundled
checkpoint's weights load into them unchanged."""
import copy

import numpy as np
import pytest
import torch
from torch import nn

from sc3k_core.network import FrameScorer, PointwiseSequential, build_network, macs_per_cloud


def classic(seq: nn.Sequential, x_bcn: torch.Tensor) -> torch.Tensor:
    """The same layers run the usual way, each module's own forward on (B, C, N)."""
    for m in seq:
        x_bcn = classic(m, x_bcn) if isinstance(m, nn.Sequential) else m(x_bcn)
    return x_bcn


def _randomise_bn(module: nn.Module, gen: torch.Generator) -> None:
    for m in module.modules():
        if isinstance(m, nn.BatchNorm1d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=gen))
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.randn(m.num_features, generator=gen))
            m.bias.data.copy_(torch.randn(m.num_features, generator=gen))


@pytest.mark.parametrize("training", [False, True])
def test_pointwise_stack_matches_the_conv1d_layout(training):
    gen = torch.Generator().manual_seed(0)
    stack = PointwiseSequential(
        PointwiseSequential(nn.Conv1d(3, 32, 1), nn.BatchNorm1d(32), nn.ReLU(inplace=True)),
        nn.Conv1d(32, 16, 1), nn.BatchNorm1d(16), nn.ReLU(inplace=True), nn.Conv1d(16, 5, 1))
    _randomise_bn(stack, gen)
    stack.train(training)
    ref_stack = copy.deepcopy(stack)
    x = torch.randn(4, 300, 3, generator=gen, requires_grad=True)
    x_ref = x.detach().clone().requires_grad_(True)
    ours = stack(x)  # (B, N, 5)
    ref = classic(ref_stack, x_ref.transpose(1, 2)).transpose(1, 2)
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-4)
    for a, b in zip(stack.buffers(), ref_stack.buffers()):  # same running statistics
        torch.testing.assert_close(a, b)
    if training:
        w = torch.randn(ours.shape, generator=gen)
        (ours * w).sum().backward()
        (ref * w).sum().backward()
        torch.testing.assert_close(x.grad, x_ref.grad, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("arch", ["fast", "paper"])
def test_networks_give_k_softmax_inputs_per_point_and_the_same_values_with_grad(arch):
    torch.manual_seed(0)
    net = build_network(arch, 7).eval()
    x = torch.randn(2, 256, 3)
    with torch.no_grad():
        a = net(x)
    b = net(x.requires_grad_(True))  # max with indices under autograd, amax without
    assert a.shape == (2, 7, 256)
    torch.testing.assert_close(a, b.detach())
    b.sum().backward()
    assert torch.isfinite(x.grad).all()


def test_frame_scorer_scores_each_candidate_independently():
    torch.manual_seed(0)
    scorer = FrameScorer().eval()
    c = torch.randn(3, 24, 64, 3)
    with torch.no_grad():
        full = scorer(c)
        alone = scorer(c[1:2, 5:6])
    assert full.shape == (3, 24)
    torch.testing.assert_close(full[1, 5], alone[0, 0])


def test_bundled_checkpoint_loads_into_the_channel_last_networks(bundled_model_path):
    from sc3k_core.model_io import load_model
    model, *_ = load_model(bundled_model_path, torch.device("cpu"))
    assert isinstance(model.network.c1, PointwiseSequential)
    assert model.network.c1[0].weight.shape[-1] == 1  # Conv1d parameters, as saved


def test_macs_count_matches_the_layer_sizes():
    n = 2048
    fast = (3 * 64 + 64 * 128 + 128 * 256 + 448 * 128 + 128 * 10) * n + 3 * 10 * n
    assert macs_per_cloud("fast", 10, n) == fast
    assert macs_per_cloud("paper", 10, n) > 10 * fast
    assert np.isclose(macs_per_cloud("fast", 10, 2 * n), 2 * fast)
