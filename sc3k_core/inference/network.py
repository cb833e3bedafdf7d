"""Keypoint networks: (B, N, 3) points -> (B, K, N) softmax weights over the points.

PaperNet is SC3K's architecture (PointNet encoder with input and feature T-Nets, two residual
blocks 1088 -> 512 -> 256, Conv1d to K). FastNet is a slim per-point MLP with a global max
feature, about 20x fewer multiply-adds, for CPUs; the canonicaliser replaces the T-Nets' job.

Layout: the per-point layers keep PointNet's Conv1d(kernel 1) + BatchNorm1d parameters (so the
checkpoints are the usual ones) but run channel-last, (B, N, C), as a matrix multiply:
on CPU, oneDNN's kernel-1 convolution is 3-4x slower than the same product as a GEMM
(`sc3k-bench` measures both). In eval mode each BatchNorm is folded into the preceding weights.
"""
from __future__ import annotations

import contextlib
from typing import NamedTuple

import torch
from torch import nn
import torch.nn.functional as F

from sc3k_core.inference.precision import fused_bfloat16_available


class Folded(NamedTuple):
    """An inference layer: weight (out, in), bias (out,), and weight_t, the same weight
    transposed and contiguous (in, out): what torch.addmm(bias, x, weight_t) wants without a
    transpose per call (measured faster than F.linear on AVX2 CPUs)."""

    weight: torch.Tensor
    bias: torch.Tensor
    weight_t: torch.Tensor


def folded(conv: nn.Conv1d, bn: nn.BatchNorm1d | None = None) -> Folded:
    """conv (kernel 1) followed by bn with its running statistics (or conv alone) as one
    affine layer.

    Without autograd (inference) the result is kept on the conv and reused until any of the
    tensors it comes from changes (a load_state_dict, an optimiser step, a train-mode
    forward, a move to another device: their version counters and storage say so). Not
    seen: writes that bypass the version counters (`.data` edits, fused optimisers); after
    those, delete the convs' `_folded` attributes."""
    # num_batches_tracked: a train-mode forward updates the running statistics inside the
    # kernel without bumping their version counters, but it does bump this counter.
    parts = (conv.weight, conv.bias) + (() if bn is None else (
        bn.weight, bn.bias, bn.running_mean, bn.running_var, bn.num_batches_tracked))
    sources = [t for t in parts if t is not None]
    # Inference tensors (a model built under inference_mode) keep no version counter: no cache.
    cacheable = not torch.is_grad_enabled() and not any(t.is_inference() for t in sources)
    key = tuple((t.data_ptr(), t._version) for t in sources) + (
        None if bn is None else bn.eps,) if cacheable else None
    cached = getattr(conv, "_folded", None)
    if cacheable and cached is not None and cached[0] == key:
        return cached[1]
    weight = conv.weight[:, :, 0]
    bias = conv.bias if conv.bias is not None else torch.zeros(
        conv.out_channels, dtype=weight.dtype, device=weight.device)
    if bn is not None:
        s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        weight, bias = weight * s[:, None], (bias - bn.running_mean) * s + bn.bias
    out = Folded(weight, bias, weight.t().contiguous() if cacheable else weight.t())
    if cacheable:
        conv._folded = (key, out)
    return out


def _fold_bn(conv: nn.Conv1d, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight (out, in) and bias (out,) of conv followed by bn (folded, cached)."""
    return folded(conv, bn)[:2]


# --- float32 CPU inference in blocks of rows ---------------------------------------------------
# The per-point layers of one block of clouds run one after the other while the block's
# activations stay in the core's cache, instead of each layer over every point of the batch
# (whose activations, e.g. 24 candidate clouds x 256 points x 256 channels = 6 MB, leave it):
# faster for the frame scorer's candidates (docs/PERFORMANCE.md, "What was tried, kept or
# dropped"), and the same sums per point, in the same order within each GEMM row.
BLOCK_ROWS = 1024


def blocked_inference(x: torch.Tensor, *batchnorms) -> bool:
    """Whether x's per-point layers take the blocked float32 path: CPU, no autograd, no
    autocast, every BatchNorm in eval mode."""
    return (x.device.type == "cpu" and not torch.is_grad_enabled()
            and not torch.is_autocast_enabled("cpu") and x.dtype == torch.float32
            and not any(bn.training for bn in batchnorms))


def _relu_mlp(h: torch.Tensor, layers) -> torch.Tensor:
    """rows (R, C_in) through Folded layers, each followed by ReLU -> (R, C_out)."""
    for layer in layers:
        h = torch.addmm(layer.bias, h, layer.weight_t).relu_()
    return h


def mlp_max_blocked(clouds: torch.Tensor, hidden: list, last: Folded) -> torch.Tensor:
    """max over the points of relu(last(relu-MLP(hidden)(points))), in blocks of about
    BLOCK_ROWS rows: clouds (M, n, C_in) -> (M, C_out). The last layer's bias and ReLU are
    applied after the max (both monotone per channel: max_pool_block's rewrite)."""
    M, n, _ = clouds.shape
    per = max(1, BLOCK_ROWS // n)
    pooled = clouds.new_empty(M, last.weight_t.shape[1])
    for i in range(0, M, per):
        h = _relu_mlp(clouds[i:i + per].reshape(-1, clouds.shape[2]), hidden)
        pooled[i:i + per] = torch.mm(h, last.weight_t).view(-1, n, pooled.shape[1]).amax(1)
    return torch.relu_(pooled + last.bias)


def max_over_points(x: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """Channel-last (B, N, C) -> (B, C) (or (B, 1, C)), the max over the points.

    amax is ~6x faster than max in the forward pass; with autograd, max (indices, a scatter
    in the backward) is ~3x faster than amax's masked backward. Same values either way."""
    if torch.is_grad_enabled() and x.requires_grad:
        return x.max(1, keepdim=keepdim).values
    return x.amax(1, keepdim=keepdim)


def _fused_dtype(x: torch.Tensor) -> torch.dtype | None:
    """The reduced dtype when x's linear layers may use oneDNN's fused linear + ReLU: CPU,
    inference, bfloat16 autocast (reduced_precision) on; else None."""
    if x.device.type != "cpu" or torch.is_grad_enabled() or not torch.is_autocast_enabled("cpu"):
        return None
    dtype = torch.get_autocast_dtype("cpu")
    # Capability, not existence: the op exists in every build, but oneDNN has no bfloat16
    # primitive for it on a CPU without native bfloat16 (precision.bfloat16_support).
    return dtype if dtype == torch.bfloat16 and fused_bfloat16_available() else None


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None,
           relu: bool = False) -> torch.Tensor:
    """F.linear, then ReLU if asked: (..., C_in) -> (..., C_out).

    In bfloat16 on a CPU (reduced_precision) the bias and the ReLU run as the GEMM's oneDNN
    post-ops (the op PyTorch's own compiler emits for linear + ReLU): a separate bfloat16
    ReLU pass over the activations costs more than the AMX GEMM itself
    (docs/PERFORMANCE.md, "What was tried, kept or dropped")."""
    dtype = _fused_dtype(x)
    if dtype is not None:
        return torch.ops.mkldnn._linear_pointwise(
            x.to(dtype).contiguous(), weight.to(dtype), None if bias is None else bias.to(dtype),
            "relu" if relu else "none", [], "")
    y = F.linear(x, weight, bias)
    return _relu(y) if relu else y


def _relu(x: torch.Tensor) -> torch.Tensor:
    """ReLU in place in inference, out of place under autograd: in place on a reshaped view
    makes the backward copy whole activations (CopySlices), measured +40 % step time."""
    return torch.relu_(x) if not torch.is_grad_enabled() else torch.relu(x)


def max_pool_block(block: "PointwiseSequential", x: torch.Tensor) -> torch.Tensor:
    """max over the points of block(x), block a Conv1d-BatchNorm1d-ReLU (conv_bn_relu):
    (B, N, C_in) -> (B, C_out).

    In inference the folded bias and the ReLU are applied to the pooled (B, C_out) features
    rather than to every point: both are monotone in each channel, so they commute with the
    max (fl(x + b) is monotone too: the same float32 values), and the largest activation of
    the network is never written twice."""
    conv, bn, _ = block
    if bn.training or torch.is_grad_enabled():
        return max_over_points(block(x))
    weight, bias = _fold_bn(conv, bn)
    return torch.relu(linear(x, weight, None).amax(1).float() + bias)


class PointwiseSequential(nn.Sequential):
    """Conv1d(k=1) / BatchNorm1d / ReLU stack applied channel-last: (B, N, C_in) -> (B, N, C_out).

    Same parameters and state_dict keys as the nn.Sequential it replaces."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        layers = list(self)
        i = 0
        while i < len(layers):
            m = layers[i]
            nxt = layers[i + 1] if i + 1 < len(layers) else None
            if isinstance(m, nn.Conv1d):
                if isinstance(nxt, nn.BatchNorm1d) and not nxt.training:
                    i += 1  # conv + folded BN (+ the ReLU after it: one fused call)
                    relu = i + 1 < len(layers) and isinstance(layers[i + 1], nn.ReLU)
                    x = linear(x, *_fold_bn(m, nxt), relu=relu)
                    i += relu
                else:
                    x = pointwise(m, x)
            elif isinstance(m, nn.BatchNorm1d):  # training: batch statistics over B * N
                x = m(x.reshape(-1, x.shape[-1])).reshape(x.shape)
            elif isinstance(m, nn.ReLU):
                x = _relu(x)
            else:
                x = m(x)
            i += 1
        return x


def reduced_precision(x: torch.Tensor, dtype: torch.dtype | None):
    """Context in which the matrix multiplies on x's device run in dtype (torch.bfloat16:
    AMX / AVX-512 BF16 kernels on CPUs that have them, tensor cores on CUDA), accumulating in
    float32; None: full precision. Only the MLPs use it: geometry (frames, ICP, weighted
    means, Procrustes) always stays in float32 / float64."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(x.device.type, dtype=dtype)


def pointwise(conv: nn.Conv1d, x: torch.Tensor) -> torch.Tensor:
    """A kernel-1 Conv1d on channel-last x: (B, N, C_in) -> (B, N, C_out)."""
    return linear(x, conv.weight[:, :, 0], conv.bias)


def conv_bn_relu(c_in: int, c_out: int) -> PointwiseSequential:
    return PointwiseSequential(nn.Conv1d(c_in, c_out, 1), nn.BatchNorm1d(c_out),
                               nn.ReLU(inplace=True))


class TNet(nn.Module):
    """PointNet's alignment network: (B, N, k) -> (B, k, k), initialised to the identity."""

    def __init__(self, k: int):
        super().__init__()
        self.k = k
        self.features = PointwiseSequential(conv_bn_relu(k, 64), conv_bn_relu(64, 128),
                                            conv_bn_relu(128, 1024))
        self.head = nn.Sequential(nn.Linear(1024, 512), nn.BatchNorm1d(512), nn.ReLU(inplace=True),
                                  nn.Linear(512, 256), nn.BatchNorm1d(256), nn.ReLU(inplace=True),
                                  nn.Linear(256, k * k))
        nn.init.zeros_(self.head[-1].weight)
        nn.init.zeros_(self.head[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        g = max_over_points(self.features(x))
        eye = torch.eye(self.k, device=x.device, dtype=x.dtype)
        return self.head(g).view(-1, self.k, self.k) + eye


class ResidualBlock(nn.Module):
    """Conv1d-BN-ReLU-Conv1d-BN plus a Conv1d skip, then ReLU (paper, Fig. 2)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.body = PointwiseSequential(nn.Conv1d(c_in, c_out, 1), nn.BatchNorm1d(c_out),
                                        nn.ReLU(inplace=True), nn.Conv1d(c_out, c_out, 1),
                                        nn.BatchNorm1d(c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, c_in) -> (B, N, c_out)."""
        return torch.relu(self.body(x) + pointwise(self.skip, x))


class PaperNet(nn.Module):
    """SC3K's keypoint network. forward: (B, N, 3) -> logits (B, K, N)."""

    def __init__(self, num_keypoints: int):
        super().__init__()
        self.input_tnet = TNet(3)
        self.conv1 = conv_bn_relu(3, 64)
        self.feature_tnet = TNet(64)
        self.conv2 = PointwiseSequential(conv_bn_relu(64, 128), nn.Conv1d(128, 1024, 1),
                                         nn.BatchNorm1d(1024))
        self.res1 = ResidualBlock(1088, 512)
        self.res2 = ResidualBlock(512, 256)
        self.out = nn.Conv1d(256, num_keypoints, 1)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        # Channel-last throughout: T^T x on (B, 3, N) is x @ T on (B, N, 3).
        x = torch.bmm(points, self.input_tnet(points))  # (B,N,3)
        local = self.conv1(x)  # (B,N,64)
        local = torch.bmm(local, self.feature_tnet(local))
        glob = max_over_points(self.conv2(local), keepdim=True)  # (B,1,1024)
        feat = torch.cat([local, glob.expand(-1, local.shape[1], -1)], 2)  # (B,N,1088)
        return pointwise(self.out, self.res2(self.res1(feat))).transpose(1, 2)


class FastNet(nn.Module):
    """Slim keypoint network. forward: (B, N, 3) -> logits (B, K, N).

    Per-point MLP 3-64-128-256, global max feature, head on [local 64+128, global 256].
    """

    def __init__(self, num_keypoints: int):
        super().__init__()
        self.c1 = conv_bn_relu(3, 64)
        self.c2 = conv_bn_relu(64, 128)
        self.c3 = conv_bn_relu(128, 256)
        self.head = PointwiseSequential(conv_bn_relu(64 + 128 + 256, 128),
                                        nn.Conv1d(128, num_keypoints, 1))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if blocked_inference(points, self.c1[1], self.c2[1], self.c3[1], self.head[0][1]):
            return self._forward_blocked(points)
        f1 = self.c1(points)  # (B,N,64)
        f2 = self.c2(f1)
        glob = max_pool_block(self.c3, f2)  # (B,256)
        block = self.head[0]  # conv_bn_relu(448, 128) on [f1, f2, glob]
        if block[1].training or torch.is_grad_enabled():
            feat = torch.cat([f1, f2, glob[:, None].expand(-1, f1.shape[1], -1)], 2)  # (B,N,448)
            return self.head(feat).transpose(1, 2)
        # Inference: the global columns of the first head layer act on one vector per cloud,
        # so they become a per-cloud bias instead of 256 of 448 input channels at every point
        # (a third of the network's multiply-adds; the same sums in another order).
        weight, bias = _fold_bn(block[0], block[1])
        local = 64 + 128
        per_cloud = F.linear(glob, weight[:, local:], bias)  # (B,128)
        feat = torch.cat([f1, f2], 2)  # (B,N,192)
        hidden = torch.relu_(torch.baddbmm(per_cloud[:, None].to(feat.dtype), feat,
                                           weight[:, :local].T.to(feat.dtype).expand(
                                               len(feat), -1, -1)))
        return pointwise(self.head[1], hidden).transpose(1, 2)

    def _forward_blocked(self, points: torch.Tensor) -> torch.Tensor:
        """forward's inference rewrite in blocks of BLOCK_ROWS points (float32, CPU): pass 1
        keeps each block's f1, f2 and the running max of the global layer; pass 2 runs the
        head per block, the global feature entering as the per-cloud bias and the local
        columns as two GEMMs (no concatenated copy). (B, N, 3) -> (B, K, N)."""
        c1, c2, c3 = (folded(b[0], b[1]) for b in (self.c1, self.c2, self.c3))
        h0, out = folded(self.head[0][0], self.head[0][1]), folded(self.head[1])
        n1 = c1.weight.shape[0]
        local = n1 + c2.weight.shape[0]
        w_f1, w_f2 = h0.weight_t[:n1], h0.weight_t[n1:local]
        logits = points.new_empty(points.shape[0], points.shape[1], out.weight.shape[0])
        for b, cloud in enumerate(points):
            feats, top = [], None
            for start in range(0, len(cloud), BLOCK_ROWS):
                f1 = _relu_mlp(cloud[start:start + BLOCK_ROWS], [c1])
                f2 = _relu_mlp(f1, [c2])
                m = torch.mm(f2, c3.weight_t).amax(0)
                top = m if top is None else torch.maximum(top, m)
                feats.append((start, f1, f2))
            glob = torch.relu_(top + c3.bias)  # (256,)
            per_cloud = torch.addmm(h0.bias, glob[None], h0.weight_t[local:])  # (1, 128)
            for start, f1, f2 in feats:
                hidden = torch.addmm(per_cloud, f1, w_f1).addmm_(f2, w_f2).relu_()
                torch.addmm(out.bias, hidden, out.weight_t,
                            out=logits[b, start:start + len(f1)])
        return logits.transpose(1, 2)


class FrameScorer(nn.Module):
    """Scores candidate frames of a cloud: (B, C, n, 3) clouds, one per candidate -> (B, C).

    One shared PointNet rates how much each rotated copy looks like the training set's
    canonical pose (the pca_learned canonicaliser). Scoring every candidate with the same
    function is a better bias than a C-way classifier of one frame (measured: 75 % vs 67 %
    validation accuracy after 4 CPU minutes on the bathtubs)."""

    def __init__(self, dropout: float = 0.0):
        super().__init__()
        self.features = PointwiseSequential(conv_bn_relu(3, 64), conv_bn_relu(64, 128),
                                            conv_bn_relu(128, 256))
        self.head = nn.Sequential(nn.Linear(256, 128), nn.ReLU(inplace=True), nn.Linear(128, 1))
        # Dropout on the head's inputs (pooled features and hidden layer) in training only;
        # applied in _rate rather than as head modules so the parameter names stay those of
        # every checkpoint.
        self.dropout = float(dropout)

    def _rate(self, pooled: torch.Tensor) -> torch.Tensor:
        """The head: pooled features (M, 256) -> logits (M, 1)."""
        if not (self.training and self.dropout):
            return self.head(pooled)
        first, act, last = self.head
        hidden = act(first(F.dropout(pooled, self.dropout, training=True)))
        return last(F.dropout(hidden, self.dropout, training=True))

    def forward(self, candidates: torch.Tensor, compute_dtype: torch.dtype | None = None
                ) -> torch.Tensor:
        """compute_dtype: None (float32) or torch.bfloat16 (reduced-precision matmuls)."""
        B, C, n, _ = candidates.shape
        blocks = list(self.features)
        if compute_dtype is None and blocked_inference(candidates, *(b[1] for b in blocks)):
            layers = [folded(b[0], b[1]) for b in blocks]
            pooled = mlp_max_blocked(candidates.reshape(B * C, n, 3), layers[:-1], layers[-1])
            return self._rate(pooled).view(B, C)
        with reduced_precision(candidates, compute_dtype):
            hidden = self.features[:-1](candidates.reshape(B * C, n, 3))
            logits = self._rate(max_pool_block(self.features[-1], hidden))
        return logits.float().view(B, C)


class FrameProposal(nn.Module):
    """A distribution over a grid of frames from one look at a cloud in its principal frame:
    (B, n, 3) -> logits (B, G) and residual rotation vectors (B, G, 3).

    One shared PointNet pass (3-64-128-256, max over the points) and a light head score every
    cell of the grid (grid_learned canonicaliser): the features are computed once, however
    many frames are rated. The residual of a cell is the small rotation (radians, in the
    cell's own frame) from the cell to the frame it stands for."""

    # The head's residual output is scaled so that its initial values are small rotations.
    RESIDUAL_SCALE = 0.5

    def __init__(self, cells: int):
        super().__init__()
        self.cells = cells
        self.features = PointwiseSequential(conv_bn_relu(3, 64), conv_bn_relu(64, 128),
                                            conv_bn_relu(128, 256))
        self.head = nn.Sequential(nn.Linear(256, 256), nn.ReLU(inplace=True),
                                  nn.Linear(256, 4 * cells))

    def forward(self, clouds: torch.Tensor, compute_dtype: torch.dtype | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        blocks = list(self.features)
        if compute_dtype is None and blocked_inference(clouds, *(b[1] for b in blocks)):
            layers = [folded(b[0], b[1]) for b in blocks]
            pooled = mlp_max_blocked(clouds, layers[:-1], layers[-1])
            out = self.head(pooled)
        else:
            with reduced_precision(clouds, compute_dtype):
                hidden = self.features[:-1](clouds)
                out = self.head(max_pool_block(self.features[-1], hidden)).float()
        out = out.view(len(clouds), self.cells, 4)
        return out[..., 0], self.RESIDUAL_SCALE * out[..., 1:]


ARCHITECTURES = {"paper": PaperNet, "fast": FastNet}


def build_network(arch: str, num_keypoints: int) -> nn.Module:
    if arch not in ARCHITECTURES:
        raise ValueError(f"unknown architecture '{arch}' (use one of {sorted(ARCHITECTURES)})")
    return ARCHITECTURES[arch](num_keypoints)


def macs_per_cloud(arch: str, num_keypoints: int, num_points: int) -> int:
    """Multiply-accumulates of one forward pass: every Conv1d(k=1) runs on all N points,
    every Linear once per cloud, plus the weighted means of the points."""
    net = build_network(arch, num_keypoints)
    total = 0
    for m in net.modules():
        if isinstance(m, nn.Conv1d):
            total += m.in_channels * m.out_channels * num_points
        elif isinstance(m, nn.Linear):
            total += m.in_features * m.out_features
    return total + 3 * num_keypoints * num_points
