"""The tracker's two ONNX parts for `export.to_onnx`: the frame encoder and one window step.

- ``encoder``: frames [T, 3, H, W] float32 RGB in [0, 1] -> fmaps [T, C, H/4, W/4]
  (dynamic T; H, W fixed at the input size, 256x192 for the shipped model).
- ``window_step``: one window of S frames and N tracks, batch dimension dropped, exactly
  `runtime.windows.TrackerBackend.step`: fmaps [S, C, h, w], query_feat [N, C], query_xy
  [N, 2] (model px), query_t [N] int64 (relative to the window start), coords [S, N, 2],
  vis [S, N], dyn [N] -> coords_out [S, N, 2] (the last of the K passes), vis_logit [S, N],
  dyn_logit [N] (dynamic S and N; the image size is baked in).

Query features are sampled outside the network (numpy in `runtime.sessions.OnnxTracker`).
Besides random inputs, the parts carry inputs from one generated evaluation clip (its first
window through the torch encoder), so the parity check also sees realistic features.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from export.parts import OnnxPart

from .tracker import DatapTracker

__all__ = ["DEFAULT_INPUT_SIZE", "PARITY_CLIP", "EncoderPart", "WindowStepPart", "onnx_parts",
           "tracker_parts", "clip_parity_inputs"]

DEFAULT_INPUT_SIZE = (256, 192)  # (W, H) the frames are resized to
# One evaluation clip (eval seed 0) for the realistic parity check: its first window.
PARITY_CLIP = dict(seed=1_000_000_000, num_tracks=256, dynamic_query_fraction=0.3)

STEP_INPUTS = ["fmaps", "query_feat", "query_xy", "query_t", "coords", "vis", "dyn"]
STEP_OUTPUTS = ["coords_out", "vis_logit", "dyn_logit"]


class EncoderPart(nn.Module):
    """frames [T, 3, H, W] in [0, 1] -> stride-4 features [T, C, H/4, W/4]."""

    def __init__(self, model: DatapTracker) -> None:
        super().__init__()
        self.encoder = model.encoder

    def forward(self, frames: Tensor) -> Tensor:
        """See the class docstring."""
        return self.encoder(frames)


class WindowStepPart(nn.Module):
    """`WindowStep` for one clip (B = 1 dropped) returning only the last pass's coords."""

    def __init__(self, model: DatapTracker, image_size: tuple[int, int]) -> None:
        super().__init__()
        self.step = model.step
        self.image_size = (int(image_size[0]), int(image_size[1]))

    def forward(self, fmaps: Tensor, query_feat: Tensor, query_xy: Tensor, query_t: Tensor,
                coords: Tensor, vis: Tensor, dyn: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """fmaps [S, C, h, w], query_feat [N, C], query_xy [N, 2], query_t [N], coords
        [S, N, 2], vis [S, N], dyn [N] -> coords [S, N, 2], vis_logit [S, N], dyn_logit [N]."""
        c, v, d = self.step(fmaps[None], query_feat[None], query_xy[None], query_t[None],
                            coords[None], vis[None], dyn[None], self.image_size)
        return c[-1, 0], v[0], d[0]


def _random_step_inputs(model: DatapTracker, image_size: tuple[int, int], S: int, N: int,
                        gen: torch.Generator) -> tuple[Tensor, ...]:
    """Random window-step inputs: S frames, N tracks, features on the model's map size."""
    cfg = model.config
    W, H = image_size
    h, w = -(-H // cfg.stride), -(-W // cfg.stride)
    fmaps = torch.randn(S, cfg.feature_dim, h, w, generator=gen)
    qxy = torch.rand(N, 2, generator=gen) * torch.tensor([W - 1.0, H - 1.0])
    qt = torch.randint(-2, S, (N,), generator=gen)
    coords = qxy[None].repeat(S, 1, 1) + torch.randn(S, N, 2, generator=gen) * 2.0
    vis = torch.rand(S, N, generator=gen)
    dyn = torch.rand(N, generator=gen)
    return fmaps, torch.randn(N, cfg.feature_dim, generator=gen), qxy, qt, coords, vis, dyn


def clip_parity_inputs(model: DatapTracker, image_size: tuple[int, int],
                       seed: int = PARITY_CLIP["seed"],
                       num_tracks: int = PARITY_CLIP["num_tracks"]
                       ) -> tuple[tuple[Tensor], tuple[Tensor, ...]]:
    """(encoder inputs, window-step inputs) of the first window of generated clip `seed` at
    image_size: its S frames, the torch encoder's features, the clip's queries that start in
    the window, positions LK-seeded as `runtime.windows.track_video` does."""
    import synth
    from runtime.windows import lk_seed, to_gray

    cfg = model.config
    S = cfg.window
    clip = synth.generate_clip(seed, num_frames=S, image_size=tuple(image_size),
                               num_tracks=num_tracks,
                               dynamic_query_fraction=PARITY_CLIP["dynamic_query_fraction"])
    frames = torch.from_numpy(clip.frames.astype(np.float32).transpose(0, 3, 1, 2) / 255.0)
    with torch.inference_mode():
        fmaps = model.encode(frames[None])[0]  # [S, C, h, w]
    qt = torch.from_numpy(clip.query_frame.astype(np.int64))  # [N]
    n = qt.shape[0]
    qxy = torch.from_numpy(clip.tracks[np.arange(n), clip.query_frame].astype(np.float32))
    with torch.inference_mode():
        qfeat = model.query_features(fmaps[None], qt[None], qxy[None])[0]  # [N, C]
    coords = np.repeat(qxy.numpy()[None], S, axis=0)  # [S, N, 2]
    if cfg.window_init == "lk":
        lk_seed(to_gray(clip.frames), coords, qt.numpy(), 0, S)
    vis = torch.ones(S, n)
    dyn = torch.full((n,), 0.5)
    return (frames,), (fmaps.clone(), qfeat.clone(), qxy, qt, torch.from_numpy(coords), vis,
                       dyn)


def tracker_parts(model: DatapTracker, image_size: tuple[int, int] = DEFAULT_INPUT_SIZE, *,
                  clip_seed: int | None = PARITY_CLIP["seed"],
                  clip_tracks: int = PARITY_CLIP["num_tracks"]) -> list[OnnxPart]:
    """The encoder and window-step `OnnxPart`s of model for frames resized to image_size
    (W, H); clip_seed: generated clip for the realistic parity inputs (None: random only)."""
    model = model.eval()
    cfg = model.config
    W, H = int(image_size[0]), int(image_size[1])
    gen = torch.Generator().manual_seed(0)
    frame_inputs = [(torch.rand(T, 3, H, W, generator=gen),) for T in (2, 3)]
    step_inputs = [_random_step_inputs(model, (W, H), S, N, gen)
                   for S, N in ((cfg.window, 24), (max(cfg.window - 3, 1), 5), (1, 1))]
    if clip_seed is not None:
        clip_frames, clip_step = clip_parity_inputs(model, (W, H), clip_seed, clip_tracks)
        frame_inputs.append(clip_frames)
        step_inputs.append(clip_step)
    common = dict(input_size=[W, H], stride=cfg.stride, feature_dim=cfg.feature_dim)
    encoder = OnnxPart(
        name="encoder", module=EncoderPart(model).eval(), example_inputs=frame_inputs[0],
        input_names=["frames"], output_names=["fmaps"],
        dynamic_axes={"frames": {0: "T"}, "fmaps": {0: "T"}},
        tolerance={"fmaps": 1e-3}, parity_inputs=frame_inputs[1:],
        meta=dict(kind="tracker_encoder", normalisation="rgb_0_1", channel_order="RGB",
                  layout="TCHW", **common, output_kinds={"fmaps": "features"}))
    seq = {0: "S", 1: "N"}
    step = OnnxPart(
        name="window_step", module=WindowStepPart(model, (W, H)).eval(),
        example_inputs=step_inputs[0], input_names=list(STEP_INPUTS),
        output_names=list(STEP_OUTPUTS),
        dynamic_axes={"fmaps": {0: "S"}, "query_feat": {0: "N"}, "query_xy": {0: "N"},
                      "query_t": {0: "N"}, "coords": seq, "vis": seq, "dyn": {0: "N"},
                      "coords_out": seq, "vis_logit": seq, "dyn_logit": {0: "N"}},
        tolerance={"coords_out": 1e-2, "vis_logit": 1e-3, "dyn_logit": 1e-3},
        parity_inputs=step_inputs[1:],
        meta=dict(kind="tracker_window_step", **common, window=cfg.window,
                  window_stride=cfg.window_stride, window_init=cfg.window_init,
                  iterations=cfg.iterations, levels=cfg.levels, radius=cfg.radius,
                  query_sampling="bilinear, zeros outside, feature px = (x - (s-1)/2) / s",
                  output_kinds={"coords_out": "position_px", "vis_logit": "logit",
                                "dyn_logit": "logit"}))
    return [encoder, step]


def onnx_parts(checkpoint: str | Path) -> list[OnnxPart]:
    """The tracker's parts (encoder, window_step) for the checkpoint at 256x192 input."""
    from .predictor import load_tracker

    return tracker_parts(load_tracker(checkpoint), DEFAULT_INPUT_SIZE)
