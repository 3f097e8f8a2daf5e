"""Filters on tracks: which tracks the solvers see. They estimate nothing."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import chdtrc, chdtri  # chi2.sf and .isf, without scipy.stats' 0.45 s import

__all__ = ["TrackSelectionOptions", "select_tracks", "TrackRejectionOptions",
           "NeighbourVoteOptions", "neighbour_vote", "image_neighbours",
           "noise_sigma_px", "track_noise_sigma_px", "fitted_noise_sigma_px",
           "inconsistent_tracks"]


@dataclass
class TrackSelectionOptions:
    """Tracks given to global positioning and bundle adjustment (the rest are triangulated
    with the final cameras)."""

    #: tracks that the two-view checks rejected more often than this fraction are dropped
    min_pair_inlier_ratio: float = 0.5
    #: at most this many tracks (the longest), then more where frames lack coverage
    max_tracks: int = 2500
    #: ... and at most this many observations in all (long clips: the longest tracks fill
    #: the budget; BA time grows with it, the final triangulation adds the rest)
    max_observations: int = 100_000
    #: each frame should see at least this many selected tracks
    min_tracks_per_frame: int = 60
    #: the two caps above hold for clips of this many frames and longer; a shorter clip of
    #: T frames may use reference_frames / T times as much (the caps bound BA's cost on long
    #: clips; on a short one with many tracks, the longest-first cut keeps the long tracks of
    #: mislabelled movers and drops static ones: 8,192 GT tracks on 119 frames, see
    #: docs/benchmarks.md, twelfth session). 0: fixed caps
    reference_frames: int = 300


def select_tracks(
    usable: np.ndarray,
    pair_inlier_ratio: np.ndarray,
    options: TrackSelectionOptions | None = None,
) -> np.ndarray:
    """Choose the tracks for the global solvers.

    Tracks rejected by the two-view checks (ratio below `min_pair_inlier_ratio`) go first;
    of the rest, the longest `max_tracks` are kept (fewer when their observations exceed
    `max_observations`; both caps scaled up on clips shorter than `reference_frames`), then
    for every frame with fewer than
    `min_tracks_per_frame` selected tracks the longest unselected tracks seen there are added.

    Args:
        usable: [N, T] bool observations usable for geometry (static, visible, registered).
        pair_inlier_ratio: [N] fraction of two-view tests each track passed (NaN: untested).
        options: limits.
    Returns:
        [N] bool selection (tracks seen at least twice).
    """
    opts = options or TrackSelectionOptions()
    if usable.ndim != 2 or pair_inlier_ratio.shape != (usable.shape[0],):
        raise ValueError(f"usable [N, T] and pair_inlier_ratio [N] expected, got "
                         f"{list(usable.shape)} and {list(pair_inlier_ratio.shape)}")
    length = usable.sum(axis=1)
    ratio = np.where(np.isfinite(pair_inlier_ratio), pair_inlier_ratio, 1.0)
    ok = (length >= 2) & (ratio >= opts.min_pair_inlier_ratio)
    score = np.where(ok, length * (0.5 + 0.5 * ratio), -1.0)
    order = np.argsort(-score, kind="stable")
    order = order[score[order] > 0]
    selected = np.zeros(usable.shape[0], bool)
    scale = max(1.0, opts.reference_frames / usable.shape[1]) if usable.shape[1] else 1.0
    n_keep = min(int(opts.max_tracks * scale),
                 int(np.searchsorted(np.cumsum(length[order]), opts.max_observations * scale,
                                     side="right")))
    selected[order[:max(n_keep, 1)]] = True
    per_frame = usable[selected].sum(axis=0)
    for frame in np.flatnonzero(per_frame < opts.min_tracks_per_frame):
        need = opts.min_tracks_per_frame - int(usable[selected, frame].sum())
        if need <= 0:
            continue
        cand = order[usable[order, frame] & ~selected[order]]
        selected[cand[:need]] = True
    return selected


@dataclass
class TrackRejectionOptions:
    """Tracks whose BA residuals are too large for the noise (mislabelled movers): dropped,
    and BA runs again without them."""

    enabled: bool = True
    #: a track is rejected when its chi-square p-value is below this (1e-4 while the noise
    #: level came out too low on short tracks; at the right level 1e-4 lets through the slow
    #: movers of issue 3's eval clip 3: ATE 0.40 -> 4.90 %, back to 0.41 % at 1e-3)
    max_p_value: float = 1e-3
    #: reject-and-re-run-BA passes
    num_passes: int = 2
    #: re-estimations of the noise level without the rejected tracks, per pass
    num_sigma_iterations: int = 2
    #: the estimated noise level is never taken below this (noiseless input: residuals at
    #: round-off level are no evidence of motion), pixels
    min_sigma_px: float = 0.1
    #: at most this fraction of the tested tracks is rejected per call, the lowest p-values
    #: first: real tracker errors are heavy-tailed, and the Gaussian test would otherwise
    #: drop half of a real clip's static tracks (teddy: 1,608 of 2,238 in two passes);
    #: the generator's 10 % mislabelled movers stay within it
    max_reject_fraction: float = 0.2


def noise_sigma_px(error_px: np.ndarray) -> float:
    """Robust per-axis noise sigma from 2D reprojection error norms.

    For isotropic Gaussian noise of sigma per axis |e|^2 / sigma^2 is chi-square with two
    degrees of freedom, whose median is 2 ln 2: sigma = sqrt(median(|e|^2) / (2 ln 2)).

    Args:
        error_px: [M] reprojection error norms, pixels (non-finite values ignored).
    Returns:
        sigma in pixels (nan when no finite error).
    """
    e = np.asarray(error_px, dtype=np.float64)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return float("nan")
    return float(np.sqrt(np.median(e * e) / (2.0 * np.log(2.0))))


def track_noise_sigma_px(sq_px2: np.ndarray, dof: np.ndarray) -> float:
    """Robust per-axis noise sigma from BA-fitted tracks' summed squared errors.

    A fitted track's sum |e|^2 / sigma^2 is chi-square with dof = 2L - 3 degrees of
    freedom, not 2L: on short tracks BA absorbs much of the noise (a 2-view track keeps a
    quarter of it), so the per-observation `noise_sigma_px` underestimates sigma there and
    the test then rejects the long tracks. This is the sigma at which half the tracks'
    p-values lie on either side, i.e. the median over tracks of sqrt(sq / median(chi2(dof))).

    Args:
        sq_px2: [N] each track's sum of squared error norms, pixels^2.
        dof: [N] its degrees of freedom (positive).
    Returns:
        sigma in pixels (nan when no track).
    """
    sq = np.asarray(sq_px2, dtype=np.float64)
    if sq.size == 0:
        return float("nan")
    per_track = sq / chdtri(np.asarray(dof, dtype=np.float64), 0.5)
    return float(np.sqrt(np.median(per_track)))


def fitted_noise_sigma_px(track: np.ndarray, error_px: np.ndarray, num_tracks: int) -> float:
    """`track_noise_sigma_px` from per-observation errors of BA-fitted tracks.

    track: [M] track index of each observation; error_px: [M] its error norm, pixels
    (non-finite ignored); num_tracks: N. Tracks with under two observations are left out.
    """
    count, sq, dof = _track_sums(track, error_px, num_tracks)
    tested = count >= 2
    return track_noise_sigma_px(sq[tested], dof[tested])


def _track_sums(track: np.ndarray, error_px: np.ndarray,
                num_tracks: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per track [N]: finite observations, their summed squared errors, and 2L - 3."""
    track = np.asarray(track, dtype=np.int64)
    e = np.asarray(error_px, dtype=np.float64)
    if track.shape != e.shape:
        raise ValueError(f"track and error_px must have one shape, got {track.shape}, {e.shape}")
    ok = np.isfinite(e)
    count = np.bincount(track[ok], minlength=num_tracks)
    sq = np.bincount(track[ok], e[ok] ** 2, minlength=num_tracks)
    return count, sq, np.maximum(2 * count - 3, 1)


def inconsistent_tracks(track: np.ndarray, error_px: np.ndarray, num_tracks: int,
                        options: TrackRejectionOptions | None = None,
                        sigma_px: float | None = None) -> tuple[np.ndarray, float]:
    """Tracks whose reprojection errors fail a chi-square test at the noise level.

    A static track of L observations refined by BA has sum |e|^2 / sigma^2 distributed as
    chi-square with 2L - 3 degrees of freedom (3: its point). A slowly moving point labelled
    static fits the epipolar geometry of short baselines but not all its views at once: its
    errors are larger on average, which the sum over a long track makes significant.

    Args:
        track: [M] track index of each observation. error_px: [M] its error norm, pixels.
        num_tracks: N. options: test level and sigma iterations.
        sigma_px: the noise level; None: estimated (track_noise_sigma_px, at least
            options.min_sigma_px), then re-estimated without the rejected tracks.
    Returns:
        rejected [N] bool (tracks with at least two observations only), sigma_px used.
    """
    opts = options or TrackRejectionOptions()
    count, sq, dof = _track_sums(track, error_px, num_tracks)
    rejected = np.zeros(num_tracks, bool)
    fixed = sigma_px is not None
    tested = count >= 2
    sigma = float(sigma_px) if fixed else max(track_noise_sigma_px(sq[tested], dof[tested]),
                                               opts.min_sigma_px)
    if not np.isfinite(sigma) or sigma <= 0:
        return rejected, sigma
    for _ in range(1 if fixed else max(opts.num_sigma_iterations, 1)):
        p = chdtrc(dof, sq / sigma**2)
        rejected = tested & (p < opts.max_p_value)
        if fixed:
            break
        kept = tested & ~rejected
        new_sigma = (max(track_noise_sigma_px(sq[kept], dof[kept]), opts.min_sigma_px)
                     if kept.any() else sigma)
        if not np.isfinite(new_sigma) or abs(new_sigma - sigma) < 1e-3 * sigma:
            break
        sigma = new_sigma
    cap = int(opts.max_reject_fraction * tested.sum())
    if rejected.sum() > cap:
        p = np.where(rejected, chdtrc(dof, sq / sigma**2), np.inf)
        keep_rejected = np.zeros(num_tracks, bool)
        # lowest p first; -log p ranks the underflowed zeros by their chi-square excess
        score = np.where(p > 0, -np.log(np.maximum(p, 1e-300)), np.inf)
        excess = sq / sigma**2 - dof
        order = np.lexsort((-excess, -score))
        keep_rejected[order[:cap]] = True
        rejected &= keep_rejected
    return rejected, sigma


@dataclass
class NeighbourVoteOptions:
    """Static-labelled tracks that move like their dynamic-labelled neighbours: relabelled
    dynamic. A segmentation that misses part of a mover leaves tracks on it labelled static;
    they move rigidly with the mover, so bundle adjustment fits them by bending the camera
    path (generated clip 3, 8,192 tracks: 85 such tracks among 2,516 points, ATE 2.9 % of
    the path against a 0.4 % floor). Their neighbours on the mover move with them and are
    mostly labelled dynamic; a static track's agreeing neighbours are static ones."""

    enabled: bool = True
    #: neighbours compared, by image distance at the window's first frame
    num_neighbours: int = 10
    #: displacements over this many frames are compared
    window_frames: int = 4
    #: a neighbour agrees when the two displacements differ by less than this, pixels
    max_flow_difference_px: float = 1.0
    #: a static-labelled track is relabelled when more than this share of its agreeing
    #: neighbours (summed over every window) are labelled dynamic ...
    max_dynamic_share: float = 0.5
    #: ... and it had at least this many agreements in all
    min_agreements: int = 10


def image_neighbours(xy: np.ndarray, k: int) -> np.ndarray:
    """[M, k] indices of the k nearest other points of each of xy [M, 2] (M > k)."""
    # scipy's k-d tree rather than OpenCV's FLANN: exact neighbours, and no index build
    # per frame worth caching
    from scipy.spatial import cKDTree

    _, nn = cKDTree(xy).query(xy, k=k + 1)
    return nn[:, 1:]  # the point itself comes first


def neighbour_vote(tracks: np.ndarray, visible: np.ndarray, static: np.ndarray,
                   opts: NeighbourVoteOptions) -> np.ndarray:
    """[N] bool: the static-labelled tracks whose agreeing neighbours are mostly dynamic.

    Args:
        tracks: [N, T, 2] pixels. visible: [N, T] bool.
        static: [N] bool, tracks labelled static (the others count as dynamic).
        opts: see NeighbourVoteOptions.
    """
    N, T = visible.shape
    step = max(int(opts.window_frames), 1)
    k = int(opts.num_neighbours)
    agree_dyn = np.zeros(N)
    agree_all = np.zeros(N)
    for t0 in range(0, T - step, step):
        both = np.flatnonzero(visible[:, t0] & visible[:, t0 + step])
        if both.size <= k:
            continue
        p = tracks[both, t0]
        flow = tracks[both, t0 + step] - p
        nn = image_neighbours(p, k)
        agree = np.linalg.norm(flow[nn] - flow[:, None], axis=2) < opts.max_flow_difference_px
        dyn = ~static[both][nn]
        agree_all[both] += agree.sum(axis=1)
        agree_dyn[both] += (agree & dyn).sum(axis=1)
    share = agree_dyn / np.maximum(agree_all, 1)
    return static & (agree_all >= opts.min_agreements) & (share > opts.max_dynamic_share)
