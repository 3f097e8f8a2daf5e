"""Dense dynamic masks from labelled tracks: each pixel takes the label of its nearest
visible track (within a radius), so depth under moving things can be told apart from
the static scene without a per-pixel segmentation network.

With depth, "nearest" is measured in (x, y, log depth) with one depth_rel of relative
depth difference counting as radius_px: a background pixel beside a mover's track but
much farther away takes the label of the background tracks instead, so masks follow the
depth edges that bound most movers.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["dynamic_mask"]


def dynamic_mask(points_xy: np.ndarray, is_dynamic: np.ndarray, image_size: tuple[int, int],
                 radius_px: float, depth: np.ndarray | None = None,
                 depth_rel: float = 0.05) -> np.ndarray:
    """[H, W] bool mask of the pixels whose nearest track within radius_px is dynamic.

    points_xy: [M, 2] pixels (x, y) of the tracks visible in this frame; is_dynamic: [M]
    bool; image_size: (W, H). Pixels farther than radius_px from every track are static.
    depth: optional [H, W] depth (any scale, larger = farther; NaN / <= 0 = unknown): the
    distance then includes radius_px x |log(d_pixel / d_track)| / depth_rel, the tracks'
    depth read at their nearest pixel; pixels or tracks without depth use image distance.
    """
    w, h = image_size
    points_xy = np.asarray(points_xy, np.float64).reshape(-1, 2)
    is_dynamic = np.asarray(is_dynamic, bool).reshape(-1)
    if points_xy.shape[0] != is_dynamic.shape[0]:
        raise ValueError(f"{points_xy.shape[0]} points but {is_dynamic.shape[0]} labels")
    if depth is not None and depth.shape != (h, w):
        raise ValueError(f"depth is {depth.shape}, expected {(h, w)}")
    if not depth_rel > 0:
        raise ValueError(f"depth_rel must be positive, got {depth_rel}")
    ok = np.all(np.isfinite(points_xy), axis=1)
    points_xy, is_dynamic = points_xy[ok], is_dynamic[ok]
    if not is_dynamic.any():
        return np.zeros((h, w), bool)
    # only pixels within radius_px of a dynamic track (in the image, a lower bound of the
    # distance with depth) can take a dynamic label: the others are not queried. Boxes of
    # radius_px + 1 around the dynamic tracks hold them all (21 -> 3 ms a frame at 320x240
    # with few movers; each query is the same, so is every label)
    candidate = _near_boxes(points_xy[is_dynamic], (w, h), radius_px + 1.0)
    ys, xs = np.nonzero(candidate)
    pixels = np.column_stack([xs, ys]).astype(np.float64)
    if depth is None:
        dist, nearest = cKDTree(points_xy).query(pixels, distance_upper_bound=radius_px)
    else:
        log_d = np.log(np.where(np.isfinite(depth) & (depth > 0), depth, np.nan))
        xi = np.clip(np.round(points_xy[:, 0]).astype(np.int64), 0, w - 1)
        yi = np.clip(np.round(points_xy[:, 1]).astype(np.int64), 0, h - 1)
        track_log = log_d[yi, xi]
        k = radius_px / depth_rel  # pixels per unit of log depth
        fill = np.nanmedian(log_d) if np.isfinite(log_d).any() else 0.0
        # Unknown depth: put it at the median (small error) rather than dropping it.
        track_z = k * np.where(np.isfinite(track_log), track_log, fill)
        pixel_log = log_d[ys, xs]
        pixel_z = k * np.where(np.isfinite(pixel_log), pixel_log, fill)
        dist, nearest = cKDTree(np.column_stack([points_xy, track_z])).query(
            np.column_stack([pixels, pixel_z]), distance_upper_bound=radius_px)
    found = np.isfinite(dist)
    label = np.zeros((h, w), bool)
    label[ys[found], xs[found]] = is_dynamic[nearest[found]]
    return label


def _near_boxes(points_xy: np.ndarray, image_size: tuple[int, int], half: float) -> np.ndarray:
    """[H, W] bool: the pixels within half (per axis) of one of points_xy [M, 2] (finite)."""
    w, h = image_size
    reach = int(np.ceil(half))
    x = np.floor(points_xy[:, 0]).astype(np.int64)
    y = np.floor(points_xy[:, 1]).astype(np.int64)
    x0, x1 = np.clip(x - reach, 0, w), np.clip(x + reach + 2, 0, w)
    y0, y1 = np.clip(y - reach, 0, h), np.clip(y + reach + 2, 0, h)
    # a box per point as four corners of a 2-D difference array, summed along both axes
    diff = np.zeros((h + 1, w + 1), np.int32)
    np.add.at(diff, (y0, x0), 1)
    np.add.at(diff, (y0, x1), -1)
    np.add.at(diff, (y1, x0), -1)
    np.add.at(diff, (y1, x1), 1)
    return np.cumsum(np.cumsum(diff, axis=0), axis=1)[:h, :w] > 0
