import numpy as np
import pytest
from scipy.linalg import sqrtm
from scipy.sparse import random as sparse_random

from sfm.bundle_adjustment import BAProblem, BundleAdjustmentOptions, bundle_adjust
from sfm.geometry import invert_poses, so3_exp
from sfm.inputs import prepare_tracks
from sfm.scene import Camera
from sfm.schur import SchurPreconditioner, _gram_chunked, block_inverse_sqrt, point_blocks
from sfm.synthetic import make_synthetic_clip


def _problem(loss="huber", refine_pp=False, fix_translations=False):
    clip = make_synthetic_clip(0, num_frames=8, num_tracks=50, dynamic_fraction=0.0)
    cfw = invert_poses(clip.world_from_cam)
    ts = prepare_tracks(clip.tracks.astype(np.float64), clip.visible, clip.image_size,
                        np.ones(50))
    obs = ts.observations()
    obs = obs.subset(np.bincount(obs.track, minlength=50)[obs.track] >= 2)
    rng = np.random.default_rng(0)
    obs.xy = obs.xy + rng.normal(0, 1.0, obs.xy.shape)
    cam = Camera.centred(clip.width, clip.height, 1.02 * clip.K[0, 0])
    prob = BAProblem(cfw[:, :3, :3], obs, np.arange(8), 0, np.unique(obs.track), cam, True,
                     False,
                     fix_translations, loss, 1.0, refine_principal_point=refine_pp,
                     principal_point_prior=0.02 if refine_pp else 0.0)
    x = prob.pack(cfw[:, :3, 3], clip.points_world[:, 0].astype(float), cam)
    return prob, x, cfw[:, :3, 3]


@pytest.mark.parametrize("refine_pp", [False, True])
@pytest.mark.parametrize("fix_translations", [False, True])
def test_change_of_variables_orthonormalises_the_jacobian(refine_pp, fix_translations):
    prob, x, t = _problem(refine_pp=refine_pp, fix_translations=fix_translations)
    J = prob.jacobian(x, t)
    pre = SchurPreconditioner(J, prob.camera_columns(), prob.point_columns(), point_floor=0.0)
    n = J.shape[1]
    P = np.column_stack([pre.to_x(e) for e in np.eye(n)])
    JP = J.toarray() @ P
    s = np.linalg.svd(JP, compute_uv=False)
    # every singular value one, except the free scale gauge (and none with fixed t)
    assert np.abs(s[:n - 1] - 1.0).max() < 1e-6
    gram = JP.T @ JP
    nc = pre.nc
    assert np.abs(gram[:nc, nc:]).max() < 1e-6  # cameras decoupled from points
    # the operator is J P and its adjoint
    op = pre.operator(J)
    rng = np.random.default_rng(1)
    v, u = rng.normal(size=n), rng.normal(size=J.shape[0])
    assert np.allclose(op.matvec(v), JP @ v)
    assert np.allclose(op.rmatvec(u), JP.T @ u)
    assert np.allclose(op.matmat(np.c_[v, 2 * v]), JP @ np.c_[v, 2 * v])


@pytest.mark.parametrize("refine_pp,fix_translations,refine_k1,anchor",
                         [(False, False, False, True), (True, False, True, True),
                          (False, True, False, False), (True, True, True, False)])
def test_schur_from_observation_blocks_matches_the_sparse_build(refine_pp, fix_translations,
                                                                 refine_k1, anchor):
    base, x, t = _problem(refine_pp=refine_pp, fix_translations=fix_translations)
    prob = BAProblem(base.R0, base.obs, np.arange(8), 0, base.tracks, base.camera, True,
                     refine_k1, fix_translations, "huber", 1.0,
                     refine_principal_point=refine_pp,
                     principal_point_prior=0.02 if refine_pp else 0.0,
                     scale_anchor=(3, 1, float(t[3, 1]), 0.7) if anchor else None)
    points = np.full((50, 3), np.nan)
    points[base.tracks] = base.unpack(x, t)[2]
    x = prob.pack(t, points, base.camera)
    if refine_k1:
        x[prob.off_k] = 0.05
    J = prob.jacobian(x, t)
    assert prob.dense_schur() and (prob.anchor_col >= 0) == anchor
    sparse = SchurPreconditioner(J, prob.camera_columns(), prob.point_columns(),
                                 point_floor=1e-10)
    dense = prob.schur(J, 1e-10)
    assert isinstance(dense.G, np.ndarray)  # the observation-block build was taken
    assert np.allclose(dense.L, sparse.L, rtol=1e-9, atol=1e-9 * np.abs(sparse.L).max())
    assert np.allclose(dense.G, sparse.G.toarray(), atol=1e-9 * np.abs(dense.G).max())
    rng = np.random.default_rng(6)
    y, g = rng.normal(size=prob.n_params), rng.normal(size=prob.n_params)
    assert np.allclose(dense.to_x(y), sparse.to_x(y), rtol=1e-7, atol=1e-9)
    assert np.allclose(dense.from_x_dual(g), sparse.from_x_dual(g), rtol=1e-7, atol=1e-9)
    # a Jacobian other than the last one computed is read back from its entries
    prob.jacobian(x + 1e-3, t)
    again = prob.schur(J, 1e-10)
    assert np.array_equal(again.L, dense.L) and np.array_equal(again.G, dense.G)


def test_columns_must_partition():
    prob, x, t = _problem()
    J = prob.jacobian(x, t)
    with pytest.raises(ValueError, match="partition"):
        SchurPreconditioner(J, prob.camera_columns()[1:], prob.point_columns())


def test_point_blocks_and_block_inverse_sqrt():
    rng = np.random.default_rng(2)
    J = sparse_random(40, 12, density=0.5, random_state=3, format="csr")
    H = (J.T @ J).toarray()
    blocks = point_blocks(J, 4)
    for j in range(4):
        assert np.allclose(blocks[j], H[3 * j:3 * j + 3, 3 * j:3 * j + 3])
    A = rng.normal(size=(5, 3, 3))
    S = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(3)
    inv_sqrt, inv = block_inverse_sqrt(S)
    for k in range(5):
        assert np.allclose(inv[k], np.linalg.inv(S[k]))
        assert np.allclose(inv_sqrt[k], np.linalg.inv(sqrtm(S[k]).real))


def test_chunked_gram_matches_dense():
    # banded rows (a window of columns each) plus two dense tail columns
    rng = np.random.default_rng(4)
    R, n = 300, 40
    A = np.zeros((R, n))
    for r in range(R):
        c = rng.integers(0, n - 8)
        A[r, c:c + rng.integers(1, 6)] = rng.normal(size=1)
        A[r, -2:] = rng.normal(size=2)
    A[rng.permutation(R)[:10]] = 0.0  # empty rows
    from scipy.sparse import csr_matrix
    for budget in (50, 500, 10**6):
        assert np.allclose(_gram_chunked(csr_matrix(A), budget), A.T @ A)


@pytest.mark.parametrize("k", [0, 2])
def test_point_term_over_frame_windows_matches_the_full_product(k, monkeypatch):
    import sfm.schur as schur_module
    from sfm.schur import ObservationBlocks, _subtract_point_term

    rng = np.random.default_rng(7)
    F, P, c = 12, 40, 6
    frame, point = [], []
    for j in range(P):  # each point seen by a window of frames, some by the held one only
        start = int(rng.integers(-1, F))
        span = np.arange(start, min(start + int(rng.integers(1, 5)), F))
        frame += (span if j % 9 else np.array([-1])).tolist()
        point += [j] * (span.size if j % 9 else 1)
    frame, point = np.array(frame), np.array(point)
    nc = c * F + k
    W = np.zeros((P, 3, nc))  # what Q H_pc is: zero outside the point's frames
    for f, j in zip(frame, point, strict=True):
        if f >= 0:
            W[j, :, c * f:c * f + c] = rng.normal(size=(3, c))
    W[:, :, c * F:] = rng.normal(size=(P, 3, k))
    blocks = ObservationBlocks(cam=np.zeros((frame.size, 2, c)), frame=frame,
                               intr=np.zeros((frame.size, 2, k)), pt=np.zeros((frame.size, 2, 3)),
                               point=point, num_frames=F, num_points=P,
                               prior_diag=np.zeros(nc))
    full = W.reshape(3 * P, nc)
    monkeypatch.setattr(schur_module, "FULL_PRODUCT_MAX_FLOPS", 0)  # always by windows
    for group in (1, 5, 32):
        monkeypatch.setattr(schur_module, "POINT_GROUP", group)
        S = np.eye(nc)
        _subtract_point_term(S, W, blocks, c)
        assert np.allclose(S, np.eye(nc) - full.T @ full, atol=1e-12)


def test_schur_and_block_jacobi_reach_the_same_cost():
    clip = make_synthetic_clip(1, num_frames=10, num_tracks=80, dynamic_fraction=0.0)
    cfw = invert_poses(clip.world_from_cam)
    ts = prepare_tracks(clip.tracks.astype(np.float64), clip.visible, clip.image_size,
                        np.ones(80))
    obs = ts.observations()
    rng = np.random.default_rng(5)
    obs.xy = obs.xy + rng.normal(0, 0.5, obs.xy.shape)
    R0 = so3_exp(rng.normal(0, 0.002, (10, 3))) @ cfw[:, :3, :3]
    R0[0] = cfw[0, :3, :3]
    t0 = cfw[:, :3, 3] + rng.normal(0, 0.01, (10, 3))
    t0[0] = cfw[0, :3, 3]
    X0 = clip.points_world[:, 0] + rng.normal(0, 0.02, (80, 3))
    cam = Camera.centred(clip.width, clip.height, 1.03 * clip.K[0, 0])
    costs, evals = {}, {}
    for pc in ("schur", "block_jacobi"):
        opts = BundleAdjustmentOptions(loss="huber", num_rounds=1, max_iterations=200,
                                       preconditioner=pc)
        res = bundle_adjust(R0, t0, X0, cam, obs, 0, opts)
        costs[pc], evals[pc] = res.final_cost, res.num_evaluations
        assert res.final_cost < 0.1 * res.initial_cost
    assert costs["schur"] == pytest.approx(costs["block_jacobi"], rel=1e-6)
    # every Schur step is an exact Gauss-Newton / trust-region step: few of them
    assert evals["schur"] <= 12 and evals["schur"] < evals["block_jacobi"], evals
    with pytest.raises(ValueError, match="preconditioner must be one of"):
        bundle_adjust(R0, t0, X0, cam, obs, 0, BundleAdjustmentOptions(preconditioner="ilu"))


def _pp_solution():
    """A BA problem with the principal point refined, at its packed start: (prob, R,
    t [T, 3], points [50, 3] NaN outside the problem, camera, options without a prior)."""
    prob, x, t = _problem(loss="linear", refine_pp=True)
    R, t_all, X, fx, _ = prob.unpack(x, t)
    cam = Camera(prob.camera.width, prob.camera.height, fx, fx, *prob.principal_point(x))
    points = np.full((50, 3), np.nan)
    points[prob.tracks] = X
    opts = BundleAdjustmentOptions(loss="linear", refine_principal_point=True,
                                   principal_point_prior=0.0)
    return prob, R, t_all, points, cam, opts


def test_principal_point_std_matches_the_dense_covariance():
    from sfm.bundle_adjustment import principal_point_std_px

    prob, R, t_all, points, cam, opts = _pp_solution()
    std = principal_point_std_px(R, t_all, points, cam, prob.obs, 0, opts, 0.5)
    ref = BAProblem(R, prob.obs, np.arange(8), 0, prob.tracks, cam, True, False, False,
                    "linear", 1.0, refine_principal_point=True)
    J = ref.jacobian(ref.pack(t_all, points, cam), t_all).toarray()
    cov = 0.25 * np.linalg.pinv(J.T @ J)  # the scale gauge has no principal point part
    assert np.allclose(std, np.sqrt(np.diag(cov)[-2:]), rtol=1e-4)


def test_column_split_matches_slicing():
    from scipy.sparse import csr_matrix

    from sfm.schur import ColumnSplit

    rng = np.random.default_rng(3)
    A = csr_matrix(rng.normal(size=(30, 12)) * (rng.random((30, 12)) < 0.3))
    a, b = np.array([0, 3, 5, 7, 9, 11]), np.array([1, 2, 4, 6, 8, 10])
    split = ColumnSplit(A, a, b)
    A2 = A.copy()
    A2.data = rng.normal(size=A2.nnz)  # same pattern, new values
    for M in (A, A2):
        Ma, Mb = split(M)
        assert np.array_equal(Ma.toarray(), M.toarray()[:, a])
        assert np.array_equal(Mb.toarray(), M.toarray()[:, b])
    other = A.copy()
    other.indices = other.indices.copy()
    other.indices[0] = (other.indices[0] + 1) % 12  # same counts per row, other columns
    with pytest.raises(ValueError, match="pattern changed"):
        split(other)


def test_principal_point_std_of_a_frame_subset_is_no_smaller():
    from dataclasses import replace

    from sfm.bundle_adjustment import principal_point_std_px

    prob, R, t_all, points, cam, opts = _pp_solution()
    full = principal_point_std_px(R, t_all, points, cam, prob.obs, 0, opts, 0.5)
    # 8 posed frames, at most 5 used: the covariance of fewer observations is wider
    few = principal_point_std_px(R, t_all, points, cam, prob.obs, 0,
                                 replace(opts, max_schur_frames=5), 0.5)
    assert np.all(np.isfinite(few)) and np.all(few >= full - 1e-9)
    assert np.any(few > 1.01 * full)


def test_schur_takes_the_sparse_build_beyond_the_dense_limits(monkeypatch):
    import sfm.bundle_adjustment as ba_module

    prob, x, t = _problem()
    monkeypatch.setattr(ba_module, "DENSE_SCHUR_MAX_ENTRIES", 3 * prob.tracks.size)
    J = prob.jacobian(x, t)
    pre = prob.schur(J, 1e-10)
    assert not prob.dense_schur() and not isinstance(pre.G, np.ndarray)


@pytest.mark.parametrize("refine_pp,refine_k1,anchor", [(False, False, True),
                                                         (True, True, True),
                                                         (False, False, False)])
def test_damped_step_solves_the_marquardt_system(refine_pp, refine_k1, anchor):
    from sfm.schur import LM_DIAGONAL_RANGE, DampedNormalEquations

    base, x, t = _problem(loss="cauchy", refine_pp=refine_pp)
    prob = BAProblem(base.R0, base.obs, np.arange(8), 0, base.tracks, base.camera, True,
                     refine_k1, False, "cauchy", 1.0, refine_principal_point=refine_pp,
                     principal_point_prior=0.02 if refine_pp else 0.0,
                     scale_anchor=(3, 1, float(t[3, 1]), 0.7) if anchor else None)
    points = np.full((50, 3), np.nan)
    points[base.tracks] = base.unpack(x, t)[2]
    x = prob.pack(t, points, base.camera)
    J = prob.jacobian(x, t)
    r = prob.residuals(x, t)
    g = J.T @ r
    cam, pt = prob.camera_columns(), prob.point_columns()
    equations = DampedNormalEquations(prob.observation_blocks(J), g[cam], g[pt], 0.0)
    H = (J.T @ J).toarray()
    D = np.clip(np.diag(H), *LM_DIAGONAL_RANGE)
    for mu in (1e-3, 0.5, 30.0):
        dc, dp = equations.step(mu)
        d = np.empty(prob.n_params)
        d[cam], d[pt] = dc, dp
        expected = np.linalg.solve(H + mu * np.diag(D), -g)
        np.testing.assert_allclose(d, expected, rtol=1e-6, atol=1e-9 * np.abs(expected).max())
    # more damping: a shorter step, turned towards the (diagonally scaled) gradient
    short, long_ = equations.step(1e3), equations.step(1e-3)
    assert np.linalg.norm(np.concatenate(short)) < np.linalg.norm(np.concatenate(long_))
