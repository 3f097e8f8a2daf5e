"""Aligned depth maps checked against each other: a pixel's depth is kept where the depth
maps of neighbour frames put a surface at the same place, and can be moved to their mean.

The depth of one frame is a network's guess refined by a plane sweep, wrong in places by
5-40 % (eval clip 0: 9 % median); independent frames are wrong in different places. This is
the geometric-consistency step of multi-view stereo fusion (as in COLMAP's stereo fusion):
every pixel is back-projected, moved into each neighbour camera and compared with that
neighbour's depth under it. Hand-written on numpy (a few array passes per neighbour) because
Open3D has no such filter and COLMAP's needs its own dense workspace.

Conventions: pixels x right / y down, pixel centres on integers, OpenCV camera axes,
world_from_cam camera-to-world, depth = z-depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .photometric_depth import neighbour_frames, pixel_rays, posed_depth_frames

__all__ = ["ConsistencyOptions", "CheckedDepths", "neighbour_depth_ratios",
           "consistent_depth", "filter_depths_multiview"]


@dataclass(frozen=True)
class ConsistencyOptions:
    """Settings of the multi-view depth check."""

    offsets: tuple[int, ...] = (-16, -8, -4, -2, 2, 4, 8, 16)  # neighbour frames
    rel_tol: float = 0.04  # a neighbour agrees when its depth is within this x the depth
    min_agreeing: int = 2  # neighbours that must agree for a pixel to be kept
    average: bool = True  # move a kept pixel's depth to the mean of it and its agreeing
    #                       neighbours'
    tol_of: str = "depth"  # rel_tol of each pixel's own depth ("depth") or of the clip's
    #                        median depth ("median": stricter beyond it, looser before it)

    def __post_init__(self) -> None:
        if not self.offsets or 0 in self.offsets:
            raise ValueError(f"offsets must be non-empty and non-zero, got {self.offsets}")
        if not self.rel_tol > 0:
            raise ValueError(f"rel_tol must be positive, got {self.rel_tol}")
        if self.tol_of not in ("depth", "median"):
            raise ValueError(f"tol_of must be 'depth' or 'median', got {self.tol_of!r}")
        if not 0 <= self.min_agreeing <= len(self.offsets):
            raise ValueError(f"min_agreeing must be in [0, {len(self.offsets)}], got "
                             f"{self.min_agreeing}")


def neighbour_depth_ratios(depth: np.ndarray, K: np.ndarray, cam_from_world_n: np.ndarray,
                           world_from_cam: np.ndarray, depth_n: np.ndarray,
                           rays: np.ndarray | None = None) -> np.ndarray:
    """For each pixel of depth [h, w] (one frame, world_from_cam [4, 4]), the neighbour's
    depth under its projection over the depth it should have there: [h, w], 1 where the two
    frames agree exactly, NaN where the point falls outside the neighbour, behind it, or on
    no depth (depth_n [h, w], cam_from_world_n [4, 4]; nearest pixel, so that depth edges
    are not blurred into the surfaces either side). rays: `pixel_rays(K, (w, h))`."""
    h, w = depth.shape
    rays = pixel_rays(K, (w, h)) if rays is None else rays
    rel = cam_from_world_n @ world_from_cam
    cam = (rel[:3, :3] @ rays) * depth.ravel() + rel[:3, 3:4]  # [3, hw] in the neighbour
    z = cam[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(K[0, 0] * cam[0] / z + K[0, 2])
        v = np.rint(K[1, 1] * cam[1] / z + K[1, 2])
    ok = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)  # False on NaN
    ratio = np.full(h * w, np.nan)
    ratio[ok] = depth_n[v[ok].astype(np.int64), u[ok].astype(np.int64)] / z[ok]
    return ratio.reshape(h, w)


def consistent_depth(depth: np.ndarray, ratios: list[np.ndarray],
                     options: ConsistencyOptions, median: float | None = None) -> np.ndarray:
    """One frame's depth [h, w] after the check: NaN where fewer than options.min_agreeing
    of the neighbour ratios (each [h, w], see `neighbour_depth_ratios`) lie within
    options.rel_tol of 1, elsewhere (options.average) scaled by the mean of 1 and the
    agreeing ratios (not their median: values this close hardly differ, and a per-pixel
    median over the neighbours cost more than the projections)."""
    if not ratios:
        return depth.copy() if options.min_agreeing == 0 else np.full_like(depth, np.nan)
    tol = options.rel_tol
    if options.tol_of == "median":
        if median is None:
            raise ValueError("tol_of='median' needs the median depth")
        with np.errstate(invalid="ignore", divide="ignore"):
            tol = options.rel_tol * median / depth
    count = np.zeros(depth.shape)
    total = np.ones(depth.shape)  # the pixel's own depth counts as a ratio of 1
    for r in ratios:
        with np.errstate(invalid="ignore"):
            agree = np.abs(r - 1.0) <= tol  # False on NaN
        count += agree
        total += np.where(agree, r, 0.0)
    out = np.where(count >= options.min_agreeing, depth, np.nan)
    if options.average:
        out = out * (total / (count + 1))
    return out.astype(depth.dtype, copy=False)


class CheckedDepths:
    """Depth maps [T, h, w] (aligned, NaN = none) each checked against its neighbour frames'
    (`consistent_depth`) when it is read: indexing gives frame t's [h, w] float32, so the
    fusion that reads one frame at a time holds no second [T, h, w] copy (0.7 GB at 1,000
    frames of 480x360). Frames without a registered camera or depth read as they are.
    K [3, 3]; world_from_cam [T, 4, 4] (NaN: not registered); median: the clip's median
    depth (`runtime.fusion.median_depth`), needed with options.tol_of = "median"."""

    def __init__(self, depths: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
                 options: ConsistencyOptions | None = None,
                 median: float | None = None) -> None:
        self.depths, self.K, self.options = depths, K, options or ConsistencyOptions()
        self.world_from_cam = world_from_cam
        self.usable, self.cam_from_world = posed_depth_frames(depths, world_from_cam)
        self.rays = pixel_rays(K, (depths.shape[2], depths.shape[1]))
        self.median = median
        # NaN is accepted: a clip with no depth at all has none (nothing is then kept)
        if self.options.tol_of == "median" and (median is None or median <= 0):
            raise ValueError(f"tol_of='median' needs a positive median depth, got {median}")

    @property
    def shape(self) -> tuple[int, int, int]:
        """(T, h, w) of the depth maps."""
        return tuple(self.depths.shape)

    def __len__(self) -> int:
        return len(self.depths)

    def __getitem__(self, t: int) -> np.ndarray:
        depth = np.asarray(self.depths[t], np.float32)
        if not self.usable[t]:
            return depth
        near = neighbour_frames(t, self.usable, self.options.offsets)
        ratios = [neighbour_depth_ratios(depth, self.K, self.cam_from_world[n],
                                         self.world_from_cam[t], self.depths[n], self.rays)
                  for n in near]
        return consistent_depth(depth, ratios, self.options, self.median)


def filter_depths_multiview(depths: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
                            options: ConsistencyOptions | None = None,
                            median: float | None = None) -> np.ndarray:
    """Every frame of depths [T, h, w] checked against its neighbours (see `CheckedDepths`):
    a new [T, h, w] float32 array."""
    checked = CheckedDepths(depths, K, world_from_cam, options, median)
    return np.stack([checked[t] for t in range(len(checked))])
