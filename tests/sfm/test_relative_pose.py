import numpy as np
import pytest

from sfm.geometry import project_points, rotation_angle_deg, so3_exp
from sfm.relative_pose import (
    RelativePoseOptions,
    estimate_relative_pose,
    rotation_from_bearings,
    rotation_parallax_px,
    sampson_distance_px,
)

K = np.array([[500.0, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])


def _pair(t2, n=300, seed=0, noise=0.0, outliers=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform([-4, -3, 5], [4, 3, 15], (n, 3))
    R2 = so3_exp(np.array([0.02, -0.05, 0.01]))
    x1, _ = project_points(X, np.eye(3), np.zeros(3), K)
    x2, _ = project_points(X, R2, np.asarray(t2, float), K)
    x1 = x1 + rng.normal(0, noise, x1.shape)
    x2 = x2 + rng.normal(0, noise, x2.shape)
    x2[:outliers] = rng.uniform([0, 0], [639, 479], (outliers, 2))
    return x1, x2, R2


def test_noiseless_pair_recovers_pose():
    t = np.array([0.3, 0.02, 0.05])
    x1, x2, R2 = _pair(t)
    pose = estimate_relative_pose(x1, x2, K)
    assert pose is not None and not pose.rotation_only
    assert rotation_angle_deg(pose.R.T @ R2) < 1e-3
    assert np.degrees(np.arccos(np.clip(pose.t @ t / np.linalg.norm(t), -1, 1))) < 0.05
    assert pose.inliers.all()


def test_outliers_are_rejected():
    x1, x2, R2 = _pair([0.3, 0.0, 0.05], noise=0.5, outliers=30)
    pose = estimate_relative_pose(x1, x2, K)
    assert rotation_angle_deg(pose.R.T @ R2) < 0.5
    assert pose.inliers[:30].mean() < 0.2 and pose.inliers[30:].mean() > 0.9


def test_pure_rotation_is_rotation_only():
    x1, x2, R2 = _pair([0.0, 0.0, 0.0], noise=0.5)
    pose = estimate_relative_pose(x1, x2, K)
    assert pose.rotation_only and np.allclose(pose.t, 0)
    assert rotation_angle_deg(pose.R.T @ R2) < 0.05
    assert pose.parallax_px < RelativePoseOptions().min_parallax_px


def test_too_few_points_and_shape_errors():
    x1, x2, _ = _pair([0.3, 0, 0], n=10)
    assert estimate_relative_pose(x1, x2, K) is None
    with pytest.raises(ValueError, match="equal shapes"):
        estimate_relative_pose(x1, x2[:5], K)


def test_kabsch_and_parallax_exact():
    rng = np.random.default_rng(1)
    b1 = rng.normal(size=(20, 3))
    b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
    R = so3_exp(np.array([0.3, -0.2, 0.5]))
    assert np.allclose(rotation_from_bearings(b1, b1 @ R.T), R)
    x1, x2, R2 = _pair([0, 0, 0])
    assert np.allclose(rotation_parallax_px(x1, x2, R2, K), 0, atol=1e-8)


def test_sampson_distance_zero_on_true_geometry():
    t = np.array([0.3, 0.02, 0.05])
    x1, x2, R2 = _pair(t)
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R2
    Kinv = np.linalg.inv(K)
    F = Kinv.T @ E @ Kinv
    assert np.allclose(sampson_distance_px(x1, x2, F), 0, atol=1e-6)
    assert sampson_distance_px(x1, x2 + [0, 3.0], F).mean() > 0.5
