"""Segmentation-head input features against closed forms."""

import numpy as np
import pytest

from runtime.seg_features import (
    MOTION_SCALE,
    NUM_FEATURES,
    nominal_focal_px,
    sample_depth,
    track_features,
)

W, H, F = 160, 120, 150.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])


def _project(points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """points_cam [N, T, 3] -> pixels [N, T, 2], z-depth [N, T]."""
    z = points_cam[..., 2]
    xy = points_cam[..., :2] / z[..., None] * F + K[:2, 2]
    return xy, z


def _static_scene(rng, n=40):
    return np.stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), rng.uniform(4, 9, n)], 1)


def test_shapes_and_no_depth_zeros():
    rng = np.random.default_rng(0)
    tracks = rng.uniform(0, 100, (7, 5, 2))
    visible = rng.random((7, 5)) > 0.2
    f = track_features(tracks, visible, None, (W, H))
    assert f.shape == (7, 5, NUM_FEATURES) and f.dtype == np.float32
    assert np.all(f[..., 2:5] == 0) and np.all(f[..., 7:10] == 0)
    assert np.abs(f[..., :2]).max() > 0.1
    assert np.all(f[~visible] == 0)  # invisible frames are zero
    with pytest.raises(ValueError):
        track_features(tracks, visible[:, :3], None, (W, H))
    with pytest.raises(ValueError):
        track_features(tracks, visible, np.ones((7, 4)), (W, H))


def test_static_camera_static_points_have_zero_motion_and_flow_mover_not():
    rng = np.random.default_rng(1)
    P = _static_scene(rng)
    T = 6
    pts = np.repeat(P[:, None], T, axis=1)  # [N, T, 3] camera does not move
    pts[0] += np.arange(T)[:, None] * np.array([0.1, 0.0, -0.2])  # one mover
    xy, z = _project(pts)
    f = track_features(xy, np.ones(z.shape, bool), z, (W, H), focal_px=F)
    assert np.abs(f[1:, :, 5:10]).max() < 1e-5
    assert np.abs(f[0, 1:, 7:10]).min(axis=0).max() > 1e-3
    assert np.abs(f[0, 1:, 9]).min() > 1e-3  # the mover approaches the camera


def test_lateral_camera_translation_closed_form():
    """Camera translating along x: every static point has camera-frame flow -dc / z_max."""
    rng = np.random.default_rng(2)
    P = _static_scene(rng)
    T, step = 5, 0.05
    centres = np.arange(T)[:, None] * np.array([step, 0.0, 0.0])  # camera centres [T, 3]
    pts = P[:, None, :] - centres[None]  # camera frame, no rotation
    xy, z = _project(pts)
    f = track_features(xy, np.ones(z.shape, bool), z, (W, H), focal_px=F)
    zmax = P[:, 2].max()  # lateral motion keeps every z, so the per-frame normaliser is fixed
    expected = np.array([-step / zmax, 0.0, 0.0]) * MOTION_SCALE
    np.testing.assert_allclose(f[:, 1:, 7:10], np.broadcast_to(expected, f[:, 1:, 7:10].shape),
                               atol=1e-5)
    np.testing.assert_allclose(f[:, 0, 7:10], 0.0)  # first frame: no motion
    # back-projection: Z = z / z_max, X = (x - cx) / f * Z
    np.testing.assert_allclose(f[..., 4], z / zmax, atol=1e-6)
    np.testing.assert_allclose(f[..., 2], (xy[..., 0] - K[0, 2]) / F * z / zmax, atol=1e-6)
    # 2D motion channel
    np.testing.assert_allclose(f[:, 1:, 5], np.diff(xy[..., 0], axis=1) / W * MOTION_SCALE,
                               atol=1e-5)


def test_depth_normalisation_is_scale_invariant_and_in_unit_interval():
    rng = np.random.default_rng(3)
    tracks = rng.uniform(0, 100, (20, 4, 2))
    depth = rng.uniform(1, 10, (20, 4))
    vis = np.ones((20, 4), bool)
    a = track_features(tracks, vis, depth, (W, H))
    b = track_features(tracks, vis, depth * 37.0, (W, H))
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert a[..., 4].max() <= 1.0 + 1e-6 and a[..., 4].min() > 0


def test_sample_depth_bilinear_on_a_ramp():
    T = 3
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    depth = np.stack([1 + 0.5 * xx + 0.25 * yy + t for t in range(T)])
    tracks = np.array([[[10.3, 20.7], [0.0, 0.0], [55.5, 3.25]], [[np.nan, 1.0]] * 3])
    d = sample_depth(depth, tracks)
    assert d.shape == (2, T)
    np.testing.assert_allclose(d[0], [1 + 5.15 + 5.175, 2.0, 3 + 27.75 + 0.8125], atol=1e-4)
    assert np.isnan(d[1]).all()
    with pytest.raises(ValueError):
        sample_depth(depth, tracks[:, :2])


def test_nominal_focal():
    assert nominal_focal_px((256, 192)) == pytest.approx(256.0)
