"""Tracks the reconstructed cameras cannot explain as one static point: movers the
segmentation missed.

A mover the camera follows (a swan filmed from a boat, a dog the phone keeps in frame)
stays put in the image while the background streams past, which a two-view epipolar test
can miss; bundle adjustment then drops its tracks as outliers, but the labels written out,
the preview and the fusion's dynamic masks still call it static. With the final cameras
the question is direct: does one 3D point, finite or at infinity, reproject onto the
track? Tracks that it does not, in a neighbourhood of such tracks, are moving.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfm.geometry import bearings_from_pixels, rt_from_poses, segment_sum
from sfm.scene import Observations
from sfm.track_filters import image_neighbours, noise_sigma_px
from sfm.triangulation import refine_points, reprojection_errors, triangulate_dlt

__all__ = ["UnexplainedTrackOptions", "track_fit_errors", "unexplained_tracks"]


@dataclass(frozen=True)
class UnexplainedTrackOptions:
    """When a static-labelled track counts as moving after the SfM."""

    #: registered frames a track must be seen in to be tested at all
    min_views: int = 8
    #: its fit error (`track_fit_errors`) must exceed this many times the noise level of
    #: the SfM's inlier points ...
    noise_factor: float = 5.0
    #: ... and this many pixels (in the pixels the SfM worked in)
    min_error_px: float = 3.0
    #: ... and more than this share of its nearest neighbours (in the image, every
    #: `neighbour_step` frames; those with a verdict: dynamic-labelled or tested) must be
    #: dynamic-labelled or flagged too: a mover is a region, a track that slid off a corner
    #: is alone
    min_neighbour_share: float = 0.5
    num_neighbours: int = 8
    neighbour_step: int = 4
    #: when more than this share of the tested tracks is flagged, the cameras rather than
    #: the tracks are in doubt, and none is returned (segmentations that miss most of a
    #: mover leave a third of the tested tracks on it: generated clip 18 of the
    #: end-to-end set, 35 %)
    max_flagged_share: float = 0.5

    def __post_init__(self) -> None:
        if self.min_views < 3 or self.num_neighbours < 1 or self.neighbour_step < 1:
            raise ValueError("min_views must be >= 3, num_neighbours and neighbour_step >= 1")
        if not (self.noise_factor >= 0 and self.min_error_px >= 0
                and 0 <= self.min_neighbour_share < 1 and 0 < self.max_flagged_share <= 1):
            raise ValueError("noise_factor and min_error_px must be >= 0, "
                             "min_neighbour_share in [0, 1) and max_flagged_share in (0, 1]")


def _track_medians(values: np.ndarray, track: np.ndarray, num_tracks: int,
                   min_count: int) -> np.ndarray:
    """[N] median of values [M] per track (NaN with fewer than min_count values)."""
    order = np.lexsort((values, track))
    count = np.bincount(track, minlength=num_tracks)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    out = np.full(num_tracks, np.nan)
    ok = count >= min_count
    lo = start[ok] + (count[ok] - 1) // 2
    hi = start[ok] + count[ok] // 2
    v = values[order]
    with np.errstate(invalid="ignore"):  # inf + inf stays inf; inf - inf never arises
        out[ok] = 0.5 * (v[lo] + v[hi])
    return out


def track_fit_errors(tracks: np.ndarray, visible: np.ndarray, cam_from_world: np.ndarray,
                     K: np.ndarray, k1: float = 0.0, min_views: int = 8
                     ) -> tuple[np.ndarray, Observations, np.ndarray]:
    """How well one static point explains each track under fixed cameras.

    tracks [N, T, 2] pixels; visible [N, T]; cam_from_world [T, 4, 4] (NaN: not
    registered); K [3, 3]; k1: the camera's radial term. Returns the [N] median
    reprojection error (px) over each track's registered views of the better of two
    points, its linear triangulation refined by Gauss-Newton and the point at infinity
    along its mean viewing ray (a far point or a rotating camera: the finite point then
    often lands behind a camera), NaN with fewer than min_views views; and the
    observations with each one's error [M] for the finite point (inf behind a camera).
    """
    N, T = visible.shape
    posed = np.all(np.isfinite(cam_from_world), axis=(1, 2))
    R, t = rt_from_poses(np.where(posed[:, None, None], cam_from_world, np.eye(4)))
    track, frame = np.nonzero(visible & posed[None, :])
    obs = Observations(track.astype(np.int64), frame.astype(np.int64),
                       tracks[track, frame].astype(np.float64), np.ones(len(track)))
    X = triangulate_dlt(R, t, K, obs, N)
    X = refine_points(R, t, K, obs, X)
    err, _ = reprojection_errors(R, t, K, obs, X, k1)
    # the point at infinity: the mean world direction of the track's rays (the
    # least-squares direction would be better only where the track fits poorly anyway)
    rays = np.einsum("mji,mj->mi", R[obs.frame], bearings_from_pixels(obs.xy, K))
    direction = segment_sum(rays, obs.track, N)
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
    far, _ = reprojection_errors(R, np.zeros_like(t), K, obs, direction, k1)
    fit = np.fmin(_track_medians(err, obs.track, N, min_views),
                  _track_medians(far, obs.track, N, min_views))
    return fit, obs, err


def _neighbour_share(tracks: np.ndarray, visible: np.ndarray, marked: np.ndarray,
                     counted: np.ndarray, k: int, step: int) -> np.ndarray:
    """[N] share of each track's k nearest image neighbours that are marked [N] among
    those counted [N] (neighbours with no verdict are no evidence either way), over every
    step-th frame it is visible in (0 where none was counted)."""
    N, T = visible.shape
    hits = np.zeros(N)
    seen = np.zeros(N)
    for t in range(0, T, step):
        here = np.flatnonzero(visible[:, t] & np.all(np.isfinite(tracks[:, t]), axis=1))
        if len(here) <= k:
            continue
        nn = image_neighbours(tracks[here, t], k)
        hits[here] += marked[here][nn].sum(axis=1)
        seen[here] += counted[here][nn].sum(axis=1)
    return hits / np.maximum(seen, 1)


def unexplained_tracks(tracks: np.ndarray, visible: np.ndarray, static: np.ndarray,
                       cam_from_world: np.ndarray, K: np.ndarray, trusted: np.ndarray,
                       k1: float = 0.0,
                       options: UnexplainedTrackOptions | None = None) -> np.ndarray:
    """[N] bool: static-labelled tracks that no static point explains, among others that
    move (see the module docstring and UnexplainedTrackOptions).

    tracks [N, T, 2] pixels; visible [N, T]; static [N] bool, the segmentation's static
    labels; cam_from_world [T, 4, 4] (NaN: not registered); K [3, 3]; trusted [N] bool,
    the SfM's inlier points, whose errors set the noise level; k1: radial term. Meant
    for a metric reconstruction: a rotation-only one leaves every track with parallax
    unexplained.
    """
    opts = options or UnexplainedTrackOptions()
    fit, obs, err = track_fit_errors(tracks, visible, cam_from_world, K, k1, opts.min_views)
    inlier_obs = trusted[obs.track] & np.isfinite(err)
    sigma = noise_sigma_px(err[inlier_obs]) if inlier_obs.any() else float("nan")
    limit = opts.min_error_px
    if np.isfinite(sigma):
        limit = max(limit, opts.noise_factor * sigma)
    with np.errstate(invalid="ignore"):
        flagged = static & (fit > limit)  # NaN (too few views) compares False
    if flagged.sum() > opts.max_flagged_share * max(int((static & np.isfinite(fit)).sum()), 1):
        return np.zeros_like(flagged)
    if not flagged.any() or opts.min_neighbour_share <= 0:
        return flagged
    share = _neighbour_share(tracks, visible, flagged | ~static, np.isfinite(fit) | ~static,
                             opts.num_neighbours, opts.neighbour_step)
    return flagged & (share > opts.min_neighbour_share)
