"""Loading the tracker and running it through `runtime.windows.track_video` with torch."""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np
import torch

from runtime.windows import TrackResult, track_video

from .checkpoint_io import dataclass_from_dict, load_weights, save_weights
from .tracker import DatapTracker, TrackerConfig

__all__ = ["DEFAULT_CHECKPOINT", "TorchBackend", "load_tracker", "save_tracker", "predict_tracks",
           "checkpoint_tag"]

log = logging.getLogger(__name__)

DEFAULT_CHECKPOINT = Path(__file__).parent / "checkpoints" / "datap_tracker.pt"


def checkpoint_tag(path: str | Path = DEFAULT_CHECKPOINT) -> str:
    """A short content hash of a checkpoint file, for cache names that must change with it."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:10]


def save_tracker(model: DatapTracker, path: str | Path, **extra) -> None:
    """Write the weights and config (no optimizer) to path."""
    save_weights(model, path, **extra)


def config_from_dict(data: dict) -> TrackerConfig:
    """A TrackerConfig from a dict (unknown keys ignored, lists made tuples)."""
    return dataclass_from_dict(TrackerConfig, data)


def load_tracker(path: str | Path = DEFAULT_CHECKPOINT) -> DatapTracker:
    """The tracker saved at path (a `save_tracker` file or a training checkpoint), in eval mode."""
    return load_weights(path, DatapTracker, TrackerConfig)


class TorchBackend:
    """`runtime.windows.TrackerBackend` on a torch `DatapTracker` (no grad; on the model's
    device, numpy in and out)."""

    def __init__(self, model: DatapTracker, input_size: tuple[int, int] = (256, 192),
                 encode_batch: int = 8) -> None:
        self.model = model.eval()
        self.device = next(model.parameters()).device
        self.window = model.config.window
        self.window_stride = model.config.window_stride
        self.window_init = model.config.window_init
        self.input_size = tuple(input_size)
        self.encode_batch = encode_batch

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(self.device)

    @torch.inference_mode()
    def encode(self, frames: np.ndarray) -> np.ndarray:
        """frames [T, 3, H, W] float32 in [0, 1] -> [T, C, H/4, W/4]."""
        n = self.encode_batch
        out = [self.model.encoder(self._tensor(frames[i:i + n]))
               for i in range(0, frames.shape[0], n)]
        return torch.cat(out).cpu().numpy()

    @torch.inference_mode()
    def query_features(self, fmaps: np.ndarray, query_t: np.ndarray,
                       query_xy: np.ndarray) -> np.ndarray:
        """fmaps [T, C, h, w], query_t [N], query_xy [N, 2] -> [N, C]."""
        f = self.model.query_features(self._tensor(fmaps)[None],
                                      self._tensor(query_t.astype(np.int64))[None],
                                      self._tensor(query_xy.astype(np.float32))[None])
        return f[0].cpu().numpy()

    @torch.inference_mode()
    def step(self, fmaps, query_feat, query_xy, query_t, coords, vis, dyn):
        """One window (see `TrackerBackend.step`)."""
        W, H = self.input_size
        t = [self._tensor(a)[None] for a in
             (fmaps, query_feat, query_xy.astype(np.float32), query_t.astype(np.int64),
              coords.astype(np.float32), vis.astype(np.float32), dyn.astype(np.float32))]
        c, v, d = self.model.step(*t, (W, H))
        return c[-1, 0].cpu().numpy(), v[0].cpu().numpy(), d[0].cpu().numpy()


def predict_tracks(frames: np.ndarray, queries: np.ndarray, model: DatapTracker | None = None,
                   *, input_size: tuple[int, int] = (256, 192), backward: bool = True,
                   num_threads: int | None = None) -> TrackResult:
    """Track queries [N, 3] (t, x, y input px) through frames [T, H, W, 3] uint8 RGB with the
    torch model (default: the committed checkpoint); see `models.windows.track_video`."""
    if num_threads:
        torch.set_num_threads(num_threads)
    model = model if model is not None else load_tracker()
    return track_video(frames, queries, TorchBackend(model, input_size), backward=backward)
