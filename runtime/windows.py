"""Sliding-window scheduling of the tracker, and `track_video`, the numpy predictor (torch-free).

Windows of S frames start every `window_stride` frames (the last one is moved back so it
ends at the last frame); consecutive windows overlap by S - window_stride frames. A new
window starts from the previous window's estimates: overlapping frames keep them, new
frames copy the last estimated frame, or, with ``window_init="lk"`` (`TrackerConfig`), are
seeded by OpenCV pyramidal LK chained from it (`lk_seed`; the network then refines LK
tracks). A track enters the first window that contains its query frame, initialised at
its query position (LK-seeded after it); frames of a window before the query frame are
not updated. The merge rule (`merge_window`) is written with indexing
and ``where`` only, so the same function serves torch (training, `models.windows`) and
numpy (inference).

The predictor `track_video` takes any object with the `TrackerBackend` methods, so the
torch model (`models.predictor.TorchBackend`) and the onnxruntime sessions
(`runtime.sessions.OnnxTracker`) share this loop. Never imports torch.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np

from .lk_refine import RefineOptions, refine_tracks

__all__ = ["INIT_MODES", "lk_seed", "to_gray", "window_starts", "merge_window",
           "TrackerBackend", "TrackResult", "track_video", "image_to_model", "model_to_image"]

log = logging.getLogger(__name__)


def window_starts(num_frames: int, window: int, stride: int) -> list[int]:
    """Start frames of the windows covering num_frames frames (one window if T <= S)."""
    if window < 1 or stride < 1 or stride > window:
        raise ValueError(f"need 1 <= stride <= window, got window={window}, stride={stride}")
    if num_frames <= window:
        return [0]
    starts = list(range(0, num_frames - window + 1, stride))
    if starts[-1] + window < num_frames:
        starts.append(num_frames - window)
    return starts


def merge_window(coords: Any, vis: Any, new_coords: Any, new_vis: Any, started: Any,
                 start: int, end: int) -> tuple[Any, Any]:
    """Write a window's estimates into the clip state and carry them forward.

    coords [B, T, N, 2], vis [B, T, N] (numpy or torch; modified and returned);
    new_coords [B, S, N, 2], new_vis [B, S, N] for frames start..end-1; started [B, S, N] 0/1 float.
    Frames where a track has started take the new values; frames after `end` take the last
    new frame's values for tracks that have started by then.
    """
    m = started[..., None]  # [B, S, N, 1]
    coords[:, start:end] = new_coords * m + coords[:, start:end] * (1 - m)
    vis[:, start:end] = new_vis * started + vis[:, start:end] * (1 - started)
    if end < coords.shape[1]:
        last = started[:, -1:]  # [B, 1, N] tracks started by the window's last frame
        m_last = last[..., None]  # [B, 1, N, 1]
        coords[:, end:] = new_coords[:, -1:] * m_last + coords[:, end:] * (1 - m_last)
        vis[:, end:] = new_vis[:, -1:] * last + vis[:, end:] * (1 - last)
    return coords, vis


class TrackerBackend(Protocol):
    """The three network calls `track_video` needs, on numpy arrays (batch size 1)."""

    window: int
    window_stride: int
    window_init: str  # one of INIT_MODES
    input_size: tuple[int, int]  # (W, H) the frames are resized to

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """frames [T, 3, H, W] float32 in [0, 1] -> features [T, C, h, w]."""

    def query_features(self, fmaps: np.ndarray, query_t: np.ndarray,
                       query_xy: np.ndarray) -> np.ndarray:
        """fmaps [T', C, h, w], query_t [N] int (indexing T'), query_xy [N, 2] -> [N, C]."""

    def step(self, fmaps: np.ndarray, query_feat: np.ndarray, query_xy: np.ndarray,
             query_t: np.ndarray, coords: np.ndarray, vis: np.ndarray,
             dyn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One window, B = 1 dropped: fmaps [S, C, h, w], query_feat [N, C], query_xy [N, 2],
        query_t [N], coords [S, N, 2], vis [S, N], dyn [N] -> coords [S, N, 2] (last pass),
        visibility logits [S, N], dynamic logits [N]."""


@dataclass
class TrackResult:
    """Output of `track_video` (T frames, N queries), in the input video's pixels."""

    tracks: np.ndarray  # [N, T, 2] float32, x then y
    visible: np.ndarray  # [N, T] bool
    visibility: np.ndarray  # [N, T] float32 probability
    dynamic: np.ndarray  # [N] float32 probability that the point moves in the world


def image_to_model(xy: np.ndarray, image_size: tuple[int, int],
                   model_size: tuple[int, int]) -> np.ndarray:
    """Pixel coordinates [..., 2] of an image of image_size (W, H) into one resized to
    model_size, OpenCV pixel centres (x' = (x + 0.5) * W' / W - 0.5)."""
    scale = np.asarray(model_size, np.float64) / np.asarray(image_size, np.float64)
    return ((np.asarray(xy, np.float64) + 0.5) * scale - 0.5).astype(np.float32)


def model_to_image(xy: np.ndarray, image_size: tuple[int, int],
                   model_size: tuple[int, int]) -> np.ndarray:
    """Inverse of `image_to_model`."""
    return image_to_model(xy, model_size, image_size)


INIT_MODES = ("copy", "lk")
LK_PARAMS = dict(winSize=(21, 21), maxLevel=2,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))


def lk_seed(gray: list[np.ndarray], coords: np.ndarray, query_t: np.ndarray, first: int,
            end: int) -> None:
    """Seed frames first..end-1 by LK flow, in place: for each frame t, tracks whose query
    frame is before t move from coords[t-1] by pyramidal LK between gray[t-1] and gray[t]
    (kept where LK fails). gray: T uint8 [H, W] frames; coords [T, N, 2]; query_t [N]."""
    for t in range(max(first, 1), end):
        idx = np.flatnonzero(query_t < t)
        if idx.size == 0:
            continue
        pos = np.ascontiguousarray(coords[t - 1, idx], dtype=np.float32).reshape(-1, 1, 2)
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(gray[t - 1], gray[t], pos, None, **LK_PARAMS)
        ok = status.reshape(-1) == 1
        coords[t, idx] = np.where(ok[:, None], nxt.reshape(-1, 2), pos.reshape(-1, 2))


def to_gray(frames: np.ndarray) -> list[np.ndarray]:
    """[T, H, W, 3] uint8 RGB, or [T, 3, H, W] float in [0, 1] -> T uint8 [H, W] grey frames."""
    if frames.dtype != np.uint8:
        frames = (np.clip(frames, 0, 1) * 255 + 0.5).astype(np.uint8).transpose(0, 2, 3, 1)
    return [cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY) for f in frames]


def _forward_pass(backend: TrackerBackend, fmaps: np.ndarray, query_t: np.ndarray,
                  query_xy: np.ndarray, gray: list[np.ndarray] | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Windows over fmaps [T, C, h, w] for queries query_t [N], query_xy [N, 2] (model px).
    gray: model-size grey frames; when given, the frames a window adds are seeded by
    LK flow (`lk_seed`) from the last estimated frame instead of copying it.
    Returns coords [T, N, 2], visibility probabilities [T, N], dynamic logits [N]."""
    T, N = fmaps.shape[0], query_t.shape[0]
    coords = np.repeat(query_xy[None].astype(np.float32), T, axis=0)  # [T, N, 2]
    vis = np.ones((T, N), np.float32)  # [T, N]
    dyn = np.full(N, 0.5, np.float32)
    dyn_sum = np.zeros(N, np.float32)
    dyn_cnt = np.zeros(N, np.float32)
    query_feat = np.zeros((N, fmaps.shape[1]), np.float32)
    have_feat = np.zeros(N, bool)
    done = 0  # frames [0, done) hold window estimates
    for start in window_starts(T, backend.window, backend.window_stride):
        end = min(start + backend.window, T)
        active = np.flatnonzero(query_t < end)
        if active.size == 0:
            continue
        if gray is not None and end > done:
            lk_seed(gray, coords, query_t, done, end)
        new = active[~have_feat[active]]
        if new.size:  # sample query features once, when a track first enters a window
            query_feat[new] = backend.query_features(fmaps, query_t[new], query_xy[new])
            have_feat[new] = True
        q_rel = query_t[active] - start
        c, v_logit, d_logit = backend.step(
            fmaps[start:end], query_feat[active], query_xy[active], q_rel,
            coords[start:end, active], vis[start:end, active], dyn[active])
        started = (np.arange(end - start)[:, None] >= q_rel[None]).astype(np.float32)  # [S, n]
        sub_c, sub_v = coords[None][:, :, active], vis[None][:, :, active]
        sub_c, sub_v = merge_window(sub_c, sub_v, c[None], 1 / (1 + np.exp(-v_logit[None])),
                                    started[None], start, end)
        coords[:, active], vis[:, active] = sub_c[0], sub_v[0]
        dyn[active] = 1 / (1 + np.exp(-d_logit))
        dyn_sum[active] += d_logit
        dyn_cnt[active] += 1
        done = end
    return coords, vis, dyn_sum / np.maximum(dyn_cnt, 1)


def track_video(frames: np.ndarray, queries: np.ndarray, backend: TrackerBackend, *,
                backward: bool = True, visibility_threshold: float = 0.5,
                init: str | None = None, refine: RefineOptions | None = None) -> TrackResult:
    """Track query points through a video.

    frames: [T, H, W, 3] uint8 RGB; queries: [N, 3] float (t, x, y), t the query frame and
    (x, y) input-image pixels (OpenCV pixel centres). Frames are resized to
    backend.input_size. backward: also track from each query back to frame 0 (a second pass
    on the reversed video, only for queries with t > 0); otherwise frames before the query
    hold the query position and are marked not visible. init: how a window's new frames
    start, "copy" (the last estimate) or "lk" (LK flow from it); None: backend.window_init,
    the mode the model was trained with. refine: sharpen the positions by LK at the input
    resolution (`runtime.lk_refine`); None: the network's positions.
    Returns a `TrackResult` in input-image pixels.
    """
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames: expected [T, H, W, 3], got {frames.shape}")
    if queries.ndim != 2 or queries.shape[1] != 3:
        raise ValueError(f"queries: expected [N, 3] (t, x, y), got {queries.shape}")
    init = init or getattr(backend, "window_init", "copy")
    if init not in INIT_MODES:
        raise ValueError(f"init must be one of {INIT_MODES}, got {init!r}")
    T, H, W = frames.shape[:3]
    query_t = np.round(queries[:, 0]).astype(np.int64)
    if query_t.size and (query_t.min() < 0 or query_t.max() >= T):
        raise ValueError(f"query frames must lie in [0, {T})")
    size = tuple(backend.input_size)
    resized = np.stack([cv2.resize(f, size, interpolation=cv2.INTER_AREA)
                        if (W, H) != size else f for f in frames])
    x = resized.astype(np.float32).transpose(0, 3, 1, 2) / 255.0  # [T, 3, h, w]
    fmaps = backend.encode(x)  # [T, C, h/4, w/4]
    qxy = image_to_model(queries[:, 1:3], (W, H), size)  # [N, 2]
    gray = to_gray(resized) if init == "lk" else None
    coords, vis, dyn_logit = _forward_pass(backend, fmaps, query_t, qxy, gray)
    before = np.arange(T)[:, None] < query_t[None]  # [T, N]
    if backward and np.any(query_t > 0):
        back = np.flatnonzero(query_t > 0)
        c_b, v_b, d_b = _forward_pass(backend, np.ascontiguousarray(fmaps[::-1]),
                                      T - 1 - query_t[back], qxy[back],
                                      None if gray is None else gray[::-1])
        c_b, v_b = c_b[::-1], v_b[::-1]  # back to forward time
        sel = before[:, back]
        coords[:, back] = np.where(sel[..., None], c_b, coords[:, back])
        vis[:, back] = np.where(sel, v_b, vis[:, back])
        dyn_logit[back] = 0.5 * (dyn_logit[back] + d_b)
    elif not backward:
        vis = np.where(before, 0.0, vis)
    tracks = model_to_image(coords, (W, H), size).transpose(1, 0, 2)  # [N, T, 2]
    visibility = vis.T.astype(np.float32)  # [N, T]
    visible = visibility > visibility_threshold
    idx = np.arange(query_t.size)
    visible[idx, query_t] = True
    tracks[idx, query_t] = queries[:, 1:3]
    if refine is not None:
        tracks = refine_tracks(frames, tracks, visible, query_t, size, refine)
    dynamic = (1 / (1 + np.exp(-dyn_logit))).astype(np.float32)
    return TrackResult(tracks=tracks.astype(np.float32), visible=visible,
                       visibility=visibility, dynamic=dynamic)
