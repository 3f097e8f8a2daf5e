"""The DATAP tracker: a CoTracker-style transformer that refines point tracks in windows
and predicts visibility and a dynamic (moving-object) probability per track.

Tensor dimensions
- B: batch (clips)
- T: frames of a clip; S: frames of one window
- N: tracks (queries); M: virtual (proxy) tracks
- C: feature channels of the encoder; D: transformer width
- H, W: height, width of the stride-4 feature map (image H, W where noted)
- K: refinement iterations; L: pyramid levels; r: correlation radius

Coordinates are image pixels of the network input, x then y, OpenCV pixel centres; the
feature maps are sampled with the convention of `models.utils` (``image_to_feature``).

The per-window computation (`WindowStep`, encoder features in, tracks in and out) is one
module that exports to ONNX with dynamic N and S; window scheduling is numpy code in
`models.windows` that the torch-free runtime reuses.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .blocks import CrossBlock, Encoder, Mlp, SelfBlock
from .utils import image_to_feature, local_correlation, sample_frames, sincos_dim, sincos_embedding

__all__ = ["TrackerConfig", "WindowStep", "DatapTracker"]


@dataclass(frozen=True)
class TrackerConfig:
    """Sizes of the tracker (the one source of the window length and stride)."""

    feature_dim: int = 64  # C
    encoder_widths: tuple[int, int, int] = (32, 48, 64)  # stride 2, 4, 8 stages
    levels: int = 3  # L: correlation pyramid at strides 4, 8, 16
    radius: int = 3  # r: (2r+1)^2 correlation samples per level
    hidden_dim: int = 64  # D
    heads: int = 4
    layers: int = 3  # (time, space) attention pairs per refinement pass
    mlp_ratio: float = 2.0
    virtual_tracks: int = 16  # M
    iterations: int = 4  # K refinement passes per window
    window: int = 8  # S
    window_stride: int = 4  # frames between window starts (window - overlap)
    window_init: str = "lk"  # how a window's new frames start: "copy" the last estimate or
    # chain OpenCV pyramidal "lk" flow from it (see models.windows.lk_seed)
    flow_freqs: int = 6  # sinusoidal frequencies of the position relative to the query
    pos_freqs: int = 6  # of the query's position in the image
    time_freqs: int = 4  # of the frame index within the window

    @property
    def stride(self) -> int:
        """Stride of the encoder output in image pixels."""
        return Encoder.stride

    @property
    def corr_dim(self) -> int:
        """Correlation features per token: L * (2r+1)^2."""
        return self.levels * (2 * self.radius + 1) ** 2

    @property
    def token_dim(self) -> int:
        """Input width of a token: flow, visibility, dynamic, feature, correlation, embeddings."""
        return (sincos_dim(2, self.flow_freqs) + 2 + self.feature_dim + self.corr_dim
                + sincos_dim(2, self.pos_freqs, False) + sincos_dim(1, self.time_freqs, False))


class WindowStep(nn.Module):
    """K refinement passes of the tracks of one window.

    Inputs (S frames of the window, N tracks active in it):
    - fmaps [B, S, C, H, W]: stride-4 encoder features of the window's frames
    - query_feat [B, N, C]: features sampled at each query (see `DatapTracker.query_features`)
    - query_xy [B, N, 2]: query positions, image pixels
    - query_t [B, N] int: query frame relative to the window start (may be < 0)
    - coords [B, S, N, 2]: initial positions, image pixels
    - vis [B, S, N]: initial visibility probability; dyn [B, N]: initial dynamic probability
    - image_size: (W, H) of the image in pixels (for the position embedding)
    Outputs: coords [K, B, S, N, 2] after each pass (frames before a track's query frame
    keep their input), visibility logits [B, S, N] and dynamic logits [B, N].
    """

    def __init__(self, config: TrackerConfig) -> None:
        super().__init__()
        self.config = config
        c, d = config.feature_dim, config.hidden_dim
        self.input_proj = nn.Linear(config.token_dim, d)
        self.virtual = nn.Parameter(torch.randn(config.virtual_tracks, d) * 0.02)  # [M, D]
        self.time_blocks = nn.ModuleList(
            SelfBlock(d, config.heads, config.mlp_ratio) for _ in range(config.layers))
        self.virtual_from_tracks = nn.ModuleList(
            CrossBlock(d, config.heads, config.mlp_ratio) for _ in range(config.layers))
        self.virtual_self = nn.ModuleList(
            SelfBlock(d, config.heads, config.mlp_ratio) for _ in range(config.layers))
        self.tracks_from_virtual = nn.ModuleList(
            CrossBlock(d, config.heads, config.mlp_ratio) for _ in range(config.layers))
        self.out_norm = nn.LayerNorm(d)
        self.delta_head = nn.Linear(d, 2)
        self.feat_head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, c), nn.GELU())
        self.feat_norm = nn.LayerNorm(c)
        self.vis_head = Mlp(c, c, 1)
        self.dyn_head = Mlp(2 * c, c, 1)

    def _pyramid(self, fmaps: Tensor) -> list[Tensor]:
        """[B*S, C, H, W] -> L maps [B*S, H_l, W_l, C] (channels last) at strides 4 * 2^l."""
        maps, out = fmaps, []
        for level in range(self.config.levels):
            if level:
                maps = F.avg_pool2d(maps, 2, stride=2)
            out.append(maps.permute(0, 2, 3, 1))  # [B*S, H_l, W_l, C]
        return out

    def _correlation(self, pyramid: list[Tensor], coords: Tensor, feat: Tensor) -> Tensor:
        """coords [B, S, N, 2] image px, feat [B, S, N, C] -> [B, S, N, L*(2r+1)^2]."""
        B, S, N, C = feat.shape
        xy = coords.reshape(B * S, N, 2)  # [B*S, N, 2]
        f = feat.reshape(B * S, N, C)  # [B*S, N, C]
        corrs = []
        for level, fmap in enumerate(pyramid):
            stride = self.config.stride * 2**level
            corrs.append(local_correlation(fmap, image_to_feature(xy, stride), f,
                                           self.config.radius))  # [B*S, N, (2r+1)^2]
        return torch.cat(corrs, dim=-1).reshape(B, S, N, -1)  # [B, S, N, L*(2r+1)^2]

    def _transformer(self, tokens: Tensor, mask: Tensor) -> Tensor:
        """tokens [B, S, N, D], mask [B, S, N] (True where the track has started) -> same."""
        B, S, N, D = tokens.shape
        M = self.config.virtual_tracks
        virtual = self.virtual.reshape(1, 1, M, D).expand(B, S, M, D)  # [B, S, M, D]
        ones = torch.ones(B * S, M, dtype=torch.bool, device=mask.device)  # [B*S, M]
        key_mask = torch.cat([ones, mask.reshape(B * S, N)], dim=1)  # [B*S, M+N]
        x = tokens
        for layer in range(self.config.layers):
            # Attention along time, within each track (virtual tracks included).
            seq = torch.cat([x, virtual], dim=2)  # [B, S, N+M, D]
            seq = seq.permute(0, 2, 1, 3).reshape(B * (N + M), S, D)  # [B*(N+M), S, D]
            seq = self.time_blocks[layer](seq)
            seq = seq.reshape(B, N + M, S, D).permute(0, 2, 1, 3)  # [B, S, N+M, D]
            x, virtual = seq[:, :, :N], seq[:, :, N:]
            # Across tracks, through the virtual tracks (cost linear in N).
            xs = x.reshape(B * S, N, D)  # [B*S, N, D]
            vs = virtual.reshape(B * S, M, D)  # [B*S, M, D]
            vs = self.virtual_from_tracks[layer](vs, torch.cat([vs, xs], dim=1), key_mask)
            vs = self.virtual_self[layer](vs)
            xs = self.tracks_from_virtual[layer](xs, vs)
            x = xs.reshape(B, S, N, D)  # [B, S, N, D]
            virtual = vs.reshape(B, S, M, D)  # [B, S, M, D]
        return self.out_norm(x)

    def forward(self, fmaps: Tensor, query_feat: Tensor, query_xy: Tensor, query_t: Tensor,
                coords: Tensor, vis: Tensor, dyn: Tensor,
                image_size: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
        """See the class docstring."""
        cfg = self.config
        B, S, C, H, W = fmaps.shape
        N = query_feat.shape[1]
        pyramid = self._pyramid(fmaps.reshape(B * S, C, H, W))  # L x [B*S, H_l, W_l, C]
        t = torch.arange(S, device=fmaps.device).reshape(1, S, 1)  # [1, S, 1]
        started = t >= query_t.reshape(B, 1, N)  # [B, S, N]
        upd = started.unsqueeze(-1).to(coords.dtype)  # [B, S, N, 1]
        size = torch.tensor(image_size, dtype=coords.dtype, device=coords.device)  # [2]
        pos_emb = sincos_embedding(query_xy / size, cfg.pos_freqs, 1.0, False)  # [B, N, P]
        pos_emb = pos_emb.reshape(B, 1, N, -1).expand(B, S, N, pos_emb.shape[-1])
        time_emb = sincos_embedding(t.to(coords.dtype).reshape(1, S, 1, 1), cfg.time_freqs,
                                    float(cfg.window), False)  # [1, S, 1, E]
        time_emb = time_emb.expand(B, S, N, time_emb.shape[-1])  # [B, S, N, E]
        feat = query_feat.reshape(B, 1, N, C).expand(B, S, N, C)  # [B, S, N, C]
        dyn_in = dyn.reshape(B, 1, N, 1).expand(B, S, N, 1)  # [B, S, N, 1]
        stride = float(cfg.stride)
        all_coords = []
        for _ in range(cfg.iterations):
            coords = coords.detach()
            corr = self._correlation(pyramid, coords, feat)  # [B, S, N, L*(2r+1)^2]
            rel = (coords - query_xy.reshape(B, 1, N, 2)) / stride  # [B, S, N, 2] feature px
            flow_emb = sincos_embedding(rel, cfg.flow_freqs, 64.0)  # [B, S, N, F]
            tokens = torch.cat([flow_emb, vis.unsqueeze(-1), dyn_in, feat, corr, pos_emb,
                                time_emb], dim=-1)  # [B, S, N, token_dim]
            x = self._transformer(self.input_proj(tokens), started)  # [B, S, N, D]
            coords = coords + self.delta_head(x) * stride * upd  # [B, S, N, 2]
            feat = feat + self.feat_head(x) * upd  # [B, S, N, C]
            all_coords.append(coords)
        feat = self.feat_norm(feat)
        vis_logit = self.vis_head(feat).squeeze(-1)  # [B, S, N]
        w = upd / upd.sum(1, keepdim=True).clamp(min=1.0)  # [B, S, N, 1] mean over started
        mean = (feat * w).sum(1)  # [B, N, C]
        spread = ((feat - mean.unsqueeze(1)).abs() * w).sum(1)  # [B, N, C]
        dyn_logit = self.dyn_head(torch.cat([mean, spread], dim=-1)).squeeze(-1)  # [B, N]
        return torch.stack(all_coords), vis_logit, dyn_logit


class DatapTracker(nn.Module):
    """Encoder + window step. ``encoder`` and ``step`` are the two exportable parts; the
    sliding-window loop is `models.windows.track_windows` (torch, for training) and
    `models.windows.track_video` (numpy, for inference)."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        super().__init__()
        self.config = config or TrackerConfig()
        self.encoder = Encoder(self.config.feature_dim, self.config.encoder_widths)
        self.step = WindowStep(self.config)

    def encode(self, frames: Tensor) -> Tensor:
        """frames [B, T, 3, H, W] in [0, 1] -> stride-4 features [B, T, C, H/4, W/4]."""
        B, T = frames.shape[:2]
        f = self.encoder(frames.reshape(B * T, *frames.shape[2:]))  # [B*T, C, h, w]
        return f.reshape(B, T, *f.shape[1:])  # [B, T, C, h, w]

    def query_features(self, fmaps: Tensor, query_t: Tensor, query_xy: Tensor) -> Tensor:
        """Features [B, N, C] of fmaps [B, T, C, H, W] at query frames query_t [B, N] (int,
        indexing fmaps' T) and image positions query_xy [B, N, 2]."""
        maps = fmaps.permute(0, 1, 3, 4, 2)  # [B, T, H, W, C]
        return sample_frames(maps, query_t, image_to_feature(query_xy, self.config.stride))
