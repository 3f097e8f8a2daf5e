"""Dense depth correction from sparse SfM depths: after a frame's depth has been scaled and
shifted onto its static SfM points, what is left at those points (the network's shape
error) is spread over the image by an edge-aware normalised convolution and divided out.

A per-frame scale and shift cannot undo a monocular network's local errors (a wall bent
by 10 %, an object pushed forward); the triangulated static points know the true depth at
a few hundred pixels of every frame. The correction is multiplicative, in log depth,
interpolated with a bilateral grid over (x, y, log depth): a point corrects the pixels
near it on the same surface, not the background behind an edge. Far from every point the
correction fades to none (a prior weight), so pixels with no evidence keep the aligned
network depth.

Conventions: pixels x right / y down, pixel centres on integers; depth = z-depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["CorrectionOptions", "correction_field", "slice_grids", "correct_depth",
           "correct_depth_with_confidence", "sample_nearest"]


@dataclass(frozen=True)
class CorrectionOptions:
    """Settings of the sparse-to-dense depth correction."""

    sigma_spacings: float = 1.0  # spatial Gaussian, in track spacings sqrt(h w / points)
    depth_sigma: float = 0.1  # edge-aware bins: Gaussian in log depth (0.1 = ~10 % depth)
    prior_points: float = 0.2  # weight of "no correction", in points at the kernel's peak
    max_abs_log: float = 0.5  # points whose log ratio exceeds this are outliers, ignored

    def __post_init__(self) -> None:
        for name in ("sigma_spacings", "depth_sigma", "prior_points", "max_abs_log"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")


def sample_nearest(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """image [h, w] at pixels xy [M, 2] (nearest pixel; NaN off the image or where xy is not
    finite)."""
    h, w = image.shape
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    finite = np.isfinite(xy).all(1)
    xi, yi = np.round(np.where(finite[:, None], xy, -1.0)).astype(np.int64).T
    inside = finite & (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.full(len(xy), np.nan)
    out[inside] = image[yi[inside], xi[inside]]
    return out


def correction_field(depth: np.ndarray, xy: np.ndarray, log_ratio: np.ndarray,
                     sigma_px: float, depth_sigma: float, prior_points: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Dense log-depth correction [h, w] from sparse log ratios, and its confidence.

    depth [h, w] positive depth (NaN / <= 0: no depth, correction 0 there); xy [M, 2] pixels
    of the sparse samples; log_ratio [M] = log(true z / depth) there. A bilateral grid:
    samples splatted into (y, x, log-depth bin) with linear weights along the bins,
    Gaussian blur of sigma_px in the image and depth_sigma in log depth, sliced at every
    pixel's own log depth; the result is sum(w r) / (sum(w) + prior), so a pixel with
    little nearby evidence keeps a correction near 0. The confidence [h, w] is
    sum(w) / (sum(w) + prior) in [0, 1): how much of the correction is evidence.
    """
    h, w = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros((h, w), np.float64)
    if not valid.any() or len(xy) == 0:
        return out, np.zeros((h, w))
    logd = np.log(np.where(valid, depth, 1.0))
    lo, hi = float(logd[valid].min()), float(logd[valid].max())
    # bins one depth_sigma apart: the blur along bins below is then a [1, 2, 1]-ish kernel
    num_bins = max(int(np.ceil((hi - lo) / depth_sigma)) + 1, 2)
    # the grid is coarse in the image too (cells of about sigma / 2): blurring a full-
    # resolution slice per bin took 60 ms a frame at 320x240
    cell = max(int(sigma_px // 2), 1)
    hc, wc = h // cell + 2, w // cell + 2
    sigma_c = sigma_px / cell
    xi = np.clip(np.round(xy[:, 0]).astype(np.int64), 0, w - 1)
    yi = np.clip(np.round(xy[:, 1]).astype(np.int64), 0, h - 1)
    pos = np.clip((logd[yi, xi] - lo) / depth_sigma, 0, num_bins - 1)
    b0 = np.minimum(np.floor(pos).astype(np.int64), num_bins - 2)
    frac = pos - b0
    xc, yc = np.round(xi / cell).astype(np.int64), np.round(yi / cell).astype(np.int64)
    num = np.zeros((num_bins, hc, wc), np.float32)
    den = np.zeros((num_bins, hc, wc), np.float32)
    for b, wb in ((b0, 1.0 - frac), (b0 + 1, frac)):
        np.add.at(num, (b, yc, xc), wb * log_ratio)
        np.add.at(den, (b, yc, xc), wb)
    # the kernel's peak value, so that prior_points is in units of "points right here"
    peak = 1.0 / (2 * np.pi * sigma_c ** 2)
    ksize = int(2 * np.ceil(3 * sigma_c) + 1)
    for grid in (num, den):
        for b in range(num_bins):
            grid[b] = cv2.GaussianBlur(grid[b], (ksize, ksize), sigma_c,
                                       borderType=cv2.BORDER_CONSTANT)
        # Gaussian of one bin along log depth (bins are depth_sigma apart)
        padded = np.pad(grid, ((1, 1), (0, 0), (0, 0)))
        grid[:] = 0.25 * padded[:-2] + 0.5 * padded[1:-1] + 0.25 * padded[2:]
    num_s, den_s = slice_grids(num, den, (logd[valid] - lo) / depth_sigma, valid, cell)
    prior = prior_points * peak * 0.5  # 0.5: the bin kernel's peak
    confidence = np.zeros((h, w))
    out[valid] = num_s / (den_s + prior)
    confidence[valid] = den_s / (den_s + prior)
    return out, confidence


def slice_grids(num: np.ndarray, den: np.ndarray, bin_pos: np.ndarray, pixels: np.ndarray,
                cell: int) -> tuple[np.ndarray, np.ndarray]:
    """The bilateral grids num, den [B, hc, wc] float32 sliced at pixels [h, w] bool:
    bilinear in the image (cv2.remap at x / cell, y / cell), linear between the two bins
    around bin_pos [M] (a pixel's fractional bin, clipped to [0, B - 1]); [M] float32 each,
    the pixels in row-major order.

    Each pixel reads its own two bins only, remapped at its own position: the same samples
    and sums as remapping every bin over the whole image (tests/runtime/
    test_depth_correction.py), without the B x h x w work (15 -> 6 ms a frame at 320x240)."""
    num_bins = num.shape[0]
    pix = np.clip(bin_pos, 0, num_bins - 1)
    p0 = np.minimum(np.floor(pix).astype(np.int64), num_bins - 2)
    pf = (pix - p0).astype(np.float32)
    ys, xs = np.nonzero(pixels)
    map_x = xs.astype(np.float32) / cell
    map_y = ys.astype(np.float32) / cell
    num_s = np.zeros(len(xs), np.float32)
    den_s = np.zeros(len(xs), np.float32)
    # int16: numpy's stable sort of 16-bit integers is a radix sort (B is the log-depth
    # range over depth_sigma, far below 32,767)
    order = np.argsort(p0.astype(np.int16), kind="stable")
    starts = np.searchsorted(p0[order], np.arange(num_bins + 1))
    for b in np.flatnonzero(starts[1:] > starts[:-1]):
        at = order[starts[b]:starts[b + 1]]
        mx, my = _as_map(map_x[at]), _as_map(map_y[at])
        w0, w1 = 1 - pf[at], pf[at]
        num_s[at] = (w0 * _remapped(num[b], mx, my, len(at))
                     + w1 * _remapped(num[b + 1], mx, my, len(at)))
        den_s[at] = (w0 * _remapped(den[b], mx, my, len(at))
                     + w1 * _remapped(den[b + 1], mx, my, len(at)))
    return num_s, den_s


_MAP_COLS = 1024  # cv2.remap takes maps of under 32,767 columns and rows


def _as_map(values: np.ndarray) -> np.ndarray:
    """values [M] float32 as a remap map [ceil(M / _MAP_COLS), _MAP_COLS] (zero padded)."""
    rows = -(-len(values) // _MAP_COLS)
    out = np.zeros(rows * _MAP_COLS, np.float32)
    out[:len(values)] = values
    return out.reshape(rows, _MAP_COLS)


def _remapped(grid: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, count: int) -> np.ndarray:
    """grid [hc, wc] float32 sampled bilinearly (cv2.remap) at the first count entries of
    the maps of `_as_map`: [count]."""
    return cv2.remap(grid, map_x, map_y, cv2.INTER_LINEAR).reshape(-1)[:count]


def correct_depth(depth: np.ndarray, xy: np.ndarray, z: np.ndarray,
                  options: CorrectionOptions | None = None) -> np.ndarray:
    """Aligned depth [h, w] corrected towards the sparse true depths z [M] at pixels
    xy [M, 2]; NaN stays NaN. Samples off the image, without depth or with a log ratio
    beyond options.max_abs_log are ignored."""
    return correct_depth_with_confidence(depth, xy, z, options)[0]


def correct_depth_with_confidence(depth: np.ndarray, xy: np.ndarray, z: np.ndarray,
                                  options: CorrectionOptions | None = None
                                  ) -> tuple[np.ndarray, np.ndarray]:
    """`correct_depth` and the correction's confidence [h, w] in [0, 1) (see
    `correction_field`; 0 where no sample reaches)."""
    options = options or CorrectionOptions()
    depth = np.asarray(depth, np.float64)
    h, w = depth.shape
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    z = np.asarray(z, np.float64).reshape(-1)
    if len(xy) != len(z):
        raise ValueError(f"xy [M, 2] and z [M] disagree: {xy.shape} and {z.shape}")
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.log(z / sample_nearest(depth, xy))
    use = np.isfinite(r) & (np.abs(r) <= options.max_abs_log)
    if not use.any():
        return depth.copy(), np.zeros((h, w))
    sigma_px = options.sigma_spacings * max(float(np.sqrt(h * w / use.sum())), 1.0)
    field, confidence = correction_field(depth, xy[use], r[use], sigma_px,
                                         options.depth_sigma, options.prior_points)
    return depth * np.exp(field), confidence
