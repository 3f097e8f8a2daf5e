"""Dense dynamic masks from labelled tracks: each pixel takes the label of its nearest
visible track (within a radius), so depth under moving things can be told apart from
the static scene without a per-pixel segmentation network."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["dynamic_mask"]


def dynamic_mask(points_xy: np.ndarray, is_dynamic: np.ndarray, image_size: tuple[int, int],
                 radius_px: float) -> np.ndarray:
    """[H, W] bool mask of the pixels whose nearest track within radius_px is dynamic.

    points_xy: [M, 2] pixels (x, y) of the tracks visible in this frame; is_dynamic: [M]
    bool; image_size: (W, H). Pixels farther than radius_px from every track are static.
    """
    w, h = image_size
    points_xy = np.asarray(points_xy, np.float64).reshape(-1, 2)
    is_dynamic = np.asarray(is_dynamic, bool).reshape(-1)
    if points_xy.shape[0] != is_dynamic.shape[0]:
        raise ValueError(f"{points_xy.shape[0]} points but {is_dynamic.shape[0]} labels")
    ok = np.all(np.isfinite(points_xy), axis=1)
    points_xy, is_dynamic = points_xy[ok], is_dynamic[ok]
    if not is_dynamic.any():
        return np.zeros((h, w), bool)
    ys, xs = np.mgrid[0:h, 0:w]
    pixels = np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64)
    dist, nearest = cKDTree(points_xy).query(pixels, distance_upper_bound=radius_px)
    found = np.isfinite(dist)
    label = np.zeros(pixels.shape[0], bool)
    label[found] = is_dynamic[nearest[found]]
    return label.reshape(h, w)
