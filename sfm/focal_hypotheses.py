"""A second focal hypothesis from the focal search's other basin, judged on the whole clip.

The focal search (`sfm.focal_search`) scores candidates on a subset of keyframes. On an
orbit the subset can be blind to the focal: at the true focal its keyframe pairs show too
little parallax and positioning collapses (that candidate scores the worst), while
focals 40 % short fit it at the noise level, and the full pipeline's BA stays in that
basin (generated eval clip 2: search 166 px, true 305 px). The whole clip does tell them
apart, so when the search's scores have a second basin nearly as good as the best, the
pipeline runs from that basin's focal too and keeps the run whose poses and camera fit
every static observation better (`hypothesis_scores`), each triangulated afresh the same
way so that neither run's own point checks decide.
"""

from __future__ import annotations

import numpy as np

from sfm.focal_search import truncated_scores
from sfm.scene import Camera, Observations
from sfm.triangulation import TriangulationOptions, triangulate_tracks

__all__ = ["alternative_focal", "fit_errors_sq", "hypothesis_scores"]


def alternative_focal(candidates_px: np.ndarray, scores: np.ndarray,
                      max_score_ratio: float) -> float:
    """The focal of the best local minimum of the search's scores other than the global one.

    Candidates are taken in focal order; a failed candidate (nan score) counts as the
    worst, so it separates basins. A local minimum scores no more than its neighbours;
    it is another basin when a candidate between it and the best scores worse than both.
    The first and last candidates are no other basin: there the scores may go on falling
    beyond the searched range (a focal valley running out of it, as on forward motion:
    KITTI 06's search range ends at 2,765 px, which fits its tracks as well as 705 px).

    Args:
        candidates_px: [G] focals, pixels. scores: [G] their scores (nan: failed).
        max_score_ratio: the second minimum must score at most this times the best.
    Returns:
        Its focal in pixels, or nan when there is none within the ratio.
    """
    f = np.asarray(candidates_px, dtype=np.float64)
    s = np.asarray(scores, dtype=np.float64)
    if f.shape != s.shape or f.ndim != 1:
        raise ValueError(f"candidates_px, scores: expected equal [G] shapes, got {f.shape}, "
                         f"{s.shape}")
    if not np.isfinite(s).any():
        return float("nan")
    order = np.argsort(f)
    f, s = f[order], np.where(np.isfinite(s[order]), s[order], np.inf)
    padded = np.concatenate([[np.inf], s, [np.inf]])
    minima = np.flatnonzero((s <= padded[:-2]) & (s <= padded[2:]) & np.isfinite(s))
    minima = minima[(minima > 0) & (minima < len(s) - 1)]
    best = int(np.argmin(s))

    def separated(i: int) -> bool:
        """A candidate between i and the best scores worse than both: another basin."""
        lo, hi = sorted((i, best))
        return bool((s[lo + 1:hi] > max(s[i], s[best])).any())

    others = [i for i in minima if i != best and separated(i)
              and s[i] <= max_score_ratio * s[best]]
    if not others:
        return float("nan")
    return float(f[min(others, key=lambda i: s[i])])


def fit_errors_sq(cam_from_world: np.ndarray, camera: Camera, obs: Observations,
                  num_tracks: int, options: TriangulationOptions) -> np.ndarray:
    """Squared reprojection errors of observations triangulated afresh at given poses.

    Args:
        cam_from_world: [T, 4, 4] poses (NaN: unregistered). camera: the intrinsics.
        obs: the M observations to score. num_tracks: N, the track count of obs.track.
        options: the triangulation's checks (the same for every hypothesis compared).
    Returns:
        [M] pixels^2, nan where the observation is not an inlier of a valid point
        (unregistered frame, failed track, error over the triangulation's threshold).
    """
    R, t = cam_from_world[:, :3, :3], cam_from_world[:, :3, 3]
    tri = triangulate_tracks(R, t, camera.K, obs, num_tracks, options, k1=camera.k1)
    ok = tri.valid[obs.track] & tri.obs_inlier
    return np.where(ok, tri.error_px**2, np.nan)


def hypothesis_scores(errors_sq: np.ndarray, truncation_px: float) -> np.ndarray:
    """Truncated mean squared error [H] of each hypothesis over the same observations.

    Args:
        errors_sq: [H, M] from `fit_errors_sq`, one row per hypothesis.
        truncation_px: errors count at most this, pixels; nan errors count it fully.
    Returns:
        [H] pixels^2 (nan for a hypothesis with no finite error); lower fits better.
    """
    # over the observations any one hypothesis explains (min_finite_fraction 1/H)
    e = np.asarray(errors_sq, dtype=np.float64)
    return truncated_scores(e, truncation_px, min_finite_fraction=1.0 / max(e.shape[0], 1))
