"""The whole dynamic scene as points: video depth aligned to the SfM reconstruction per
frame, the static part fused into one cloud, the dynamic part kept per frame.

Works at the "work" resolution the depth maps are stored at (the tracker's input size);
K is the camera scaled to it. Conventions: pixels x right / y down, pixel centres on
integers, OpenCV camera axes, `world_from_cam` camera-to-world, depth = z-depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dense_labels import dynamic_mask
from .fusion import FusionOptions, align_depth_scale_shift, clean_cloud, dynamic_points, fuse_static

__all__ = ["SceneCloud", "align_frame_depths", "dynamic_masks", "fuse_scene"]

MIN_ALIGN_POINTS = 8  # static points a frame needs for its scale and shift


@dataclass
class SceneCloud:
    """Fused points: static [M, 3] with colours [M, 3] in [0, 1]; dynamic [K, 3] with
    colours and the frame index [K] each was seen in."""

    static_points: np.ndarray
    static_colors: np.ndarray
    dynamic_points: np.ndarray
    dynamic_colors: np.ndarray
    dynamic_frame: np.ndarray

    def combined(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All points [M+K, 3], colours, and frame index [M+K] (-1 for static points)."""
        frame = np.concatenate([np.full(len(self.static_points), -1, np.int32),
                                self.dynamic_frame.astype(np.int32)])
        return (np.concatenate([self.static_points, self.dynamic_points]),
                np.concatenate([self.static_colors, self.dynamic_colors]), frame)


def _sample_nearest(depth: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """depth [h, w] at pixels xy [M, 2] (nearest pixel; NaN outside)."""
    h, w = depth.shape
    xi, yi = np.round(xy[:, 0]).astype(np.int64), np.round(xy[:, 1]).astype(np.int64)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.full(len(xy), np.nan)
    out[inside] = depth[yi[inside], xi[inside]]
    return out


def align_frame_depths(depths: np.ndarray, tracks: np.ndarray, visible: np.ndarray,
                       static_points: np.ndarray, point_ok: np.ndarray,
                       cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's depth scaled and shifted onto the SfM depth of its static points.

    depths [T, h, w] relative depth (larger = farther); tracks [N, T, 2] in the depth maps'
    pixels; visible [N, T]; static_points [N, 3] world points (NaN where none); point_ok [N]
    points to trust; cam_from_world [T, 4, 4] (NaN rows: not registered).
    Returns aligned depth [T, h, w] float32 (NaN where a frame could not be aligned or the
    result is not in front of the camera) and per frame (scale, shift, points used) [T, 3].
    """
    T = depths.shape[0]
    aligned = np.full(depths.shape, np.nan, np.float32)
    fit = np.full((T, 3), np.nan)
    for t in range(T):
        if not np.all(np.isfinite(cam_from_world[t])):
            continue
        idx = np.flatnonzero(point_ok & visible[:, t] & np.all(np.isfinite(static_points), 1))
        if idx.size < MIN_ALIGN_POINTS:
            continue
        z = static_points[idx] @ cam_from_world[t, 2, :3] + cam_from_world[t, 2, 3]
        d = _sample_nearest(depths[t], tracks[idx, t])
        ok = np.isfinite(d) & (z > 0)
        if ok.sum() < MIN_ALIGN_POINTS:
            continue
        scale, shift, inlier = align_depth_scale_shift(d[ok], z[ok])
        if not scale > 0:
            continue
        frame = scale * depths[t].astype(np.float64) + shift
        aligned[t] = np.where(frame > 0, frame, np.nan)
        fit[t] = scale, shift, int(inlier.sum())
    return aligned, fit


def dynamic_masks(tracks: np.ndarray, visible: np.ndarray, is_dynamic: np.ndarray,
                  image_size: tuple[int, int], radius_px: float) -> np.ndarray:
    """[T, h, w] bool dynamic regions from labelled tracks ([N, T, 2] in work pixels,
    visible [N, T], is_dynamic [N] bool), see `runtime.dense_labels.dynamic_mask`."""
    T = tracks.shape[1]
    return np.stack([dynamic_mask(tracks[visible[:, t], t], is_dynamic[visible[:, t]],
                                  image_size, radius_px) for t in range(T)])


def fuse_scene(frames: np.ndarray, aligned_depths: np.ndarray, dyn_masks: np.ndarray,
               K: np.ndarray, world_from_cam: np.ndarray,
               options: FusionOptions | None = None) -> SceneCloud:
    """Static TSDF cloud plus per-frame dynamic points of a reconstructed clip.

    frames [T, h, w, 3] uint8 RGB; aligned_depths [T, h, w] (NaN = none); dyn_masks
    [T, h, w] bool; K [3, 3] at the work resolution; world_from_cam [T, 4, 4].
    """
    options = options or FusionOptions()
    usable = np.isfinite(aligned_depths)
    static_pts, static_col = fuse_static(frames, np.where(usable, aligned_depths, 0.0),
                                         ~dyn_masks & usable, K, world_from_cam, options)
    finite = aligned_depths[usable]
    if len(static_pts) and finite.size:
        voxel = options.voxel_frac * float(np.median(finite))
        static_pts, static_col = clean_cloud(static_pts, static_col, voxel, options)
    dyn_pts, dyn_col, dyn_frame = dynamic_points(frames, np.where(usable, aligned_depths, 0.0),
                                                 dyn_masks & usable, K, world_from_cam,
                                                 options)
    return SceneCloud(np.asarray(static_pts, np.float64), np.asarray(static_col, np.float64),
                      dyn_pts, dyn_col, dyn_frame)
