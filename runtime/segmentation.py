"""Dynamic / static decision per track: the segmentation head in onnxruntime, windows over
long clips, and the late fusion with the tracker's own dynamic probability. Torch-free.

The rule, in one place (`fuse_dynamic`, `DYNAMIC_THRESHOLD`):

    p_dynamic = sigmoid(w_head * head_logit + w_tracker * logit(p_tracker) + bias)
    dynamic   = p_dynamic > DYNAMIC_THRESHOLD

with (w_head, w_tracker, bias) fitted by logistic regression on tracker outputs of
training clips (``python -m models.train_seg --fit-fusion``) and stored in the manifest
entry's ``meta["fusion"]``, one set with depth ("depth") and one without ("no_depth").
A track the head cannot see (fewer than 2 visible frames in every window) gets
head_logit = 0, so only the tracker term decides it; no tracker probability
(``tracker_dynamic=None``) means logit(p_tracker) = 0.

Windows: ``meta["window"]`` frames every ``meta["window_stride"]`` (the last one moved back
to end at the last frame, as the tracker's windows); a track's head logit is the mean of
its window logits weighted by its visible frames in each window. Tracks that start late
simply have no visible frames in the early windows.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from runtime.seg_features import track_features
from runtime.sessions import create_session, model_entry
from runtime.windows import window_starts

__all__ = ["DYNAMIC_THRESHOLD", "DEFAULT_FUSION", "fuse_dynamic", "seg_window_starts",
           "head_logits", "OnnxSegmenter"]

DYNAMIC_THRESHOLD = 0.5
DEFAULT_FUSION = {"w_head": 1.0, "w_tracker": 0.0, "bias": 0.0}  # head alone, uncalibrated
MIN_VISIBLE = 2


def fuse_dynamic(head_logit: np.ndarray | None, tracker_prob: np.ndarray | None,
                 params: dict) -> np.ndarray:
    """Final dynamic probability [N] from the head's logit [N] (None: 0) and the tracker's
    dynamic probability [N] (None: 0.5) with params {w_head, w_tracker, bias}."""
    if head_logit is None and tracker_prob is None:
        raise ValueError("need head_logit or tracker_prob")
    n = len(head_logit) if head_logit is not None else len(tracker_prob)
    h = np.zeros(n) if head_logit is None else np.asarray(head_logit, dtype=np.float64)
    if tracker_prob is None:
        lt = np.zeros(n)
    else:
        p = np.clip(np.asarray(tracker_prob, dtype=np.float64), 1e-4, 1 - 1e-4)
        lt = np.log(p / (1 - p))
    z = float(params["w_head"]) * h + float(params["w_tracker"]) * lt + float(params["bias"])
    return 1.0 / (1.0 + np.exp(-z))


def seg_window_starts(num_frames: int, window: int, stride: int) -> list[int]:
    """Start frames of the windows covering num_frames frames (one window if T <= window);
    `runtime.windows.window_starts`, with at least 2 frames a window (motion needs two)."""
    if window < 2:
        raise ValueError(f"need 2 <= window and 1 <= stride <= window, got {window}, {stride}")
    return window_starts(num_frames, window, stride)


def head_logits(run: Callable[[np.ndarray, np.ndarray], np.ndarray], tracks: np.ndarray,
                visible: np.ndarray, depth_at_tracks: np.ndarray | None,
                image_size: tuple[int, int], *, window: int, stride: int,
                focal_px: float | None = None) -> np.ndarray:
    """Head logits [N] over sliding windows: run(features [n, S, 10], visible [n, S] float32)
    -> [n] logits (ONNX session or torch model); tracks [N, T, 2] px, visible [N, T],
    depth_at_tracks [N, T] or None. Tracks never seen in a window with >= 2 visible frames
    get 0."""
    tracks = np.asarray(tracks, dtype=np.float32)
    visible = np.asarray(visible, dtype=bool) & np.isfinite(tracks).all(-1)
    N, T = visible.shape
    total = np.zeros(N)
    weight = np.zeros(N)
    for s in seg_window_starts(T, window, stride):
        e = min(s + window, T)
        vis = visible[:, s:e]
        count = vis.sum(1)
        idx = np.flatnonzero(count >= MIN_VISIBLE)
        if idx.size == 0:
            continue
        d = depth_at_tracks[idx, s:e] if depth_at_tracks is not None else None
        feats = track_features(tracks[idx, s:e], vis[idx], d, image_size, focal_px)
        logit = np.asarray(run(feats, vis[idx].astype(np.float32)), dtype=np.float64)
        total[idx] += logit * count[idx]
        weight[idx] += count[idx]
    return np.where(weight > 0, total / np.maximum(weight, 1), 0.0)


class OnnxSegmenter:
    """The exported segmentation head ("segmentation" in the manifest) on onnxruntime."""

    def __init__(self, model_dir: str | Path | None = None, threads: int | None = None) -> None:
        path, entry = model_entry("segmentation", model_dir)
        self.session = create_session(path, threads)
        self.meta = entry.get("meta", {})
        self.window = int(self.meta.get("window", 24))
        self.stride = int(self.meta.get("window_stride", 12))
        self.fusion = self.meta.get("fusion") or {}

    def _run(self, features: np.ndarray, visible: np.ndarray) -> np.ndarray:
        return self.session.run(["logit"], {"features": features.astype(np.float32),
                                            "visible": visible.astype(np.float32)})[0]

    def head_logits(self, tracks: np.ndarray, visible: np.ndarray,
                    depth_at_tracks: np.ndarray | None, image_size: tuple[int, int],
                    focal_px: float | None = None) -> np.ndarray:
        """The head's logits [N] (see `head_logits`)."""
        return head_logits(self._run, tracks, visible, depth_at_tracks, image_size,
                           window=self.window, stride=self.stride, focal_px=focal_px)

    def fusion_params(self, with_depth: bool) -> dict:
        """The fusion parameters for the variant with or without depth."""
        return self.fusion.get("depth" if with_depth else "no_depth", DEFAULT_FUSION)

    def predict(self, tracks: np.ndarray, visible: np.ndarray,
                depth_at_tracks: np.ndarray | None, image_size: tuple[int, int],
                tracker_dynamic: np.ndarray | None = None,
                focal_px: float | None = None) -> np.ndarray:
        """Final dynamic probability [N] of tracks [N, T, 2] px, visible [N, T],
        depth_at_tracks [N, T] or None (w/o-depth variant), image_size (W, H),
        tracker_dynamic [N] probability or None."""
        h = self.head_logits(tracks, visible, depth_at_tracks, image_size, focal_px)
        return fuse_dynamic(h, tracker_dynamic, self.fusion_params(depth_at_tracks is not None))

    def classify(self, *args, **kwargs) -> np.ndarray:
        """dynamic [N] bool = predict(...) > DYNAMIC_THRESHOLD."""
        return self.predict(*args, **kwargs) > DYNAMIC_THRESHOLD
