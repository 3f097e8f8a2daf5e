import cv2
import numpy as np
import pytest

from sfm.geometry import project_points, so3_exp
from sfm.inputs import prepare_tracks
from sfm.self_calibration import (
    estimate_focal,
    focal_costs_from_fundamentals,
    focal_costs_from_homographies,
    select_calibration_pairs,
)
from sfm.synthetic import make_synthetic_clip


def test_costs_vanish_at_the_true_focal():
    f, cx, cy = 600.0, 319.5, 239.5
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    R = so3_exp(np.array([0.05, 0.2, -0.02]))
    t = np.array([0.5, 0.1, 0.2])
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    Kinv = np.linalg.inv(K)
    F = (Kinv.T @ E @ Kinv)[None]
    grid = np.array([400.0, 600.0, 900.0])
    c = focal_costs_from_fundamentals(F, grid, cx, cy)[0]
    assert c[1] < 1e-9 and c[0] > 1e-3 and c[2] > 1e-3
    H = (K @ R @ Kinv)[None]
    h = focal_costs_from_homographies(H, grid, cx, cy)[0]
    assert h[1] < 1e-9 and h.min() == h[1]
    with pytest.raises(ValueError, match="F: expected"):
        focal_costs_from_fundamentals(np.eye(3), grid, cx, cy)


@pytest.mark.parametrize(("motion", "source"), [("orbit", "fundamental"),
                                                 ("pure_rotation", "homography")])
def test_estimate_focal_on_clips(motion, source):
    clip = make_synthetic_clip(0, num_frames=30, num_tracks=300, motion=motion)
    rng = np.random.default_rng(0)
    ts = prepare_tracks(clip.tracks + rng.normal(0, 0.5, clip.tracks.shape), clip.visible,
                        clip.image_size, 1.0 - clip.dynamic)
    est = estimate_focal(ts, ts.visible & (ts.static_weight > 0.5))
    assert est.source == source
    # an initial guess for BA (which refines it, see test_pipeline): within 25%
    assert est.focal_px == pytest.approx(clip.K[0, 0], rel=0.25)


def test_static_camera_falls_back_to_the_prior():
    clip = make_synthetic_clip(0, num_frames=20, num_tracks=200, motion="static")
    ts = prepare_tracks(clip.tracks, clip.visible, clip.image_size, 1.0 - clip.dynamic)
    est = estimate_focal(ts, ts.visible & (ts.static_weight > 0.5))
    assert est.source == "prior" and est.focal_px == pytest.approx(1.2 * 640)


def test_select_calibration_pairs_long_baselines_first():
    vis = np.ones((50, 40), bool)
    pairs = select_calibration_pairs(vis, 10, 10)
    assert len(pairs) == 10 and pairs[0][1] - pairs[0][0] == 20
    assert all(0 <= i < j < 40 for i, j in pairs)


def test_opencv_fundamental_convention():
    # our score assumes x2^T F x1 = 0 for cv2.findFundamentalMat(p1, p2)
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    X = rng.uniform([-3, -3, 5], [3, 3, 12], (100, 3))
    x1, _ = project_points(X, np.eye(3), np.zeros(3), K)
    x2, _ = project_points(X, so3_exp(np.array([0, 0.1, 0])), np.array([0.5, 0, 0.1]), K)
    F, _ = cv2.findFundamentalMat(x1, x2, cv2.FM_8POINT)
    r = np.einsum("ni,ij,nj->n", np.c_[x2, np.ones(100)], F, np.c_[x1, np.ones(100)])
    assert np.abs(r).max() < 1e-6
