"""The classical tracker as a `TrackerBackend`: OpenCV pyramidal Lucas-Kanade chained frame
to frame, with a forward-backward check deciding visibility.

It plugs into the same streaming scheduler as the network (`runtime.streaming`): its
"features" are the grey frames themselves, the windows' new frames are seeded by LK
(`window_init = "lk"`, done by the scheduler), and its window step only decides
visibility. It is the baseline of the benchmarks ("classical tracks") and a tracker that
needs no model files.
"""

from __future__ import annotations

import cv2
import numpy as np

from .windows import LK_PARAMS

__all__ = ["LkTracker"]

VISIBLE_LOGIT = 6.0  # what the step reports for a point that passes the check


class LkTracker:
    """`runtime.windows.TrackerBackend` for pyramidal LK at input_size (W, H).

    fb_threshold_px: a point is visible on a frame while its forward-backward error from
    the previous frame stays below this (in input_size pixels), and stays hidden after
    the first failure inside a window.
    """

    window = 8
    window_stride = 4
    window_init = "lk"

    def __init__(self, input_size: tuple[int, int] = (320, 240), fb_threshold_px: float = 1.0):
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.fb_threshold_px = float(fb_threshold_px)

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """frames [T, 3, H, W] float in [0, 1] -> grey frames [T, 1, H, W] float32 0..255."""
        rgb = np.clip(frames, 0, 1).transpose(0, 2, 3, 1) * 255.0
        gray = rgb @ np.array([0.299, 0.587, 0.114], np.float32)
        return np.round(gray)[:, None].astype(np.float32)

    def query_features(self, fmaps: np.ndarray, query_t: np.ndarray,
                       query_xy: np.ndarray) -> np.ndarray:
        """No appearance features: [N, 1] zeros."""
        return np.zeros((len(query_xy), 1), np.float32)

    def step(self, fmaps: np.ndarray, query_feat: np.ndarray, query_xy: np.ndarray,
             query_t: np.ndarray, coords: np.ndarray, vis: np.ndarray,
             dyn: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Keep the (LK-seeded) coords [S, N, 2]; visibility logits [S, N] from the
        forward-backward check between consecutive frames (once lost, a point stays
        hidden: LK does not find it again); dynamic logits [N] = 0."""
        S, N = coords.shape[:2]
        gray = [f[0].astype(np.uint8) for f in fmaps]
        ok = np.ones((S, N), bool)
        ok[0] = (vis[0] > 0.5) | (query_t >= 0)  # a track from earlier windows keeps its state
        for t in range(1, S):
            idx = np.flatnonzero(query_t < t)
            if idx.size == 0:
                continue
            p1 = np.ascontiguousarray(coords[t, idx], np.float32).reshape(-1, 1, 2)
            back, status, _ = cv2.calcOpticalFlowPyrLK(gray[t], gray[t - 1], p1, None,
                                                       **LK_PARAMS)
            err = np.linalg.norm(back.reshape(-1, 2) - coords[t - 1, idx], axis=1)
            ok[t, idx] = (status.reshape(-1) == 1) & (err < self.fb_threshold_px) & ok[t - 1, idx]
        logits = np.where(ok, VISIBLE_LOGIT, -VISIBLE_LOGIT).astype(np.float32)
        return coords.astype(np.float32), logits, np.zeros(N, np.float32)
