"""Global positioning: camera translations and points jointly, from known rotations.

With rotations R_i (cam_from_world) known, every observation m = (m_x, m_y) (normalised
coordinates) of point X_j in frame i gives two equations linear in X_j and t_i:

    (R_i X_j + t_i)_x - m_x (R_i X_j + t_i)_z = 0
    (R_i X_j + t_i)_y - m_y (R_i X_j + t_i)_z = 0

Dividing by the depth z turns them into the reprojection error (x/z - m_x, y/z - m_y).
We solve the homogeneous system in the least-squares sense with the gauge fixed by
t_root = 0 and sum_i |t_i|^2 = 1 (the smallest eigenvector of the camera system; a
linear depth constraint instead lets one far point take all the scale while everything
else collapses), by iteratively reweighted least squares: weights 1 / z^2 from the
previous iterate (reprojection error) times Cauchy weights on the pixel error (robust to
outlier tracks). The result is rescaled to a mean depth of one. Unlike translation averaging from
pairwise directions, this sees the spacing of cameras moving along a straight line,
which video often does (GLOMAP's argument for joint positioning).

Each iterate is exact: the points are eliminated by a Schur complement and the dense
3F x 3F camera system is solved by a symmetric eigendecomposition.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from sfm.geometry import pixels_to_normalized, segment_sum
from sfm.scene import Observations

__all__ = ["GlobalPositioningOptions", "PositioningResult", "global_positioning",
           "resect_translations", "truncated_mean_sq"]

logger = logging.getLogger(__name__)


@dataclass
class GlobalPositioningOptions:
    """Linear known-rotation positioning with IRLS."""

    num_iterations: int = 10
    #: Cauchy scales in pixels for the successive iterations (the last one repeats)
    robust_scales_px: tuple[float, ...] = (64.0, 32.0, 16.0, 8.0, 4.0, 2.0)
    #: frames with fewer observations are left unregistered
    min_observations_per_frame: int = 8
    #: tracks processed per block when forming the Schur complement (memory bound)
    block_tracks: int = 1000
    #: frames whose fraction of inlier observations (robust weight > 0.5) ends below this
    #: are resected from the points (see `resect_translations`); 0 disables it
    min_frame_inlier_ratio: float = 0.5
    resection_iterations: int = 10
    #: the iterate returned is the one with the lowest mean truncated squared reprojection
    #: error, min(e^2, c^2) with this c in pixels (c^2 behind the camera): the reweighting
    #: is not monotone and can walk from a good first iterate into the collapsed solution
    #: (eval clip 3 with clean labels: 0.7 px median error at iteration 0, 12 px at 9)
    selection_truncation_px: float = 4.0


@dataclass
class PositioningResult:
    """Result of `global_positioning`.

    - t: [T, 3] cam_from_world translations (NaN for frames not positioned).
    - points: [N, 3] world points (NaN for tracks without observations).
    - error_px: [M] reprojection error of each observation (inf behind the camera).
    - weight: [M] final robust weight of each observation, in [0, 1].
    """

    t: np.ndarray
    points: np.ndarray
    error_px: np.ndarray
    weight: np.ndarray


def global_positioning(
    R: np.ndarray,
    K: np.ndarray,
    obs: Observations,
    num_tracks: int,
    root: int,
    options: GlobalPositioningOptions | None = None,
) -> PositioningResult:
    """Camera translations and world points from rotations and track observations.

    Args:
        R: [T, 3, 3] cam_from_world rotations (NaN rows: frame not registered).
        K: [3, 3] intrinsics.
        obs: M observations (track, frame, xy pixels, weight); observations of frames
            with NaN rotations are ignored.
        num_tracks: N.
        root: frame whose camera centre is the origin (t_root = 0); needs a rotation.
        options: iteration count and robust schedule.
    Returns:
        A PositioningResult. Scale: the mean absolute depth of the observations is one.
    Raises:
        ValueError: root without a rotation or inconsistent shapes.
    """
    opts = options or GlobalPositioningOptions()
    T = R.shape[0]
    if R.shape != (T, 3, 3):
        raise ValueError(f"R: expected [T, 3, 3], got {list(R.shape)}")
    if not np.isfinite(R[root]).all():
        raise ValueError(f"root frame {root} has no rotation")
    known = np.isfinite(R).all(axis=(1, 2))
    use = known[obs.frame] & (obs.weight > 0)
    counts = np.bincount(obs.frame[use], minlength=T)
    known &= counts >= opts.min_observations_per_frame
    known[root] = True
    use = known[obs.frame] & (obs.weight > 0)
    per_track = np.bincount(obs.track[use], minlength=num_tracks)
    use &= per_track[obs.track] >= 2

    M_all = len(obs)
    fr, tr = obs.frame[use], obs.track[use]
    tracks_used, jj = np.unique(tr, return_inverse=True)
    n_pts = tracks_used.size
    f_px = 0.5 * (K[0, 0] + K[1, 1])
    m = pixels_to_normalized(obs.xy[use], K)
    Ro = R[fr]
    # [M, 2, 3]: coefficients of X_j in the two equations
    a = np.stack([Ro[:, 0] - m[:, :1] * Ro[:, 2], Ro[:, 1] - m[:, 1:] * Ro[:, 2]], axis=1)
    M = len(fr)
    c = np.zeros((M, 2, 3))
    c[:, 0, 0] = 1.0
    c[:, 1, 1] = 1.0
    c[:, 0, 2] = -m[:, 0]
    c[:, 1, 2] = -m[:, 1]

    frames_free = np.flatnonzero(known & (np.arange(T) != root))
    col = np.full(T, -1, np.int64)
    col[frames_free] = np.arange(frames_free.size)
    F = frames_free.size
    oc = col[fr]  # camera column per observation (-1 for the root)
    free = oc >= 0

    s = obs.weight[use].astype(np.float64).copy()  # residual weights
    t = np.zeros((T, 3))
    X = np.zeros((n_pts, 3))
    err = np.zeros(M)
    robust = np.ones(M)
    t_prev, X_prev = t, X
    best_score, best = np.inf, None
    # An iterate collapsing onto the cameras has denormal depths and so infinite weights
    # below; it scores inf / NaN and is never kept as the best. Its arithmetic stays as
    # it is (a depth floor changed the answer on 6 of 27 end-to-end clips, 7th session),
    # without printing floating-point warnings at the user (clips/pillow.mp4).
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        for it in range(opts.num_iterations):
            V = segment_sum(s[:, None, None] * np.einsum("mki,mkj->mij", a, a), jj, n_pts)
            tr_V = np.trace(V, axis1=1, axis2=2)
            V += (1e-8 * np.maximum(tr_V, 1e-300))[:, None, None] * np.eye(3)
            W = s[:, None, None] * np.einsum("mki,mkj->mij", c, a)  # [M, 3(t), 3(X)]
            U = segment_sum(s[:, None, None] * np.einsum("mki,mkj->mij", c, c), fr, T)

            L = np.linalg.cholesky(V)  # V = L L^T
            Linv = np.linalg.inv(L)
            Vinv = np.swapaxes(Linv, 1, 2) @ Linv
            S = np.zeros((3 * F, 3 * F))
            for k, fk in enumerate(frames_free):
                S[3 * k:3 * k + 3, 3 * k:3 * k + 3] = U[fk]
            B = W @ np.swapaxes(Linv[jj], 1, 2)  # W_o L_j^-T, [M, 3, 3]
            order = np.argsort(jj, kind="stable")
            starts = np.searchsorted(jj[order], np.arange(0, n_pts, opts.block_tracks))
            bounds = list(starts) + [M]
            for b0, b1 in zip(bounds[:-1], bounds[1:], strict=True):
                sel = order[b0:b1]
                sel = sel[free[sel]]
                if sel.size == 0:
                    continue
                j0 = jj[order[b0]]
                width = int(jj[sel].max() - j0 + 1)
                Bd = np.zeros((3 * F, 3 * width))
                rows = (3 * oc[sel])[:, None, None] + np.arange(3)[None, :, None]
                cols = (3 * (jj[sel] - j0))[:, None, None] + np.arange(3)[None, None, :]
                Bd[rows, cols] = B[sel]
                S -= Bd @ Bd.T
            S = 0.5 * (S + S.T)
            if F == 0:
                break
            # min t^T S t subject to sum |c_i - c_root|^2 = sum |t_i|^2 = 1: smallest eigenvector
            evals, evecs = np.linalg.eigh(S)
            t = np.zeros((T, 3))
            t[frames_free] = evecs[:, 0].reshape(F, 3)
            WtT = segment_sum(np.einsum("mij,mi->mj", W[free], t[fr[free]]), jj[free], n_pts)
            X = -np.einsum("nij,nj->ni", Vinv, WtT)
            z = np.einsum("mi,mi->m", Ro[:, 2], X[jj]) + t[fr, 2]
            if np.sum(np.sign(z)) < 0:  # the eigenvector's sign: points in front of the cameras
                t, X, z = -t, -X, -z
            # report in a scale with mean absolute depth one
            scale = float(np.mean(np.abs(z)))
            if not (np.isfinite(scale) and scale > 1e-300):
                # every point on its cameras: the system's trivial solution; keep the previous
                # iterate (the caller checks it, see sfm.pipeline._check_positioning)
                logger.debug("positioning iter %d: all depths zero, stopping", it)
                t, X = t_prev, X_prev
                break
            t, X, z = t / scale, X / scale, z / scale
            t_prev, X_prev = t, X
            x_cam = np.einsum("mij,mj->mi", Ro, X[jj]) + t[fr]
            with np.errstate(divide="ignore", invalid="ignore"):
                err = f_px * np.linalg.norm(x_cam[:, :2] / x_cam[:, 2:3] - m, axis=1)
            err = np.where(z > 0, err, np.inf)
            score = truncated_mean_sq(err, opts.selection_truncation_px, obs.weight[use])
            if score < best_score:
                best_score, best = score, (t, X, z, err)
            sigma = opts.robust_scales_px[min(it, len(opts.robust_scales_px) - 1)]
            robust = np.where(z > 0, 1.0 / (1.0 + (err / sigma) ** 2), 0.0)
            z_floor = 1e-3 * np.median(z[z > 0]) if (z > 0).any() else 1.0
            zpos = np.maximum(np.where(z > 0, z, 1.0), z_floor)
            s = obs.weight[use] * robust / zpos**2
            median = (float(np.median(err[np.isfinite(err)])) if np.isfinite(err).any()
                      else np.inf)
            logger.debug("positioning iter %d: median error %.3f px, %.1f%% inliers "
                         "(sigma %.1f px)", it, median, 100 * np.mean(robust > 0.5), sigma)

    if best is not None:
        if best[0] is not t_prev:
            logger.debug("positioning: keeping an earlier iterate (score %.3f px^2)",
                         best_score)
        t, X, z, err = best
        robust = np.where(z > 0, 1.0 / (1.0 + (err / opts.robust_scales_px[-1]) ** 2), 0.0)

    # Frames the joint solution gave up on: on low-parallax clips its algebraic first
    # iterate can park one camera (often the root, whose t is fixed at 0) far from the
    # others, with all its observations outliers. Resect them from the points.
    if opts.min_frame_inlier_ratio > 0 and F > 0:
        inl = np.bincount(fr, weights=(robust > 0.5).astype(np.float64), minlength=T)
        tot = np.bincount(fr, minlength=T)
        bad = known & (inl < opts.min_frame_inlier_ratio * np.maximum(tot, 1))
        good_pt = np.bincount(jj, weights=(robust > 0.5) & ~bad[fr], minlength=n_pts) >= 2
        if bad.any() and bad.sum() < known.sum() / 2:
            sel = bad[fr] & good_pt[jj]
            t_new = resect_translations(R, m[sel], fr[sel], X[jj[sel]], T,
                                        opts.resection_iterations,
                                        opts.robust_scales_px[-1] / f_px)
            ok = bad & np.isfinite(t_new).all(axis=1)
            t[ok] = t_new[ok]
            if ok[root]:  # back to the gauge: root camera centre at the origin
                c_root = -R[root].T @ t[root]
                X = X - c_root
                t[known] = t[known] + np.einsum("tij,j->ti", R[known], c_root)
                t[root] = 0.0
            x_cam = np.einsum("mij,mj->mi", Ro, X[jj]) + t[fr]
            z = x_cam[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                err = f_px * np.linalg.norm(x_cam[:, :2] / x_cam[:, 2:3] - m, axis=1)
            err = np.where(z > 0, err, np.inf)
            robust = np.where(z > 0, 1.0 / (1.0 + (err / opts.robust_scales_px[-1]) ** 2), 0.0)
            logger.info("positioning: %d of %d frames with few inliers resected",
                        int(ok.sum()), int(bad.sum()))

    t_out = np.full((T, 3), np.nan)
    t_out[known] = t[known]
    pts = np.full((num_tracks, 3), np.nan)
    pts[tracks_used] = X
    err_all = np.full(M_all, np.inf)
    err_all[use] = err
    w_all = np.zeros(M_all)
    w_all[use] = robust
    return PositioningResult(t=t_out, points=pts, error_px=err_all, weight=w_all)


def truncated_mean_sq(error_px: np.ndarray, truncation_px: float,
                      weight: np.ndarray | None = None) -> float:
    """Weighted mean of min(e^2, c^2) over errors [M] pixels (inf counts c^2)."""
    e2 = np.minimum(np.square(error_px), float(truncation_px) ** 2)
    w = np.ones(e2.shape) if weight is None else np.asarray(weight, np.float64)
    return float(np.sum(w * e2) / max(float(np.sum(w)), 1e-300))


def resect_translations(R: np.ndarray, m: np.ndarray, frame: np.ndarray, X: np.ndarray,
                        num_frames: int, num_iterations: int = 10,
                        robust_scale: float = 1e-2) -> np.ndarray:
    """Translations of frames with known rotations from known points (linear, IRLS).

    Per observation (m_x, m_y) of X in frame i: (R_i X + t_i)_x - m_x (R_i X + t_i)_z = 0
    and the same for y, linear in t_i; weights 1 / z^2 (reprojection error) times Cauchy
    weights of scale `robust_scale` (normalised units) from the previous iterate.

    Args:
        R: [T, 3, 3] cam_from_world rotations. m: [M, 2] normalised image coordinates.
        frame: [M] int64 frame of each observation. X: [M, 3] world point of each.
        num_frames: T. num_iterations: IRLS iterations. robust_scale: Cauchy scale.
    Returns:
        [T, 3] translations (NaN for frames with fewer than 3 observations).
    """
    M = len(frame)
    t = np.full((num_frames, 3), np.nan)
    if M == 0:
        return t
    RX = np.einsum("mij,mj->mi", R[frame], X)  # [M, 3]
    c = np.zeros((M, 2, 3))
    c[:, 0, 0] = 1.0
    c[:, 1, 1] = 1.0
    c[:, 0, 2] = -m[:, 0]
    c[:, 1, 2] = -m[:, 1]
    rhs = -np.stack([RX[:, 0] - m[:, 0] * RX[:, 2], RX[:, 1] - m[:, 1] * RX[:, 2]], axis=1)
    w = np.ones(M)
    counts = np.bincount(frame, minlength=num_frames)
    ok = counts >= 3
    tt = np.zeros((num_frames, 3))
    for _ in range(max(num_iterations, 1)):
        A = segment_sum(w[:, None, None] * np.einsum("mki,mkj->mij", c, c), frame, num_frames)
        b = segment_sum(w[:, None] * np.einsum("mki,mk->mi", c, rhs), frame, num_frames)
        ok &= np.trace(A, axis1=1, axis2=2) > 0  # every observation lost (behind the camera)
        A[~ok] = np.eye(3)
        A += 1e-12 * np.trace(A, axis1=1, axis2=2)[:, None, None] * np.eye(3)
        tt = np.linalg.solve(A, b[..., None])[..., 0]
        xc = RX + tt[frame]
        z = xc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.linalg.norm(xc[:, :2] / z[:, None] - m, axis=1)
        zpos = np.where(z > 1e-9, z, np.inf)
        w = np.where(z > 1e-9, 1.0 / (1.0 + (e / robust_scale) ** 2) / zpos**2, 0.0)
    t[ok] = tt[ok]
    return t
