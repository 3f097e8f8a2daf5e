"""The picture a person looks at first: a frame with its tracks coloured static or
dynamic, beside the camera trajectory seen from above (OpenCV drawing, no matplotlib)."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["STATIC_RGB", "DYNAMIC_RGB", "draw_tracks", "draw_trajectory_top_view",
           "preview_image"]

STATIC_RGB = (40, 220, 60)
DYNAMIC_RGB = (240, 50, 40)


def draw_tracks(frame: np.ndarray, points: np.ndarray, dynamic_prob: np.ndarray,
                radius_px: int = 2) -> np.ndarray:
    """Frame [H, W, 3] uint8 RGB with points [N, 2] (pixels, x then y) drawn green
    (static) to red (dynamic) by dynamic_prob [N] in [0, 1]; NaN points are skipped."""
    out = frame.copy()
    ok = np.all(np.isfinite(points), axis=1)
    static, dynamic = np.array(STATIC_RGB, float), np.array(DYNAMIC_RGB, float)
    for (x, y), p in zip(points[ok], np.clip(dynamic_prob[ok], 0, 1), strict=True):
        colour = tuple(int(c) for c in (1 - p) * static + p * dynamic)
        cv2.circle(out, (int(round(x)), int(round(y))), radius_px, colour, -1, cv2.LINE_AA)
    return out


def draw_trajectory_top_view(world_from_cam: np.ndarray, size_px: int,
                             points_world: np.ndarray | None = None,
                             warning: str | None = None) -> np.ndarray:
    """Top view [S, S, 3] uint8 RGB of camera centres (world x right, z up the picture,
    OpenCV world with y down) from poses [T, 4, 4] (NaN rows = not registered), with
    optional static points [M, 3] in grey and a warning line in red at the bottom. Start
    is a circle, end a square."""
    canvas = np.full((size_px, size_px, 3), 250, np.uint8)
    centres = world_from_cam[:, :3, 3]
    valid = np.all(np.isfinite(centres), axis=1)
    if valid.sum() == 0:
        cv2.putText(canvas, "no registered frames", (10, size_px // 2),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (120, 0, 0), 1, cv2.LINE_AA)
        return canvas
    xz = centres[valid][:, [0, 2]]
    cloud = None
    if points_world is not None and len(points_world):
        cloud = points_world[np.all(np.isfinite(points_world), axis=1)][:, [0, 2]]
    # Frame the trajectory plus the bulk of the points (robust to far outliers).
    frame_pts = xz if cloud is None or not len(cloud) else np.vstack(
        [xz, np.percentile(cloud, [5, 95], axis=0)])
    lo, hi = frame_pts.min(0), frame_pts.max(0)
    span = max(float((hi - lo).max()), 1e-6)
    margin = 0.1 * size_px
    scale = (size_px - 2 * margin) / span
    centre = (lo + hi) / 2

    def to_px(p: np.ndarray) -> np.ndarray:
        q = (p - centre) * scale
        return np.column_stack([size_px / 2 + q[:, 0], size_px / 2 - q[:, 1]]).astype(np.int32)

    if cloud is not None:
        for x, y in to_px(cloud):
            if 0 <= x < size_px and 0 <= y < size_px:
                canvas[y, x] = (170, 170, 170)
    path = to_px(xz)
    cv2.polylines(canvas, [path.reshape(-1, 1, 2)], False, (30, 90, 200), 2, cv2.LINE_AA)
    cv2.circle(canvas, tuple(int(v) for v in path[0]), 5, (0, 150, 0), -1, cv2.LINE_AA)
    cv2.rectangle(canvas, tuple(int(v) - 4 for v in path[-1]),
                  tuple(int(v) + 4 for v in path[-1]), (200, 0, 0), -1)
    label = f"{int(valid.sum())}/{len(valid)} frames registered, top view (x, z)"
    cv2.putText(canvas, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    if warning:
        cv2.putText(canvas, warning, (6, size_px - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (200, 0, 0), 1, cv2.LINE_AA)
    return canvas


def preview_image(frame: np.ndarray, points: np.ndarray, dynamic_prob: np.ndarray,
                  world_from_cam: np.ndarray, points_world: np.ndarray | None = None,
                  warning: str | None = None) -> np.ndarray:
    """Tracks on a frame [H, W, 3] beside the top view (with an optional warning), same
    height: [H, W + H, 3] RGB."""
    left = draw_tracks(frame, points, dynamic_prob)
    right = draw_trajectory_top_view(world_from_cam, frame.shape[0], points_world, warning)
    return np.concatenate([left, right], axis=1)
