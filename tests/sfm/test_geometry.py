import numpy as np
import pytest

from sfm.geometry import (
    bearings_from_pixels,
    camera_centers,
    invert_poses,
    normalized_to_pixels,
    pixels_to_normalized,
    poses_from_rt,
    project_points,
    rotation_angle_deg,
    skew,
    so3_exp,
    so3_left_jacobian,
    so3_log,
)

K = np.array([[500.0, 0, 320], [0, 480, 240], [0, 0, 1]])


def test_skew_is_cross_product():
    rng = np.random.default_rng(0)
    w, v = rng.normal(size=(2, 5, 3))
    assert np.allclose(np.einsum("nij,nj->ni", skew(w), v), np.cross(w, v))


def test_exp_log_round_trip_and_shapes():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(4, 2, 3))
    R = so3_exp(w)
    assert R.shape == (4, 2, 3, 3)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
    w_small = w / np.linalg.norm(w, axis=-1, keepdims=True) * 1.0  # angle 1 rad < pi
    assert np.allclose(so3_log(so3_exp(w_small)), w_small, atol=1e-12)
    assert np.allclose(rotation_angle_deg(so3_exp(w_small)), np.degrees(1.0))


def test_rotation_angle_precise_near_identity():
    R = so3_exp(np.array([1e-9, 0, 0]))
    assert rotation_angle_deg(R) == pytest.approx(np.degrees(1e-9), rel=1e-6)


def test_left_jacobian_matches_finite_differences():
    rng = np.random.default_rng(2)
    for w in [rng.normal(size=3), np.array([1e-6, 0, 2e-6])]:
        J = so3_left_jacobian(w)
        h = 1e-6
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            # exp(w + e) exp(w)^-1 ~= exp(J e)
            d = so3_log(so3_exp(w + e) @ so3_exp(w).T) / h
            assert np.allclose(d, J[:, k], atol=1e-5)


def test_shape_checks():
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        so3_exp(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="xy"):
        pixels_to_normalized(np.zeros((3, 3)), K)


def test_pixel_round_trip_and_bearings():
    xy = np.array([[0.0, 0.0], [639.0, 479.0], [320.0, 240.0]])
    assert np.allclose(normalized_to_pixels(pixels_to_normalized(xy, K), K), xy)
    b = bearings_from_pixels(xy, K)
    assert np.allclose(np.linalg.norm(b, axis=-1), 1.0)
    assert np.allclose(b[2], [0, 0, 1])


def test_project_points_known_answer():
    X = np.array([[1.0, 2.0, 10.0]])
    uv, z = project_points(X, np.eye(3)[None], np.zeros((1, 3)), K)
    assert np.allclose(uv, [[320 + 50, 240 + 96]])
    assert np.allclose(z, 10)


def test_pose_inverse_round_trip_and_centres():
    rng = np.random.default_rng(3)
    R = so3_exp(rng.normal(size=(5, 3)))
    t = rng.normal(size=(5, 3))
    P = poses_from_rt(R, t)
    assert np.allclose(invert_poses(invert_poses(P)), P)
    assert np.allclose(invert_poses(P)[:, :3, 3], camera_centers(R, t))
    assert np.allclose(P @ invert_poses(P), np.eye(4), atol=1e-12)


def test_posed_frames_needs_a_whole_pose():
    from sfm.geometry import posed_frames

    R = np.tile(np.eye(3), (3, 1, 1))
    t = np.zeros((3, 3))
    R[1, 2, 0] = np.nan  # a rotation with a hole
    t[2, 1] = np.nan  # a translation with a hole
    assert posed_frames(R, t).tolist() == [True, False, False]


def test_segment_sum_adds_rows_by_index():
    from sfm.geometry import segment_sum

    values = np.arange(12.0).reshape(4, 3)
    out = segment_sum(values, np.array([2, 0, 2, 2]), 4)
    np.testing.assert_array_equal(out, [values[1], np.zeros(3), values[[0, 2, 3]].sum(0),
                                        np.zeros(3)])
    assert segment_sum(np.zeros((0, 3, 3)), np.zeros(0, np.int64), 2).shape == (2, 3, 3)
