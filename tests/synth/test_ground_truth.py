"""The generator's ground truth agrees with its own images and geometry."""

import cv2
import numpy as np


def _cam_points(clip, track_idx, frame_idx):
    """Camera-frame coordinates [M, 3] of tracks' 3D points at the given frames."""
    world = clip.points_world[track_idx, frame_idx].astype(np.float64)
    pose = clip.world_from_cam[frame_idx]
    return np.einsum("mji,mj->mi", pose[:, :3, :3], world - pose[:, :3, 3])


def _bilinear(image, xy):
    maps = xy.astype(np.float32)
    return cv2.remap(image.astype(np.float32), maps[:, :1], maps[:, 1:], cv2.INTER_LINEAR)[:, 0]


def test_tracks_are_projections_of_their_3d_points(small_clip):
    n, t = small_clip.tracks.shape[:2]
    ii, tt = np.meshgrid(np.arange(n), np.arange(t), indexing="ij")
    cam = _cam_points(small_clip, ii.ravel(), tt.ravel())
    front = cam[:, 2] > 0.05
    proj = (small_clip.K @ cam[front].T).T
    proj = proj[:, :2] / proj[:, 2:]
    np.testing.assert_allclose(proj, small_clip.tracks.reshape(-1, 2)[front], atol=2e-3)
    assert np.all(np.isfinite(small_clip.tracks.reshape(-1, 2)[front]))


def test_tracks_visible_at_their_query_frame(small_clip):
    n = len(small_clip.tracks)
    assert small_clip.visible[np.arange(n), small_clip.query_frame].all()
    assert 0.15 < small_clip.dynamic.mean() < 0.5
    assert 0.3 < small_clip.visible.mean() < 1.0  # occlusions and exits happen


def test_visible_static_track_keeps_its_colour(small_clip):
    n, t = small_clip.tracks.shape[:2]
    colours = np.full((n, t, 3), np.nan)
    for k in range(t):
        vis = small_clip.visible[:, k]
        colours[vis, k] = _bilinear(small_clip.frames[k], small_clip.tracks[vis, k])
    reference = colours[np.arange(n), small_clip.query_frame]
    diff = np.abs(colours - reference[:, None]).max(-1)  # 0..255
    static = diff[~small_clip.dynamic]
    static = static[np.isfinite(static)]
    # Lambert shading is view-independent, so a static point's colour changes only by
    # resampling (largest at texture edges).
    assert np.median(static) < 1.0
    assert np.percentile(static, 80) < 3.0
    # A wrong track (shifted by 5 px) would not keep its colour: the test can fail.
    shifted = _bilinear(small_clip.frames[0], small_clip.tracks[:, 0] + 5.0)
    vis0 = small_clip.visible[:, 0] & ~small_clip.dynamic
    assert np.median(np.abs(shifted[vis0] - colours[vis0, 0]).max(-1)) > np.median(static)


def test_depth_map_agrees_with_track_geometry(small_clip):
    ii, tt = np.nonzero(small_clip.visible)
    pixel = np.round(small_clip.tracks[ii, tt]).astype(int)
    depth_map = small_clip.depth[tt, pixel[:, 1], pixel[:, 0]]
    z = _cam_points(small_clip, ii, tt)[:, 2]
    rel = np.abs(depth_map - z) / z
    assert np.median(rel) < 0.005
    assert (rel < 0.01).mean() > 0.9  # the rest sit on depth edges


def test_depth_maps_agree_across_views(small_clip):
    """Static pixels of frame 0, lifted with their depth and moved to the last frame,
    land where the last depth map says (where they are not occluded there)."""
    clip = small_clip
    h, w = clip.depth.shape[1:]
    ys, xs = np.mgrid[0:h:3, 0:w:3]
    xs, ys = xs.ravel(), ys.ravel()
    keep = ~clip.masks[0, ys, xs]
    xs, ys = xs[keep], ys[keep]
    z = clip.depth[0, ys, xs].astype(np.float64)
    cam0 = np.linalg.inv(clip.K) @ np.stack([xs, ys, np.ones_like(xs)]) * z
    world = clip.world_from_cam[0, :3, :3] @ cam0 + clip.world_from_cam[0, :3, 3:]
    last = clip.world_from_cam[-1]
    cam1 = last[:3, :3].T @ (world - last[:3, 3:])
    proj = clip.K @ cam1
    u, v = proj[0] / proj[2], proj[1] / proj[2]
    inside = (cam1[2] > 0.1) & (u > 0) & (u < w - 1) & (v > 0) & (v < h - 1)
    du, dv = np.round(u[inside]).astype(int), np.round(v[inside]).astype(int)
    static_there = ~clip.masks[-1, dv, du]
    ratio = (clip.depth[-1, dv, du] / cam1[2, inside])[static_there]
    assert inside.mean() > 0.5
    assert (np.abs(ratio - 1) < 0.02).mean() > 0.85  # the rest is hidden in the last view
    # Seeing past a static surface point would mean a wrong depth map or pose.
    assert (ratio > 1.02).mean() < 0.02


def test_masks_agree_with_dynamic_labels(small_clip):
    ii, tt = np.nonzero(small_clip.visible)
    pixel = np.round(small_clip.tracks[ii, tt]).astype(int)
    mask = small_clip.masks[tt, pixel[:, 1], pixel[:, 0]]
    assert (mask == small_clip.dynamic[ii]).mean() > 0.98


def test_occluded_tracks_are_behind_the_visible_surface(small_clip):
    tracks = small_clip.tracks
    w, h = small_clip.image_size
    inside = ((tracks[..., 0] >= 0) & (tracks[..., 0] <= w - 1)
              & (tracks[..., 1] >= 0) & (tracks[..., 1] <= h - 1))
    ii, tt = np.nonzero(inside & ~small_clip.visible)
    assert len(ii) > 50
    # The occluder covers the exact sub-pixel point, so it is within one pixel of it.
    pixel = np.round(tracks[ii, tt]).astype(int)
    z = _cam_points(small_clip, ii, tt)[:, 2]
    front = np.zeros(len(ii), bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            y = np.clip(pixel[:, 1] + dy, 0, h - 1)
            x = np.clip(pixel[:, 0] + dx, 0, w - 1)
            front |= small_clip.depth[tt, y, x] < 0.99 * z
    # The few others lie on surfaces seen edge-on (thin slabs), thinner than a pixel.
    assert front.mean() > 0.97


def test_dynamic_points_move_and_static_points_do_not(small_clip):
    spread = np.ptp(small_clip.points_world, axis=1).max(-1)
    assert np.all(spread[~small_clip.dynamic] < 1e-4)
    assert np.median(spread[small_clip.dynamic]) > 0.05
