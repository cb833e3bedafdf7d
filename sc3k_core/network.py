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

import torch
import torch.nn.functional as F
from torch import nn


def _fold_bn(conv: nn.Conv1d, bn: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight (out, in) and bias (out,) of conv followed by bn with its running statistics."""
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    return conv.weight[:, :, 0] * s[:, None], (bias - bn.running_mean) * s + bn.bias


def max_over_points(x: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """Channel-last (B, N, C) -> (B, C) (or (B, 1, C)), the max over the points.

    amax is ~6x faster than max in the forward pass; with autograd, max (indices, a scatter
    in the backward) is ~3x faster than amax's masked backward. Same values either way."""
    if torch.is_grad_enabled() and x.requires_grad:
        return x.max(1, keepdim=keepdim).values
    return x.amax(1, keepdim=keepdim)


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
                    x = F.linear(x, *_fold_bn(m, nxt))
                    i += 1
                else:
                    x = pointwise(m, x)
            elif isinstance(m, nn.BatchNorm1d):  # training: batch statistics over B * N
                x = m(x.reshape(-1, x.shape[-1])).reshape(x.shape)
            elif isinstance(m, nn.ReLU):
                # Out of place under autograd: in place on the reshaped view makes the
                # backward copy whole activations (CopySlices), measured +40 % step time.
                x = torch.relu_(x) if not torch.is_grad_enabled() else torch.relu(x)
            else:
                x = m(x)
            i += 1
        return x


def pointwise(conv: nn.Conv1d, x: torch.Tensor) -> torch.Tensor:
    """A kernel-1 Conv1d on channel-last x: (B, N, C_in) -> (B, N, C_out)."""
    return F.linear(x, conv.weight[:, :, 0], conv.bias)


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
        f1 = self.c1(points)  # (B,N,64)
        f2 = self.c2(f1)
        glob = max_over_points(self.c3(f2), keepdim=True)  # (B,1,256)
        feat = torch.cat([f1, f2, glob.expand(-1, f1.shape[1], -1)], 2)  # (B,N,448)
        return self.head(feat).transpose(1, 2)


class FrameScorer(nn.Module):
    """Scores candidate frames of a cloud: (B, C, n, 3) clouds, one per candidate -> (B, C).

    One shared PointNet rates how much each rotated copy looks like the training set's
    canonical pose (the pca_learned canonicaliser). Scoring every candidate with the same
    function is a better bias than a C-way classifier of one frame (measured: 75 % vs 67 %
    validation accuracy after 4 CPU minutes on the bathtubs)."""

    def __init__(self):
        super().__init__()
        self.features = PointwiseSequential(conv_bn_relu(3, 64), conv_bn_relu(64, 128),
                                            conv_bn_relu(128, 256))
        self.head = nn.Sequential(nn.Linear(256, 128), nn.ReLU(inplace=True), nn.Linear(128, 1))

    def forward(self, candidates: torch.Tensor) -> torch.Tensor:
        B, C, n, _ = candidates.shape
        feat = max_over_points(self.features(candidates.reshape(B * C, n, 3)))
        return self.head(feat).view(B, C)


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
