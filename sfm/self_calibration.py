"""Focal length from two-view geometry, before any 3D: the initial guess that BA refines.

Principal point at the image centre, square pixels, one focal length f for the clip.

- Translating camera (Mendonca & Cipolla 1999): for the right K, E = K^T F K has two
  equal non-zero singular values. Each pair with parallax scores a focal by
  (s1 - s2) / s1 of its E; the clip's focal minimises the median score over pairs.
- Rotating camera: H = K R K^-1 for the right K, so K^-1 H K is a rotation; each pair
  scores a focal by (s1 - s3) / s1 of K^-1 H K normalised.

A flat score (pure translation, tiny rotations) means the focal length is not observable
from two views; `estimate_focal` then says so and returns the prior.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import minimize_scalar

from sfm.scene import TrackSet

__all__ = [
    "SelfCalibrationOptions",
    "FocalEstimate",
    "focal_costs_from_fundamentals",
    "focal_costs_from_homographies",
    "estimate_focal",
    "select_calibration_pairs",
]

logger = logging.getLogger(__name__)


@dataclass
class SelfCalibrationOptions:
    """Focal search range, pair selection and robust thresholds."""

    #: prior focal when nothing better is known, as a factor of max(width, height) (COLMAP's 1.2)
    prior_focal_factor: float = 1.2
    #: searched focal range, as factors of max(width, height)
    min_focal_factor: float = 0.25
    max_focal_factor: float = 5.0
    num_grid: int = 120
    max_pairs: int = 60
    min_covisible_tracks: int = 40
    max_points_per_pair: int = 400
    max_epipolar_error_px: float = 1.0
    #: a pair is rotation-like when a homography keeps this fraction of F's inliers
    homography_inlier_ratio: float = 0.9
    #: the median score must vary at least this much over the range to be trusted
    min_cost_contrast: float = 0.05


@dataclass
class FocalEstimate:
    """Result of `estimate_focal`.

    - focal_px: the estimate (the prior when not observable).
    - source: 'fundamental', 'homography' or 'prior'.
    - num_pairs: pairs that voted. contrast: (max - min) / max of the median score.
    """

    focal_px: float
    source: str
    num_pairs: int
    contrast: float


def _K(f: np.ndarray, cx: float, cy: float) -> np.ndarray:
    K = np.zeros(f.shape + (3, 3))
    K[..., 0, 0] = f
    K[..., 1, 1] = f
    K[..., 0, 2] = cx
    K[..., 1, 2] = cy
    K[..., 2, 2] = 1.0
    return K


def focal_costs_from_fundamentals(
    F: np.ndarray, focals: np.ndarray, cx: float, cy: float
) -> np.ndarray:
    """Mendonca-Cipolla scores (s1 - s2) / s1 of E = K^T F K.

    Args:
        F: [P, 3, 3] fundamental matrices (x2^T F x1 = 0, pixels).
        focals: [G] candidate focal lengths, pixels. cx, cy: principal point, pixels.
    Returns:
        [P, G] scores in [0, 1]; 0 means a valid essential matrix.
    """
    F = np.asarray(F, dtype=np.float64)
    if F.ndim != 3 or F.shape[1:] != (3, 3):
        raise ValueError(f"F: expected [P, 3, 3], got {list(F.shape)}")
    K = _K(np.asarray(focals, dtype=np.float64), cx, cy)  # [G, 3, 3]
    E = np.swapaxes(K, 1, 2)[None] @ F[:, None] @ K[None]  # [P, G, 3, 3]
    s = np.linalg.svd(E, compute_uv=False)
    return (s[..., 0] - s[..., 1]) / np.maximum(s[..., 0], 1e-300)


def focal_costs_from_homographies(
    H: np.ndarray, focals: np.ndarray, cx: float, cy: float
) -> np.ndarray:
    """Scores (s1 - s3) / s1 of K^-1 H K (zero for a rotation).

    Args:
        H: [P, 3, 3] homographies (x2 ~ H x1, pixels).
        focals: [G] candidate focal lengths. cx, cy: principal point.
    Returns:
        [P, G] scores in [0, 1].
    """
    H = np.asarray(H, dtype=np.float64)
    if H.ndim != 3 or H.shape[1:] != (3, 3):
        raise ValueError(f"H: expected [P, 3, 3], got {list(H.shape)}")
    K = _K(np.asarray(focals, dtype=np.float64), cx, cy)
    A = np.linalg.inv(K)[None] @ H[:, None] @ K[None]
    s = np.linalg.svd(A, compute_uv=False)
    return (s[..., 0] - s[..., 2]) / np.maximum(s[..., 0], 1e-300)


def select_calibration_pairs(
    static_visible: np.ndarray, max_pairs: int, min_covisible: int
) -> list[tuple[int, int]]:
    """Long-baseline pairs spread over the clip: for strides from T/2 down to 1, pairs
    (i, i + s) with enough co-visible tracks, at most max_pairs in all.

    Args:
        static_visible: [N, T] bool. max_pairs: cap. min_covisible: tracks in both frames.
    Returns:
        List of (frame1, frame2).
    """
    T = static_visible.shape[1]
    S = static_visible.astype(np.int32)
    chosen: list[tuple[int, int]] = []
    used: set[tuple[int, int]] = set()
    stride = max(T // 2, 1)
    while stride >= 1 and len(chosen) < max_pairs:
        counts = np.einsum("nt,nt->t", S[:, :-stride], S[:, stride:]) if stride < T else []
        ok = np.flatnonzero(np.asarray(counts) >= min_covisible)
        if ok.size:
            step = max(1, ok.size // max(1, (max_pairs - len(chosen)) // 2 + 1))
            for i in ok[::step]:
                if (i, i + stride) not in used:
                    used.add((int(i), int(i + stride)))
                    chosen.append((int(i), int(i + stride)))
                if len(chosen) >= max_pairs:
                    break
        stride //= 2
    return chosen


def _minimise(costs: np.ndarray, grid: np.ndarray) -> tuple[float, float]:
    """Focal minimising the median score over pairs, refined between grid neighbours."""
    med = np.median(costs, axis=0)
    k = int(np.argmin(med))
    contrast = float((med.max() - med.min()) / max(med.max(), 1e-300))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    return float(grid[k]), contrast if hi > lo else 0.0


def estimate_focal(
    tracks: TrackSet, static_visible: np.ndarray, options: SelfCalibrationOptions | None = None
) -> FocalEstimate:
    """Initial focal length of the clip from fundamental matrices or homographies.

    Args:
        tracks: the clip's tracks. static_visible: [N, T] bool usable observations.
        options: search range and thresholds.
    Returns:
        A FocalEstimate (source 'prior' when the focal length is not observable).
    """
    opts = options or SelfCalibrationOptions()
    W, H = tracks.width, tracks.height
    cx, cy = (W - 1) / 2.0, (H - 1) / 2.0
    size = float(max(W, H))
    prior = opts.prior_focal_factor * size
    grid = size * np.geomspace(opts.min_focal_factor, opts.max_focal_factor, opts.num_grid)
    pairs = select_calibration_pairs(static_visible, opts.max_pairs, opts.min_covisible_tracks)
    Fs, Hs = [], []
    for i, j in pairs:
        idx = np.flatnonzero(static_visible[:, i] & static_visible[:, j])
        if idx.size > opts.max_points_per_pair:
            idx = idx[np.linspace(0, idx.size - 1, opts.max_points_per_pair).astype(np.int64)]
        p1 = np.ascontiguousarray(tracks.xy[idx, i])
        p2 = np.ascontiguousarray(tracks.xy[idx, j])
        if np.median(np.linalg.norm(p1 - p2, axis=1)) < 2.0:
            continue  # no motion at all: votes for nothing
        try:
            F, fmask = cv2.findFundamentalMat(p1, p2, cv2.USAC_MAGSAC,
                                              opts.max_epipolar_error_px, 0.999, 1000)
            Hm, hmask = cv2.findHomography(p1, p2, cv2.USAC_MAGSAC,
                                           2.0 * opts.max_epipolar_error_px, maxIters=1000,
                                           confidence=0.999)
        except cv2.error:  # USAC asserts when it finds no model (degenerate point sets)
            continue
        n_f = int(fmask.sum()) if fmask is not None else 0
        n_h = int(hmask.sum()) if hmask is not None else 0
        if Hm is not None and n_h >= opts.homography_inlier_ratio * max(n_f, 1):
            Hs.append(Hm / np.cbrt(np.linalg.det(Hm)))
        elif F is not None and F.shape == (3, 3) and n_f >= 15:
            Fs.append(F / np.linalg.norm(F))
    logger.info("self-calibration: %d pairs with parallax, %d rotation-like", len(Fs), len(Hs))
    estimate = FocalEstimate(prior, "prior", 0, 0.0)
    if len(Fs) >= 3 and len(Fs) >= len(Hs) / 4:
        costs = focal_costs_from_fundamentals(np.stack(Fs), grid, cx, cy)
        source = "fundamental"
        fun = focal_costs_from_fundamentals
        mats = np.stack(Fs)
    elif len(Hs) >= 3:
        costs = focal_costs_from_homographies(np.stack(Hs), grid, cx, cy)
        source = "homography"
        fun = focal_costs_from_homographies
        mats = np.stack(Hs)
    else:
        return estimate
    f0, contrast = _minimise(costs, grid)
    if contrast < opts.min_cost_contrast:
        return FocalEstimate(prior, "prior", len(mats), contrast)
    k = int(np.argmin(np.abs(grid - f0)))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    res = minimize_scalar(lambda f: float(np.median(fun(mats, np.array([f]), cx, cy))),
                          bounds=(lo, hi), method="bounded", options={"xatol": 1e-3 * f0})
    focal = float(res.x) if res.success else f0
    logger.info("self-calibration: f = %.1f px from %d %s pairs (contrast %.2f)", focal,
                len(mats), source, contrast)
    return FocalEstimate(focal, source, len(mats), contrast)
