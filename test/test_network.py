"""The channel-last networks compute exactly what the classic (B, C, N) Conv1d layout computes,
in training (batch statistics, gradients) and in eval mode (BatchNorm folded), and the bundled
checkpoint's weights load into them unchanged."""
import copy
import re

import numpy as np
import pytest
import torch
from torch import nn

from sc3k_core.config import ConfigError, load_config
from sc3k_core.inference.model import KeypointModel
from sc3k_core.inference.network import (build_network, FrameScorer, macs_per_cloud,
                                         PointwiseSequential, reduced_precision)
from sc3k_core.inference.precision import bfloat16_support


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


def test_verifier_dropout_acts_in_training_only_and_keeps_the_parameter_names():
    """model.verifier_dropout: in train mode two passes differ, in eval mode the scorer is the
    plain one with the same weights, and its parameters are named as every checkpoint's."""
    torch.manual_seed(0)
    plain, dropped = FrameScorer(), FrameScorer(0.5)
    dropped.load_state_dict(plain.state_dict())
    assert dropped.state_dict().keys() == plain.state_dict().keys()
    c = torch.randn(3, 4, 64, 3)
    with torch.no_grad():
        torch.testing.assert_close(dropped.eval()(c), plain.eval()(c))  # the blocked path
    torch.testing.assert_close(dropped(c), plain(c))  # with autograd: the layered path
    with torch.no_grad():
        assert not torch.allclose(dropped.train()(c), dropped(c))  # (moves BatchNorm's stats)
    with pytest.raises(ConfigError, match=re.escape("model.verifier_dropout must be in [0, 1)")):
        load_config(None, ["model.verifier_dropout=1"])
    grid = KeypointModel(load_config(None, ["model.verifier_dropout=0.3"]).model)
    assert grid.canonicalizer.frame_head.dropout == 0.3


def test_bundled_checkpoint_loads_into_the_channel_last_networks(bundled_model_path):
    from sc3k_core.inference.model_io import load_model
    model, *_ = load_model(bundled_model_path, torch.device("cpu"))
    assert isinstance(model.network.c1, PointwiseSequential)
    assert model.network.c1[0].weight.shape[-1] == 1  # Conv1d parameters, as saved


def test_macs_count_matches_the_layer_sizes():
    n = 2048
    fast = (3 * 64 + 64 * 128 + 128 * 256 + 448 * 128 + 128 * 10) * n + 3 * 10 * n
    assert macs_per_cloud("fast", 10, n) == fast
    assert macs_per_cloud("paper", 10, n) > 10 * fast
    assert np.isclose(macs_per_cloud("fast", 10, 2 * n), 2 * fast)


def _bundled_model(path):
    from sc3k_core.inference.model_io import load_model
    return load_model(path, torch.device("cpu")).model.eval()


def _inputs(gen, b=3, n=512):
    x = torch.randn(b, n, 3, generator=gen)
    return x / x.norm(dim=2).amax(1)[:, None, None]


def _model_and_inputs(path, seed: int):
    """The bundled model in eval mode, unit-sphere clouds (3, 512, 3) and frame-scorer
    candidate clouds (2, 24, 256, 3)."""
    gen = torch.Generator().manual_seed(seed)
    x = _inputs(gen)
    return _bundled_model(path), x, torch.randn(2, 24, 256, 3, generator=gen) * 0.5


def test_inference_rewrites_give_the_plain_layers_values(bundled_model_path):
    """In inference the folded bias and ReLU of the last layer follow the max over the points,
    and FastNet's global feature is a per-cloud bias (network.max_pool_block, FastNet.forward):
    the bundled model's logits and frame scores equal the plain layer-by-layer computation
    (which autograd mode runs) to float32 rounding."""
    model, x, cands = _model_and_inputs(bundled_model_path, 0)
    with torch.inference_mode():
        fast_logits, fast_scores = model.network(x), model.canonicalizer.frame_head(cands)
    with torch.enable_grad():
        plain_logits = model.network(x.clone().requires_grad_(True)).detach()
        plain_scores = model.canonicalizer.frame_head(cands.clone().requires_grad_(True)).detach()
    torch.testing.assert_close(fast_logits, plain_logits, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(fast_scores, plain_scores, rtol=1e-5, atol=1e-5)


def test_folded_weights_follow_a_weight_change(bundled_model_path):
    """The folded conv + BatchNorm weights are reused between inference calls, and rebuilt as
    soon as a parameter or running statistic changes in place (load_state_dict, optimiser)."""
    model = _bundled_model(bundled_model_path)
    x = _inputs(torch.Generator().manual_seed(1))
    with torch.inference_mode():
        before = model.network(x)
    other = build_network("fast", model.cfg.num_keypoints).eval()
    _randomise_bn(other, torch.Generator().manual_seed(2))
    model.network.load_state_dict(other.state_dict())
    with torch.inference_mode():
        after, expected = model.network(x), other(x)
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, expected, rtol=1e-5, atol=1e-5)


def test_folded_weights_follow_a_train_mode_forward(bundled_model_path):
    """A train-mode forward moves the BatchNorm running statistics (without bumping their
    version counters): the next inference call must fold the new statistics, as the plain
    layer-by-layer path does."""
    model, x, _ = _model_and_inputs(bundled_model_path, 4)
    with torch.inference_mode():
        model.network(x)  # fills the folded-weight cache
    model.network.train()
    with torch.no_grad():
        model.network(x * 3.0)  # batch statistics of another input enter the running ones
    model.network.eval()
    with torch.inference_mode():
        cached = model.network(x)
    with torch.enable_grad():
        plain = model.network(x.clone().requires_grad_(True)).detach()
    torch.testing.assert_close(cached, plain, rtol=1e-5, atol=1e-5)


@pytest.mark.skipif(not bfloat16_support("cpu")[0],
                    reason=f"bfloat16 is not native here: {bfloat16_support('cpu')[1]}")
def test_bfloat16_matmuls_stay_close_to_float32(bundled_model_path):
    """reduced_precision (InferenceOptions.compute_dtype): float32 out, within bfloat16's
    rounding of the float32 logits; the frame scorer ranks candidates nearly alike."""
    model, x, cands = _model_and_inputs(bundled_model_path, 3)
    with torch.inference_mode():
        ref_logits, ref_scores = model.network(x), model.canonicalizer.frame_head(cands)
        with reduced_precision(x, torch.bfloat16):  # as KeypointModel.forward runs it
            logits = model.network(x)
        scores = model.canonicalizer.frame_head(cands, torch.bfloat16)
    assert scores.dtype == torch.float32
    scale = ref_logits.abs().max()
    assert (logits.float() - ref_logits).abs().max() < 0.03 * scale
    assert (scores - ref_scores).abs().max() < 0.03 * ref_scores.abs().max()


def test_blocked_float32_inference_computes_what_the_layer_by_layer_path_does(
        bundled_model_path, monkeypatch):
    """The blocked CPU path (network.blocked_inference: each block of BLOCK_ROWS rows through
    every layer while it is in the cache) gives the layer-by-layer path's values: FastNet on
    clouds of more points than one block (so the global max and the head span blocks) and
    fewer, the frame scorer on candidate batches that split unevenly into blocks."""
    from sc3k_core.inference import network
    model, _, _ = _model_and_inputs(bundled_model_path, 1)
    gen = torch.Generator().manual_seed(5)
    clouds = {n: torch.randn(2, n, 3, generator=gen) / 2 for n in
              (network.BLOCK_ROWS // 2, 2 * network.BLOCK_ROWS + 77)}
    cands = torch.randn(3, 7, 256, 3, generator=gen) / 2  # 21 clouds: 4 per block, last 1
    with torch.inference_mode():
        blocked = {n: model.network(x) for n, x in clouds.items()}
        scores = model.canonicalizer.frame_head(cands)
        assert network.blocked_inference(cands)
        monkeypatch.setattr(network, "blocked_inference", lambda *a, **k: False)
        for n, x in clouds.items():
            # float32 rounding of the reassociated sums grows with the values (the bundled
            # model's logits reach ~250 on these clouds): a tolerance relative to their scale
            ref = model.network(x)
            scale = max(1.0, float(ref.abs().max()))
            torch.testing.assert_close(blocked[n], ref, rtol=1e-5, atol=1e-6 * scale)
        torch.testing.assert_close(scores, model.canonicalizer.frame_head(cands), rtol=1e-5,
                                   atol=1e-5)
