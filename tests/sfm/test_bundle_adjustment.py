from dataclasses import replace

import numpy as np
import pytest
from conftest import pose_errors
from scipy.optimize._numdiff import approx_derivative

from sfm.bundle_adjustment import (
    LOSSES,
    SCHUR_STEPS,
    BAProblem,
    BundleAdjustmentOptions,
    bundle_adjust,
    loss_ratio,
    robust_cost,
    scale_anchor,
)
from sfm.geometry import invert_poses, so3_exp
from sfm.inputs import prepare_tracks
from sfm.scene import Camera
from sfm.synthetic import make_synthetic_clip


def _scene(seed=0, frames=8, tracks=40):
    clip = make_synthetic_clip(seed, num_frames=frames, num_tracks=tracks, dynamic_fraction=0.0)
    cfw = invert_poses(clip.world_from_cam)
    ts = prepare_tracks(clip.tracks.astype(np.float64), clip.visible, clip.image_size,
                        np.full(tracks, 0.8))
    return clip, cfw[:, :3, :3], cfw[:, :3, 3], clip.points_world[:, 0].astype(float), ts


@pytest.mark.parametrize("loss", LOSSES)
@pytest.mark.parametrize("fix_translations", [False, True])
def test_analytic_jacobian_matches_finite_differences(loss, fix_translations):
    clip, R, t, X, ts = _scene()
    obs = ts.observations()
    cam = Camera(clip.width, clip.height, 510.0, 520.0, 319.5, 239.5, k1=0.03)
    anchor = None if fix_translations else scale_anchor(R, t, np.arange(8), 0)
    prob = BAProblem(R, obs, np.arange(8), 0, np.arange(40), cam, True, True,
                     fix_translations, loss, 0.8, refine_principal_point=True,
                     principal_point_prior=0.02, scale_anchor=anchor)
    assert prob.principal_point(prob.pack(t, X, cam)) == (319.5, 239.5)
    assert (prob.anchor_col >= 0) == (anchor is not None)
    rng = np.random.default_rng(1)
    x = prob.pack(t, X, cam)
    x[:prob.n_rot] += rng.normal(0, 0.05, prob.n_rot)  # away from the linearisation point
    x[prob.off_t:prob.off_f] += rng.normal(0, 0.01, prob.off_f - prob.off_t)
    J = prob.jacobian(x, t).toarray()
    J_fd = approx_derivative(lambda v: prob.residuals(v, t), x, method="3-point")
    assert np.abs(J - J_fd).max() < 1e-5 * np.abs(J).max()
    assert J.shape == (2 * len(obs) + 2 + (anchor is not None), prob.n_params)


@pytest.mark.parametrize("loss", LOSSES)
def test_residuals_square_to_the_robust_cost(loss):
    clip, R, t, X, ts = _scene()
    obs = ts.observations()
    cam = Camera.centred(clip.width, clip.height, 530.0)  # wrong focal: large errors
    prob = BAProblem(R, obs, np.arange(8), 0, np.arange(40), cam, True, False, False, loss, 2.0)
    x = prob.pack(t, X, cam)
    assert 0.5 * np.sum(prob.residuals(x, t) ** 2) == pytest.approx(
        robust_cost(prob.errors(x, t), loss, 2.0), rel=1e-12)


@pytest.mark.parametrize("loss", ["huber", "soft_l1", "cauchy"])
def test_loss_ratio_derivative(loss):
    s = np.array([1e-6, 0.3, 0.99, 1.01, 4.0, 50.0])
    q, dq = loss_ratio(s, loss)
    h = 1e-7
    q2, _ = loss_ratio(s + h, loss)
    q1, _ = loss_ratio(s - h, loss)
    assert np.allclose(dq, (q2 - q1) / (2 * h), atol=1e-5)
    assert (q <= 1).all() and (q > 0).all()
    with pytest.raises(ValueError, match="loss must be one of"):
        loss_ratio(s, "tukey")


def test_ba_recovers_perturbed_noiseless_scene():
    clip, R, t, X, ts = _scene(2, frames=12, tracks=120)
    rng = np.random.default_rng(3)
    R0 = so3_exp(rng.normal(0, 0.003, (12, 3))) @ R
    R0[0] = R[0]
    t0 = t + rng.normal(0, 0.01, t.shape)
    t0[0] = t[0]
    X0 = X + rng.normal(0, 0.02, X.shape)
    cam0 = Camera.centred(clip.width, clip.height, clip.K[0, 0] * 1.03)
    res = bundle_adjust(R0, t0, X0, cam0, ts.observations(), 0,
                        BundleAdjustmentOptions(loss="linear", num_rounds=1))
    assert res.final_cost < 1e-8 * res.initial_cost
    assert res.camera.fx == pytest.approx(clip.K[0, 0], rel=1e-6)
    world_from_cam = invert_poses(np.concatenate(
        [np.concatenate([res.R, res.t[:, :, None]], 2), np.tile([[[0, 0, 0, 1.0]]], (12, 1, 1))],
        1))
    rot, cmax, _ = pose_errors(world_from_cam, clip.world_from_cam)
    assert rot < 1e-5 and cmax < 1e-6


def test_scale_anchor_holds_the_scale_gauge():
    clip, R, t, X, ts = _scene(2, frames=12, tracks=120)
    centres = -np.einsum("fji,fj->fi", R, t)
    frame, axis, value, sens = scale_anchor(R, t, np.arange(12), 0)
    assert frame == int(np.argmax(np.linalg.norm(centres - centres[0], axis=1)))
    assert value == t[frame, axis] and abs(sens) > 0
    # the sensitivity is the derivative of t[frame, axis] along the scale gauge
    s = 1.001
    c_scaled = centres[0] + s * (centres[frame] - centres[0])
    assert -(R[frame] @ c_scaled)[axis] - value == pytest.approx((s - 1) * sens, rel=1e-6)
    assert scale_anchor(R, t, np.array([0]), 0) is None
    rng = np.random.default_rng(4)
    t0 = t + rng.normal(0, 0.01, t.shape)
    t0[0] = t[0]
    X0 = X + rng.normal(0, 0.02, X.shape)
    cam = Camera.centred(clip.width, clip.height, clip.K[0, 0])
    res = bundle_adjust(R, t0, X0, cam, ts.observations(), 0,
                        BundleAdjustmentOptions(loss="linear", num_rounds=1))
    _, axis0, value0, _ = scale_anchor(R, t0, np.arange(12), 0)
    frame0 = scale_anchor(R, t0, np.arange(12), 0)[0]
    assert res.t[frame0, axis0] == pytest.approx(value0, rel=1e-5)
    assert res.final_cost < 1e-6 * res.initial_cost


def test_ba_drops_outlier_observations():
    clip, R, t, X, ts = _scene(4, frames=10, tracks=80)
    obs = ts.observations()
    obs.xy[::11] += 30.0
    cam = Camera.centred(clip.width, clip.height, clip.K[0, 0])
    res = bundle_adjust(R, t, X, cam, obs, 0, BundleAdjustmentOptions(num_rounds=2))
    assert not res.obs_inlier[::11].any()
    assert res.obs_inlier.mean() > 0.85


def test_bad_options():
    clip, R, t, X, ts = _scene()
    cam = Camera.centred(clip.width, clip.height, 500.0)
    with pytest.raises(ValueError, match="loss must be one of"):
        bundle_adjust(R, t, X, cam, ts.observations(), 0, BundleAdjustmentOptions(loss="l2"))
    R_bad = R.copy()
    R_bad[0] = np.nan
    with pytest.raises(ValueError, match="root frame"):
        bundle_adjust(R_bad, t, X, cam, ts.observations(), 0)


def test_ba_recovers_an_offset_principal_point():
    clip, R, t, X, ts = _scene(frames=12, tracks=150)
    obs = ts.observations()
    # tracks of a camera whose principal point is 12 px right, 8 px below the centre
    true = Camera(clip.width, clip.height, clip.K[0, 0], clip.K[1, 1], clip.K[0, 2] + 12.0,
                  clip.K[1, 2] + 8.0)
    xc = np.einsum("mij,mj->mi", R[obs.frame], X[obs.track]) + t[obs.frame]
    obs.xy = xc[:, :2] / xc[:, 2:] * true.fx + np.array([true.cx, true.cy])
    start = Camera.centred(clip.width, clip.height, 1.02 * clip.K[0, 0])
    opts = BundleAdjustmentOptions(refine_principal_point=True, principal_point_prior=0.0,
                                   num_rounds=1, max_iterations=100)
    res = bundle_adjust(R, t, X, start, obs, 0, opts)
    assert res.camera.cx == pytest.approx(true.cx, abs=0.5)
    assert res.camera.cy == pytest.approx(true.cy, abs=0.5)
    assert res.camera.fx == pytest.approx(true.fx, rel=2e-3)


def test_per_axis_principal_point_prior():
    clip, R, t, X, ts = _scene()
    obs = ts.observations()
    cam = Camera(clip.width, clip.height, 510.0, 510.0, 321.0, 238.0)
    prob = BAProblem(R, obs, np.arange(8), 0, np.arange(40), cam, True, False, False,
                     "huber", 1.0, refine_principal_point=True,
                     principal_point_prior=(0.02, 1e-4))
    x = prob.pack(t, X, cam)
    x[prob.off_c:prob.off_c + 2] += (3.0, 2.0)
    r = prob.residuals(x, t)
    # prior residuals: loss_scale * (c - c0) / (sigma * max(W, H)) per axis
    assert np.allclose(r[-2:], [3.0 / (0.02 * 640), 2.0 / (1e-4 * 640)])
    J = prob.jacobian(x, t).toarray()
    J_fd = approx_derivative(lambda v: prob.residuals(v, t), x, method="3-point")
    assert np.abs(J - J_fd).max() < 1e-5 * np.abs(J).max()
    with pytest.raises(ValueError, match="both axes or neither"):
        BAProblem(R, obs, np.arange(8), 0, np.arange(40), cam, True, False, False,
                  refine_principal_point=True, principal_point_prior=(0.02, 0.0))


def test_point_step_solves_the_points_with_cameras_held():
    """One Gauss-Newton step on the points alone, at the true cameras of a noiseless scene,
    takes perturbed points (nearly) onto the truth: the problem is almost linear there."""
    from sfm.bundle_adjustment import _point_step

    clip, R, t, X, ts = _scene(4, frames=10, tracks=80)
    rng = np.random.default_rng(0)
    X0 = X + rng.normal(0, 0.02, X.shape)
    cam = Camera(clip.width, clip.height, clip.K[0, 0], clip.K[1, 1], clip.K[0, 2], clip.K[1, 2])
    obs = ts.observations()
    prob = BAProblem(R, obs, np.arange(10), 0, np.unique(obs.track), cam, False, False,
                     loss="linear")
    x0 = prob.pack(t, X0, cam)
    r0 = prob.residuals(x0, t)
    x1, r1 = _point_step(prob, x0, r0, prob.jacobian(x0, t), t)
    assert np.allclose(r1, prob.residuals(x1, t))
    assert r1 @ r1 < 1e-4 * (r0 @ r0)
    X1 = prob.unpack(x1, t)[2]
    # (the median: a point seen along nearly one ray keeps its depth error at zero cost)
    err0 = np.median(np.abs(X0[prob.tracks] - X[prob.tracks]))
    err1 = np.median(np.abs(X1 - X[prob.tracks]))
    assert err1 < 1e-2 * err0


def _focal_valley_problem():
    """Noisy forward-motion tracks of a 24-frame clip, its cam_from_world, GT points and a
    camera whose focal starts 30 % long: BA walks a long valley of focal against depth."""
    clip = make_synthetic_clip(5, num_frames=24, num_tracks=200, dynamic_fraction=0.0,
                               motion="forward")
    cfw = invert_poses(clip.world_from_cam)
    rng = np.random.default_rng(1)
    noisy = prepare_tracks(clip.tracks + rng.normal(0, 0.5, clip.tracks.shape), clip.visible,
                           clip.image_size, np.ones(200))
    cam0 = Camera.centred(clip.width, clip.height, clip.K[0, 0] * 1.3)
    return clip, cfw, noisy.observations(), cam0


def test_inner_point_iterations_walk_the_focal_valley_faster():
    """Focal started 30 % long on noisy forward-motion tracks: with the points re-solved
    after each camera step, BA (the whitened trust-region step) reaches the same cost in
    fewer steps, and no point is taken behind its cameras."""
    from sfm.triangulation import reprojection_errors

    clip, cfw, obs, cam0 = _focal_valley_problem()
    runs = {}
    for inner in (0, 1):
        opts = BundleAdjustmentOptions(num_rounds=1, max_iterations=200,
                                       inner_point_iterations=inner, preconditioner="schur",
                                       schur_step="trust_region")
        runs[inner] = bundle_adjust(cfw[:, :3, :3], cfw[:, :3, 3],
                                    clip.points_world[:, 0].astype(float), cam0, obs, 0, opts)
    assert runs[1].final_cost <= runs[0].final_cost * (1 + 1e-6)
    assert runs[1].num_evaluations < runs[0].num_evaluations
    assert runs[1].camera.fx == pytest.approx(runs[0].camera.fx, rel=1e-3)
    _, depth = reprojection_errors(runs[1].R, runs[1].t, runs[1].camera.K, obs, runs[1].points)
    assert (depth > 0).all()


def test_levenberg_marquardt_walks_the_focal_valley_in_fewer_steps():
    """The same valley: Marquardt-damped steps end within 1 % of the trust-region steps'
    cost (another of the robust loss's local minima: 291.0 against 289.6) at the same focal,
    near the truth."""
    clip, cfw, obs, cam0 = _focal_valley_problem()
    runs = {}
    for step in SCHUR_STEPS:
        opts = BundleAdjustmentOptions(num_rounds=1, max_iterations=200, preconditioner="schur",
                                       schur_step=step)
        runs[step] = bundle_adjust(cfw[:, :3, :3], cfw[:, :3, 3],
                                   clip.points_world[:, 0].astype(float), cam0, obs, 0, opts)
    lm, tr = runs["lm"], runs["trust_region"]
    assert lm.final_cost <= tr.final_cost * 1.01
    assert lm.final_cost < 0.05 * lm.initial_cost
    assert lm.camera.fx == pytest.approx(tr.camera.fx, rel=2e-3)
    assert lm.camera.fx == pytest.approx(clip.K[0, 0], rel=0.02)
    with pytest.raises(ValueError, match="schur_step"):
        bundle_adjust(cfw[:, :3, :3], cfw[:, :3, 3], clip.points_world[:, 0].astype(float),
                      cam0, obs, 0, BundleAdjustmentOptions(schur_step="dogleg"))


def test_hold_camera_first_solves_with_the_camera_held_then_frees_it():
    """hold_camera_first: the first round is a solve with the focal held, then one with it
    free from there (the same as the two BAs run one after the other); later rounds and a
    BA that holds the camera anyway are unchanged."""
    clip, cfw, obs, cam0 = _focal_valley_problem()
    R, t, X = cfw[:, :3, :3], cfw[:, :3, 3], clip.points_world[:, 0].astype(float)
    one = dict(num_rounds=1, max_iterations=30, preconditioner="schur")
    both = bundle_adjust(R, t, X, cam0, obs, 0,
                         BundleAdjustmentOptions(hold_camera_first=True, **one))
    held = bundle_adjust(R, t, X, cam0, obs, 0,
                         BundleAdjustmentOptions(refine_focal=False, **one))
    then = bundle_adjust(held.R, held.t, held.points, cam0, obs, 0,
                         BundleAdjustmentOptions(**one))
    assert held.camera.fx == cam0.fx and both.camera.fx != cam0.fx
    assert both.camera.fx == pytest.approx(then.camera.fx, rel=1e-6)
    assert both.final_cost == pytest.approx(then.final_cost, rel=1e-6)
    np.testing.assert_allclose(both.t, then.t, rtol=1e-6, atol=1e-9)
    assert both.num_evaluations == held.num_evaluations + then.num_evaluations
    for opts in (BundleAdjustmentOptions(refine_focal=False, **one),
                 BundleAdjustmentOptions(refine_focal=False, num_rounds=2)):
        plain = bundle_adjust(R, t, X, cam0, obs, 0, opts)
        flagged = bundle_adjust(R, t, X, cam0, obs, 0, replace(opts, hold_camera_first=True))
        np.testing.assert_array_equal(plain.t, flagged.t)
        assert plain.final_cost == flagged.final_cost


def test_camera_stall_rescue_keeps_the_lower_of_the_two_starts():
    """camera_stall_rescue: a first round that stalls with little gain is solved again with
    the camera held first, and the lower cost of the two is kept (a round whose gain is
    enough is left as it is). Stall tests that fire early force both outcomes: after 2
    steps the free solve is ahead, after 4 the held-first one."""
    clip, cfw, obs, cam0 = _focal_valley_problem()
    R, t, X = cfw[:, :3, :3], cfw[:, :3, 3], clip.points_world[:, 0].astype(float)
    for steps, held_first_wins in ((2, False), (4, True)):
        one = dict(num_rounds=1, max_iterations=30, preconditioner="schur",
                   stall_steps=steps, stall_tolerance=0.5)
        free = bundle_adjust(R, t, X, cam0, obs, 0, BundleAdjustmentOptions(**one))
        first = bundle_adjust(R, t, X, cam0, obs, 0,
                              BundleAdjustmentOptions(hold_camera_first=True, **one))
        assert free.status.startswith("stalled")
        assert (first.final_cost < free.final_cost) == held_first_wins
        rescued = bundle_adjust(R, t, X, cam0, obs, 0, BundleAdjustmentOptions(
            camera_stall_rescue=True, camera_stall_rescue_gain=1.0, **one))
        best = first if held_first_wins else free
        assert rescued.final_cost == pytest.approx(best.final_cost, rel=1e-9)
        np.testing.assert_allclose(rescued.t, best.t, rtol=1e-9, atol=1e-12)
        assert rescued.camera.fx == pytest.approx(best.camera.fx, rel=1e-9)
        assert rescued.num_evaluations == free.num_evaluations + first.num_evaluations
        never = bundle_adjust(R, t, X, cam0, obs, 0, BundleAdjustmentOptions(
            camera_stall_rescue=True, camera_stall_rescue_gain=0.0, **one))
        assert never.final_cost == free.final_cost
        assert never.num_evaluations == free.num_evaluations
