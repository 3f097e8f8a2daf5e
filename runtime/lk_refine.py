"""Sub-pixel refinement of the network's tracks with Lucas-Kanade at the input resolution.

The DATAP tracker works at its model input (256x192 or 320x180): one model pixel is 7.5
input pixels on a 1920x1080 video, and its estimates are good to about a model pixel.
Pyramidal LK on the full-resolution frames is good to a fraction of an input pixel where
it works (texture, small motion) and fails badly where it does not (fast motion,
occlusion, repeated texture). `refine_tracks` takes the best of both: each track is
followed frame to frame by LK at the input resolution, started from the network's
estimate (shifted by the correction already found on the previous frame), and the LK
position is kept while it passes a forward-backward check (and, optionally, stays within
a gate around the network's estimate); otherwise the track falls back to the network on
that frame and LK restarts from there. LK sharpens where it works; the network carries
the track through what LK cannot follow and predicts the motion LK starts from. Frames
before a track's query frame are refined the same way backwards in time. Torch-free
(numpy + OpenCV).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .gain import compensate_frames

__all__ = ["RefineOptions", "gate_px", "refine_step", "refine_tracks"]


@dataclass(frozen=True)
class RefineOptions:
    """How far LK may move the network's estimate, and when LK is trusted."""

    #: LK's position may differ from the network's by at most this many *model* pixels;
    #: None: no limit. On 6 training clips delta_avg rose with the gate (2 px: 0.623, 8 px:
    #: 0.634, 32 px: 0.650, none: 0.658; network alone 0.608), so none is the default.
    gate_model_px: float | None = None
    #: forward-backward error (input pixels) above which LK is not trusted on a frame
    fb_threshold_px: float = 1.0
    win_size: int = 21
    #: pyramid levels above the base: small, as LK starts next to the answer
    max_level: int = 1

    def lk_params(self) -> dict:
        """Keyword arguments of cv2.calcOpticalFlowPyrLK (initial flow given)."""
        return dict(winSize=(self.win_size, self.win_size), maxLevel=self.max_level,
                    criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
                    flags=cv2.OPTFLOW_USE_INITIAL_FLOW)


def refine_step(gray_prev: np.ndarray, gray_next: np.ndarray, refined_prev: np.ndarray,
                net_prev: np.ndarray, net_next: np.ndarray, follow: np.ndarray, gate: float,
                options: RefineOptions | None = None) -> np.ndarray:
    """Positions [N, 2] on the next frame: the network's net_next [N, 2], except for the
    tracks with follow [N] set (visible on both frames), which LK moves from their refined
    positions refined_prev [N, 2], started at net_next shifted by refined_prev - net_prev,
    wherever LK passes its checks. Grey [H, W] uint8 frames; positions in their pixels."""
    opts = options or RefineOptions()
    out = np.array(net_next, np.float32, copy=True)
    idx = np.flatnonzero(follow)
    if idx.size == 0:
        return out
    prev = np.ascontiguousarray(refined_prev[idx], np.float32).reshape(-1, 1, 2)
    guess = np.ascontiguousarray(net_next[idx] + (refined_prev[idx] - net_prev[idx]),
                                 np.float32).reshape(-1, 1, 2)
    params = opts.lk_params()
    nxt, ok, _ = cv2.calcOpticalFlowPyrLK(gray_prev, gray_next, prev, guess.copy(), **params)
    back, ok_b, _ = cv2.calcOpticalFlowPyrLK(gray_next, gray_prev, nxt, prev.copy(), **params)
    nxt, back = nxt.reshape(-1, 2), back.reshape(-1, 2)
    fb = np.linalg.norm(back - prev.reshape(-1, 2), axis=1)
    keep = (ok.reshape(-1) == 1) & (ok_b.reshape(-1) == 1) & (fb < opts.fb_threshold_px)
    keep &= np.isfinite(nxt).all(axis=1)
    keep &= np.linalg.norm(nxt - net_next[idx], axis=1) <= gate
    out[idx[keep]] = nxt[keep]
    return out


def gate_px(options: RefineOptions, image_size: tuple[int, int],
            model_size: tuple[int, int]) -> float:
    """The gate in image pixels (inf without one) for images of image_size (W, H)."""
    if options.gate_model_px is None:
        return float("inf")
    return options.gate_model_px * max(image_size[0] / model_size[0],
                                       image_size[1] / model_size[1])


def _refine_forward(gray: list[np.ndarray], net: np.ndarray, visible: np.ndarray,
                    start: np.ndarray, gate: float, opts: RefineOptions) -> np.ndarray:
    """One time direction: tracks [T, N, 2] refined on frames after each start [N]."""
    out = net.copy()
    for t in range(1, len(gray)):
        out[t] = refine_step(gray[t - 1], gray[t], out[t - 1], net[t - 1], net[t],
                             (start < t) & visible[t] & visible[t - 1], gate, opts)
    return out


def refine_tracks(frames: np.ndarray | list[np.ndarray], tracks: np.ndarray,
                  visible: np.ndarray, query_frame: np.ndarray, model_size: tuple[int, int],
                  options: RefineOptions | None = None, *,
                  gain_compensation: bool = True) -> np.ndarray:
    """Refined tracks [N, T, 2] (input pixels) of tracks [N, T, 2] with visible [N, T] and
    query_frame [N], on frames [T, H, W, 3] uint8 RGB or T grey [H, W] uint8 images at the
    input resolution; model_size (w, h): the tracker's input size (the gate is in its
    pixels); gain_compensation: LK sees the frames rescaled as in `runtime.gain`.
    The query frame itself and invisible frames keep the network's positions."""
    opts = options or RefineOptions()
    tracks = np.asarray(tracks, np.float32)
    visible = np.asarray(visible, bool)
    query_frame = np.asarray(query_frame, np.int64)
    if tracks.ndim != 3 or tracks.shape[-1] != 2 or visible.shape != tracks.shape[:2]:
        raise ValueError(f"expected tracks [N, T, 2] and visible [N, T], got {tracks.shape} "
                         f"and {visible.shape}")
    gray = [f if f.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2GRAY)
            for f in frames]
    if len(gray) != tracks.shape[1]:
        raise ValueError(f"{len(gray)} frames for tracks of {tracks.shape[1]} frames")
    if gain_compensation:
        gray = compensate_frames(gray)
    H, W = gray[0].shape
    gate = gate_px(opts, (W, H), model_size)
    net = tracks.transpose(1, 0, 2)  # [T, N, 2]
    vis = visible.T
    fwd = _refine_forward(gray, net, vis, query_frame, gate, opts)
    T = len(gray)
    bwd = _refine_forward(gray[::-1], net[::-1], vis[::-1], T - 1 - query_frame, gate,
                          opts)[::-1]
    before = np.arange(T)[:, None] < query_frame[None]  # [T, N]
    out = np.where(before[..., None], bwd, fwd)
    return np.ascontiguousarray(out.transpose(1, 0, 2))
