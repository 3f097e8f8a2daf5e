"""The epipolar baseline: Sampson distance closed form, and a synthetic mover is flagged."""

import numpy as np
import pytest

from runtime.motion_classical import (
    classify_epipolar,
    epipolar_dynamic_scores,
    sampson_distance_px,
)

W, H, F = 320, 240, 280.0


def _rot_y(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _scene(camera_moves: bool, seed: int = 0):
    """120 static points and 15 points of a rigid mover, T = 12: tracks [N, T, 2], dynamic."""
    rng = np.random.default_rng(seed)
    T = 12
    static = np.stack([rng.uniform(-3, 3, 120), rng.uniform(-2, 2, 120),
                       rng.uniform(5, 12, 120)], 1)
    mover = np.array([0.5, 0.3, 6.0]) + rng.uniform(-0.4, 0.4, (15, 3))
    tracks = np.zeros((135, T, 2))
    for t in range(T):
        R = _rot_y(0.01 * t) if camera_moves else np.eye(3)
        c = np.array([0.08 * t, 0.01 * t, 0.0]) if camera_moves else np.zeros(3)
        world = np.concatenate([static, mover + np.array([0.0, 0.06 * t, 0.05 * t])])
        cam = (world - c) @ R  # cam_from_world with world_from_cam = [R | c]
        tracks[:, t] = cam[:, :2] / cam[:, 2:] * F + np.array([W / 2, H / 2])
    tracks += rng.normal(0, 0.2, tracks.shape)
    dynamic = np.arange(135) >= 120
    return tracks, np.ones(tracks.shape[:2], bool), dynamic


def test_sampson_distance_pure_translation_closed_form():
    F_x = np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # [t]_x, t = x axis, K = I
    x1 = np.array([[1.0, 2.0], [3.0, -1.0]])
    x2 = np.array([[5.0, 2.0], [0.0, 1.0]])
    np.testing.assert_allclose(sampson_distance_px(F_x, x1, x2), [0.0, 2 / np.sqrt(2)])


@pytest.mark.parametrize("camera_moves", [True, False])
def test_mover_flagged_static_points_not(camera_moves):
    tracks, visible, dynamic = _scene(camera_moves)
    scores = epipolar_dynamic_scores(tracks, visible, (W, H))
    assert scores.shape == (135,)
    assert np.median(scores[dynamic]) > 4 * np.median(scores[~dynamic])
    pred = classify_epipolar(tracks, visible, (W, H), threshold_px=1.0)
    assert pred[dynamic].mean() > 0.8
    assert pred[~dynamic].mean() < 0.1


def test_invisible_tracks_get_nan_and_shape_errors():
    tracks, visible, _ = _scene(True, seed=1)
    visible[:3] = False
    scores = epipolar_dynamic_scores(tracks, visible, (W, H))
    assert np.isnan(scores[:3]).all() and np.isfinite(scores[3:]).all()
    assert not classify_epipolar(tracks, visible, (W, H))[:3].any()
    with pytest.raises(ValueError):
        epipolar_dynamic_scores(tracks[..., :1], visible, (W, H))
