"""Long clips: the SfM on evenly spaced keyframes, every other frame posed by PnP.

Bundle adjustment grows faster than the number of frames (1,000 frames of 640x480 took 433 s
of SfM, 275 s of it BA, docs/benchmarks.md), while the frames between two keyframes of a
video add little geometry. So above `PipelineOptions.max_full_frames` frames the pipeline
runs on that many evenly spaced frames, each other frame is posed from the static points it
sees (OpenCV's solvePnPRansac started from the nearest keyframe's pose, then
solvePnPRefineLM on the inliers), and every static track is triangulated again with all the
poses (`sfm.pipeline.triangulate_all`). A result that is not a 3D reconstruction (rotation
only, a still camera) is not extended: the caller then runs on every frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["KeyframeOptions", "keyframe_indices", "register_by_pnp"]


@dataclass(frozen=True)
class KeyframeOptions:
    """Posing the frames between keyframes."""

    min_points: int = 12  # static points a frame must see with a pose to be posed
    max_error_px: float = 4.0  # RANSAC inlier threshold
    min_inlier_ratio: float = 0.5  # of the points it sees


def keyframe_indices(num_frames: int, count: int) -> np.ndarray:
    """`count` evenly spaced frame indices [K] of 0..num_frames-1, first and last included."""
    if count >= num_frames:
        return np.arange(num_frames)
    return np.unique(np.round(np.linspace(0, num_frames - 1, max(count, 2))).astype(np.int64))


def register_by_pnp(points: np.ndarray, xy: np.ndarray, usable: np.ndarray, K: np.ndarray,
                    k1: float, cam_from_world: np.ndarray, frames: np.ndarray,
                    options: KeyframeOptions | None = None) -> np.ndarray:
    """cam_from_world [T, 4, 4] with `frames` [F] posed from the points they see.

    points [N, 3] world points (NaN: none); xy [N, T, 2] pixels; usable [N, T] bool
    observations to use; K [3, 3] and radial k1 of the shared camera; cam_from_world
    [T, 4, 4] with the known poses (NaN rows: unknown; each frame starts from the nearest
    known one). A frame is left NaN when it sees fewer than options.min_points points or
    RANSAC keeps fewer than options.min_inlier_ratio of them.
    """
    opts = options or KeyframeOptions()
    out = cam_from_world.copy()
    known = np.flatnonzero(np.all(np.isfinite(cam_from_world.reshape(len(out), -1)), axis=1))
    has_point = np.all(np.isfinite(points), axis=1)
    dist = np.array([k1, 0.0, 0.0, 0.0])
    for t in frames:
        idx = np.flatnonzero(has_point & usable[:, t])
        if idx.size < opts.min_points or known.size == 0:
            continue
        start = cam_from_world[known[np.argmin(np.abs(known - t))]]
        rvec, _ = cv2.Rodrigues(start[:3, :3])
        tvec = start[:3, 3].reshape(3, 1).copy()
        obj = points[idx].astype(np.float64)
        img = xy[idx, t].astype(np.float64)
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, K, dist, rvec=rvec, tvec=tvec, useExtrinsicGuess=True,
            iterationsCount=100, reprojectionError=opts.max_error_px, confidence=0.999,
            flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok or inliers is None or len(inliers) < max(opts.min_points,
                                                           opts.min_inlier_ratio * idx.size):
            continue
        inl = inliers.reshape(-1)
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, dist, rvec, tvec)
        pose = np.eye(4)
        pose[:3, :3] = cv2.Rodrigues(rvec)[0]
        pose[:3, 3] = tvec.reshape(3)
        out[t] = pose
    return out
