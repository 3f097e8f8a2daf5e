"""Per-track, per-frame input features of the motion-segmentation head (numpy, torch-free).

Layout of the 10 channels of `track_features` (``FEATURE_LAYOUT``), for track n at frame t:

- 0-1 ``u, v``: the 2D position normalised to [-1, 1] (pixel centres: x = 0 -> -1,
  x = W - 1 -> +1; the same for y).
- 2-4 ``X, Y, Z``: the point back-projected with a pinhole camera, principal point at the
  image centre and focal ``focal_px`` (unknown at this stage of the pipeline: by default
  the nominal ``NOMINAL_FOCAL_FACTOR * max(W, H)``, i.e. a 53 degree field of view along
  the longer side), from the depth normalised per frame: ``Z = d / max_n d`` over the
  tracks visible at t, so Z is in (0, 1]; ``X = (x - cx) / f * Z``, ``Y = (y - cy) / f * Z``.
- 5-6 ``du, dv``: 2D motion since the previous frame, ``(x_t - x_{t-1}) / max(W, H)``
  times ``MOTION_SCALE``.
- 7-9 ``dX, dY, dZ``: scene flow in the camera frame since the previous frame,
  ``P_t - P_{t-1}`` times ``MOTION_SCALE``.

Motion channels are zero at the first frame and wherever the track is not visible at t or
t - 1; all channels are zero where the track is not visible at t (the head masks those
frames). With ``depth_at_tracks=None`` channels 2-4 and 7-9 are zero: the head's
"without depth" variant. Convention: scene flow is in each frame's camera axes (camera
poses are not known before SfM), so a static point under a moving camera has non-zero
flow that is common to all static points; the head compares tracks to separate the two.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FEATURE_LAYOUT", "NUM_FEATURES", "NOMINAL_FOCAL_FACTOR", "MOTION_SCALE",
           "nominal_focal_px", "sample_depth", "track_features"]

FEATURE_LAYOUT = ("u", "v", "X", "Y", "Z", "du", "dv", "dX", "dY", "dZ")
NUM_FEATURES = len(FEATURE_LAYOUT)
NOMINAL_FOCAL_FACTOR = 1.0  # nominal focal = factor * max(W, H) pixels
MOTION_SCALE = 10.0  # per-frame motions are small; scale them to about unit size


def nominal_focal_px(image_size: tuple[int, int]) -> float:
    """The nominal focal in pixels for image_size (W, H) when the true one is unknown."""
    return NOMINAL_FOCAL_FACTOR * float(max(image_size))


def sample_depth(depth: np.ndarray, tracks: np.ndarray) -> np.ndarray:
    """Depth at the tracks' positions: depth [T, H, W], tracks [N, T, 2] pixels (x, y) ->
    [N, T] float32, bilinear at OpenCV pixel centres, positions clamped into the image
    (NaN positions give NaN)."""
    depth = np.asarray(depth, dtype=np.float32)
    tracks = np.asarray(tracks, dtype=np.float32)
    if depth.ndim != 3 or tracks.ndim != 3 or tracks.shape[-1] != 2:
        raise ValueError(f"expected depth [T, H, W] and tracks [N, T, 2], got {depth.shape} "
                         f"and {tracks.shape}")
    if tracks.shape[1] != depth.shape[0]:
        raise ValueError(f"tracks have {tracks.shape[1]} frames, depth {depth.shape[0]}")
    T, H, W = depth.shape
    bad = ~np.isfinite(tracks).all(-1)  # [N, T]
    x = np.clip(np.nan_to_num(tracks[..., 0]), 0, W - 1)
    y = np.clip(np.nan_to_num(tracks[..., 1]), 0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), W - 2) if W > 1 else np.zeros_like(x, int)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2) if H > 1 else np.zeros_like(y, int)
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    ax, ay = x - x0, y - y0
    t = np.broadcast_to(np.arange(T)[None, :], x.shape)
    out = ((1 - ax) * (1 - ay) * depth[t, y0, x0] + ax * (1 - ay) * depth[t, y0, x1]
           + (1 - ax) * ay * depth[t, y1, x0] + ax * ay * depth[t, y1, x1])
    out = out.astype(np.float32)
    out[bad] = np.nan
    return out


def track_features(tracks: np.ndarray, visible: np.ndarray, depth_at_tracks: np.ndarray | None,
                   image_size: tuple[int, int], focal_px: float | None = None) -> np.ndarray:
    """Features [N, T, 10] float32 (layout in the module docstring) of tracks [N, T, 2] pixels
    (x, y), visible [N, T] bool, depth_at_tracks [N, T] (larger = farther, any positive scale)
    or None, image_size (W, H); focal_px None: `nominal_focal_px`."""
    tracks = np.asarray(tracks, dtype=np.float64)
    visible = np.asarray(visible, dtype=bool)
    if tracks.ndim != 3 or tracks.shape[-1] != 2 or visible.shape != tracks.shape[:2]:
        raise ValueError(f"expected tracks [N, T, 2] and visible [N, T], got {tracks.shape} "
                         f"and {visible.shape}")
    W, H = (float(s) for s in image_size)
    N, T = visible.shape
    vis = visible & np.isfinite(tracks).all(-1)
    xy = np.where(vis[..., None], tracks, 0.0)
    f = float(focal_px) if focal_px else nominal_focal_px((W, H))
    cx, cy = (W - 1) / 2, (H - 1) / 2
    out = np.zeros((N, T, NUM_FEATURES), np.float64)
    out[..., 0] = (xy[..., 0] - cx) / max(cx, 0.5)
    out[..., 1] = (xy[..., 1] - cy) / max(cy, 0.5)
    pair = np.zeros((N, T), bool)
    pair[:, 1:] = vis[:, 1:] & vis[:, :-1]
    motion = np.zeros((N, T, 2))
    motion[:, 1:] = xy[:, 1:] - xy[:, :-1]
    out[..., 5:7] = motion / max(W, H) * MOTION_SCALE
    if depth_at_tracks is not None:
        depth = np.asarray(depth_at_tracks, dtype=np.float64)
        if depth.shape != (N, T):
            raise ValueError(f"depth_at_tracks must be [N, T] = {(N, T)}, got {depth.shape}")
        good = vis & np.isfinite(depth) & (depth > 0)
        vis_d = good
        d = np.where(good, depth, 0.0)
        scale = d.max(0)  # [T] the farthest visible track of each frame
        z = np.where(good, d / np.where(scale > 0, scale, 1.0)[None, :], 0.0)
        out[..., 2] = (xy[..., 0] - cx) / f * z
        out[..., 3] = (xy[..., 1] - cy) / f * z
        out[..., 4] = z
        pair_d = np.zeros((N, T), bool)
        pair_d[:, 1:] = vis_d[:, 1:] & vis_d[:, :-1]
        flow = np.zeros((N, T, 3))
        flow[:, 1:] = out[:, 1:, 2:5] - out[:, :-1, 2:5]
        out[..., 7:10] = np.where(pair_d[..., None], flow, 0.0) * MOTION_SCALE
        out[..., 2:5] = np.where(vis_d[..., None], out[..., 2:5], 0.0)
    out[..., 5:7] = np.where(pair[..., None], out[..., 5:7], 0.0)
    out = np.where(vis[..., None], out, 0.0)
    return out.astype(np.float32)
