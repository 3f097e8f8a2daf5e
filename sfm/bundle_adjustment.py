"""Global bundle adjustment with `scipy.optimize.least_squares` and an analytic sparse Jacobian.

Parameters: per free frame a rotation increment d_i (R_i = exp(d_i) R0_i, radians) and the
cam_from_world translation t_i; per point its world position X_j; optionally the shared
focal length f (fx = f, fy = f * fy0 / fx0) and the SIMPLE_RADIAL coefficient k1. The
reference frame's pose is held fixed and one translation coordinate of the frame farthest
from it by a stiff prior (the scale gauge, `scale_anchor`).

Per observation o of point j in frame i the reprojection error, in pixels, is
e_o = sqrt(w_o) * (pi(R_i X_j + t_i) - x_o) with

    m = (x/z, y/z), d = 1 + k1 |m|^2, pi = (fx d m_x + cx, fy d m_y + cy).

Robust loss per observation, as Ceres and COLMAP apply it (to the squared norm of the
2-vector, not to x and y apart as scipy's built-in `loss` would): the cost is
0.5 * sum_o c^2 rho(|e_o|^2 / c^2) with c = `loss_scale_px`. We hand least_squares the
residuals r_o = phi(s_o) e_o, phi = sqrt(rho(s) / s), s = |e|^2 / c^2, whose squares sum
to exactly that cost, with loss='linear'; their Jacobian is (phi I + q'(s) / (phi c^2)
e e^T) de/dx with q = rho(s) / s. So `result.cost` is Ceres' cost of the same problem.

Conditioning: least_squares runs in variables y with x = x_ref + P y for a constant P built
at x_ref. `preconditioner='schur'` (default): P eliminates the points (a camera step moves
each point by its optimal response) and whitens the reduced camera system with its dense
Cholesky factor, so J P is orthonormal at x_ref and LSMR needs a few iterations per step
(sfm.schur; the Jacobian goes to least_squares as a LinearOperator). A change of variables
is only exact where it is built, so least_squares takes one trust-region step per call, each
from a P rebuilt at the current point, and `_solve_schur` carries the trust radius across
calls: every step is an exact Schur-complement step, as in Ceres' Schur solvers.
`preconditioner='block_jacobi'`: P block diagonal with (J_b^T J_b)^(-1/2) per camera (6x6)
and per point (3x3), plus x_scale='jac'.
After each solve, observations above `max_reproj_error_px` are dropped and it solves again.

Jacobian blocks (x_c = R X + t camera point):
    dr/dx_c = D_pi(m) @ [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]]
    dx_c/dt = I,  dx_c/dX = R,  dx_c/dd = -[R X]_x J_l(d)      (left Jacobian of SO(3))
    dr/df = (d m_x, a d m_y),   dr/dk1 = (fx |m|^2 m_x, fy |m|^2 m_y)
    dr/dcx = (1, 0),   dr/dcy = (0, 1)                      (optional principal point)
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np
import scipy.linalg
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix

from sfm.geometry import posed_frames, so3_exp, so3_left_jacobian
from sfm.scene import Camera, Observations
from sfm.schur import (
    ColumnSplit,
    DampedNormalEquations,
    ObservationBlocks,
    SchurPreconditioner,
    pc_scatter_index,
    point_blocks,
)

__all__ = ["LOSSES", "PRECONDITIONERS", "SCHUR_STEPS", "BundleAdjustmentOptions",
           "BundleAdjustmentResult", "BAProblem", "bundle_adjust", "scale_anchor",
           "robust_cost", "loss_ratio", "block_jacobi", "principal_point_std_px"]

logger = logging.getLogger(__name__)

LOSSES = ("linear", "huber", "soft_l1", "cauchy")
PRECONDITIONERS = ("auto", "schur", "block_jacobi")
SCHUR_STEPS = ("lm", "trust_region")
#: the Schur build from observation blocks holds H_pc and H_pp^-1 H_pc dense ([3P, nc]:
#: at most this many entries, 32 MB each); beyond that the sparse build, whose products
#: hold only the non-zeros. Within the limit the dense build is the faster one at every
#: clip length (one idle core: 1,300 points x 48 frames 40 against 51 ms a build, 700 x
#: 300 frames 125 against 196 ms; `sfm.schur._subtract_point_term` takes frame windows)
DENSE_SCHUR_MAX_ENTRIES = 4_000_000


@dataclass
class BundleAdjustmentOptions:
    """Global BA; the solver and loss are built from these when it runs."""

    #: Cauchy, not Huber: the movers labelled static move coherently, and Huber's linear
    #: tail lets a few dozen of them bend a free focal (eval clip 2, BA started at the ground
    #: truth with its 10 % mislabels: focal +27.7 % under Huber, +12.7 % under Cauchy;
    #: +11.6 % / +1.7 % after track rejection). Measured on the 8 eval clips, the demo and
    #: 11 real clips: see docs/benchmarks.md (fourth session)
    loss: str = "cauchy"
    loss_scale_px: float = 1.0
    refine_focal: bool = True
    refine_k1: bool = False
    #: refine the principal point (cx, cy) too; off by default (COLMAP's default too: it is
    #: poorly constrained on most video), see PipelineOptions.refine_principal_point
    refine_principal_point: bool = False
    #: Gaussian prior on the principal point around its start (the image centre), sigma as a
    #: fraction of max(width, height); its residuals are loss_scale_px * (c - c0) / sigma
    #: (0: no prior)
    principal_point_prior: float = 0.02
    #: per-axis override of principal_point_prior, (sigma_x, sigma_y) as fractions (a tiny
    #: sigma holds that axis at its start: see PipelineOptions.max_principal_point_std_px)
    principal_point_prior_xy: tuple[float, float] | None = None
    #: hold every translation fixed (pure rotation: points act as directions)
    fix_translations: bool = False
    #: fix the scale gauge (see `scale_anchor`)
    fix_scale: bool = True
    #: residual evaluations per round (least_squares max_nfev; with 'schur', steps)
    max_iterations: int = 50
    function_tolerance: float = 1e-8
    #: 'schur' solver: stop when the last `stall_steps` steps together lowered the cost by
    #: less than this fraction (real tracks leave a long tail of 0.02 %-steps: poorly
    #: triangulated points creeping in depth, a focal along a flat valley; 0: off)
    stall_tolerance: float = 1e-3
    stall_steps: int = 5
    parameter_tolerance: float = 1e-8
    gradient_tolerance: float = 1e-8
    #: 'lsmr' (iterative, sparse) is the only trust-region solver scipy offers for sparse J
    tr_solver: str = "lsmr"
    #: change of variables that conditions J for LSMR: 'schur' (points eliminated, dense
    #: reduced camera system; see sfm.schur), 'block_jacobi' (per camera and point block) or
    #: 'auto': 'schur' up to `max_schur_frames` free frames, else 'block_jacobi' (one core:
    #: schur 3.2x faster at 50 frames x 1k tracks, 1.7x at 300 x 1k; the dense 6F x 6F
    #: Cholesky per step grows as F^3, hence the cap). 'schur' needs tr_solver='lsmr'
    preconditioner: str = "auto"
    max_schur_frames: int = 600
    #: eigenvalue floor of the points' 3x3 blocks, relative to their largest: poorly
    #: triangulated points would otherwise make the change of variables stale after a step
    schur_point_floor: float = 1e-6
    #: LSMR iterations per trust-region step, and its atol = btol
    lsmr_max_iterations: int = 100
    lsmr_tolerance: float = 1e-10
    #: 'schur' solver: after each step, this many Gauss-Newton steps on the points alone
    #: (cameras held; 3x3 per point, each kept where it lowers that point's cost; Ceres'
    #: "inner iterations"), and a step least_squares rejected is taken when its points,
    #: re-solved, make it downhill. On the main BA of a 48-frame clip whose focal starts
    #: 30 % long: 19 steps instead of 55, at a lower cost. Off by default: the pipeline's
    #: later stages then take other paths on LK tracks (20 end-to-end clips' saved tracks:
    #: SfM 27 % faster, but 13 reconstructions instead of 15; docs/benchmarks.md,
    #: thirteenth session)
    inner_point_iterations: int = 0
    #: 'schur' preconditioner: how a step is taken. 'trust_region': least_squares one step at
    #: a time in whitened variables (`_solve_schur`). 'lm': Levenberg-Marquardt with
    #: Marquardt's diag(J^T J) damping, solved exactly by the Schur complement
    #: (`sfm.schur.DampedNormalEquations`; the trust radius as Ceres updates it; where the
    #: observation-block build does not apply, or with inner_point_iterations, the
    #: 'trust_region' step is taken). 'lm' reaches lower costs in fewer steps where the
    #: whitened trust region creeps (DAVIS blackswan's main BA: 1,536 in 25 steps against
    #: 2,253 after 50), BA 29-54 % faster over the saved clips, but the pipeline then ends
    #: elsewhere on several clips (KITTI ATE 0.15 -> 0.28 %, a static clip and DAVIS cup
    #: fail): not the default (docs/benchmarks.md, twenty-eighth session)
    schur_step: str = "trust_region"
    #: 'lm': the first step's trust radius (1 / damping), as Ceres' initial radius
    lm_initial_radius: float = 1e4
    #: drop observations above this reprojection error between solves
    max_reproj_error_px: float = 4.0
    #: with the focal (k1, principal point) free: the first round solves with them held,
    #: then frees them from there. The whitened trust region only shortens the Gauss-
    #: Newton step, never turns it: where the camera's direction is flat and nonlinear
    #: (forward motion) a first step that moves the focal far is rejected again and again,
    #: and the poses and points stall with it (KITTI's full-width tracks: 0.167 -> 0.022 m).
    #: Off by default: on the saved clips the generated rows improve (median ATE 1.55 ->
    #: 0.78 %) but the SfM is 47 % slower there, KITTI's default tracks get worse and three
    #: DAVIS focals move 1.4-3x (docs/benchmarks.md, twenty-ninth session)
    hold_camera_first: bool = False
    #: with the focal (k1, principal point) free: when the first round stalls having lowered
    #: the cost by less than camera_stall_rescue_gain, it is solved again from the start
    #: as hold_camera_first does, and the lower of the two costs is kept (off by default:
    #: it changes no generated clip's result, for 25 % more SfM time)
    camera_stall_rescue: bool = False
    camera_stall_rescue_gain: float = 0.01
    #: solve-then-drop rounds (1 = a single solve, no dropping)
    num_rounds: int = 3
    #: points need this many observations to stay in the problem
    min_track_length: int = 2
    verbose: int = 0
    extra: dict = field(default_factory=dict)


@dataclass
class BundleAdjustmentResult:
    """Result of `bundle_adjust`.

    - R: [T, 3, 3], t: [T, 3] cam_from_world (unchanged for frames not in the problem).
    - points: [N, 3] (unchanged for tracks not in the problem).
    - camera: refined camera.
    - obs_inlier: [M] bool, observations kept in the last round.
    - initial_cost, final_cost: 0.5 * sum rho, of the last round's problem.
    - num_evaluations: residual evaluations over all rounds; solve_time_s: least_squares time.
    """

    R: np.ndarray
    t: np.ndarray
    points: np.ndarray
    camera: Camera
    obs_inlier: np.ndarray
    initial_cost: float
    final_cost: float
    num_evaluations: int
    solve_time_s: float
    status: str = ""


def robust_cost(residuals: np.ndarray, loss: str, scale: float) -> float:
    """0.5 * sum rho over observations, as scipy's least_squares and Ceres define it.

    Args:
        residuals: [M, 2] pixel residuals (already weighted).
        loss: one of LOSSES. scale: the loss scale in pixels.
    Returns:
        The cost (pixels^2).
    """
    if loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
    s = np.sum(np.asarray(residuals, dtype=np.float64) ** 2, axis=-1) / scale**2
    if loss == "linear":
        rho = s
    elif loss == "huber":
        rho = np.where(s <= 1.0, s, 2.0 * np.sqrt(s) - 1.0)
    elif loss == "soft_l1":
        rho = 2.0 * (np.sqrt(1.0 + s) - 1.0)
    else:
        rho = np.log1p(s)
    return float(0.5 * scale**2 * rho.sum())


def loss_ratio(s: np.ndarray, loss: str) -> tuple[np.ndarray, np.ndarray]:
    """q(s) = rho(s) / s and its derivative q'(s), for s = |e|^2 / c^2 >= 0.

    Args:
        s: [M] scaled squared residual norms. loss: one of LOSSES.
    Returns:
        q [M] in (0, 1] and dq [M] (<= 0).
    """
    s = np.asarray(s, dtype=np.float64)
    if loss == "linear":
        return np.ones_like(s), np.zeros_like(s)
    if loss == "huber":
        big = s > 1.0
        sb = np.where(big, s, 1.0)
        q = np.where(big, 2.0 / np.sqrt(sb) - 1.0 / sb, 1.0)
        dq = np.where(big, -sb**-1.5 + sb**-2.0, 0.0)
        return q, dq
    if loss == "soft_l1":
        r = np.sqrt(1.0 + s)
        return 2.0 / (r + 1.0), -1.0 / ((r + 1.0) ** 2 * r)
    if loss == "cauchy":
        small = s < 1e-4
        ss = np.where(small, 1.0, s)
        q = np.where(small, 1.0 - s / 2.0 + s * s / 3.0, np.log1p(ss) / ss)
        dq = np.where(small, -0.5 + 2.0 * s / 3.0, (ss / (1.0 + ss) - np.log1p(ss)) / ss**2)
        return q, dq
    raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")


class BAProblem:
    """Residuals and analytic sparse Jacobian of one BA problem.

    Args:
        R0: [T, 3, 3] cam_from_world rotations at which the increments are zero.
        obs: M observations (frames must be in `frames`, tracks in `tracks`).
        frames: [F] frames in the problem; root: a frame in it whose pose is fixed.
        tracks: [P] point indices in the problem.
        camera: initial camera; refine_focal / refine_k1 / fix_translations as in the options.
        loss, loss_scale_px: per-observation robust loss (see the module docstring).
        scale_anchor: (frame, axis, value, sensitivity): hold t[frame, axis] at value with
            a stiff prior (weight 1e3 loss_scale_px / sensitivity, sensitivity = the
            coordinate's derivative along the scale gauge), see `scale_anchor`.
    The parameter vector is [d (3F'), t (3F'), X (3P), f?, k1?, cx?, cy?] with F' = free
    frames.
    """

    def __init__(self, R0: np.ndarray, obs: Observations, frames: np.ndarray, root: int,
                 tracks: np.ndarray, camera: Camera, refine_focal: bool, refine_k1: bool,
                 fix_translations: bool = False, loss: str = "linear",
                 loss_scale_px: float = 1.0, refine_principal_point: bool = False,
                 principal_point_prior: float | tuple[float, float] = 0.0,
                 scale_anchor: tuple[int, int, float, float] | None = None):
        if loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {loss!r}")
        self.loss = loss
        self.loss_scale_px = float(loss_scale_px)
        self.R0 = R0
        self.obs = obs
        self.camera = camera
        self.aspect = camera.fy / camera.fx
        self.refine_focal = refine_focal
        self.refine_k1 = refine_k1
        self.refine_pp = refine_principal_point
        sigma = np.broadcast_to(np.asarray(principal_point_prior, dtype=np.float64),
                                (2,)) * max(camera.width, camera.height)
        #: weights of the principal point prior residuals, per axis (0: none)
        self.pp_weight = (np.where(sigma > 0, self.loss_scale_px / np.where(sigma > 0, sigma, 1),
                                   0.0) if refine_principal_point else np.zeros(2))
        if (self.pp_weight > 0).any() and not (self.pp_weight > 0).all():
            raise ValueError("principal_point_prior: both axes or neither need a prior")
        self.has_pp_prior = bool((self.pp_weight > 0).all())
        self.pp0 = np.array([camera.cx, camera.cy], dtype=np.float64)
        self.fix_translations = fix_translations
        T = R0.shape[0]
        self.free_frames = np.array([f for f in frames if f != root], dtype=np.int64)
        self.frame_col = np.full(T, -1, np.int64)
        self.frame_col[self.free_frames] = np.arange(self.free_frames.size)
        self.tracks = np.asarray(tracks, dtype=np.int64)
        self.track_col = np.full(int(max(obs.track.max(initial=0), self.tracks.max(initial=0)))
                                 + 1, -1, np.int64)
        self.track_col[self.tracks] = np.arange(self.tracks.size)
        F, P = self.free_frames.size, self.tracks.size
        self.n_rot = 3 * F
        self.n_trans = 0 if fix_translations else 3 * F
        self.off_t = self.n_rot
        self.off_X = self.n_rot + self.n_trans
        self.off_f = self.off_X + 3 * P
        self.off_k = self.off_f + (1 if refine_focal else 0)
        self.off_c = self.off_k + (1 if refine_k1 else 0)
        self.n_params = self.off_c + (2 if refine_principal_point else 0)
        self.sqrt_w = np.sqrt(obs.weight)
        self._split: ColumnSplit | None = None
        self._dense_ok: bool | None = None
        # scale gauge: one translation coordinate of one free frame held by a stiff prior
        self.anchor_col, self.anchor_value, self.anchor_weight = -1, 0.0, 0.0
        if scale_anchor is not None and self.n_trans and self.frame_col[scale_anchor[0]] >= 0:
            frame, axis, self.anchor_value, sensitivity = scale_anchor
            self.anchor_col = self.off_t + 3 * int(self.frame_col[frame]) + int(axis)
            self.anchor_weight = 1e3 * self.loss_scale_px / max(abs(sensitivity), 1e-12)
        #: rows after the observations': the principal point prior's two, then the anchor's
        self.n_prior = 2 * int(self.has_pp_prior) + int(self.anchor_col >= 0)
        self._build_pattern()

    # --- parameter vector -------------------------------------------------------------
    def pack(self, t: np.ndarray, X: np.ndarray, camera: Camera) -> np.ndarray:
        x = np.zeros(self.n_params)
        if self.n_trans:
            x[self.off_t:self.off_X] = t[self.free_frames].ravel()
        x[self.off_X:self.off_f] = X[self.tracks].ravel()
        if self.refine_focal:
            x[self.off_f] = camera.fx
        if self.refine_k1:
            x[self.off_k] = camera.k1
        if self.refine_pp:
            x[self.off_c:self.off_c + 2] = (camera.cx, camera.cy)
        return x

    def camera_columns(self) -> np.ndarray:
        """[nc] rotation and translation columns frame by frame, then the intrinsics."""
        F = self.free_frames.size
        per_frame = [3 * np.arange(F)[:, None] + np.arange(3)[None]]
        if self.n_trans:
            per_frame.append(self.off_t + 3 * np.arange(F)[:, None] + np.arange(3)[None])
        cols = np.concatenate(per_frame, axis=1).ravel()
        return np.r_[cols, np.arange(self.off_f, self.n_params)].astype(np.int64)

    def point_columns(self) -> np.ndarray:
        """[3P] point columns, point by point."""
        return np.arange(self.off_X, self.off_f, dtype=np.int64)

    def column_blocks(self, J: csr_matrix) -> tuple[csr_matrix, csr_matrix]:
        """J's camera-and-intrinsics columns and its point columns (`camera_columns`,
        `point_columns` order), for a Jacobian of this problem."""
        if self._split is None:
            self._split = ColumnSplit(J, self.camera_columns(), self.point_columns())
        return self._split(J)

    def schur(self, J: csr_matrix, point_floor: float) -> SchurPreconditioner:
        """The Schur change of variables at a Jacobian of this problem."""
        if self.dense_schur():
            return SchurPreconditioner.from_observation_blocks(
                self.observation_blocks(J), self.camera_columns(), self.point_columns(),
                point_floor=point_floor)
        return SchurPreconditioner(J, self.camera_columns(), self.point_columns(),
                                   point_floor=point_floor, blocks=self.column_blocks(J))

    def dense_schur(self) -> bool:
        """Whether the Schur build from observation blocks applies: H_pc small enough to
        hold dense, and one observation per (track, frame)."""
        if self._dense_ok is None:
            F, P = self.free_frames.size, self.tracks.size
            nc = F * (6 if self.n_trans else 3) + (self.n_params - self.off_f)
            fc = self.frame_col[self.obs.frame]
            key = self.track_col[self.obs.track][fc >= 0] * max(F, 1) + fc[fc >= 0]
            self._dense_ok = bool(3 * P * nc <= DENSE_SCHUR_MAX_ENTRIES
                                  and np.unique(key).size == key.size)
        return self._dense_ok

    def observation_blocks(self, J: csr_matrix) -> ObservationBlocks:
        """J (a Jacobian of this problem) as per-observation blocks, camera columns in
        `camera_columns` order (a held frame's camera block holds values to be ignored)."""
        c = 6 if self.n_trans else 3
        if self._blocks is not None and self._blocks[0] is J:
            blocks = self._blocks[1]
        else:  # a Jacobian this problem did not just compute: read its entries back
            blocks = np.zeros(self._row_mask.shape)
            blocks[self._row_mask] = J.data[:self._n_obs_entries]
        F = self.free_frames.size
        k = self.n_params - self.off_f
        prior_diag = np.zeros(c * F + k)
        pos = self._n_obs_entries
        if self.has_pp_prior:
            prior_diag[c * F + self.off_c - self.off_f + np.arange(2)] = J.data[pos:pos + 2] ** 2
            pos += 2
        if self.anchor_col >= 0:
            frame, axis = divmod(self.anchor_col - self.off_t, 3)
            prior_diag[c * frame + 3 + axis] = J.data[pos] ** 2
        o = self.obs
        frame, point = self.frame_col[o.frame], self.track_col[o.track]
        if self._pc_index is None:  # the same observations at every step
            self._pc_index = pc_scatter_index(frame, point, c, c * F + k)
        return ObservationBlocks(cam=blocks[:, :, :c], frame=frame,
                                 intr=blocks[:, :, c + 3:], pt=blocks[:, :, c:c + 3],
                                 point=point, num_frames=F,
                                 num_points=self.tracks.size, prior_diag=prior_diag,
                                 pc_index=self._pc_index)

    def principal_point(self, x: np.ndarray) -> tuple[float, float]:
        """(cx, cy) at x, pixels."""
        if self.refine_pp:
            return float(x[self.off_c]), float(x[self.off_c + 1])
        return float(self.camera.cx), float(self.camera.cy)

    def unpack(self, x: np.ndarray, t0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                               float, float]:
        """Rotations [T,3,3], translations [T,3], points [P,3], fx, k1 at x."""
        F = self.free_frames.size
        R = self.R0.copy()
        d = x[:self.n_rot].reshape(F, 3)
        R[self.free_frames] = so3_exp(d) @ self.R0[self.free_frames]
        t = t0.copy()
        if self.n_trans:
            t[self.free_frames] = x[self.off_t:self.off_X].reshape(F, 3)
        X = x[self.off_X:self.off_f].reshape(-1, 3)
        fx = x[self.off_f] if self.refine_focal else self.camera.fx
        k1 = x[self.off_k] if self.refine_k1 else self.camera.k1
        return R, t, X, float(fx), float(k1)

    # --- sparsity pattern -------------------------------------------------------------
    def _build_pattern(self) -> None:
        o = self.obs
        M = len(o)
        fc = self.frame_col[o.frame]
        pc = self.track_col[o.track]
        if (pc < 0).any():
            raise ValueError("observations of tracks outside the problem")
        free = fc >= 0
        # `jacobian` fills [M, 2, c + 3 + k] blocks per observation row: the frame's camera
        # columns, the point's, then the intrinsics, which is ascending column order, so
        # the block entries kept (all but a held frame's camera columns) are the rows' CSR
        # entries in order; the prior rows (principal point, scale anchor) follow, one
        # entry each
        c = 6 if self.n_trans else 3
        self._row_mask = np.ones((M, 2, c + 3 + self.n_params - self.off_f), bool)
        self._row_mask[~free, :, :c] = False
        self._n_obs_entries = int(self._row_mask.sum())
        cols = np.empty(self._row_mask.shape, np.int64)
        cols[:, :, :3] = 3 * fc[:, None, None] + np.arange(3)
        if self.n_trans:
            cols[:, :, 3:6] = self.off_t + 3 * fc[:, None, None] + np.arange(3)
        cols[:, :, c:c + 3] = self.off_X + 3 * pc[:, None, None] + np.arange(3)
        cols[:, :, c + 3:] = np.arange(self.off_f, self.n_params)
        prior_cols = ([self.off_c, self.off_c + 1] if self.has_pp_prior else []) + (
            [self.anchor_col] if self.anchor_col >= 0 else [])
        indices = np.concatenate([cols[self._row_mask], np.array(prior_cols, np.int64)])
        per_row = np.r_[self._row_mask.sum(axis=2).ravel(), np.ones(len(prior_cols), np.int64)]
        index_dtype = np.int32 if max(indices.size, self.n_params) < 2**31 else np.int64
        self._indices = indices.astype(index_dtype)
        self._indptr = np.r_[0, np.cumsum(per_row)].astype(index_dtype)
        self._free = free
        self._blocks: tuple[csr_matrix, np.ndarray] | None = None
        self._pc_index: np.ndarray | None = None  # see observation_blocks

    # --- model ------------------------------------------------------------------------
    def _camera_points(self, x: np.ndarray, t0: np.ndarray):
        R, t, X, fx, k1 = self.unpack(x, t0)
        o = self.obs
        RX = np.einsum("mij,mj->mi", R[o.frame], X[self.track_col[o.track]])
        xc = RX + t[o.frame]
        return R, t, X, fx, k1, RX, xc

    def errors(self, x: np.ndarray, t0: np.ndarray) -> np.ndarray:
        """[M, 2] weighted reprojection errors e_o in pixels (before the robust loss)."""
        _, _, _, fx, k1, _, xc = self._camera_points(x, t0)
        cx, cy = self.principal_point(x)
        z = xc[:, 2]
        mx, my = xc[:, 0] / z, xc[:, 1] / z
        d = 1.0 + k1 * (mx * mx + my * my)
        u = fx * d * mx + cx
        v = fx * self.aspect * d * my + cy
        r = np.stack([u - self.obs.xy[:, 0], v - self.obs.xy[:, 1]], axis=1)
        return r * self.sqrt_w[:, None]

    def _robust(self, e: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c2 = self.loss_scale_px**2
        q, dq = loss_ratio(np.sum(e * e, axis=1) / c2, self.loss)
        phi = np.sqrt(q)
        return phi, dq / (phi * c2), q

    def residuals(self, x: np.ndarray, t0: np.ndarray) -> np.ndarray:
        """[2M (+2)] robustified residuals phi(s_o) e_o, (u, v) interleaved per observation,
        then the principal point prior's two residuals if any; 0.5 * |r|^2 is the cost."""
        e = self.errors(x, t0)
        phi, _, _ = self._robust(e)
        r = (phi[:, None] * e).ravel()
        if self.has_pp_prior:
            prior = self.pp_weight * (np.array(self.principal_point(x)) - self.pp0)
            r = np.concatenate([r, prior])
        if self.anchor_col >= 0:
            r = np.append(r, self.anchor_weight * (x[self.anchor_col] - self.anchor_value))
        return r

    def jacobian(self, x: np.ndarray, t0: np.ndarray) -> csr_matrix:
        """[2M (+2), n_params] analytic Jacobian of `residuals` as a CSR matrix."""
        R, _, _, fx, k1, RX, xc = self._camera_points(x, t0)
        o = self.obs
        M = len(o)
        fy = fx * self.aspect
        iz = 1.0 / xc[:, 2]
        mx, my = xc[:, 0] * iz, xc[:, 1] * iz
        r2 = mx * mx + my * my
        d = 1.0 + k1 * r2
        # robust loss: G = phi I + kappa e e^T on every 2-row block, times the observation
        # weight; written out per entry (numpy's batched 2x2 products are several times
        # slower than these vector operations)
        cx, cy = self.principal_point(x)
        sw = self.sqrt_w
        e0 = (fx * d * mx + cx - o.xy[:, 0]) * sw
        e1 = (fy * d * my + cy - o.xy[:, 1]) * sw
        phi, kappa, _ = self._robust(np.stack([e0, e1], axis=1))
        g00, g01, g11 = (phi + kappa * e0 * e0) * sw, kappa * e0 * e1 * sw, (
            phi + kappa * e1 * e1) * sw
        # H = G D_pi, D_pi = d(u, v) / d(mx, my)
        p00, p01 = fx * (d + 2 * k1 * mx * mx), fx * 2 * k1 * mx * my
        p10, p11 = fy * 2 * k1 * mx * my, fy * (d + 2 * k1 * my * my)
        h = ((g00 * p00 + g01 * p10, g00 * p01 + g01 * p11),
             (g01 * p00 + g11 * p10, g01 * p01 + g11 * p11))
        c = 6 if self.n_trans else 3
        k = self.n_params - self.off_f
        blocks = np.empty((M, 2, c + 3 + k))  # per observation row: camera, point, intrinsics
        J_xc = blocks[:, :, c - 3:c]  # d/d(camera point), in the translation slots if any
        for r in range(2):
            J_xc[:, r, 0] = h[r][0] * iz
            J_xc[:, r, 1] = h[r][1] * iz
            J_xc[:, r, 2] = -(h[r][0] * mx + h[r][1] * my) * iz
        blocks[:, :, c:c + 3] = J_xc @ R[o.frame]
        # rotation: d(R X)/d(d) = -skew(R X) J_l(d), and a @ skew(v) = a x v; held frames get
        # values the pattern drops
        Jl = so3_left_jacobian(x[:self.n_rot].reshape(-1, 3))[np.maximum(
            self.frame_col[o.frame], 0)]
        blocks[:, :, :3] = -np.cross(J_xc, RX[:, None, :]) @ Jl
        col = c + 3
        for r, (gu, gv) in enumerate(((g00, g01), (g01, g11))):
            q = col
            if self.refine_focal:
                blocks[:, r, q] = gu * d * mx + gv * self.aspect * d * my
                q += 1
            if self.refine_k1:
                blocks[:, r, q] = gu * fx * r2 * mx + gv * fy * r2 * my
                q += 1
            if self.refine_pp:
                blocks[:, r, q], blocks[:, r, q + 1] = gu, gv
        data = blocks[self._row_mask]  # row by row, columns ascending: CSR order
        priors = []
        if self.has_pp_prior:
            priors.append(np.array(self.pp_weight, dtype=np.float64))
        if self.anchor_col >= 0:
            priors.append(np.array([self.anchor_weight]))
        if priors:
            data = np.concatenate([data] + priors)
        J = csr_matrix((data, self._indices, self._indptr),
                       shape=(2 * M + self.n_prior, self.n_params))
        self._blocks = (J, blocks)
        return J


def block_jacobi(J: csr_matrix, prob: BAProblem) -> csr_matrix:
    """Block-diagonal P with P_b = (J_b^T J_b + eps)^(-1/2) per camera, point and intrinsic.

    Args:
        J: [2M, n] Jacobian of `prob` at the reference point.
        prob: the problem (for the column layout).
    Returns:
        [n, n] CSR matrix; J @ P has unit-scaled, decorrelated blocks.
    """
    F = prob.free_frames.size
    P = prob.tracks.size
    cam_blocks = [np.arange(3 * f, 3 * f + 3) for f in range(F)]
    if prob.n_trans:
        cam_blocks = [np.r_[b, prob.off_t + b] for b in cam_blocks]
    groups = []
    if F:
        groups.append(np.stack(cam_blocks))
    if P:
        groups.append(prob.off_X + np.arange(3 * P).reshape(P, 3))
    if prob.n_params > prob.off_f:
        groups.append(np.arange(prob.off_f, prob.n_params)[:, None])
    col_sq = np.asarray(J.multiply(J).sum(axis=0)).ravel()
    rows, cols, vals = [], [], []
    Jc = J.tocsc()
    for idx in groups:
        k = idx.shape[1]
        if k == 1:
            Pb = (1.0 / np.sqrt(np.maximum(col_sq[idx[:, 0]], 1e-300)))[:, None, None]
        else:
            # J_b^T J_b per block from the columns' inner products
            H = np.zeros((idx.shape[0], k, k))
            for a in range(k):
                ca = Jc[:, idx[:, a]]
                for b in range(a, k):
                    cb = Jc[:, idx[:, b]]
                    H[:, a, b] = H[:, b, a] = np.asarray(ca.multiply(cb).sum(axis=0)).ravel()
            w, V = np.linalg.eigh(H)
            w = np.maximum(w, 1e-10 * np.maximum(w[:, -1:], 1e-300))
            Pb = (V * w[:, None, :] ** -0.5) @ np.swapaxes(V, 1, 2)
        rows.append(np.repeat(idx, k, axis=1).ravel())
        cols.append(np.tile(idx, (1, k)).ravel())
        vals.append(Pb.ravel())
    n = prob.n_params
    return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(n, n))


def scale_anchor(R: np.ndarray, t: np.ndarray, frames: np.ndarray, root: int
                 ) -> tuple[int, int, float, float] | None:
    """(frame, axis, value, sensitivity) fixing BA's scale gauge, or None.

    With the root pose fixed, scaling the scene about the root's centre c_r by s moves
    camera k's translation t_k = -R_k c_k along -R_k (c_k - c_r). Holding the coordinate
    of the frame farthest from the root that moves most with s fixes the scale, as
    COLMAP fixes one coordinate of a second camera; without it BA can shrink the whole
    scene towards the root on degenerate tracks (seen on a real clip: points and cameras
    within 1e-13 of each other, passing as a trajectory).

    Args:
        R, t: [T, 3, 3], [T, 3] cam_from_world. frames: [F] frames in the problem.
        root: the fixed frame.
    Returns:
        The anchor, or None when no frame is away from the root.
    """
    free = np.array([f for f in frames if f != root], np.int64)
    if free.size == 0:
        return None
    c = -np.einsum("fji,fj->fi", R[free], t[free])
    c_root = -R[root].T @ t[root]
    away = np.linalg.norm(c - c_root, axis=1)
    k = int(np.argmax(away))
    if not away[k] > 0:
        return None
    sens = -R[free[k]] @ (c[k] - c_root)
    axis = int(np.argmax(np.abs(sens)))
    return int(free[k]), axis, float(t[free[k], axis]), float(sens[axis])


def bundle_adjust(
    R: np.ndarray,
    t: np.ndarray,
    points: np.ndarray,
    camera: Camera,
    obs: Observations,
    root: int,
    options: BundleAdjustmentOptions | None = None,
    callback: Callable[[], None] | None = None,
) -> BundleAdjustmentResult:
    """Refine poses, points and the camera by robust least squares; drop outliers; repeat.

    Args:
        R: [T, 3, 3], t: [T, 3] cam_from_world (frames with NaN are left out).
        points: [N, 3] initial points (tracks with NaN are left out).
        camera: initial camera (principal point fixed unless refine_principal_point).
        obs: M observations with weights (zero-weight observations are left out).
        root: frame whose pose is held fixed.
        options: loss, tolerances, rounds.
        callback: called at every residual evaluation (may raise to stop).
    Returns:
        A BundleAdjustmentResult.
    """
    opts = options or BundleAdjustmentOptions()
    if opts.loss not in LOSSES:
        raise ValueError(f"loss must be one of {LOSSES}, got {opts.loss!r}")
    if opts.tr_solver not in ("lsmr", "exact"):
        raise ValueError(f"tr_solver must be 'lsmr' or 'exact', got {opts.tr_solver!r}")
    if opts.preconditioner not in PRECONDITIONERS:
        raise ValueError(f"preconditioner must be one of {PRECONDITIONERS}, "
                         f"got {opts.preconditioner!r}")
    if opts.schur_step not in SCHUR_STEPS:
        raise ValueError(f"schur_step must be one of {SCHUR_STEPS}, got {opts.schur_step!r}")
    if opts.preconditioner == "schur" and opts.tr_solver != "lsmr":
        raise ValueError("preconditioner 'schur' needs tr_solver 'lsmr'")
    if opts.preconditioner == "auto":
        has_pose = posed_frames(R, t)
        n_free = int(np.unique(obs.frame[has_pose[obs.frame]]).size)
        schur = opts.tr_solver == "lsmr" and n_free <= opts.max_schur_frames
        opts = replace(opts, preconditioner="schur" if schur else "block_jacobi")
    R = R.copy()
    t = t.copy()
    X = points.copy()
    cam = camera
    posed = posed_frames(R, t)
    if not posed[root]:
        raise ValueError(f"root frame {root} has no pose")
    active = posed[obs.frame] & np.isfinite(X[obs.track]).all(axis=1) & (obs.weight > 0)
    n_eval = 0
    solve_time = 0.0
    initial_cost = final_cost = float("nan")
    status = ""
    for rnd in range(max(opts.num_rounds, 1)):
        counts = np.bincount(obs.track[active], minlength=X.shape[0])
        active &= counts[obs.track] >= opts.min_track_length
        sub = obs.subset(active)
        if len(sub) == 0:
            break
        frames = np.unique(np.r_[sub.frame, root])
        tracks = np.unique(sub.track)
        t_start = time.perf_counter()
        anchor = (scale_anchor(R, t, frames, root)
                  if opts.fix_scale and not opts.fix_translations else None)
        problem = partial(_round_problem, obs=sub, frames=frames, root=root, tracks=tracks,
                          camera=cam, opts=opts, anchor=anchor)
        free_camera = opts.refine_focal or opts.refine_k1 or opts.refine_principal_point
        if rnd == 0 and opts.hold_camera_first and free_camera:
            prob, x, res, nfev, t = _held_then_free(problem, R, t, X, cam, opts, callback)
        else:
            prob = problem(R, True)
            x, res, nfev = _solve(prob, prob.pack(t, X, cam), t, opts, callback)
            if (rnd == 0 and opts.camera_stall_rescue and free_camera
                    and res["message"].startswith("stalled")
                    and res["cost"] > (1 - opts.camera_stall_rescue_gain) * res["initial_cost"]):
                prob_h, x_h, res_h, nfev_h, t_h = _held_then_free(problem, R, t, X, cam, opts,
                                                                  callback)
                nfev += nfev_h
                logger.debug("BA round 0 stalled at %.6g: from the held-camera solve %.6g",
                             res["cost"], res_h["cost"])
                if res_h["cost"] < res["cost"]:
                    prob, x, res, t = prob_h, x_h, res_h, t_h
        t_fixed = t
        initial_cost = res["initial_cost"]
        solve_time += time.perf_counter() - t_start
        n_eval += nfev
        status = res["message"]
        Rn, tn, Xp, fx, k1 = prob.unpack(x, t_fixed)
        final_cost = res["cost"]
        R, t = Rn, tn
        X[tracks] = Xp
        cx, cy = prob.principal_point(x)
        cam = Camera(cam.width, cam.height, fx, fx * prob.aspect, cx, cy, k1)
        logger.debug("BA round %d: %d obs, %d points, cost %.6g -> %.6g, %d evals, %.2fs, f=%.2f",
                     rnd, len(sub), tracks.size, initial_cost, final_cost, nfev,
                     time.perf_counter() - t_start, fx)
        if rnd == opts.num_rounds - 1:
            break
        err = np.full(len(obs), np.inf)
        err[active] = np.linalg.norm(prob.errors(x, t_fixed), axis=1) / np.maximum(
            prob.sqrt_w, 1e-300)
        new = active & (err <= opts.max_reproj_error_px)
        if np.array_equal(new, active):
            break
        active = new
    return BundleAdjustmentResult(R=R, t=t, points=X, camera=cam, obs_inlier=active,
                                  initial_cost=initial_cost, final_cost=final_cost,
                                  num_evaluations=n_eval, solve_time_s=solve_time, status=status)


def _round_problem(R: np.ndarray, free: bool, *, obs: Observations, frames: np.ndarray,
                   root: int, tracks: np.ndarray, camera: Camera,
                   opts: BundleAdjustmentOptions, anchor) -> BAProblem:
    """One round's BAProblem from rotations R [T, 3, 3], with the camera free as opts says
    when free, else held."""
    return BAProblem(R, obs, frames, root, tracks, camera, free and opts.refine_focal,
                     free and opts.refine_k1, opts.fix_translations, opts.loss,
                     opts.loss_scale_px, free and opts.refine_principal_point,
                     _pp_prior(opts), anchor)


def _held_then_free(problem: Callable[[np.ndarray, bool], BAProblem], R: np.ndarray,
                    t: np.ndarray, X: np.ndarray, cam: Camera, opts: BundleAdjustmentOptions,
                    callback: Callable[[], None] | None
                    ) -> tuple[BAProblem, np.ndarray, dict, int, np.ndarray]:
    """One solve with the camera held, then one with it free from there (see
    BundleAdjustmentOptions.hold_camera_first). problem(R0, free) builds the round's
    problem; R [T, 3, 3], t [T, 3], X [N, 3] the start. Returns the free problem, its
    solution, its result (initial cost: the held solve's), the evaluations of both and the
    translations [T, 3] the free problem is relative to."""
    held = problem(R, False)
    xh, res_h, nfev_h = _solve(held, held.pack(t, X, cam), t, opts, callback)
    R_h, t_h, X_h = held.unpack(xh, t)[:3]
    X = X.copy()
    X[held.tracks] = X_h
    prob = problem(R_h, True)
    x, res, nfev = _solve(prob, prob.pack(t_h, X, cam), t_h, opts, callback)
    return prob, x, dict(res, initial_cost=res_h["initial_cost"]), nfev_h + nfev, t_h


def _lsmr_options(opts: BundleAdjustmentOptions) -> dict:
    """tr_options for least_squares' LSMR (empty for the exact solver)."""
    if opts.tr_solver != "lsmr":
        return {}
    # LSMR's default tolerances stop it after a step or two on BA (the residual is
    # dominated by noise): iterate to lsmr_max_iterations instead
    return {"atol": opts.lsmr_tolerance, "btol": opts.lsmr_tolerance, "conlim": 0.0,
            "maxiter": opts.lsmr_max_iterations}


def _solve(prob: BAProblem, x_ref: np.ndarray, t_fixed: np.ndarray,
           opts: BundleAdjustmentOptions, callback: Callable[[], None] | None
           ) -> tuple[np.ndarray, dict, int]:
    """least_squares on one problem from x_ref; returns x, {initial_cost, cost, message}, nfev."""
    if opts.preconditioner == "schur":
        if (opts.schur_step == "lm" and opts.inner_point_iterations == 0
                and prob.dense_schur()):
            return _solve_lm(prob, x_ref, t_fixed, opts, callback)
        return _solve_schur(prob, x_ref, t_fixed, opts, callback)
    P = block_jacobi(prob.jacobian(x_ref, t_fixed), prob)

    def fun(y):
        if callback is not None:
            callback()
        return prob.residuals(x_ref + P @ y, t_fixed)

    def jac(y):
        return (prob.jacobian(x_ref + P @ y, t_fixed) @ P).tocsr()

    initial_cost = 0.5 * float(np.sum(prob.residuals(x_ref, t_fixed) ** 2))
    res = least_squares(fun, np.zeros(prob.n_params), jac=jac, method="trf", loss="linear",
                        x_scale="jac", tr_solver=opts.tr_solver,
                        tr_options=_lsmr_options(opts), max_nfev=opts.max_iterations,
                        ftol=opts.function_tolerance, xtol=opts.parameter_tolerance,
                        gtol=opts.gradient_tolerance, verbose=opts.verbose)
    return x_ref + P @ res.x, {"initial_cost": initial_cost, "cost": float(res.cost),
                               "message": res.message}, int(res.nfev)


def _solve_lm(prob: BAProblem, x_ref: np.ndarray, t_fixed: np.ndarray,
              opts: BundleAdjustmentOptions, callback: Callable[[], None] | None
              ) -> tuple[np.ndarray, dict, int]:
    """Levenberg-Marquardt with Marquardt's diagonal, each step solved exactly through the
    points' Schur complement (`sfm.schur.DampedNormalEquations`); returns x,
    {initial_cost, cost, message}, and the residual evaluations (one per trial step).

    The trust radius (1 / damping) is updated as Ceres does: after a step taken with gain
    ratio rho, radius / max(1/3, 1 - (2 rho - 1)^3); after a rejected one divided by v, v
    doubling while they fail. Stopping rules as `_solve_schur`'s (stall, ftol, xtol, gtol).
    """
    x = x_ref
    J = prob.jacobian(x, t_fixed)
    r = prob.residuals(x, t_fixed)
    cost = initial_cost = 0.5 * float(r @ r)
    cam_cols, pt_cols = prob.camera_columns(), prob.point_columns()
    radius, v = opts.lm_initial_radius, 2.0
    nfev, message = 0, "no step taken"
    history = [cost]  # cost after each trial (rejected ones repeat it)
    while nfev < opts.max_iterations:
        stop = _stalled(history, opts)
        if stop:
            message = stop
            break
        g = J.T @ r
        if float(np.max(np.abs(g), initial=0.0)) <= opts.gradient_tolerance:
            message = "`gtol` termination condition is satisfied."
            break
        equations = DampedNormalEquations(prob.observation_blocks(J), g[cam_cols], g[pt_cols],
                                          opts.schur_point_floor)
        taken = False
        while nfev < opts.max_iterations and not taken:
            nfev += 1
            solved = equations.step(1.0 / radius)
            if solved is not None:
                if callback is not None:
                    callback()
                d = np.empty(prob.n_params)
                d[cam_cols], d[pt_cols] = solved
                r_t = prob.residuals(x + d, t_fixed)
                cost_t = 0.5 * float(r_t @ r_t)
                Jd = J @ d
                predicted = -float(r @ Jd) - 0.5 * float(Jd @ Jd)
                rho = (cost - cost_t) / predicted if predicted > 0 else -1.0
                taken = bool(np.isfinite(cost_t) and rho > LM_MIN_GAIN_RATIO)
            history.append(cost_t if taken else cost)
            if not taken:
                radius /= v
                v *= 2.0
                message = "step rejected"
                if radius < LM_MIN_RADIUS:
                    message = "trust radius below its minimum"
                    break
        if not taken:
            break
        converged = cost - cost_t <= opts.function_tolerance * cost
        x, r, cost = x + d, r_t, cost_t
        radius = min(radius / max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), LM_MAX_RADIUS)
        v = 2.0
        stop = _converged(converged, d, x, opts)
        message = stop or "step taken"
        if stop:
            break
        J = prob.jacobian(x, t_fixed)
    return x, {"initial_cost": initial_cost, "cost": cost, "message": message}, nfev


def _stalled(history: list[float], opts: BundleAdjustmentOptions) -> str | None:
    """The stopping message when the last opts.stall_steps steps (costs in history, one per
    step) together lowered the cost by less than opts.stall_tolerance of it (0: never)."""
    k = opts.stall_steps
    if opts.stall_tolerance > 0 and k > 0 and len(history) > k and (
            history[-k - 1] - history[-1] <= opts.stall_tolerance * history[-k - 1]):
        return f"stalled: cost down less than {opts.stall_tolerance:g} in {k} steps"
    return None


def _converged(cost_converged: bool, step: np.ndarray, x: np.ndarray,
               opts: BundleAdjustmentOptions) -> str | None:
    """The stopping message after a step taken (step [n], x [n] after it): ftol when the
    cost converged, xtol when the step is below opts.parameter_tolerance of x; else None."""
    if cost_converged:
        return "`ftol` termination condition is satisfied."
    if float(np.linalg.norm(step)) <= opts.parameter_tolerance * (
            opts.parameter_tolerance + float(np.linalg.norm(x))):
        return "`xtol` termination condition is satisfied."
    return None


#: `_solve_lm`: a step is taken when it achieves this fraction of the decrease its model
#: predicts (Ceres' min_relative_decrease), and the trust radius stays in this range
LM_MIN_GAIN_RATIO = 1e-3
LM_MIN_RADIUS = 1e-32
LM_MAX_RADIUS = 1e16


def _solve_schur(prob: BAProblem, x_ref: np.ndarray, t_fixed: np.ndarray,
                 opts: BundleAdjustmentOptions, callback: Callable[[], None] | None
                 ) -> tuple[np.ndarray, dict, int]:
    """least_squares one trust-region step at a time, each in variables whitened at the
    current point (sfm.schur), so every step is an exact Schur-complement step.

    A change of variables is only exact where it is built, and least_squares cannot change
    its variables between iterations; so each call takes one step (max_nfev=2: the start,
    one trial) and this loop keeps the trust radius across calls with the usual
    actual-to-predicted reduction rule (the radius is in units of the Gauss-Newton step
    length, which J P orthonormal makes |P^T g|). The Jacobian least_squares evaluates at
    an accepted step is the next step's J.
    """
    tr_options = _lsmr_options(opts)
    x = x_ref
    J = prob.jacobian(x, t_fixed)
    r = prob.residuals(x, t_fixed)
    cost = initial_cost = 0.5 * float(r @ r)
    radius, nfev, message = 1.0, 0, "no step taken"
    history = [cost]  # cost after each step (rejected steps repeat it)
    while nfev < opts.max_iterations:
        stop = _stalled(history, opts)
        if stop:
            message = stop
            break
        pre = prob.schur(J, opts.schur_point_floor)
        g_norm = float(np.linalg.norm(pre.from_x_dual(J.T @ r)))
        if g_norm <= opts.gradient_tolerance:
            message = "`gtol` termination condition is satisfied."
            break
        seen: dict = {}

        def fun(y, x0=x, r0=r, pre=pre, seen=seen):
            if not y.any():
                return r0
            if callback is not None:
                callback()
            seen["y"] = y.copy()
            seen["r"] = prob.residuals(x0 + pre.to_x(y), t_fixed)
            return seen["r"]

        def jac(y, x0=x, J0=J, pre=pre, seen=seen):
            if y.any():
                J0 = seen["J"] = prob.jacobian(x0 + pre.to_x(y), t_fixed)
            return pre.operator(J0)

        res = least_squares(fun, np.zeros(prob.n_params), jac=jac, method="trf",
                            loss="linear", x_scale=radius * g_norm, tr_solver="lsmr",
                            tr_options=dict(tr_options), max_nfev=2,
                            ftol=opts.function_tolerance, xtol=opts.parameter_tolerance,
                            gtol=opts.gradient_tolerance, verbose=opts.verbose)
        nfev += 1
        if opts.inner_point_iterations > 0 and "y" in seen and (
                not res.x.any() or float(res.cost) >= cost):
            # the trial least_squares rejected may be downhill once its points follow
            y = seen["y"]
            x_t, r_t = x + pre.to_x(y), seen["r"]
            if np.isfinite(r_t).all():
                J_t = prob.jacobian(x_t, t_fixed)
                x_in, r_in = _point_step(prob, x_t, r_t, J_t, t_fixed)
                cost_in = 0.5 * float(r_in @ r_in)
                if cost_in < cost:
                    res.x, res.cost = y, cost_in
                    seen["r"], seen["J"] = r_in, prob.jacobian(x_in, t_fixed)
                    seen["inner_done"] = x_in
        step = pre.to_x(res.x)
        history.append(min(cost, float(res.cost)))
        if not res.x.any() or float(res.cost) >= cost:
            radius *= 0.25  # rejected: least_squares has already left x where it was
            message = res.message
            if radius < 1e-10:
                break
            continue
        Jd = J @ step
        predicted = -float(r @ Jd) - 0.5 * float(Jd @ Jd)
        actual = cost - float(res.cost)
        x, r, J = seen.get("inner_done", x + step), seen["r"], seen.get("J")
        if J is None:
            J = prob.jacobian(x, t_fixed)
        for _ in range(opts.inner_point_iterations - ("inner_done" in seen)):
            x_in, r_in = _point_step(prob, x, r, J, t_fixed)
            cost_in = 0.5 * float(r_in @ r_in)
            if not cost_in < float(res.cost):
                break
            actual += float(res.cost) - cost_in
            res.cost, x, r = cost_in, x_in, r_in
            J = prob.jacobian(x, t_fixed)
            history[-1] = cost_in
        ratio = actual / predicted if predicted > 0 else 0.0
        step_len = float(np.linalg.norm(res.x)) / (radius * g_norm)
        if ratio < 0.25:
            radius *= 0.25
        elif ratio > 0.75 and step_len > 0.95:
            radius = min(2.0 * radius, 1e3)
        converged = actual <= opts.function_tolerance * cost
        cost = float(res.cost)
        stop = _converged(converged, step, x, opts)
        message = stop or res.message
        if stop:
            break
    return x, {"initial_cost": initial_cost, "cost": cost, "message": message}, nfev


def _point_step(prob: BAProblem, x: np.ndarray, r: np.ndarray, J: csr_matrix,
                t_fixed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One Gauss-Newton step of the points alone (cameras held: 3x3 per point), kept for
    each point whose own cost it lowers; returns (x, residuals at x).

    With the cameras held the points are independent problems, so each is accepted on its
    own: a point seen along nearly one ray takes a huge depth step, which may lower the
    total cost while leaving that point behind its cameras."""
    _, J_p = prob.column_blocks(J)
    P = prob.tracks.size
    H = point_blocks(J_p, P)
    g = (J_p.T @ r).reshape(P, 3)
    scale = np.maximum(np.trace(H, axis1=1, axis2=2), 1e-300)[:, None, None]
    H = H + 1e-6 * scale * np.eye(3)  # a little damping along poorly seen directions
    dX = -np.linalg.solve(H, g[..., None])[..., 0]  # [P, 3]
    x_new = x.copy()
    x_new[prob.off_X:prob.off_f] += dX.ravel()
    r_new = prob.residuals(x_new, t_fixed)
    M = len(prob.obs)
    point_of_obs = prob.track_col[prob.obs.track]
    before = np.bincount(point_of_obs, (r[:2 * M] ** 2).reshape(M, 2).sum(1), P)
    after = np.bincount(point_of_obs, (r_new[:2 * M] ** 2).reshape(M, 2).sum(1), P)
    # a point seen along nearly one ray fits as well at infinity behind its cameras (it
    # projects to the same pixels): moves beyond half its nearest depth, or behind a
    # camera, are not taken
    z_old = prob._camera_points(x, t_fixed)[-1][:, 2]
    z_new = prob._camera_points(x_new, t_fixed)[-1][:, 2]
    near = np.full(P, np.inf)
    np.minimum.at(near, point_of_obs, z_old)
    behind = np.bincount(point_of_obs, ~(z_new > 0), P) > 0
    worse = ~(after < before) | behind | ~(np.linalg.norm(dX, axis=1) <= 0.5 * near)
    if worse.any():
        X_cols = prob.off_X + 3 * np.flatnonzero(worse)[:, None] + np.arange(3)
        x_new[X_cols] = x[X_cols]
        rows = np.repeat(worse[point_of_obs], 2)
        r_new[:2 * M][rows] = r[:2 * M][rows]
    return x_new, r_new


def principal_point_std_px(R: np.ndarray, t: np.ndarray, points: np.ndarray, camera: Camera,
                           obs: Observations, root: int, options: BundleAdjustmentOptions,
                           sigma_px: float) -> np.ndarray:
    """Standard deviations of (cx, cy) at a BA solution, from the reduced camera system.

    The covariance of the parameters is sigma^2 (J^T J)^-1 (J of the robustified, weighted
    residuals, the principal point prior included); its intrinsics block is that of the
    inverse of the Schur complement S (points eliminated), see sfm.schur.

    Args:
        R, t, points, camera, obs, root: a BA solution and its observations (all kept).
        options: the BA options (loss, prior; the principal point is refined here).
        sigma_px: noise level per axis, pixels.
    Returns:
        [2] standard deviations of cx and cy, pixels.

    With more than options.max_schur_frames posed frames the system is that of an evenly
    spaced subset of them (the root kept): its S is dense, 0.25 GB at 940 frames and
    quadratic beyond. Fewer observations can only widen the covariance, so the long-clip
    answer errs towards holding the principal point.
    """
    posed = posed_frames(R, t)
    frames = np.flatnonzero(posed)
    if frames.size > options.max_schur_frames:
        subset = frames[np.round(np.linspace(0, frames.size - 1,
                                             options.max_schur_frames)).astype(np.int64)]
        posed = np.zeros_like(posed)
        posed[np.r_[subset, root]] = True
    ok = posed[obs.frame] & np.isfinite(points[obs.track]).all(axis=1) & (obs.weight > 0)
    sub = obs.subset(ok)
    prob = BAProblem(R, sub, np.unique(np.r_[sub.frame, root]), root, np.unique(sub.track),
                     camera, options.refine_focal, options.refine_k1,
                     options.fix_translations, options.loss, options.loss_scale_px, True,
                     _pp_prior(options))
    x = prob.pack(t, points, camera)
    pre = SchurPreconditioner(prob.jacobian(x, t), prob.camera_columns(),
                              prob.point_columns(), point_floor=options.schur_point_floor)
    # the principal point's columns are the last two of the reduced system
    E = np.zeros((pre.nc, 2))
    E[-2:, :] = np.eye(2)
    Z = scipy.linalg.cho_solve((pre.L, True), E)
    return sigma_px * np.sqrt(np.maximum(np.diag(Z[-2:, :]), 0.0))


def _pp_prior(opts: BundleAdjustmentOptions) -> float | tuple[float, float]:
    """The principal point prior sigmas, per axis where given."""
    if opts.principal_point_prior_xy is not None:
        return tuple(opts.principal_point_prior_xy)
    return opts.principal_point_prior
