"""Classical motion segmentation baseline: epipolar residuals of tracks over a window.

For frame pairs (t, t + g), g in ``gaps``, a fundamental matrix is fitted robustly with
OpenCV's USAC MAGSAC++ (``cv2.USAC_MAGSAC``) to the tracks visible in both frames; each
track's Sampson distance (pixels) to it is its residual for that pair. A pair whose median
track displacement is below ``static_motion_px`` (the camera barely moves: F is
degenerate) uses the displacement minus the median displacement instead. A track's score
is the median of its residuals over the pairs it is visible in (NaN when none); it is
dynamic when the score exceeds ``threshold_px``. Torch-free (numpy + OpenCV).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["DEFAULT_GAPS", "DEFAULT_THRESHOLD_PX", "sampson_distance_px",
           "epipolar_dynamic_scores", "classify_epipolar"]

DEFAULT_GAPS = (2, 4, 8)
DEFAULT_THRESHOLD_PX = 1.0  # chosen on training clips with tracker outputs (docs/benchmarks.md)


def sampson_distance_px(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Sampson distance [P] in pixels of correspondences x1 -> x2 ([P, 2] px each) under the
    fundamental matrix F [3, 3] (x2^T F x1 = 0)."""
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], axis=1)  # [P, 3]
    h2 = np.concatenate([x2, np.ones((len(x2), 1))], axis=1)
    fx1 = h1 @ F.T  # [P, 3] = F x1
    ftx2 = h2 @ F  # [P, 3] = F^T x2
    e = np.sum(h2 * fx1, axis=1)
    denom = fx1[:, 0] ** 2 + fx1[:, 1] ** 2 + ftx2[:, 0] ** 2 + ftx2[:, 1] ** 2
    return np.sqrt(e ** 2 / np.maximum(denom, 1e-12))


def _pair_residuals(x1: np.ndarray, x2: np.ndarray, static_motion_px: float,
                    ransac_threshold_px: float) -> np.ndarray | None:
    """Residuals [P] px of one frame pair, or None if no model could be fitted."""
    disp = np.linalg.norm(x2 - x1, axis=1)
    if np.median(disp) < static_motion_px:
        flow = x2 - x1
        return np.linalg.norm(flow - np.median(flow, axis=0), axis=1)
    try:
        F, _ = cv2.findFundamentalMat(x1.astype(np.float64), x2.astype(np.float64),
                                      cv2.USAC_MAGSAC, ransac_threshold_px, 0.999, 2000)
    except cv2.error:  # USAC found no model (degenerate point sets)
        return None
    if F is None or F.shape != (3, 3):
        return None
    return sampson_distance_px(F, x1, x2)


def epipolar_dynamic_scores(tracks: np.ndarray, visible: np.ndarray,
                            image_size: tuple[int, int], *,
                            gaps: tuple[int, ...] = DEFAULT_GAPS,
                            static_motion_px: float = 0.5,
                            ransac_threshold_px: float = 1.0,
                            min_points: int = 15, seed: int = 0) -> np.ndarray:
    """Per-track score [N] (median epipolar residual in px over frame pairs; NaN if the
    track is in no usable pair) of tracks [N, T, 2] px, visible [N, T]; image_size (W, H)
    only bounds the points (tracks outside the image count as not visible)."""
    tracks = np.asarray(tracks, dtype=np.float64)
    visible = np.asarray(visible, dtype=bool)
    if tracks.ndim != 3 or tracks.shape[-1] != 2 or visible.shape != tracks.shape[:2]:
        raise ValueError(f"expected tracks [N, T, 2] and visible [N, T], got {tracks.shape} "
                         f"and {visible.shape}")
    W, H = image_size
    inside = ((tracks[..., 0] >= -0.5) & (tracks[..., 0] <= W - 0.5)
              & (tracks[..., 1] >= -0.5) & (tracks[..., 1] <= H - 0.5))
    vis = visible & np.isfinite(tracks).all(-1) & inside
    N, T = vis.shape
    cv2.setRNGSeed(seed)
    residuals: list[list[float]] = [[] for _ in range(N)]
    for g in gaps:
        for t in range(0, T - g):
            both = np.flatnonzero(vis[:, t] & vis[:, t + g])
            if both.size < min_points:
                continue
            r = _pair_residuals(tracks[both, t], tracks[both, t + g], static_motion_px,
                                ransac_threshold_px)
            if r is None:
                continue
            for i, value in zip(both, r, strict=True):
                residuals[i].append(float(value))
    return np.array([np.median(r) if r else np.nan for r in residuals])


def classify_epipolar(tracks: np.ndarray, visible: np.ndarray, image_size: tuple[int, int], *,
                      threshold_px: float = DEFAULT_THRESHOLD_PX, **kwargs) -> np.ndarray:
    """dynamic [N] bool: epipolar score > threshold_px (tracks without a score: static)."""
    scores = epipolar_dynamic_scores(tracks, visible, image_size, **kwargs)
    return np.nan_to_num(scores, nan=0.0) > threshold_px
