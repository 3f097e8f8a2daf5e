"""Depth-aware trajectory motion segmentation head (DATAP-SfM, section 3.2), PyTorch.

Dimensions: N tracks, T frames of the window, C = 10 input features per frame
(`runtime.seg_features.FEATURE_LAYOUT`), D = the width, M = the number of clusters.

    features [N, T, C], visible [N, T]
      -> 2-layer MLP per frame (+ sinusoidal frame-index embedding)        [N, T, D]
      -> transformer encoder: attention along time within each track, invisible frames
         masked out of the keys (F.scaled_dot_product_attention)           [N, T, D]
      -> pooling over time: masked mean and max, linear                      [N, D]
      -> OANet decoder over the tracks, as [1, D, N]:
         PointCN blocks (context normalisation over the tracks), DiffPool to M clusters,
         order-aware filtering among the clusters, DiffUnpool back to the tracks, PointCN
      -> logit per track                                                      [N]

Design: attention runs along time (cost linear in N, so thousands of tracks fit); the
context across tracks (which motion is the camera's, shared by the static majority) comes
from the decoder's context normalisation and its soft clusters. Every op is permutation
equivariant over tracks. The sigmoid and the fusion with the tracker's own dynamic
probability are applied outside the network (`runtime.segmentation.fuse_dynamic`, its
parameters in the checkpoint config),
so the runtime holds the one rule (`runtime.segmentation`).

The w/o-depth variant is the same network: training drops the depth channels (sets them to
zero, as `track_features(..., None)` does) for a fraction of the samples, and the
checkpoint holds separate fusion parameters for "depth" and "no_depth".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from runtime.seg_features import FEATURE_LAYOUT, NUM_FEATURES

from .checkpoint_io import load_weights, save_weights

__all__ = ["SegConfig", "SegmentationHead", "save_segmenter", "load_segmenter", "onnx_parts",
           "DEFAULT_SEG_CHECKPOINT"]

DEFAULT_SEG_CHECKPOINT = Path(__file__).parent / "checkpoints" / "segmentation.pt"


@dataclass(frozen=True)
class SegConfig:
    """Sizes of the head and the window it runs on."""

    num_features: int = NUM_FEATURES
    dim: int = 64
    heads: int = 4
    time_layers: int = 2
    time_freqs: int = 8
    clusters: int = 32
    blocks_before: int = 2  # PointCN blocks before DiffPool
    blocks_after: int = 2  # PointCN blocks after DiffUnpool
    filters: int = 2  # order-aware filtering blocks among the clusters
    window: int = 24  # frames per window at inference
    window_stride: int = 12
    fusion: dict = field(default_factory=dict)  # {"depth"|"no_depth": {w_head, w_tracker, bias}}


class TimeBlock(nn.Module):
    """Pre-norm transformer block, attention along time within each track."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))

    def forward(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """x [N, T, D], bias [N, 1, 1, T] additive attention bias -> [N, T, D]."""
        N, T, D = x.shape
        qkv = self.qkv(self.norm1(x)).reshape(N, T, 3, self.heads, D // self.heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # each [N, heads, T, D / heads]
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)
        x = x + self.proj(a.transpose(1, 2).reshape(N, T, D))  # [N, T, D]
        return x + self.mlp(self.norm2(x))


class ContextNorm(nn.Module):
    """Normalise each channel over the points (last axis), then a per-channel affine."""

    def __init__(self, channels: int, eps: float = 1e-3) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(1, channels, 1))
        self.bias = nn.Parameter(torch.zeros(1, channels, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [1, C, P] -> [1, C, P]."""
        mean = x.mean(-1, keepdim=True)
        var = ((x - mean) ** 2).mean(-1, keepdim=True)
        return (x - mean) / torch.sqrt(var + self.eps) * self.weight + self.bias


class PointCN(nn.Module):
    """OANet's PointCN residual block: (context norm, ReLU, 1x1 conv) twice, plus skip."""

    def __init__(self, channels: int, out_channels: int | None = None) -> None:
        super().__init__()
        out_channels = out_channels or channels
        self.body = nn.Sequential(ContextNorm(channels), nn.ReLU(),
                                  nn.Conv1d(channels, out_channels, 1),
                                  ContextNorm(out_channels), nn.ReLU(),
                                  nn.Conv1d(out_channels, out_channels, 1))
        self.skip = (nn.Identity() if out_channels == channels
                     else nn.Conv1d(channels, out_channels, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [1, C, P] -> [1, C_out, P]."""
        return self.body(x) + self.skip(x)


class DiffPool(nn.Module):
    """Soft-assign the N points to M clusters (softmax over the points)."""

    def __init__(self, channels: int, clusters: int) -> None:
        super().__init__()
        self.assign = nn.Sequential(ContextNorm(channels), nn.ReLU(),
                                    nn.Conv1d(channels, clusters, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [1, C, N] -> [1, C, M]."""
        s = torch.softmax(self.assign(x), dim=2)  # [1, M, N]
        return torch.matmul(x, s.transpose(1, 2))  # [1, C, M]


class DiffUnpool(nn.Module):
    """Spread the M clusters back to the N points (softmax over the clusters)."""

    def __init__(self, channels: int, clusters: int) -> None:
        super().__init__()
        self.assign = nn.Sequential(ContextNorm(channels), nn.ReLU(),
                                    nn.Conv1d(channels, clusters, 1))

    def forward(self, x_points: torch.Tensor, x_clusters: torch.Tensor) -> torch.Tensor:
        """x_points [1, C, N], x_clusters [1, C, M] -> [1, C, N]."""
        s = torch.softmax(self.assign(x_points), dim=1)  # [1, M, N]
        return torch.matmul(x_clusters, s)  # [1, C, N]


class OAFilter(nn.Module):
    """Order-aware filtering: PointCN over the channels, a 1x1 conv across the M clusters
    (their learned order), PointCN again; residual."""

    def __init__(self, channels: int, clusters: int) -> None:
        super().__init__()
        self.conv1 = nn.Sequential(ContextNorm(channels), nn.ReLU(),
                                   nn.Conv1d(channels, channels, 1))
        self.conv2 = nn.Sequential(nn.LayerNorm(channels), nn.ReLU(),
                                   nn.Linear(channels, channels))
        self.mix = nn.Conv1d(clusters, clusters, 1)  # across clusters
        self.conv3 = nn.Sequential(ContextNorm(channels), nn.ReLU(),
                                   nn.Conv1d(channels, channels, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [1, C, M] -> [1, C, M]."""
        y = self.conv1(x)  # [1, C, M]
        y = y + self.mix(y.transpose(1, 2)).transpose(1, 2)  # mix along M
        y = self.conv3(y + self.conv2(y.transpose(1, 2)).transpose(1, 2))
        return x + y


def _time_embedding(T: int, freqs: int, like: torch.Tensor) -> torch.Tensor:
    """[T, 2 * freqs] sin/cos of the frame index (periods 2 .. 64 frames)."""
    t = torch.arange(T, dtype=like.dtype, device=like.device)[:, None]  # [T, 1]
    periods = 2.0 ** torch.linspace(1.0, 6.0, freqs, dtype=like.dtype, device=like.device)
    angle = 2 * math.pi * t / periods[None, :]  # [T, F]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=1)


class SegmentationHead(nn.Module):
    """features [N, T, C], visible [N, T] (0/1 float) -> dynamic logit [N]."""

    def __init__(self, config: SegConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or SegConfig()
        D = config.dim
        self.embed = nn.Sequential(nn.Linear(config.num_features + 1, D), nn.GELU(),
                                   nn.Linear(D, D))
        self.time_proj = nn.Linear(2 * config.time_freqs, D)
        self.time_blocks = nn.ModuleList(TimeBlock(D, config.heads)
                                         for _ in range(config.time_layers))
        self.pool_norm = nn.LayerNorm(D)
        self.pool = nn.Linear(2 * D + 1, D)
        self.before = nn.Sequential(*[PointCN(D) for _ in range(config.blocks_before)])
        self.down = DiffPool(D, config.clusters)
        self.filters = nn.Sequential(*[OAFilter(D, config.clusters)
                                       for _ in range(config.filters)])
        self.up = DiffUnpool(D, config.clusters)
        self.after = nn.Sequential(PointCN(2 * D, D),
                                   *[PointCN(D) for _ in range(config.blocks_after - 1)])
        self.out = nn.Conv1d(D, 1, 1)

    def forward(self, features: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
        """features [N, T, C], visible [N, T] float 0/1 -> logit [N]."""
        N, T, _ = features.shape
        vis = visible.to(features.dtype)[..., None]  # [N, T, 1]
        x = self.embed(torch.cat([features, vis], dim=-1))  # [N, T, D]
        x = x + self.time_proj(_time_embedding(T, self.config.time_freqs, features))[None]
        bias = ((1.0 - vis[..., 0]) * -1e4)[:, None, None, :]  # [N, 1, 1, T]
        for block in self.time_blocks:
            x = block(x, bias)
        x = self.pool_norm(x)  # [N, T, D]
        count = vis.sum(1)  # [N, 1]
        mean = (x * vis).sum(1) / torch.clamp(count, min=1.0)  # [N, D]
        peak = (x + (vis - 1.0) * 1e4).max(1).values * torch.clamp(count, max=1.0)  # [N, D]
        frac = count / T  # [N, 1] fraction of the window the track is seen in
        y = self.pool(torch.cat([mean, peak, frac], dim=1))  # [N, D]
        y = y.transpose(0, 1)[None]  # [1, D, N]
        y = self.before(y)  # [1, D, N]
        clusters = self.filters(self.down(y))  # [1, D, M]
        y = self.after(torch.cat([y, self.up(y, clusters)], dim=1))  # [1, D, N]
        return self.out(y)[0, 0]  # [N]


def save_segmenter(model: SegmentationHead, path: str | Path, **extra) -> None:
    """Weights and config (no optimizer) to path."""
    save_weights(model, path, **extra)


def load_segmenter(path: str | Path = DEFAULT_SEG_CHECKPOINT) -> SegmentationHead:
    """The head saved at path (a `save_segmenter` file or a training checkpoint), eval mode."""
    return load_weights(path, SegmentationHead, SegConfig)


def onnx_parts(checkpoint: str | Path = DEFAULT_SEG_CHECKPOINT) -> list:
    """The head as one `export.parts.OnnxPart` named "segmentation" (dynamic N and T)."""
    from export.parts import OnnxPart

    model = load_segmenter(checkpoint)
    gen = torch.Generator().manual_seed(0)
    N, T = 48, model.config.window
    feats = torch.randn(N, T, model.config.num_features, generator=gen)
    vis = (torch.rand(N, T, generator=gen) > 0.2).float()
    feats = feats * vis[..., None]
    feats2 = torch.randn(300, 9, model.config.num_features, generator=gen)
    vis2 = (torch.rand(300, 9, generator=gen) > 0.3).float()
    cfg = model.config
    meta = dict(kind="dynamic_logit", feature_layout=list(FEATURE_LAYOUT),
                window=cfg.window, window_stride=cfg.window_stride,
                fusion=cfg.fusion, threshold=0.5,
                inputs_doc="features [N, T, 10] float32 (runtime.seg_features.track_features), "
                           "visible [N, T] float32 0/1",
                outputs_doc="logit [N]: dynamic logit of the head alone; the runtime fuses it "
                            "with the tracker's dynamic probability")
    return [OnnxPart(name="segmentation", module=model, example_inputs=(feats, vis),
                     input_names=["features", "visible"], output_names=["logit"],
                     dynamic_axes={"features": {0: "N", 1: "T"}, "visible": {0: "N", 1: "T"},
                                   "logit": {0: "N"}},
                     tolerance={"logit": 1e-3}, parity_inputs=[(feats2, vis2 * 1.0)],
                     meta=meta)]
