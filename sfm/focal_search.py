"""Focal length by reconstruction: score candidate focals by a small fixed-focal SfM.

Two-view self-calibration (`sfm.self_calibration`, Mendonca-Cipolla) fails on critical or
nearly critical motions: an orbit whose optical axes meet near one point, forward motion
(optical axis along the translation), and clips where few static points remain. It then
returns a focal off by 20-80 %, and BA, whose cost is flat along the focal direction on
such motions, does not recover from it.

Here every candidate focal f (log-spaced over a range of horizontal fields of view, plus
the two-view estimate) runs the whole pipeline, with f held fixed, on a small subset of
the clip: `num_keyframes` evenly spaced frames and the `max_tracks` static tracks seen in
most of them. A wrong focal cannot explain all the views at once, so its reconstruction
has larger reprojection errors. The score of a candidate is the truncated quadratic

    score(f) = mean over subset observations of min(|e|^2, c^2),  c = `truncation_px`

(c^2 for observations of unregistered frames or untriangulated points), robust to the
outlier tracks. The best candidate is then refined by the same subset reconstruction with
the focal free in BA (within the two neighbouring candidates), and the full pipeline's BA
refines it again.

`reconstruct_subset` is passed in by the pipeline (this module does not import it).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from sfm.errors import SfmCancelled
from sfm.scene import Camera, Reconstruction, TrackSet

__all__ = ["FocalSearchOptions", "FocalSearchResult", "candidate_focals",
           "select_calibration_subset", "reprojection_errors_sq", "truncated_scores",
           "search_focal"]

logger = logging.getLogger(__name__)

#: reconstruct_subset(tracks, camera, refine_focal) -> Reconstruction
SubsetReconstructor = Callable[[TrackSet, Camera, bool], Reconstruction]
#: mapper(fn, items) -> iterable of fn(item), in the order of items
Mapper = Callable[[Callable[[float], np.ndarray], list[float]], Iterable[np.ndarray]]


@dataclass
class FocalSearchOptions:
    """Candidate focals, the calibration subset and the score."""

    #: horizontal field of view range of the candidates, degrees
    min_fov_deg: float = 25.0
    max_fov_deg: float = 115.0
    #: 7 candidates (39 % apart) and the 2 midpoints around the best (18 % apart there):
    #: the six passing eval clips of benchmarks/sfm_gt_tracks.py keep the focal that 12
    #: candidates gave, at about half the search time (docs/benchmarks.md, fifth session)
    num_candidates: int = 7
    #: after the grid, the geometric midpoints between the best candidate and its grid
    #: neighbours are scored too (a coarse grid plus 2 midpoints resolves the best as finely
    #: as a grid of twice the size near it, for fewer reconstructions)
    midpoint_candidates: bool = True
    #: the calibration subset: evenly spaced keyframes and the longest static tracks
    num_keyframes: int = 20
    max_tracks: int = 400
    min_keyframes_per_track: int = 2
    #: truncation of the squared reprojection error in the score, pixels
    truncation_px: float = 2.0
    #: at least this fraction of the candidates must give a reconstruction
    min_ok_fraction: float = 0.5
    #: refine the best candidate by the subset's BA with the focal free
    refine: bool = True
    #: BA effort per candidate (the subset is small; the full BA refines later)
    max_ba_iterations: int = 10
    #: candidates' BA refines the principal point (focal held): with it at the image
    #: centre, an off-centre principal point biases which focal fits best
    refine_principal_point: bool = True
    ba_rounds: int = 1


@dataclass
class FocalSearchResult:
    """Result of `search_focal`.

    - focal_px: the estimate (nan when no candidate gave a reconstruction).
    - candidates_px: [G] focals tried; scores: [G] their scores (nan: failed), pixels^2.
    - best_index: index of the best candidate; refined: whether the refinement was kept.
    """

    focal_px: float
    candidates_px: np.ndarray
    scores: np.ndarray
    best_index: int
    refined: bool


def candidate_focals(width: int, min_fov_deg: float, max_fov_deg: float, num: int,
                     extra_px: tuple[float, ...] = ()) -> np.ndarray:
    """Focals of `num` horizontal fields of view, log-spaced in focal, plus `extra_px`.

    Args:
        width: image width, pixels. min_fov_deg < max_fov_deg: in (0, 180) degrees.
        num: >= 2 candidates. extra_px: more candidates (kept when inside the range).
    Returns:
        [G] float64 focal lengths in pixels, sorted ascending, f = (width / 2) / tan(fov / 2).
    """
    if not 0.0 < min_fov_deg < max_fov_deg < 180.0:
        raise ValueError(f"need 0 < min_fov_deg < max_fov_deg < 180, got "
                         f"{min_fov_deg}, {max_fov_deg}")
    if num < 2:
        raise ValueError(f"num must be >= 2, got {num}")
    f_lo = 0.5 * width / np.tan(np.radians(max_fov_deg) / 2.0)
    f_hi = 0.5 * width / np.tan(np.radians(min_fov_deg) / 2.0)
    grid = np.geomspace(f_lo, f_hi, num)
    extra = np.array([f for f in extra_px if np.isfinite(f) and f_lo <= f <= f_hi])
    return np.sort(np.concatenate([grid, extra]))


def select_calibration_subset(static_visible: np.ndarray, num_keyframes: int, max_tracks: int,
                              min_keyframes_per_track: int = 2, min_per_keyframe: int = 30,
                              seed: int = 0
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Evenly spaced keyframes and tracks spread evenly over them.

    Tracks seen in at least `min_keyframes_per_track` keyframes are drawn uniformly at
    random (fixed seed), not the longest ones first: on forward motion the longest tracks
    are distant points without parallax. Keyframes seen by fewer than `min_per_keyframe`
    drawn tracks are then topped up.

    Args:
        static_visible: [N, T] bool usable observations.
        num_keyframes: at most this many frames (all when T is smaller).
        max_tracks: at most this many tracks.
        min_keyframes_per_track: tracks seen in fewer keyframes are left out.
        min_per_keyframe: top-up target per keyframe (may exceed max_tracks a little).
        seed: random seed of the draw.
    Returns:
        frames [K] int64 ascending, tracks [P] int64 ascending.
    """
    if static_visible.ndim != 2:
        raise ValueError(f"static_visible: expected [N, T], got {list(static_visible.shape)}")
    T = static_visible.shape[1]
    frames = np.unique(np.linspace(0, T - 1, min(num_keyframes, T)).round().astype(np.int64))
    seen = static_visible[:, frames]  # [N, K]
    eligible = seen.sum(axis=1) >= min_keyframes_per_track
    rng = np.random.default_rng(seed)
    order = rng.permutation(np.flatnonzero(eligible))
    chosen = np.zeros(static_visible.shape[0], bool)
    chosen[order[:max_tracks]] = True
    for k in range(frames.size):
        have = int((chosen & seen[:, k]).sum())
        if have < min_per_keyframe:
            cand = order[seen[order, k] & ~chosen[order]]
            chosen[cand[:min_per_keyframe - have]] = True
    tracks = np.flatnonzero(chosen)
    return frames, tracks.astype(np.int64)


def reprojection_errors_sq(rec: Reconstruction, xy: np.ndarray, mask: np.ndarray
                           ) -> np.ndarray:
    """Squared reprojection errors of the masked observations (nan where nothing projects).

    Args:
        rec: a reconstruction of the clip. xy: [N, T, 2] pixels. mask: [N, T] bool.
    Returns:
        [M] float64 squared errors in pixels^2, in np.nonzero(mask) order; nan for
        unregistered frames, untriangulated points and points behind the camera.
    """
    track, frame = np.nonzero(mask)
    cfw = rec.cam_from_world[frame]  # [M, 4, 4]
    X = rec.points[track]  # [M, 3]
    xc = np.einsum("mij,mj->mi", cfw[:, :3, :3], X) + cfw[:, :3, 3]  # [M, 3]
    cam = rec.camera
    with np.errstate(invalid="ignore", divide="ignore"):
        m = xc[:, :2] / xc[:, 2:3]
        d = 1.0 + cam.k1 * (m**2).sum(axis=1, keepdims=True)
        p = m * d * np.array([cam.fx, cam.fy]) + np.array([cam.cx, cam.cy])
        e2 = ((p - xy[track, frame]) ** 2).sum(axis=1)
        ok = np.isfinite(e2) & (xc[:, 2] > 1e-9)
    return np.where(ok, e2, np.nan)


def truncated_scores(errors_sq: np.ndarray, truncation_px: float,
                     min_finite_fraction: float = 0.5) -> np.ndarray:
    """Per-candidate mean of min(e^2, c^2) over a common set of observations.

    The common set is the observations that project (finite error) in at least
    `min_finite_fraction` of the candidates; a candidate pays c^2 for each of them it
    does not project. Scoring every candidate on its own valid observations instead would
    favour short focals: their wider rays pass the triangulation-angle checks more often.

    Args:
        errors_sq: [G, M] squared errors (nan: not projected), one row per candidate; rows
            all nan are failed candidates. truncation_px: c, pixels.
    Returns:
        [G] scores in pixels^2 (nan for failed candidates or an empty common set).
    """
    e = np.asarray(errors_sq, dtype=np.float64)
    c2 = float(truncation_px) ** 2
    ok_rows = np.isfinite(e).any(axis=1)
    scores = np.full(e.shape[0], np.nan)
    if not ok_rows.any():
        return scores
    common = np.isfinite(e[ok_rows]).mean(axis=0) >= min_finite_fraction
    if not common.any():
        return scores
    t = np.where(np.isfinite(e[:, common]), np.minimum(e[:, common], c2), c2)
    scores[ok_rows] = t[ok_rows].mean(axis=1)
    return scores


def search_focal(tracks: TrackSet, static_visible: np.ndarray,
                 reconstruct_subset: SubsetReconstructor,
                 options: FocalSearchOptions | None = None,
                 extra_candidates_px: tuple[float, ...] = (),
                 mapper: Mapper = lambda fn, items: map(fn, items)) -> FocalSearchResult:
    """The focal whose fixed-focal reconstruction of a clip subset fits best.

    Args:
        tracks: the clip. static_visible: [N, T] bool usable observations.
        reconstruct_subset: runs the pipeline on a TrackSet with a given camera, focal held
            fixed (False) or refined (True); exceptions count as a failed candidate, except
            SfmCancelled, which stops the search.
        options: candidates, subset and score. extra_candidates_px: more candidates (e.g.
            the two-view estimate).
        mapper: mapper(fn, items) -> fn(item) for each item in order (e.g. `functools.
            partial(sfm.parallel.parallel_map, workers=2)`: the candidates are independent).
    Returns:
        A FocalSearchResult (focal_px nan when every candidate failed).
    """
    opts = options or FocalSearchOptions()
    W, H = tracks.width, tracks.height
    frames, sel = select_calibration_subset(static_visible, opts.num_keyframes, opts.max_tracks,
                                            opts.min_keyframes_per_track)
    grid = candidate_focals(W, opts.min_fov_deg, opts.max_fov_deg, opts.num_candidates,
                            extra_candidates_px)
    if sel.size < 8 or frames.size < 3:
        return FocalSearchResult(float("nan"), grid, np.full(grid.size, np.nan), -1, False)
    sub = TrackSet(xy=tracks.xy[sel][:, frames], visible=tracks.visible[sel][:, frames],
                   static_weight=tracks.static_weight[sel][:, frames], width=W, height=H)
    mask = static_visible[sel][:, frames]

    def errors(f: float, refine: bool) -> tuple[np.ndarray, float]:
        nan = np.full(int(mask.sum()), np.nan)
        try:
            rec = reconstruct_subset(sub, Camera.centred(W, H, f), refine)
        except SfmCancelled:
            raise
        except Exception as exc:  # noqa: BLE001 -- a failed candidate scores nothing
            logger.debug("focal %.1f px: %s", f, exc)
            return nan, f
        if rec.status != "ok":
            return nan, f
        return reprojection_errors_sq(rec, sub.xy, mask), rec.camera.fx

    def fixed(f: float) -> np.ndarray:
        return errors(float(f), False)[0]

    def fixed_all(focals) -> np.ndarray:
        """Squared errors [len(focals), M] of the focals held fixed, through mapper."""
        return np.stack(list(mapper(fixed, list(focals))))

    e2 = fixed_all(grid)  # [G, M]
    scores = truncated_scores(e2, opts.truncation_px)
    # most candidates without a reconstruction (pure rotation, too little parallax): the
    # few that got one are not evidence about the focal
    if np.isfinite(scores).sum() < opts.min_ok_fraction * grid.size:
        return FocalSearchResult(float("nan"), grid, scores, -1, False)
    if opts.midpoint_candidates:
        grid, e2 = _add_midpoints(grid, e2, int(np.nanargmin(scores)), fixed_all)
        scores = truncated_scores(e2, opts.truncation_px)
    k = int(np.nanargmin(scores))
    focal, refined = float(grid[k]), False
    if opts.refine:
        e_ref, f_ref = errors(focal, True)
        s_ref = truncated_scores(np.stack([e2[k], e_ref]), opts.truncation_px)[1]
        lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
        if np.isfinite(s_ref) and s_ref <= scores[k] * 1.01 and lo <= f_ref <= hi:
            focal, refined = float(f_ref), True
    logger.info("focal search: f = %.1f px (best candidate %.1f px, score %.3f px^2 over %d "
                "frames x %d tracks)", focal, grid[k], scores[k], frames.size, sel.size)
    return FocalSearchResult(focal, grid, scores, k, refined)


def _add_midpoints(grid: np.ndarray, errors_sq: np.ndarray, best: int,
                   errors_of: Callable[[list[float]], np.ndarray]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The grid [G] and its errors [G, M] with the geometric midpoints between grid[best]
    and its neighbours added (sorted by focal); errors_of(focals) -> [len(focals), M]."""
    mids = [float(np.sqrt(grid[best] * grid[j])) for j in (best - 1, best + 1)
            if 0 <= j < grid.size]
    if not mids:
        return grid, errors_sq
    grid = np.concatenate([grid, mids])
    errors_sq = np.concatenate([errors_sq, errors_of(mids)])
    order = np.argsort(grid)
    return grid[order], errors_sq[order]
