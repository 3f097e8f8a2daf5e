"""Multi-view triangulation of tracks with fixed cameras, with angle and cheirality checks.

Each track is triangulated by the linear (DLT) method on normalised coordinates, then
refined by a few Gauss-Newton steps on its reprojection error; observations with a large
reprojection error or behind a camera are dropped and the track re-triangulated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfm.geometry import camera_centers, pixels_to_normalized, posed_frames, segment_sum
from sfm.scene import Observations

__all__ = [
    "TriangulationOptions",
    "TriangulationResult",
    "triangulate_dlt",
    "refine_points",
    "reprojection_errors",
    "triangulation_angles_deg",
    "triangulate_tracks",
]


@dataclass
class TriangulationOptions:
    """Checks on triangulated tracks."""

    max_reproj_error_px: float = 4.0
    #: the widest angle between two rays of a point must reach this
    min_tri_angle_deg: float = 1.0
    #: inlier observations a point needs
    min_track_length: int = 2
    #: ... and this fraction of its observations (a random walk fits a few, not most)
    min_inlier_ratio: float = 0.5
    #: a point's mean inlier error may be at most this factor times the median over points
    #: (the noise level, estimated from the data), and never needs to be below
    #: `mean_error_floor_px`
    max_mean_error_factor: float = 3.0
    mean_error_floor_px: float = 1.0
    num_refine_iterations: int = 3
    #: drop-the-worst-observation-and-retriangulate rounds
    num_rounds: int = 4


@dataclass
class TriangulationResult:
    """Result of `triangulate_tracks`.

    - points: [N, 3] world points (NaN where the track failed).
    - valid: [N] bool, points that passed every check.
    - obs_inlier: [M] bool, observations of valid points within the reprojection threshold
      and in front of their camera.
    - error_px: [M] reprojection error of every observation (inf where none).
    - tri_angle_deg: [N] widest ray angle of each point (NaN where none).
    """

    points: np.ndarray
    valid: np.ndarray
    obs_inlier: np.ndarray
    error_px: np.ndarray
    tri_angle_deg: np.ndarray


def triangulate_dlt(
    R: np.ndarray, t: np.ndarray, K: np.ndarray, obs: Observations, num_tracks: int,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """Linear multi-view triangulation (smallest eigenvector of sum A^T A per track).

    Args:
        R: [T, 3, 3], t: [T, 3] cam_from_world. K: [3, 3].
        obs: M observations. num_tracks: N.
        weights: [M] non-negative weights (default ones).
    Returns:
        [N, 3] float64 points; NaN for tracks with fewer than two weighted observations or
        at infinity.
    """
    w = np.ones(len(obs)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(obs),):
        raise ValueError(f"weights: expected [{len(obs)}], got {list(w.shape)}")
    m = pixels_to_normalized(obs.xy, K)
    P = np.concatenate([R[obs.frame], t[obs.frame][:, :, None]], axis=2)  # [M, 3, 4]
    r1 = m[:, :1] * P[:, 2] - P[:, 0]
    r2 = m[:, 1:] * P[:, 2] - P[:, 1]
    AtA = w[:, None, None] * (r1[:, :, None] * r1[:, None, :] + r2[:, :, None] * r2[:, None, :])
    A = segment_sum(AtA, obs.track, num_tracks)
    count = np.bincount(obs.track, weights=(w > 0).astype(np.float64), minlength=num_tracks)
    ok = count >= 2
    X = np.full((num_tracks, 3), np.nan)
    if ok.any():
        _, vecs = np.linalg.eigh(A[ok])
        h = vecs[:, :, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            Xh = h[:, :3] / h[:, 3:4]
        X[ok] = np.where(np.abs(h[:, 3:4]) > 1e-12, Xh, np.nan)
    return X


def reprojection_errors(
    R: np.ndarray, t: np.ndarray, K: np.ndarray, obs: Observations, X: np.ndarray,
    k1: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel reprojection error [M] and camera depth [M] of each observation.

    Args:
        R: [T, 3, 3], t: [T, 3] cam_from_world. K: [3, 3]. obs: M observations.
        X: [N, 3] points (NaN allowed). k1: SIMPLE_RADIAL coefficient.
    Returns:
        error_px [M] (inf where the point is NaN or behind the camera) and depth [M].
    """
    x_cam = np.einsum("mij,mj->mi", R[obs.frame], X[obs.track]) + t[obs.frame]
    z = x_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        mxy = x_cam[:, :2] / z[:, None]
        if k1:
            mxy = mxy * (1.0 + k1 * np.sum(mxy * mxy, axis=1, keepdims=True))
        uv = np.stack([K[0, 0] * mxy[:, 0] + K[0, 2], K[1, 1] * mxy[:, 1] + K[1, 2]], axis=1)
        err = np.linalg.norm(uv - obs.xy, axis=1)
    err = np.where((z > 0) & np.isfinite(err), err, np.inf)
    return err, z


def refine_points(
    R: np.ndarray, t: np.ndarray, K: np.ndarray, obs: Observations, X: np.ndarray,
    weights: np.ndarray | None = None, num_iterations: int = 3,
) -> np.ndarray:
    """Gauss-Newton on each point's weighted reprojection error, cameras fixed.

    Args:
        R, t: [T, 3, 3], [T, 3] cam_from_world. K: [3, 3]. obs: M observations.
        X: [N, 3] initial points (NaN rows stay NaN).
        weights: [M] non-negative weights (default ones).
        num_iterations: Gauss-Newton steps.
    Returns:
        [N, 3] refined points.
    """
    w = np.ones(len(obs)) if weights is None else np.asarray(weights, dtype=np.float64)
    n = X.shape[0]
    X = X.copy()
    Ro = R[obs.frame]
    fx, fy = K[0, 0], K[1, 1]
    for _ in range(num_iterations):
        Xo = X[obs.track]
        x_cam = np.einsum("mij,mj->mi", Ro, Xo) + t[obs.frame]
        z = x_cam[:, 2]
        good = np.isfinite(z) & (z > 1e-12) & (w > 0)
        zs = np.where(good, z, 1.0)
        u = fx * x_cam[:, 0] / zs + K[0, 2]
        v = fy * x_cam[:, 1] / zs + K[1, 2]
        r = np.stack([u - obs.xy[:, 0], v - obs.xy[:, 1]], axis=1)  # [M, 2]
        J_cam = np.zeros((len(obs), 2, 3))
        J_cam[:, 0, 0] = fx / zs
        J_cam[:, 0, 2] = -fx * x_cam[:, 0] / zs**2
        J_cam[:, 1, 1] = fy / zs
        J_cam[:, 1, 2] = -fy * x_cam[:, 1] / zs**2
        J = J_cam @ Ro  # [M, 2, 3]
        ww = np.where(good, w, 0.0)
        H = segment_sum(ww[:, None, None] * np.einsum("mki,mkj->mij", J, J), obs.track, n)
        g = segment_sum(ww[:, None] * np.einsum("mki,mk->mi", J, np.nan_to_num(r)), obs.track, n)
        ok = np.isfinite(X).all(axis=1) & np.isfinite(H).all(axis=(1, 2))
        ok[ok] &= np.linalg.det(H[ok]) > 1e-300
        trace = np.trace(H, axis1=1, axis2=2)
        H = H + (1e-9 * trace)[:, None, None] * np.eye(3)
        step = np.zeros_like(X)
        if ok.any():
            step[ok] = np.linalg.solve(H[ok], g[ok][:, :, None])[:, :, 0]
        X = X - step
    return X


def triangulation_angles_deg(
    R: np.ndarray, t: np.ndarray, obs: Observations, X: np.ndarray,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """[N] widest angle (degrees) between the rays from a point to its cameras.

    Uses the two-step farthest-ray approximation of the widest pair (exact for two rays):
    the ray farthest from the mean ray, then the ray farthest from that one. Observations
    with zero weight are ignored. NaN for points with fewer than two rays.
    """
    n = X.shape[0]
    w = np.ones(len(obs)) if weights is None else np.asarray(weights)
    keep = (w > 0) & np.isfinite(X[obs.track]).all(axis=1)
    tr = obs.track[keep]
    c = camera_centers(R, t)[obs.frame[keep]]
    u = c - X[tr]
    u = u / np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-300)
    mean = segment_sum(u, tr, n)
    mean = mean / np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)

    def farthest_from(ref: np.ndarray) -> np.ndarray:
        cos = np.einsum("mi,mi->m", u, ref[tr])
        best = np.full(n, np.inf)
        np.minimum.at(best, tr, cos)
        # index of the (first) observation reaching the minimum cosine
        hit = cos <= best[tr]
        idx = np.full(n, -1, np.int64)
        sel = np.flatnonzero(hit)
        idx[tr[sel[::-1]]] = sel[::-1]
        return idx

    a = farthest_from(mean)
    has = a >= 0
    ua = np.zeros((n, 3))
    ua[has] = u[a[has]]
    b = farthest_from(ua)
    angle = np.full(n, np.nan)
    ok = has & (b >= 0) & (np.bincount(tr, minlength=n) >= 2)
    cos_ab = np.einsum("ni,ni->n", ua[ok], u[b[ok]])
    angle[ok] = np.degrees(np.arccos(np.clip(cos_ab, -1.0, 1.0)))
    return angle


def triangulate_tracks(
    R: np.ndarray, t: np.ndarray, K: np.ndarray, obs: Observations, num_tracks: int,
    options: TriangulationOptions | None = None, k1: float = 0.0,
) -> TriangulationResult:
    """Triangulate every track seen in `obs` with fixed cameras and check the result.

    Observations of frames without a pose (NaN) are ignored. A point is valid when it has
    at least `min_track_length` inlier observations (reprojection error below
    `max_reproj_error_px`, positive depth), at least `min_inlier_ratio` of its observations
    inliers, a widest ray angle of `min_tri_angle_deg` or more, and a mean inlier error
    within `max_mean_error_factor` times the median over points (or the floor).

    Args:
        R, t: [T, 3, 3], [T, 3] cam_from_world. K: [3, 3]. obs: M observations.
        num_tracks: N. options: thresholds. k1: radial distortion used for the errors
            (the linear and Gauss-Newton steps ignore it; keep it small).
    Returns:
        A TriangulationResult.
    """
    opts = options or TriangulationOptions()
    posed = posed_frames(R, t)
    Rf = np.where(posed[:, None, None], R, np.eye(3))
    tf = np.where(posed[:, None], t, 0.0)
    inlier = posed[obs.frame] & (obs.weight > 0)
    X = np.full((num_tracks, 3), np.nan)
    redo = np.ones(len(obs), bool)  # observations of the tracks to (re)triangulate
    err = np.full(len(obs), np.inf)
    for _ in range(max(opts.num_rounds, 1)):
        # only the tracks that lost an observation last round change
        sub = obs.subset(redo)
        w = np.where(inlier[redo], sub.weight, 0.0)
        X_sub = triangulate_dlt(Rf, tf, K, sub, num_tracks, w)
        X_sub = refine_points(Rf, tf, K, sub, X_sub, w, opts.num_refine_iterations)
        changed = np.unique(sub.track)
        X[changed] = X_sub[changed]
        err[redo], _ = reprojection_errors(Rf, tf, K, sub, X, k1)
        # drop the worst inlier observation of each track whose worst error is too large
        # (one bad observation spoils all of a track's errors, so not all above threshold)
        e_in = np.where(inlier, err, -1.0)
        worst = np.full(num_tracks, -1.0)
        np.maximum.at(worst, obs.track, e_in)
        drop = inlier & (e_in >= worst[obs.track]) & (e_in > opts.max_reproj_error_px)
        if not drop.any():
            break
        inlier = inlier & ~drop
        dropped = np.zeros(num_tracks, bool)
        dropped[obs.track[drop]] = True
        redo = dropped[obs.track]
    # err is current: only the re-solved tracks' points moved, and their errors were redone
    inlier = posed[obs.frame] & (obs.weight > 0) & (err <= opts.max_reproj_error_px)
    angle = triangulation_angles_deg(Rf, tf, obs, X, inlier.astype(np.float64))
    count = np.bincount(obs.track[inlier], minlength=num_tracks)
    total = np.bincount(obs.track[posed[obs.frame] & (obs.weight > 0)], minlength=num_tracks)
    valid = (count >= opts.min_track_length) & (angle >= opts.min_tri_angle_deg)
    valid &= count >= opts.min_inlier_ratio * total
    valid &= np.isfinite(X).all(axis=1)
    err_sum = np.bincount(obs.track[inlier], weights=err[inlier], minlength=num_tracks)
    mean_err = err_sum / np.maximum(count, 1)
    if valid.any():
        limit = max(opts.mean_error_floor_px,
                    opts.max_mean_error_factor * float(np.median(mean_err[valid])))
        valid &= mean_err <= limit
    inlier &= valid[obs.track]
    err = np.where(posed[obs.frame], err, np.inf)
    return TriangulationResult(points=np.where(valid[:, None], X, np.nan), valid=valid,
                               obs_inlier=inlier, error_px=err, tri_angle_deg=angle)
