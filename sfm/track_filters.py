"""Filters on tracks: which tracks the solvers see. They estimate nothing."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TrackSelectionOptions", "select_tracks"]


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


def select_tracks(
    usable: np.ndarray,
    pair_inlier_ratio: np.ndarray,
    options: TrackSelectionOptions | None = None,
) -> np.ndarray:
    """Choose the tracks for the global solvers.

    Tracks rejected by the two-view checks (ratio below `min_pair_inlier_ratio`) go first;
    of the rest, the longest `max_tracks` are kept (fewer when their observations exceed
    `max_observations`), then for every frame with fewer than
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
    n_keep = min(opts.max_tracks, int(np.searchsorted(np.cumsum(length[order]),
                                                      opts.max_observations, side="right")))
    selected[order[:max(n_keep, 1)]] = True
    per_frame = usable[selected].sum(axis=0)
    for frame in np.flatnonzero(per_frame < opts.min_tracks_per_frame):
        need = opts.min_tracks_per_frame - int(usable[selected, frame].sum())
        if need <= 0:
            continue
        cand = order[usable[order, frame] & ~selected[order]]
        selected[cand[:need]] = True
    return selected
