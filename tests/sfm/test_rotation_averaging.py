import numpy as np
import pytest

from sfm.geometry import rotation_angle_deg, so3_exp
from sfm.rotation_averaging import (
    RotationAveragingOptions,
    average_rotations,
    chordal_rotations,
    relative_rotation_residuals_deg,
    spanning_tree_rotations,
)


def _problem(T=40, seed=0):
    rng = np.random.default_rng(seed)
    R = so3_exp(rng.normal(0, 1, (T, 3)))
    edges = np.array([(i, i + s) for s in (1, 2, 4, 8) for i in range(T - s)])
    R_rel = R[edges[:, 1]] @ np.swapaxes(R[edges[:, 0]], 1, 2)
    return R, edges, R_rel


def _err_deg(R_est, R_gt):
    G = R_est[0].T @ R_gt[0]  # gauge: the first frame
    return rotation_angle_deg(np.swapaxes(R_est @ G, 1, 2) @ R_gt)


@pytest.mark.parametrize("init", ["chordal", "spanning_tree"])
def test_noiseless_relative_rotations_give_exact_rotations(init):
    R, edges, R_rel = _problem()
    opts = RotationAveragingOptions(init_method=init)
    R_est = average_rotations(len(R), edges, R_rel, options=opts)
    assert _err_deg(R_est, R).max() < 1e-9
    assert np.allclose(R_est[0], np.eye(3))
    assert relative_rotation_residuals_deg(R_est, edges, R_rel).max() < 1e-9


def test_closed_form_initialisers_exact():
    R, edges, R_rel = _problem(seed=1)
    w = np.ones(len(edges))
    assert _err_deg(chordal_rotations(len(R), edges, R_rel, w, 0), R).max() < 1e-9
    assert _err_deg(spanning_tree_rotations(len(R), edges, R_rel, w, 0), R).max() < 1e-9


def test_robust_to_outlier_edges():
    R, edges, R_rel = _problem(T=60, seed=2)
    rng = np.random.default_rng(3)
    noisy = R_rel @ so3_exp(np.radians(0.2) * rng.normal(size=(len(edges), 3)))
    bad = rng.random(len(edges)) < 0.1
    noisy[bad] = so3_exp(rng.normal(0, 1.5, (bad.sum(), 3)))
    R_est = average_rotations(len(R), edges, noisy)
    assert _err_deg(R_est, R).max() < 1.5
    res = relative_rotation_residuals_deg(R_est, edges, noisy)
    assert np.median(res[bad]) > 10 and np.median(res[~bad]) < 1


def test_disconnected_frames_are_nan_and_errors():
    R, edges, R_rel = _problem(T=10)
    keep = (edges < 7).all(axis=1)
    R_est = average_rotations(12, edges[keep], R_rel[keep])
    assert np.isnan(R_est[7:]).all() and np.isfinite(R_est[:7]).all()
    with pytest.raises(ValueError, match="R_rel"):
        average_rotations(10, edges, R_rel[:3])
    with pytest.raises(ValueError, match="init_method"):
        average_rotations(10, edges, R_rel, options=RotationAveragingOptions(init_method="x"))
