"""The global SfM controller: numbered, timed stages that run in order.

    1. self_calibration     initial focal: candidates scored by a fixed-focal subset
                            reconstruction (skipped when intrinsics are given)
    2. view_graph           pairs, MAGSAC essential matrices, pair filters, motion checks
    3. rotation_averaging   chordal init + L1 / Geman-McClure IRLS, rotation-error filter
    4. global_positioning   track selection, joint cameras-and-points positioning
    5. triangulation        multi-view triangulation with angle and cheirality checks
    6. bundle_adjustment    robust global BA (scipy least_squares, analytic sparse Jacobian,
                            Schur-complement change of variables); poorly constrained
                            principal point axes held at the centre; tracks failing a
                            chi-square test on their residuals (mislabelled movers) dropped
                            and BA run again
    7. final_triangulation  every static track against the final cameras, inlier flags

When the focal search's scores have a second basin nearly as good as the best, stages 2-7
run from both focals and the run fitting every static observation better is kept
(sfm.focal_hypotheses), or the second basin's camera path when the best basin's run ends
rotation-only; the second basin's run stops early when its BA heads for the best basin's
focal.

A run that ends rotation-only, registers under 80 % of the frames or finds no verified
pair runs once more with relaxed view-graph thresholds, kept when it gives a camera path
over 80 % of the frames (sfm.retry).

`PipelineOptions.skip` names stages to skip: self_calibration (use the focal prior),
triangulation (BA starts from the positioning points), bundle_adjustment. The others are
needed by every later stage.

When the camera hardly moves the pipeline says so in `Reconstruction.status` instead of
inventing a trajectory: 'static_camera' (identity poses) or 'pure_rotation' (rotations and
focal length refined by a rotation-only BA, camera centres at the origin, no points).

Gauge of the result: the first registered frame is the world frame (identity pose); the
scale is that of global positioning (mean point depth about one).
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from functools import partial

import numpy as np

from sfm.bundle_adjustment import (
    BundleAdjustmentOptions,
    BundleAdjustmentResult,
    bundle_adjust,
    principal_point_std_px,
)
from sfm.errors import (
    PositioningCollapsed,
    SecondBasinAbandoned,
    SfmCancelled,
    SfmError,
    SfmInputError,
)
from sfm.focal_hypotheses import alternative_focal, fit_errors_sq, hypothesis_scores
from sfm.focal_search import FocalSearchOptions, search_focal
from sfm.geometry import bearings_from_pixels, camera_centers, posed_frames, poses_from_rt
from sfm.global_positioning import GlobalPositioningOptions, PositioningResult, global_positioning
from sfm.inputs import InputOptions, parse_intrinsics, prepare_tracks, static_mask
from sfm.keyframes import KeyframeOptions, keyframe_indices, register_by_pnp
from sfm.parallel import BackgroundJob, can_fork, in_worker, parallel_map
from sfm.retry import RetryOptions, needs_retry, relaxed_options, retry_is_better
from sfm.rotation_averaging import RotationAveragingOptions, average_rotations
from sfm.scene import Camera, Observations, Reconstruction, TrackSet, ViewGraph
from sfm.self_calibration import SelfCalibrationOptions, estimate_focal
from sfm.threads import blas_threads
from sfm.track_filters import (
    NeighbourVoteOptions,
    TrackRejectionOptions,
    TrackSelectionOptions,
    fitted_noise_sigma_px,
    inconsistent_tracks,
    neighbour_vote,
    select_tracks,
)
from sfm.triangulation import (
    TriangulationOptions,
    TriangulationResult,
    reprojection_errors,
    triangulate_tracks,
)
from sfm.view_graph import ViewGraphOptions, build_view_graph
from sfm.view_graph_filters import (
    filter_pairs_by_inliers,
    filter_pairs_by_rotation_error,
    largest_connected_component,
    track_inlier_ratio,
)

__all__ = ["STAGES", "SKIPPABLE_STAGES", "SELF_CALIBRATION_METHODS", "ViewGraphFilterOptions",
           "MotionOptions", "PipelineOptions", "reconstruct", "ProgressCallback"]

logger = logging.getLogger(__name__)

STAGES = ("self_calibration", "view_graph", "rotation_averaging", "global_positioning",
          "triangulation", "bundle_adjustment", "final_triangulation")
SKIPPABLE_STAGES = ("self_calibration", "triangulation", "bundle_adjustment")
#: what progress reports while the best basin's run waits for the second basin's
#: (sfm.focal_hypotheses), which runs in a forked child without progress of its own
SECOND_BASIN_WAIT = "waiting for the second focal basin's run"
SELF_CALIBRATION_METHODS = ("focal_search", "two_view")

#: progress(stage, fraction in [0, 1]); returning False stops the run (SfmCancelled)
ProgressCallback = Callable[[str, float], "bool | None"]


@dataclass
class ViewGraphFilterOptions:
    """Pair filters applied after two-view estimation and after rotation averaging."""

    min_inliers: int = 30
    min_inlier_ratio: float = 0.3
    max_rotation_error_deg: float = 2.0


@dataclass
class MotionOptions:
    """When is the camera static, or only rotating."""

    #: static camera: no pair moves the static points more than this (median), pixels
    max_static_flow_px: float = 1.0
    #: translation observable: at least this many valid pairs with parallax
    min_parallax_pairs: int = 5
    #: ... and at least this fraction of the valid pairs
    min_parallax_pair_fraction: float = 0.02
    #: frames need this many inlier observations to count as registered
    min_observations_per_frame: int = 10


@dataclass
class PipelineOptions:
    """Options of every stage; solvers and losses are built from them when a stage runs."""

    inputs: InputOptions = field(default_factory=InputOptions)
    #: static-labelled tracks moving with their dynamic-labelled neighbours are relabelled
    #: dynamic before anything else (sfm.track_filters.neighbour_vote)
    neighbour_vote: NeighbourVoteOptions = field(default_factory=NeighbourVoteOptions)
    self_calibration: SelfCalibrationOptions = field(default_factory=SelfCalibrationOptions)
    focal_search: FocalSearchOptions = field(default_factory=FocalSearchOptions)
    #: when the focal search's scores have a second basin scoring at most this factor times
    #: the best, stages 2-7 run from that basin's focal too and the run fitting every
    #: static observation better is kept (sfm.focal_hypotheses; 0: never). Eval clip 2
    #: (orbit, 8,192 tracks): basins at 166 px (0.441 px^2) and 521 px (0.523), truth
    #: 305 px; the run from 521 px ends at +0.2 %. The other seven clips' second basins
    #: score 1.8x (clip 3) and 2.3x (clip 0) their best, or there is none.
    focal_second_basin_max_score_ratio: float = 1.5
    #: the second basin's run stops when its first BA moves the focal nearer the best
    #: basin's start than its own (it would repeat the best basin's run, slowly)
    focal_second_basin_abandon: bool = True
    #: when the best basin's run ends rotation-only, the second basin's run is awaited and
    #: kept if it gives a 3D path (else the rotation-only result stands), as the retry
    #: (sfm.retry) prefers a path to rotations only. On mover_dominated_1000000003 it
    #: replaces the retry: SfM 34 -> 12 s, ATE 4.89 / 6.67 -> 6.22 % under two BLAS kernel
    #: families; the 15 real clips unchanged (docs/benchmarks.md, thirtieth session)
    focal_second_basin_after_rotation: bool = True
    #: the two runs are compared on at most this many observations (every k-th track)
    focal_hypothesis_max_observations: int = 100_000
    #: 'focal_search' (candidates scored by a subset reconstruction, see sfm.focal_search)
    #: or 'two_view' (Mendonca-Cipolla only, see sfm.self_calibration)
    self_calibration_method: str = "focal_search"
    view_graph: ViewGraphOptions = field(default_factory=ViewGraphOptions)
    view_graph_filter: ViewGraphFilterOptions = field(default_factory=ViewGraphFilterOptions)
    motion: MotionOptions = field(default_factory=MotionOptions)
    rotation_averaging: RotationAveragingOptions = field(
        default_factory=RotationAveragingOptions)
    track_selection: TrackSelectionOptions = field(default_factory=TrackSelectionOptions)
    global_positioning: GlobalPositioningOptions = field(
        default_factory=GlobalPositioningOptions)
    triangulation: TriangulationOptions = field(default_factory=TriangulationOptions)
    #: widest-ray angle the points entering BA need (stage 5; the final triangulation uses
    #: `triangulation.min_tri_angle_deg`). Measured both ways: 0.25 deg brings eval clip 2
    #: (orbit) with the true intrinsics from ATE 1.34 % to 0.59 % of the path, but on the
    #: demo clip's LK tracks (forward motion, self-calibrated) the far, low-parallax points
    #: drag BA away: ATE 1.1 % -> 24.9 %. Hence 1 deg.
    ba_min_tri_angle_deg: float = 1.0
    bundle_adjustment: BundleAdjustmentOptions = field(default_factory=BundleAdjustmentOptions)
    #: after BA: tracks whose residuals fail a chi-square test are dropped and BA re-runs
    track_rejection: TrackRejectionOptions = field(default_factory=TrackRejectionOptions)
    #: refine the focal length in BA when intrinsics are given too
    refine_given_intrinsics: bool = False
    #: refine the principal point in BA with the focal (unknown intrinsics, or given and
    #: refined), from the image centre with a weak prior (BundleAdjustmentOptions); axes
    #: the data hardly constrain are then held at the centre (max_principal_point_std_px).
    #: With it at the centre an off-centre principal point biases the focal by several
    #: percent even at the BA optimum from ground truth (synth eval clips: +1.4 % sideways,
    #: +7.7 % forward, +10 % orbit)
    refine_principal_point: bool = True
    #: refine the principal point of given intrinsics (with the prior; the focal stays fixed
    #: unless refine_given_intrinsics); the focal search's candidates use it
    refine_given_principal_point: bool = False
    #: after BA, an axis of the principal point whose standard deviation (data only, no
    #: prior) exceeds this goes back to the image centre and is held there, and BA runs
    #: again: sideways and orbiting cameras hardly constrain cy, which then trades with the
    #: pitch of every camera (0: no check)
    max_principal_point_std_px: float = 2.0
    #: self-calibrated focal: BA with the focal held and the track rejection run first,
    #: then BA with the focal free on the remaining tracks. Off: on the demo clip's LK
    #: tracks it halves the ATE (1.1 % -> 0.59 %), but on GT tracks with mislabels the
    #: rejection at a still imperfect focal drops true static tracks (eval clip 3: 82/119
    #: frames registered instead of 119/119; clip 7 focal -2.4 % instead of -1.1 %)
    clean_before_focal: bool = False
    #: when BA moves a self-calibrated focal by more than this fraction, stages 2-6 run
    #: again with the refined focal (at most max_calibration_passes passes in all)
    recalibration_threshold: float = 0.03
    max_calibration_passes: int = 2
    #: the recalibration pass starts at a camera refitted by BA over every static track,
    #: the low-parallax ones too (on a rotation-heavy path they pin the focal and the
    #: principal point as points at infinity would; the main BA leaves them out for the
    #: poses' sake, see ba_min_tri_angle_deg), and holds it: the first pass's rotations
    #: came from the focal BA moved away from, and BA, freeing the focal again, stays near
    #: them. Refitting after every first pass instead (not only when BA moved the focal)
    #: changed no result on the 8,192-track eval clips but cost up to 2x the time
    #: (docs/benchmarks.md, fifteenth session)
    camera_refit: bool = True
    #: ... and that pass, when kept, is followed by one repositioning pass (as
    #: repositioning_passes; eval clip 3: ATE 0.75 -> 0.40 % of the path)
    camera_refit_repositions: bool = True
    #: the refit's BA: at most this many steps, stopping when 5 steps lower the cost by
    #: less than camera_refit_stall_tolerance (the focal valley is flat: the main BA's
    #: 1e-3 stops it early), on at most this many observations (every k-th track: the
    #: camera is 3 numbers)
    camera_refit_max_iterations: int = 100
    camera_refit_stall_tolerance: float = 1e-5
    camera_refit_max_observations: int = 100_000
    #: after the calibration passes, stages 4-6 run this many times more, positioning from
    #: the best pass's BA rotations (the averaged ones are a few tenths of a degree off,
    #: which on a rotation-heavy path starts BA in a worse basin), kept when they register
    #: as many frames. Off: on the 20 end-to-end clips' LK tracks one more clip under 1 %
    #: ATE and the same median, on the 8,192-track eval clips no target flips, but the
    #: 300-frame x 5,000-track SfM takes 89 s instead of about 55 (docs/benchmarks.md,
    #: fourteenth session)
    repositioning_passes: int = 0
    #: the repositioning passes hold the camera the passes before them refined
    repositioning_holds_intrinsics: bool = True
    #: a self-calibrated focal that BA takes beyond this narrow a horizontal field of view
    #: is not credible (BA ran off along a flat valley: DAVIS blackswan went to f = 36,367 px,
    #: a 1.3 deg view); the run then ends as the flagged rotation-only result
    min_credible_fov_deg: float = 5.0
    #: fewer registered frames than this fraction of the clip (and at least 2) is not a
    #: camera path: the run ends as the flagged rotation-only result
    min_registered_fraction: float = 0.25
    #: stages to skip, from SKIPPABLE_STAGES
    skip: tuple[str, ...] = ()
    #: BLAS threads while the pipeline runs (None: leave as is); see sfm.threads
    max_blas_threads: int | None = 1
    #: clips longer than this run on this many evenly spaced keyframes, the other frames
    #: posed by PnP (sfm.keyframes; 0: every frame, however many)
    max_full_frames: int = 300
    keyframes: KeyframeOptions = field(default_factory=KeyframeOptions)
    #: processes for the focal search's candidates and the view graph's pairs (forked, see
    #: sfm.parallel; 1: this process only). The result does not depend on it.
    workers: int = 1
    #: a run that ends rotation-only or registers too few frames runs once more with
    #: relaxed view-graph thresholds (sfm.retry)
    retry: RetryOptions = field(default_factory=RetryOptions)

    def to_dict(self) -> dict:
        """JSON-ready nested dict of every option."""
        return asdict(self)


class _Run:
    """Stage bookkeeping: numbering, timing, progress and cancellation."""

    def __init__(self, progress: ProgressCallback | None, skip: tuple[str, ...]):
        self.progress = progress
        self.skip = set(skip)
        self.timings: dict[str, float] = {}
        self._stage = ""

    def report(self, fraction: float) -> None:
        if self.progress is not None and self.progress(self._stage, float(fraction)) is False:
            raise SfmCancelled(f"stopped by the progress callback during {self._stage}")

    def report_as(self, label: str, fraction: float) -> None:
        """Progress under a label that is not a stage (a wait between stages)."""
        stage, self._stage = self._stage, label
        try:
            self.report(fraction)
        finally:
            self._stage = stage

    def stage(self, name: str):
        run = self

        class _Ctx:
            def __enter__(self):
                run._stage = name
                run._t0 = time.perf_counter()
                logger.info("stage %d/%d: %s", STAGES.index(name) + 1, len(STAGES), name)
                run.report(0.0)
                return self

            def __exit__(self, exc_type, exc, tb):
                run.timings[name] = run.timings.get(name, 0.0) + time.perf_counter() - run._t0
                if exc_type is None:
                    run.report(1.0)
                return False

        return _Ctx()


def _check_skip(skip: tuple[str, ...]) -> None:
    for name in skip:
        if name not in STAGES:
            raise ValueError(f"unknown stage {name!r}; stages are {', '.join(STAGES)}")
        if name not in SKIPPABLE_STAGES:
            raise ValueError(f"stage {name!r} cannot be skipped; skippable: "
                             f"{', '.join(SKIPPABLE_STAGES)}")


def reconstruct(
    tracks: np.ndarray,
    visible: np.ndarray,
    image_size: tuple[int, int],
    *,
    static_weight: np.ndarray | None = None,
    intrinsics: Camera | np.ndarray | tuple[float, float, float, float] | None = None,
    options: PipelineOptions | None = None,
    progress: ProgressCallback | None = None,
) -> Reconstruction:
    """Camera poses, intrinsics and static 3D points from point tracks of one video.

    Args:
        tracks: [N, T, 2] pixels, x then y (OpenCV pixel-centre convention).
        visible: [N, T] bool.
        image_size: (width, height) in pixels.
        static_weight: [N] or [N, T] probability in [0, 1] that a track is static (e.g.
            1 - dynamic probability); None: all static. Observations below
            `options.inputs.min_static_weight` are ignored, the rest weight the residuals.
        intrinsics: known camera as a Camera, (fx, fy, cx, cy) or a 3x3 K; None: the focal
            length is estimated and the principal point is the image centre.
        options: stage options; defaults to `PipelineOptions()`.
        progress: progress(stage, fraction) callback; returning False stops the run. A
            retry's stages are named '<stage> (retry)'.
    Returns:
        A Reconstruction (see its `status`: 'ok', 'pure_rotation' or 'static_camera';
        `stats['retry']` when a second run with relaxed thresholds was tried, sfm.retry).
    Raises:
        SfmInputError: unusable input (shapes, NaN, out-of-image points, too few frames or
            static tracks).
        SfmError: nothing could be reconstructed (no verified frame pair, retry included).
        SfmCancelled: the progress callback returned False.
    """
    opts = options or PipelineOptions()
    _check_skip(tuple(opts.skip))
    if opts.self_calibration_method not in SELF_CALIBRATION_METHODS:
        raise ValueError(f"self_calibration_method must be one of {SELF_CALIBRATION_METHODS}, "
                         f"got {opts.self_calibration_method!r}")
    with blas_threads(opts.max_blas_threads):
        start = time.perf_counter()
        try:
            rec, error = _reconstruct_any(tracks, visible, image_size, static_weight,
                                          intrinsics, opts, progress), None
        except (SfmInputError, SfmCancelled):
            raise
        except SfmError as err:  # no verified pair: the relaxed thresholds may find some
            rec, error = None, err
        if not needs_retry(rec, opts.retry):
            if rec is None:
                raise error
            return rec
        return _retry(rec, error, time.perf_counter() - start, tracks, visible, image_size,
                      static_weight, intrinsics, opts, progress)


def _retry(rec: Reconstruction | None, error: SfmError | None, first_seconds: float,
           tracks, visible, image_size, static_weight, intrinsics, opts: PipelineOptions,
           progress: ProgressCallback | None) -> Reconstruction:
    """The run again with relaxed thresholds (sfm.retry): the retry's reconstruction when
    it is better, else the first (or the first's error); stats['retry'] says what ran."""
    first = ({"status": "error", "registered": 0, "message": str(error)} if rec is None else
             {"status": rec.status, "registered": int(rec.registered.sum()),
              "message": rec.message})
    logger.info("the run gave %s: trying again with relaxed view-graph thresholds",
                first["status"])
    start = time.perf_counter()
    shown = None if progress is None else (
        lambda stage, fraction: progress(f"{stage} (retry)", fraction))
    retry_error = None
    try:
        again = _reconstruct_any(tracks, visible, image_size, static_weight, intrinsics,
                                 relaxed_options(opts), shown)
    except SfmCancelled:
        raise
    except SfmError as err:
        again, retry_error = None, str(err)
    seconds = time.perf_counter() - start
    kept = again is not None and retry_is_better(again, opts.retry)
    info = {"first": first, "seconds": seconds, "kept": kept,
            "status": "error" if again is None else again.status,
            "registered": 0 if again is None else int(again.registered.sum())}
    if retry_error is not None:
        info["message"] = retry_error
    if not kept:
        if rec is None:
            raise error
        rec.stats["retry"] = info
        rec.timings_s = {**rec.timings_s, "retry": seconds}
        return rec
    again.stats["retry"] = info
    again.timings_s = {"first_attempt": first_seconds, **again.timings_s}
    again.message += (f" (a second run with relaxed pair thresholds; the first gave "
                      f"{_first_outcome(first, again.num_frames)})")
    return again


def _first_outcome(first: dict, num_frames: int) -> str:
    """What the first run gave, for the message of a kept retry."""
    if first["status"] == "pure_rotation":
        return "no camera translation"
    if first["status"] == "error":
        return "no reconstruction"
    return f"{first['registered']}/{num_frames} frames"


def _reconstruct_any(tracks, visible, image_size, static_weight, intrinsics,
                     opts: PipelineOptions, progress: ProgressCallback | None
                     ) -> Reconstruction:
    """One run: on keyframes for a long clip (every frame when they give no 3D
    reconstruction), else on every frame."""
    attempt: dict = {}
    if opts.max_full_frames > 0 and np.ndim(tracks) == 3 and (
            np.shape(tracks)[1] > opts.max_full_frames):
        start = time.perf_counter()
        rec = _reconstruct_keyframes(tracks, visible, image_size, static_weight,
                                     intrinsics, opts, progress, attempt)
        if rec is not None:
            return rec
        attempt["seconds"] = time.perf_counter() - start
    rec = _reconstruct(tracks, visible, image_size, static_weight, intrinsics, opts,
                       progress)
    if attempt:  # what the keyframes cost before this run on every frame
        rec.stats["keyframe_attempt"] = attempt
        rec.timings_s = {"keyframe_attempt": attempt["seconds"], **rec.timings_s}
    return rec


def _reconstruct_keyframes(tracks, visible, image_size, static_weight, intrinsics,
                           opts: PipelineOptions, progress: ProgressCallback | None,
                           attempt: dict) -> Reconstruction | None:
    """The pipeline on opts.max_full_frames keyframes, the other frames posed by PnP and
    every static track triangulated again (sfm.keyframes); None when the keyframes give no
    3D reconstruction (the caller then runs on every frame; attempt gets their status)."""
    ts = prepare_tracks(tracks, visible, image_size, static_weight, opts.inputs)
    T = ts.num_frames
    keys = keyframe_indices(T, opts.max_full_frames)
    rec = _reconstruct(ts.xy[:, keys], ts.visible[:, keys], (ts.width, ts.height),
                       ts.static_weight[:, keys], intrinsics,
                       replace(opts, max_full_frames=0), progress)
    if rec.status != "ok":
        logger.info("keyframes gave %s: reconstructing every frame", rec.status)
        attempt.update(keyframes=int(keys.size), status=rec.status)
        return None
    run = _Run(progress, ())
    run.timings = dict(rec.timings_s)
    with run.stage("final_triangulation"):
        # the keyframes' checked points only: their tracks passed triangulation and the
        # track rejection there
        usable = static_mask(ts, opts.inputs.min_static_weight) & rec.point_inlier[:, None]
        cam_from_world = np.full((T, 4, 4), np.nan)
        cam_from_world[keys] = rec.cam_from_world
        others = np.setdiff1d(np.arange(T), keys)
        cam_from_world = register_by_pnp(rec.points, ts.xy, usable, rec.camera.K,
                                         rec.camera.k1, cam_from_world, others,
                                         opts.keyframes)
        tri, registered, obs_inlier, point_err = triangulate_all(
            ts, usable, cam_from_world[:, :3, :3], cam_from_world[:, :3, 3], rec.camera, opts)
    cam_from_world[~registered] = np.nan
    stats = dict(rec.stats, num_frames=T, num_keyframes=int(keys.size),
                 num_registered=int(registered.sum()), num_points=int(tri.valid.sum()))
    message = (f"{int(registered.sum())}/{T} frames registered ({keys.size} keyframes, the "
               f"others by PnP), {int(tri.valid.sum())} points, f = {rec.camera.fx:.1f} px "
               f"({rec.focal_source})")
    logger.info(message)
    return Reconstruction(cam_from_world=cam_from_world, camera=rec.camera,
                          points=np.where(tri.valid[:, None], tri.points, np.nan),
                          point_inlier=tri.valid, point_error_px=point_err,
                          observation_inlier=obs_inlier, registered=registered, status="ok",
                          message=message, focal_source=rec.focal_source,
                          timings_s=run.timings, stats=stats, view_graph=rec.view_graph)


def _reconstruct(tracks, visible, image_size, static_weight, intrinsics,
                 opts: PipelineOptions, progress: ProgressCallback | None) -> Reconstruction:
    run = _Run(progress, tuple(opts.skip))
    ts = prepare_tracks(tracks, visible, image_size, static_weight, opts.inputs)
    static = static_mask(ts, opts.inputs.min_static_weight)
    W, H = ts.width, ts.height
    T, N = ts.num_frames, ts.num_tracks
    stats: dict = {"num_frames": T, "num_tracks": N,
                   "num_static_tracks": int((static.sum(axis=1) >= 2).sum())}
    if opts.neighbour_vote.enabled:
        labelled_static = static.sum(axis=1) * 2 >= np.maximum(ts.visible.sum(axis=1), 1)
        flip = neighbour_vote(ts.xy, ts.visible, labelled_static, opts.neighbour_vote)
        static &= ~flip[:, None]
        stats["num_relabelled_dynamic"] = int(flip.sum())
        if not (static.sum(axis=1) >= 2).any():
            raise SfmInputError("no static track is left after the neighbour vote")

    given = parse_intrinsics(intrinsics, W, H)
    # 1. self-calibration
    with run.stage("self_calibration"):
        camera, focal_source = _self_calibrate(ts, static, given, opts, run, stats)
    alternative = _second_basin_focal(stats, focal_source, opts)
    if not np.isfinite(alternative):
        return _reconstruct_at(ts, static, camera, focal_source, given, opts, run, stats)
    return _reconstruct_two_basins(ts, static, camera, alternative, given, opts, run, stats)


def _second_basin_focal(stats: dict, focal_source: str, opts: PipelineOptions) -> float:
    """The focal of the focal search's second basin (sfm.focal_hypotheses), nan if none."""
    search = stats.get("self_calibration", {}).get("focal_search")
    if (search is None or focal_source != "self_calibrated"
            or not opts.focal_second_basin_max_score_ratio > 0):
        return float("nan")
    return alternative_focal(np.array(search["candidates_px"]),
                             np.array(search["scores"], dtype=np.float64),
                             opts.focal_second_basin_max_score_ratio)


def _reconstruct_two_basins(ts: TrackSet, static: np.ndarray, camera: Camera,
                            alternative_px: float, given: Camera | None,
                            opts: PipelineOptions, run: _Run, stats: dict) -> Reconstruction:
    """Stages 2-7 from the self-calibrated camera and again from the focal search's second
    basin (alternative_px); the run that fits every static observation better is kept."""
    second_camera = Camera.centred(ts.width, ts.height, alternative_px)
    pristine = copy.deepcopy(stats)

    def stats_of_second(best_basin_px: float | None) -> dict:
        # the recalibration trigger measures how far BA moves the focal from this start;
        # with best_basin_px the run is abandoned when it heads there
        # (_abandon_second_basin)
        second = copy.deepcopy(pristine)
        second["self_calibration"].update(focal_px=alternative_px,
                                          source="focal_search_second_basin")
        if best_basin_px is not None:
            second["self_calibration"]["best_basin_px"] = best_basin_px
        return second

    second_stats = stats_of_second(camera.fx)
    logger.info("focal search: a second basin at %.1f px; stages 2-7 run from both",
                alternative_px)
    starts = {"start_px": [camera.fx, alternative_px]}
    # the two runs are independent: with a second core the second basin's runs in a forked
    # child meanwhile. Same result as one after the other: the child is a worker, so its
    # stages run serially, and every stage gives the same result with any worker count.
    forking = opts.workers > 1 and can_fork()
    second_run = _Run(None, tuple(run.skip)) if forking else run  # progress: the parent's
    run_opts = replace(opts, workers=opts.workers - 1) if forking else opts

    def second_attempt() -> tuple[Reconstruction | SfmError, dict[str, float]]:
        rec = _attempt_at(ts, static, second_camera, given, run_opts, second_run,
                          second_stats)
        return rec, second_run.timings  # the child's: its copy of second_run is not ours

    background = BackgroundJob(second_attempt, start=forking)
    second: Reconstruction | SfmError | None = None
    try:
        first = _attempt_at(ts, static, camera, given, run_opts, run, stats)
        # a first run without a 3D path has nothing to compare with: the second is dropped
        # (or, with focal_second_basin_after_rotation, is the 3D path)
        rotation_only = isinstance(first, Reconstruction) and first.status == "pure_rotation"
        if isinstance(first, SfmError) or first.status == "ok" or (
                rotation_only and opts.focal_second_basin_after_rotation):
            # the child reports no progress: say what is awaited, and let a progress
            # callback cancel meanwhile (the demo clip: 22 s of waiting)
            second, second_timings = background.result(
                waiting=lambda: run.report_as(SECOND_BASIN_WAIT, 0.0))
            if forking:  # the child's stage seconds count too, as when the runs take turns
                for name, seconds in second_timings.items():
                    run.timings[name] = run.timings.get(name, 0.0) + seconds
                if isinstance(second, Reconstruction):
                    second.timings_s = run.timings
    finally:
        background.cancel()
    if (isinstance(first, SfmError) or rotation_only) and isinstance(
            second, SecondBasinAbandoned):
        # it headed for a basin whose run failed: it is the only answer left, so finish it
        second = _attempt_at(ts, static, second_camera, given, opts, run,
                             stats_of_second(None))
    if isinstance(first, SfmError):  # the second basin may still give a reconstruction
        logger.info("the run from the best basin failed (%s)", first)
        if isinstance(second, SfmError):
            raise first
        second.stats["focal_hypotheses"] = {**starts, "first_failed": str(first), "kept": 1}
        return second
    if first.status != "ok":
        if isinstance(second, Reconstruction) and second.status == "ok":
            logger.info("the run from the best basin ended %s: keeping the second basin's",
                        first.status)
            second.stats["focal_hypotheses"] = {**starts, "first_status": first.status,
                                                "kept": 1}
            return second
        return first
    if isinstance(second, SfmError):
        first.stats["focal_hypotheses"] = {**starts, "second_failed": str(second), "kept": 0}
        return first
    scores = np.full(2, np.nan)
    if second.status == "ok":
        with run.stage("final_triangulation"):
            obs = ts.observations(_every_kth_track(static, opts.focal_hypothesis_max_observations))
            tri_opts = replace(opts.triangulation, min_tri_angle_deg=0.0)
            errors = np.stack([fit_errors_sq(r.cam_from_world, r.camera, obs, ts.num_tracks,
                                             tri_opts) for r in (first, second)])
            scores = hypothesis_scores(errors, opts.focal_search.truncation_px)
    kept = 1 if scores[1] < scores[0] else 0  # nan compares False: the first stays
    rec = (first, second)[kept]
    rec.stats["focal_hypotheses"] = {
        **starts, "focal_px": [first.camera.fx, second.camera.fx],
        "status": [first.status, second.status], "scores": scores.tolist(), "kept": kept}
    logger.info("focal hypotheses: f = %.1f / %.1f px score %.4f / %.4f px^2: keeping the %s",
                first.camera.fx, second.camera.fx, scores[0], scores[1],
                ("best basin's run", "second basin's run")[kept])
    return rec


def _abandon_second_basin(stats: dict, start_px: float, moved_px: float,
                          opts: PipelineOptions) -> None:
    """Raise SecondBasinAbandoned when this is the second basin's run and its BA moved the
    focal from start_px to moved_px, nearer (in log focal) the best basin's start than its
    own: its recalibration pass would walk into the best basin's valley, slowly (the camera
    refit's BA: 20 of the 52 s of many_movers_1000000006's SfM), to repeat that run."""
    best_px = stats.get("self_calibration", {}).get("best_basin_px")
    if not opts.focal_second_basin_abandon or best_px is None:
        return
    if abs(np.log(moved_px / best_px)) < abs(np.log(moved_px / start_px)):
        raise SecondBasinAbandoned(
            f"the second focal basin's run moved the focal from {start_px:.1f} to "
            f"{moved_px:.1f} px, nearer the best basin's {best_px:.1f} px: abandoned")


def _attempt_at(ts: TrackSet, static: np.ndarray, camera: Camera, given: Camera | None,
                opts: PipelineOptions, run: _Run, stats: dict) -> Reconstruction | SfmError:
    """`_reconstruct_at` from a self-calibrated camera, its SfmError returned, not raised
    (SfmCancelled is still raised)."""
    try:
        return _reconstruct_at(ts, static, camera, "self_calibrated", given, opts, run, stats)
    except SfmCancelled:
        raise
    except SfmError as err:
        return err


def _every_kth_track(usable: np.ndarray, max_observations: int) -> np.ndarray:
    """usable [N, T] bool thinned to every k-th track, k the smallest giving at most
    max_observations observations (a camera or a fit score needs few of them)."""
    every = int(np.ceil(usable.sum() / max(max_observations, 1)))
    if every <= 1:
        return usable
    return usable & (np.arange(usable.shape[0]) % every == 0)[:, None]


def _self_calibrate(ts: TrackSet, static: np.ndarray, given: Camera | None,
                    opts: PipelineOptions, run: _Run, stats: dict) -> tuple[Camera, str]:
    """Stage 1: the camera to start from and its focal's source ('given', 'default' or
    'self_calibrated'); the two-view estimate and the focal search go into stats."""
    W, H = ts.width, ts.height
    if given is not None:
        camera, focal_source = given, "given"
    elif "self_calibration" in run.skip:
        camera = Camera.centred(W, H, opts.self_calibration.prior_focal_factor * max(W, H))
        focal_source = "default"
    else:
        est = estimate_focal(ts, static, opts.self_calibration)
        focal, source = est.focal_px, est.source
        stats["self_calibration"] = {"two_view_focal_px": est.focal_px,
                                     "two_view_source": est.source, "num_pairs": est.num_pairs,
                                     "contrast": est.contrast}
        # rotation-dominated clips (homography source): the search needs parallax
        if opts.self_calibration_method == "focal_search" and est.source != "homography":
            extra = (est.focal_px,) if est.source != "prior" else ()

            def subset(sub: TrackSet, cam: Camera, refine: bool) -> Reconstruction:
                if not in_worker():  # progress is the parent's to show
                    run.report(0.5)  # lets the progress callback stop the search
                return _reconstruct_subset(sub, cam, refine, opts)

            fs = search_focal(ts, static, subset, opts.focal_search, extra,
                              mapper=partial(parallel_map, workers=opts.workers))
            stats["self_calibration"]["focal_search"] = {
                "candidates_px": fs.candidates_px.tolist(), "scores": fs.scores.tolist(),
                "best_index": fs.best_index, "refined": fs.refined}
            if np.isfinite(fs.focal_px):
                focal, source = fs.focal_px, "focal_search"
        camera = Camera.centred(W, H, focal)
        focal_source = "self_calibrated" if source != "prior" else "default"
        stats["self_calibration"].update(focal_px=focal, source=source)

    return camera, focal_source


def _reconstruct_at(ts: TrackSet, static: np.ndarray, camera: Camera, focal_source: str,
                    given: Camera | None, opts: PipelineOptions, run: _Run, stats: dict
                    ) -> Reconstruction:
    """Stages 2-7 from the camera of stage 1 (static [N, T]: the usable observations)."""
    W, H = ts.width, ts.height
    T, N = ts.num_frames, ts.num_tracks
    passes = opts.max_calibration_passes if focal_source == "self_calibrated" else 1
    rejected = np.zeros(N, bool)  # tracks dropped after BA (see _reject_tracks)
    # the state after each pass that got through BA: a recalibration pass whose
    # positioning collapses (cat.mp4, at a refined focal 6 % from the first) keeps the
    # previous one rather than ending rotation-only, and stage 7 keeps the better of them
    passes_done: list[tuple] = []
    hold_camera = False  # a pass at the refitted camera holds it (camera_refit)
    for calibration_pass in range(max(passes, 1)):
        static = static & ~rejected[:, None]
        stats["calibration_passes"] = calibration_pass + 1
        # 2. view graph
        with run.stage("view_graph"):
            graph = build_view_graph(ts, static, camera.K, opts.view_graph, run.report,
                                     workers=opts.workers)
            vf = opts.view_graph_filter
            filter_pairs_by_inliers(graph, vf.min_inliers, vf.min_inlier_ratio)
            valid = graph.valid_pairs()
            stats["num_pairs"] = len(graph.pairs)
            stats["num_valid_pairs"] = len(valid)
            flows = np.array([p.flow_px for p in graph.pairs if np.isfinite(p.flow_px)])
            max_flow = float(flows.max()) if flows.size else 0.0
            stats["max_pair_flow_px"] = max_flow
            # no pair measured (too few tracks in common) is no evidence of a still camera
            if flows.size and max_flow < opts.motion.max_static_flow_px:
                return _static_result(ts, camera, focal_source, graph, run, stats)
            if not valid:
                raise SfmError(f"no frame pair passed the two-view checks ({len(graph.pairs)} "
                               "tried): too few static tracks in common, or too much noise")

        # 3. rotation averaging
        with run.stage("rotation_averaging"):
            R = _average(graph, T, opts.rotation_averaging)
            if filter_pairs_by_rotation_error(graph, R, vf.max_rotation_error_deg):
                R = _average(graph, T, opts.rotation_averaging, init=R)
                filter_pairs_by_rotation_error(graph, R, vf.max_rotation_error_deg)
            component = largest_connected_component(graph)
            R[~component] = np.nan
            R_averaged, camera_averaged = R.copy(), camera
            valid = graph.valid_pairs()
            n_parallax = sum(1 for p in valid if not p.rotation_only)
            stats["num_parallax_pairs"] = n_parallax
            stats["num_valid_pairs_after_rotation_filter"] = len(valid)
            translation_observable = (
                n_parallax >= opts.motion.min_parallax_pairs
                and n_parallax >= opts.motion.min_parallax_pair_fraction * len(valid))
        if not translation_observable:
            # (also on a recalibration pass: no parallax at the refined focal is evidence
            # of a rotation, not a failed optimisation; DAVIS camel)
            return _rotation_result(ts, static, camera, focal_source, given, R, graph, run,
                                    stats, opts)

        root = int(np.flatnonzero(component)[0])
        try:
            R, t, camera, rejected, root = _position_and_adjust(
                ts, static, component, R, camera, graph, root, rejected, given, focal_source,
                opts, run, stats, hold_intrinsics=hold_camera)
        except PositioningCollapsed as err:
            if passes_done:
                (R, t, camera, rejected, graph, root, R_averaged,
                 camera_averaged) = _keep_previous_pass(passes_done[-1], stats, str(err))
                break
            # the translation is not observable after all: the rotation-only result,
            # flagged, rather than a failure or an invented path
            logger.info("%s: falling back to rotations only", err)
            stats["positioning_collapsed"] = str(err)
            stats["rotation_only_reason"] = ("the static tracks do not constrain the "
                                             "camera translation (positioning collapsed)")
            return _rotation_result(ts, static, camera, focal_source, given, R, graph,
                                    run, stats, opts)
        passes_done.append((R, t, camera, rejected.copy(), graph, root, R_averaged,
                            camera_averaged))
        # a focal that BA moved far from the self-calibration: redo stages 2-6 with it
        f_start = stats.get("self_calibration", {}).get("focal_px", camera.fx)
        if calibration_pass + 1 >= passes or "bundle_adjustment" in run.skip or (
                abs(camera.fx / f_start - 1.0) <= opts.recalibration_threshold):
            break
        _abandon_second_basin(stats, f_start, camera.fx, opts)
        logger.info("focal moved from %.1f to %.1f px in BA: another pass", f_start, camera.fx)
        if opts.camera_refit:
            with run.stage("bundle_adjustment"):
                refit = _refit_camera(ts, static & ~rejected[:, None], R, t, camera, root,
                                      opts, run)
            stats["camera_refit"] = {"ba_px": camera.fx, "refit_px": refit.fx,
                                     "refit_principal_point": [refit.cx, refit.cy]}
            camera, hold_camera = refit, True
            continue
        camera = Camera(W, H, camera.fx, camera.fy, camera.cx, camera.cy)

    def final(state: tuple) -> tuple:
        return triangulate_all(ts, static & ~state[3][:, None], state[0], state[1], state[2],
                               opts)

    # 7. final triangulation of every static track, for each pass that got through BA
    with run.stage("final_triangulation"):
        finals = [final(state) for state in passes_done]
    best = _best_pass(finals)
    if best != len(finals) - 1:
        # a recalibration pass that restarts at the refined focal can lose frames the
        # first pass's BA kept at that same focal (a rotation-heavy clip: 41/48 frames
        # and 88 points against 48/48 and 224): it refines nothing then
        (R, t, camera, rejected, graph, root, R_averaged,
         camera_averaged) = _keep_previous_pass(
            passes_done[best], stats, "it registered fewer frames than the first "
            f"({int(finals[-1][1].sum())} against {int(finals[best][1].sum())})")
    # stages 4-6 again, from the best pass's BA rotations: positioning from accurate
    # rotations starts BA nearer the truth than the first BA ended (docs/benchmarks.md,
    # fourteenth session: eval clip 3 with the true intrinsics, ATE 0.73 -> 0.37 %)
    refit_pass_kept = hold_camera and len(passes_done) > 1 and best == len(passes_done) - 1
    repositioning = opts.repositioning_passes + int(
        refit_pass_kept and opts.camera_refit_repositions)
    for _ in range(repositioning if "bundle_adjustment" not in run.skip else 0):
        component = posed_frames(R, t)
        if component.sum() < 2:
            break
        start_root = root if component[root] else int(np.flatnonzero(component)[0])
        try:
            state = _position_and_adjust(
                ts, static & ~rejected[:, None], component, R, camera, graph, start_root,
                rejected, given, focal_source, opts, run, stats,
                hold_intrinsics=opts.repositioning_holds_intrinsics)
        except SfmCancelled:
            raise
        except SfmError as err:  # collapsed, or nothing positioned: it refines nothing
            _keep_previous_pass(passes_done[best], stats, str(err), "repositioning_failed")
            break
        stats["repositioning_passes"] = stats.get("repositioning_passes", 0) + 1
        passes_done.append(state[:4] + (graph, state[4], R_averaged, camera_averaged))
        with run.stage("final_triangulation"):
            finals.append(final(passes_done[-1]))
        if int(finals[-1][1].sum()) < int(finals[best][1].sum()):
            _keep_previous_pass(passes_done[best], stats, "it registered fewer frames "
                                f"({int(finals[-1][1].sum())} against "
                                f"{int(finals[best][1].sum())})", "repositioning_failed")
            break
        best = len(finals) - 1
        R, t, camera, rejected, _, root = passes_done[best][:6]
    tri, registered, obs_inlier, point_err = finals[best]

    fov = camera.fov_x_deg
    if focal_source == "self_calibrated" and not fov >= opts.min_credible_fov_deg:
        logger.info("focal diverged in BA (f = %.0f px): falling back to rotations only",
                    camera.fx)
        stats["diverged_focal_px"] = float(camera.fx)
        stats["rotation_only_reason"] = (
            f"the focal ran off in bundle adjustment (f = {camera.fx:.0f} px, a {fov:.1f} deg "
            "view): the tracks constrain neither the focal nor the translation")
        return _rotation_result(ts, static, camera_averaged, focal_source, given, R_averaged,
                                graph, run, stats, opts, refine=False)

    cam_from_world = np.full((T, 4, 4), np.nan)
    cam_from_world[registered] = poses_from_rt(R[registered], t[registered])
    if registered.sum() < max(2.0, opts.min_registered_fraction * T):
        if np.isfinite(R_averaged).all(axis=(1, 2)).sum() >= 2:
            # rotations are known but (almost) no 3D path survives: the flagged rotation-only
            # result (DAVIS paragliding-launch: 0 of 80; a generated forward clip on LK
            # tracks: 2 of 48, f twice the truth), as for a collapsed positioning; from
            # the averaged rotations and the focal they were made with
            logger.info("only %d of %d frames registered: falling back to rotations only",
                        int(registered.sum()), T)
            stats["rotation_only_reason"] = (
                f"only {int(registered.sum())} of {T} frames kept a 3D path")
            return _rotation_result(ts, static, camera_averaged, focal_source, given,
                                    R_averaged, graph, run, stats, opts, refine=False)
        raise SfmError(f"only {int(registered.sum())} of {T} frames could be registered: the "
                       "static tracks are too few or too inconsistent for a camera path")
    _check_not_collapsed(cam_from_world[registered], tri.points[tri.valid])
    stats["num_registered"] = int(registered.sum())
    stats["num_points"] = int(tri.valid.sum())
    errs = tri.error_px[tri.obs_inlier]
    stats["median_reproj_error_px"] = float(np.median(errs)) if errs.size else float("nan")
    message = (f"{int(registered.sum())}/{T} frames registered, {int(tri.valid.sum())} points, "
               f"f = {camera.fx:.1f} px ({focal_source})")
    logger.info(message)
    return Reconstruction(cam_from_world=cam_from_world, camera=camera,
                          points=np.where(tri.valid[:, None], tri.points, np.nan),
                          point_inlier=tri.valid, point_error_px=point_err,
                          observation_inlier=obs_inlier, registered=registered, status="ok",
                          message=message, focal_source=focal_source, timings_s=run.timings,
                          stats=stats, view_graph=graph)


def _position_and_adjust(ts: TrackSet, static: np.ndarray, component: np.ndarray,
                         R: np.ndarray, camera: Camera, graph: ViewGraph, root: int,
                         rejected: np.ndarray, given: Camera | None, focal_source: str,
                         opts: PipelineOptions, run: _Run, stats: dict,
                         hold_intrinsics: bool = False
                         ) -> tuple[np.ndarray, np.ndarray, Camera, np.ndarray, int]:
    """Stages 4-6 from the rotations R [T, 3, 3] of the frames in component [T]: global
    positioning, triangulation, bundle adjustment (the camera held when hold_intrinsics)
    and track rejection.

    Returns R, t [T, 3] (cam_from_world; NaN: not posed), the camera, rejected [N] (the
    given tracks and those dropped here) and the root frame; raises PositioningCollapsed.
    """
    N = ts.num_tracks
    rejected = rejected.copy()
    # 4. global positioning
    with run.stage("global_positioning"):
        ratio, _ = track_inlier_ratio(graph, N)
        usable = static & component[None, :]
        selected = select_tracks(usable, ratio, opts.track_selection)
        stats["num_selected_tracks"] = int(selected.sum())
        obs = ts.observations(usable & selected[:, None])
        pos, R, obs = _position(R, camera.K, obs, N, root, opts.global_positioning)
        t = pos.t
        R = np.where(np.isfinite(t).all(axis=1)[:, None, None], R, np.nan)
        points = pos.points
        posed = np.isfinite(t).all(axis=1)
        if not posed.any():
            raise SfmError("no camera could be positioned: the static tracks do not agree "
                           "on one rigid scene")
        if not posed[root]:  # positioning gave up on the root: BA's gauge moves on
            root = int(np.flatnonzero(posed)[0])

    # 5. triangulation
    with run.stage("triangulation"):
        if "triangulation" not in run.skip:
            tri = triangulate_tracks(R, t, camera.K, obs, N, replace(
                opts.triangulation, min_tri_angle_deg=opts.ba_min_tri_angle_deg))
            points = tri.points
            ba_obs = obs.subset(tri.obs_inlier)
        else:
            ba_obs = obs.subset(pos.weight > 0.5)
        stats["num_triangulated_selected"] = int(np.isfinite(points).all(axis=1).sum())

    # 6. bundle adjustment
    with run.stage("bundle_adjustment"):
        if "bundle_adjustment" not in run.skip:
            ba_opts = _ba_options(opts, given)
            if hold_intrinsics:
                ba_opts = replace(ba_opts, refine_focal=False, refine_k1=False,
                                  refine_principal_point=False)
            if opts.clean_before_focal and ba_opts.refine_focal and given is None:
                # the focal's BA cost is flat on forward and orbit motion: a few
                # outlier tracks (movers labelled static) then drag it far from the
                # self-calibration. Drop them with the focal held first.
                held = replace(ba_opts, refine_focal=False, refine_principal_point=False)
                pre = bundle_adjust(R, t, points, camera, ba_obs, root, held,
                                    callback=lambda: run.report(0.5))
                pre, dropped = _reject_tracks(pre, ba_obs, root, N, held,
                                              opts.track_rejection,
                                              lambda: run.report(0.5))
                rejected |= dropped
                ba_obs = ba_obs.subset(pre.obs_inlier)
                R, t, points = pre.R, pre.t, pre.points
            ba = bundle_adjust(R, t, points, camera, ba_obs, root, ba_opts,
                               callback=lambda: run.report(0.5))
            ba, ba_opts = _check_principal_point(ba, ba_obs, root, ba_opts, opts, stats,
                                                 lambda: run.report(0.5))
            if focal_source == "self_calibrated":
                ba, ba_opts = _hold_runaway_focal(ba, (R, t, points, camera), ba_obs,
                                                  root, ba_opts, opts, stats,
                                                  lambda: run.report(0.5))
            ba, dropped = _reject_tracks(ba, ba_obs, root, N, ba_opts, opts.track_rejection,
                                         lambda: run.report(0.5))
            rejected |= dropped
            stats["num_rejected_tracks"] = int(rejected.sum())
            R, t, camera = ba.R, ba.t, ba.camera
            stats["bundle_adjustment"] = {
                "initial_cost": ba.initial_cost, "final_cost": ba.final_cost,
                "num_evaluations": ba.num_evaluations, "solve_time_s": ba.solve_time_s,
                "num_observations": int(ba.obs_inlier.sum()), "message": ba.status}

    return R, t, camera, rejected, root


def triangulate_all(ts: TrackSet, usable: np.ndarray, R: np.ndarray, t: np.ndarray,
                    camera: Camera, opts: PipelineOptions
                    ) -> tuple[TriangulationResult, np.ndarray, np.ndarray, np.ndarray]:
    """Every usable observation (usable [N, T] bool) triangulated with the poses R [T, 3, 3],
    t [T, 3] (NaN: unposed): (the triangulation, registered [T] bool: posed with enough
    inlier observations, observation inliers [N, T], mean inlier error per point [N])."""
    N, T = usable.shape
    all_obs = ts.observations(usable)
    posed = posed_frames(R, t)
    tri = triangulate_tracks(R, t, camera.K, all_obs, N, opts.triangulation, k1=camera.k1)
    per_frame = np.bincount(all_obs.frame[tri.obs_inlier], minlength=T)
    registered = posed & (per_frame >= opts.motion.min_observations_per_frame)
    obs_inlier = np.zeros((N, T), bool)
    obs_inlier[all_obs.track, all_obs.frame] = tri.obs_inlier
    err_sum = np.bincount(all_obs.track[tri.obs_inlier], tri.error_px[tri.obs_inlier], N)
    err_cnt = np.bincount(all_obs.track[tri.obs_inlier], minlength=N)
    with np.errstate(invalid="ignore", divide="ignore"):
        point_err = np.where(err_cnt > 0, err_sum / err_cnt, np.nan)
    return tri, registered, obs_inlier, point_err


def _refit_camera(ts: TrackSet, static: np.ndarray, R: np.ndarray, t: np.ndarray,
                  camera: Camera, root: int, opts: PipelineOptions, run: _Run) -> Camera:
    """The camera of a BA run to convergence from the poses R [T, 3, 3], t [T, 3] over
    every static track (static [N, T]), however little parallax it has; the given camera
    when that BA's focal is not credible (outside the focal search's field of view)."""
    posed = posed_frames(R, t)
    obs = ts.observations(_every_kth_track(static & posed[None, :],
                                           opts.camera_refit_max_observations))
    tri = triangulate_tracks(R, t, camera.K, obs, ts.num_tracks,
                             replace(opts.triangulation, min_tri_angle_deg=0.0), k1=camera.k1)
    ba_opts = replace(_ba_options(opts, None), stall_tolerance=opts.camera_refit_stall_tolerance,
                      max_iterations=opts.camera_refit_max_iterations)
    ba = bundle_adjust(R, t, tri.points, camera, obs.subset(tri.obs_inlier), root, ba_opts,
                       callback=lambda: run.report(0.5))
    fs = opts.focal_search
    if not fs.min_fov_deg <= ba.camera.fov_x_deg <= fs.max_fov_deg:
        return camera
    return ba.camera


def _best_pass(finals: list[tuple]) -> int:
    """Index of the calibration pass whose final triangulation (`triangulate_all` results)
    registers the most frames; the latest on a tie."""
    return max((int(f[1].sum()), i) for i, f in enumerate(finals))[1]


def _keep_previous_pass(previous: tuple, stats: dict, reason: str,
                        key: str = "recalibration_failed") -> tuple:
    """The state of the previous pass, noting in stats[key] why the later one failed."""
    logger.info("the %s pass failed (%s): keeping the previous pass", key.split("_")[0],
                reason)
    stats[key] = reason
    return previous


#: camera-centre spread / median point distance below which the cameras have collapsed
COLLAPSE_RATIO = 1e-4


def _check_not_collapsed(cam_from_world: np.ndarray, points: np.ndarray) -> None:
    """Raise SfmError when the registered cameras ([K, 4, 4]) sit on one point while the
    points ([M, 3]) are at finite distance: translation fell into the scale gauge (BA on
    tracks that barely constrain it), which would otherwise pass as a trajectory."""
    if len(cam_from_world) < 2:
        return
    if len(points) == 0:
        raise SfmError("no static point survived triangulation: no trajectory is reported")
    centres = camera_centers(cam_from_world[:, :3, :3], cam_from_world[:, :3, 3])
    spread = float(np.linalg.norm(centres - centres.mean(0), axis=1).max())
    distance = float(np.median(np.linalg.norm(points - centres.mean(0), axis=1)))
    if not spread > COLLAPSE_RATIO * distance:
        raise SfmError(f"the camera path collapsed to a point (spread {spread:.2g} vs point "
                       f"distance {distance:.2g}): the tracks do not constrain the camera "
                       "translation; no trajectory is reported")


#: median observation depth / camera path extent below which positioning has collapsed
POSITIONING_COLLAPSE_RATIO = 0.01


def _position(R: np.ndarray, K: np.ndarray, obs: Observations, N: int, root: int,
              opts: GlobalPositioningOptions, max_retries: int = 2
              ) -> tuple[PositioningResult, np.ndarray, Observations]:
    """Global positioning; where it collapses (`_check_positioning`), the frames carrying
    the norm of the collapsed solution are left out and it runs again: those whose
    observations it mostly rejected, and those far from every other camera
    (`_isolated_frames`; the root too, which the next run then replaces by the frame with
    the most observations). Returns the result and the rotations and observations it used
    (left-out frames: NaN rotation, no observations, NaN translation)."""
    for attempt in range(max_retries + 1):
        pos = global_positioning(R, K, obs, N, root, opts)
        try:
            _check_positioning(R, pos.t, pos.points, obs)
            return pos, R, obs
        except PositioningCollapsed:
            if attempt == max_retries:
                raise
        T = R.shape[0]
        count = np.bincount(obs.frame, minlength=T)
        support = np.bincount(obs.frame, weights=pos.weight, minlength=T)
        posed = np.isfinite(pos.t).all(axis=1)
        weak = posed & (support < 0.5 * count)
        weak[root] = False
        isolated = _isolated_frames(R, pos.t)
        leave = weak | isolated
        positioned = int(posed.sum())
        if not leave.any() or positioned - int(leave.sum()) < max(3, positioned // 2):
            raise PositioningCollapsed(
                f"global positioning collapsed ({int(weak.sum())} of {positioned} frames "
                "weakly supported): the static tracks do not constrain the camera "
                "translation; no trajectory is reported")
        logger.info("positioning collapsed: leaving out %d weakly supported and %d isolated "
                    "frames", int(weak.sum()), int(isolated.sum()))
        R = np.where(leave[:, None, None], np.nan, R)
        obs = obs.subset(~leave[obs.frame])
        if leave[root]:
            root = int(np.argmax(np.where(posed & ~leave, count, -1)))
    raise AssertionError("unreachable")


#: a camera this many times further from the median camera centre than the median camera
#: is isolated (`_isolated_frames`)
ISOLATION_FACTOR = 10.0


def _isolated_frames(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[T] bool: posed frames whose camera centre is ISOLATION_FACTOR times further from the
    median centre than the median frame is (R [T, 3, 3], t [T, 3] cam_from_world, NaN: not
    posed). A collapsed positioning can put all cameras but a few onto one point and the
    few far away (many_movers_1000000002 at f = 319.3 px: the root 98 from 25 cameras
    within 0.3 of each other); the few then carry the norm."""
    posed = posed_frames(R, t)
    out = np.zeros(len(t), bool)
    if posed.sum() < 3:
        return out
    centres = camera_centers(R[posed], t[posed])
    dist = np.linalg.norm(centres - np.median(centres, axis=0), axis=1)
    typical = float(np.median(dist))
    out[np.flatnonzero(posed)] = dist > ISOLATION_FACTOR * typical if typical > 0 else dist > 0
    return out


def _check_positioning(R: np.ndarray, t: np.ndarray, points: np.ndarray,
                       obs: Observations) -> None:
    """Raise PositioningCollapsed when global positioning put the points onto the cameras.

    The homogeneous positioning system has a near-trivial solution when the tracks hardly
    constrain translation: a few cameras carry the unit norm and every point sits next to
    its cameras (a real clip: path extent 0.6, median point distance 0.004). BA cannot
    leave it, and its output would pass as a trajectory.

    Args: R, t [T, 3, 3], [T, 3] cam_from_world (NaN: not positioned); points [N, 3];
        obs: the positioned observations.
    """
    posed = posed_frames(R, t)
    ok = posed[obs.frame] & np.isfinite(points[obs.track]).all(axis=1)
    if posed.sum() < 2 or not ok.any():
        return  # nothing positioned: the caller says so
    centres = camera_centers(R[posed], t[posed])
    extent = float(np.ptp(centres, axis=0).max())
    xc = np.einsum("mij,mj->mi", R[obs.frame[ok]], points[obs.track[ok]]) + t[obs.frame[ok]]
    depth = float(np.median(np.abs(xc[:, 2])))
    # a few far points can carry the scale while the rest sit on the cameras: the median
    # depth then is a tiny fraction of the mean (a real clip: 1e-10 of it)
    mean_depth = float(np.mean(np.abs(xc[:, 2])))
    if (not depth >= POSITIONING_COLLAPSE_RATIO * extent or extent <= 0
            or not depth >= 1e-3 * mean_depth):
        raise PositioningCollapsed(
            f"global positioning collapsed (median point depth {depth:.2g} for a camera path "
            f"of {extent:.2g}): the static tracks do not constrain the camera translation; "
            "no trajectory is reported")


def _reconstruct_subset(sub: TrackSet, camera: Camera, refine_focal: bool,
                        opts: PipelineOptions) -> Reconstruction:
    """The pipeline on a focal-search subset with a given camera (see sfm.focal_search)."""
    fs = opts.focal_search
    ba = BundleAdjustmentOptions(**asdict(opts.bundle_adjustment))
    ba.max_iterations = min(ba.max_iterations, fs.max_ba_iterations)
    ba.num_rounds = min(ba.num_rounds, fs.ba_rounds)
    # no triangulation-angle check: it passes more points at short focals (wider rays),
    # which would bias the scores towards them
    tri = replace(opts.triangulation, min_tri_angle_deg=0.0)
    # no track rejection either: it costs a BA per candidate (the truncated score is robust)
    rej = replace(opts.track_rejection, enabled=False)
    sub_opts = replace(opts, bundle_adjustment=ba, triangulation=tri, track_rejection=rej,
                       max_principal_point_std_px=0.0,
                       refine_given_intrinsics=refine_focal,
                       refine_given_principal_point=fs.refine_principal_point,
                       max_calibration_passes=1, repositioning_passes=0, skip=(),
                       max_blas_threads=None, workers=1)
    return _reconstruct(sub.xy, sub.visible, (sub.width, sub.height), sub.static_weight,
                        camera, sub_opts, None)


def _check_principal_point(ba: BundleAdjustmentResult, obs: Observations, root: int,
                           ba_opts: BundleAdjustmentOptions, opts: PipelineOptions,
                           stats: dict, callback: Callable[[], None]
                           ) -> tuple[BundleAdjustmentResult, BundleAdjustmentOptions]:
    """Hold poorly constrained principal point axes at the image centre and re-run BA."""
    if not ba_opts.refine_principal_point or opts.max_principal_point_std_px <= 0:
        return ba, ba_opts
    inl = obs.subset(ba.obs_inlier)
    err, _ = reprojection_errors(ba.R, ba.t, ba.camera.K, inl, ba.points, ba.camera.k1)
    # initial=-1: no inlier gives nan, as the per-observation estimate did, not a ValueError
    sigma = max(fitted_noise_sigma_px(inl.track, err, int(inl.track.max(initial=-1)) + 1),
                opts.track_rejection.min_sigma_px)
    data_only = replace(ba_opts, principal_point_prior=0.0, principal_point_prior_xy=None)
    try:
        std = principal_point_std_px(ba.R, ba.t, ba.points, ba.camera, inl, root, data_only,
                                     sigma)
    except np.linalg.LinAlgError:
        std = np.full(2, np.inf)
    weak = ~(std <= opts.max_principal_point_std_px)
    stats["principal_point_std_px"] = std.tolist()
    stats["principal_point_held"] = weak.tolist()
    if not weak.any():
        return ba, ba_opts
    cam = ba.camera
    centre = np.array([(cam.width - 1) / 2.0, (cam.height - 1) / 2.0])
    cx, cy = np.where(weak, centre, [cam.cx, cam.cy])
    start = Camera(cam.width, cam.height, cam.fx, cam.fy, float(cx), float(cy), cam.k1)
    if weak.all():
        new_opts = replace(ba_opts, refine_principal_point=False)
    else:
        prior = ba_opts.principal_point_prior or 0.02
        new_opts = replace(ba_opts, principal_point_prior_xy=tuple(
            float(v) for v in np.where(weak, 1e-7, prior)))
    logger.info("principal point std %.2f, %.2f px: axes %s held at the centre", std[0],
                std[1], "xy" if weak.all() else ("x" if weak[0] else "y"))
    ba = bundle_adjust(ba.R, ba.t, ba.points, start, obs, root, new_opts, callback=callback)
    return ba, new_opts


def _hold_runaway_focal(ba: BundleAdjustmentResult, start: tuple, obs: Observations,
                        root: int, ba_opts: BundleAdjustmentOptions, opts: PipelineOptions,
                        stats: dict, callback: Callable[[], None]
                        ) -> tuple[BundleAdjustmentResult, BundleAdjustmentOptions]:
    """BA again with the focal held at its start when the free focal left the focal
    search's field-of-view range (start: the BA's initial R, t, points, camera).

    On a slow sideways pan of 1,000 frames BA slid from the search's 885 px to 4,659 px
    (true 610 px) along the flat focal valley, and the path went with it: ATE 7.6 % of the
    extent, 0.63 % with the focal held at 885 px. A view narrower than
    `min_credible_fov_deg` is left alone: the run ends rotation-only then (stage 7).
    """
    if not ba_opts.refine_focal:
        return ba, ba_opts
    fs = opts.focal_search
    fov = ba.camera.fov_x_deg
    if fov < opts.min_credible_fov_deg or fs.min_fov_deg <= fov <= fs.max_fov_deg:
        return ba, ba_opts
    R, t, points, camera = start
    logger.info("BA took the focal from %.1f to %.1f px (a %.1f deg view, outside %g-%g): "
                "held at %.1f px", camera.fx, ba.camera.fx, fov, fs.min_fov_deg,
                fs.max_fov_deg, camera.fx)
    stats.setdefault("focal_held", []).append(
        {"start_px": float(camera.fx), "free_ba_px": float(ba.camera.fx), "fov_deg": fov})
    held = replace(ba_opts, refine_focal=False)
    return bundle_adjust(R, t, points, camera, obs, root, held, callback=callback), held


def _reject_tracks(ba: BundleAdjustmentResult, obs: Observations, root: int, N: int,
                   ba_opts: BundleAdjustmentOptions, opts: TrackRejectionOptions,
                   callback: Callable[[], None]) -> tuple[BundleAdjustmentResult, np.ndarray]:
    """Drop tracks whose BA residuals fail the chi-square test, re-run BA; [N] dropped."""
    dropped = np.zeros(N, bool)
    if not opts.enabled:
        return ba, dropped
    for _ in range(max(opts.num_passes, 0)):
        inl = obs.subset(ba.obs_inlier)
        err, _ = reprojection_errors(ba.R, ba.t, ba.camera.K, inl, ba.points, ba.camera.k1)
        bad, sigma = inconsistent_tracks(inl.track, err, N, opts)
        bad &= ~dropped
        if not bad.any():
            break
        logger.info("track rejection: %d tracks fail the chi-square test (sigma %.2f px)",
                    int(bad.sum()), sigma)
        dropped |= bad
        keep = ba.obs_inlier & ~dropped[obs.track]
        ba = bundle_adjust(ba.R, ba.t, ba.points, ba.camera, obs.subset(keep), root, ba_opts,
                           callback=callback)
        inlier = np.zeros(len(obs), bool)
        inlier[np.flatnonzero(keep)[ba.obs_inlier]] = True
        ba.obs_inlier = inlier
    return ba, dropped


def _average(graph: ViewGraph, T: int, opts: RotationAveragingOptions,
             init: np.ndarray | None = None) -> np.ndarray:
    valid = graph.valid_pairs()
    edges = np.array([[p.frame1, p.frame2] for p in valid], np.int64).reshape(-1, 2)
    R_rel = np.array([p.R for p in valid]).reshape(-1, 3, 3)
    weights = np.array([p.num_inliers for p in valid], np.float64)
    return average_rotations(T, edges, R_rel, weights, opts, init=init)


def _ba_options(opts: PipelineOptions, given: Camera | None) -> BundleAdjustmentOptions:
    ba = BundleAdjustmentOptions(**asdict(opts.bundle_adjustment))
    ba.refine_principal_point = ba.refine_principal_point or opts.refine_principal_point
    if given is not None and not opts.refine_given_intrinsics:
        ba.refine_focal = False
        ba.refine_k1 = False
        ba.refine_principal_point = opts.refine_given_principal_point
    return ba


def _empty(T: int, N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return (np.full((N, 3), np.nan), np.zeros(N, bool), np.full(N, np.nan),
            np.zeros((N, T), bool))


def _static_result(ts: TrackSet, camera: Camera, focal_source: str, graph: ViewGraph,
                   run: _Run, stats: dict) -> Reconstruction:
    T, N = ts.num_frames, ts.num_tracks
    points, inl, err, obs_inl = _empty(T, N)
    if focal_source == "self_calibrated":
        focal_source = "default"  # nothing moved: no two-view evidence about the focal
    message = (f"static camera: no frame pair moves the static points by "
               f"{stats['max_pair_flow_px']:.2f} px or more; identity poses, no 3D points")
    logger.info(message)  # the caller reports the result (see _rotation_result)
    return Reconstruction(cam_from_world=np.tile(np.eye(4), (T, 1, 1)), camera=camera,
                          points=points, point_inlier=inl, point_error_px=err,
                          observation_inlier=obs_inl, registered=np.ones(T, bool),
                          status="static_camera", message=message, focal_source=focal_source,
                          timings_s=run.timings, stats=stats, view_graph=graph)


def _rotation_result(ts: TrackSet, static: np.ndarray, camera: Camera, focal_source: str,
                     given: Camera | None, R: np.ndarray, graph: ViewGraph, run: _Run,
                     stats: dict, opts: PipelineOptions, refine: bool = True) -> Reconstruction:
    """Pure rotation: refine rotations (and focal) with points as directions, t = 0.

    refine=False keeps R and the camera as given: the fallbacks of a clip whose path did
    come out of positioning (too few frames registered, the focal ran off), where a
    rotation-only BA would bend the rotations to absorb the translation (a translating
    orbit: 19 deg off end to end). A collapsed positioning keeps the refinement: the
    translation is then too weak to see (pillow: f 695 px without it, 311 with it; its
    sibling clips from the same phone give 366-376 px)."""
    T, N = ts.num_frames, ts.num_tracks
    posed = np.isfinite(R).all(axis=(1, 2))
    root = int(np.flatnonzero(posed)[0])
    t = np.where(posed[:, None], 0.0, np.nan)
    obs = ts.observations(static & posed[None, :])
    # each track's direction from its first observation, at unit distance
    first = np.full(N, -1, np.int64)
    first[obs.track[::-1]] = np.arange(len(obs))[::-1]
    dirs = np.full((N, 3), np.nan)
    has = first >= 0
    b = bearings_from_pixels(obs.xy[first[has]], camera.K)
    dirs[has] = np.einsum("nji,nj->ni", R[obs.frame[first[has]]], b)
    with run.stage("bundle_adjustment"):
        if refine and "bundle_adjustment" not in run.skip:
            ba_opts = _ba_options(opts, given)
            ba_opts.fix_translations = True
            ba_opts.refine_principal_point = False  # keep the rotation-only BA small
            # each direction keeps a free depth: cap the effort, one round
            ba_opts.max_iterations = min(ba_opts.max_iterations, 30)
            ba_opts.num_rounds = 1
            ba = bundle_adjust(R, t, dirs, camera, obs, root, ba_opts,
                               callback=lambda: run.report(0.5))
            R, camera = ba.R, ba.camera
            stats["bundle_adjustment"] = {"initial_cost": ba.initial_cost,
                                          "final_cost": ba.final_cost,
                                          "num_evaluations": ba.num_evaluations}
    points, inl, err, obs_inl = _empty(T, N)
    cam_from_world = np.full((T, 4, 4), np.nan)
    cam_from_world[posed] = poses_from_rt(R[posed], np.zeros((int(posed.sum()), 3)))
    stats["num_registered"] = int(posed.sum())
    why = stats.get("rotation_only_reason") or (
        f"only {stats['num_parallax_pairs']} of "
        f"{stats['num_valid_pairs_after_rotation_filter']} frame pairs show parallax")
    message = (f"pure rotation: {why}; rotations and f = {camera.fx:.1f} px ({focal_source}), "
               "camera centres left at the origin, no 3D points")
    # info, not warning: the focal search's subset reconstructions end here too, and the
    # caller reports the final result's message (datap-run printed this line on clips
    # that ended "ok")
    logger.info(message)
    return Reconstruction(cam_from_world=cam_from_world, camera=camera, points=points,
                          point_inlier=inl, point_error_px=err, observation_inlier=obs_inl,
                          registered=posed, status="pure_rotation", message=message,
                          focal_source=focal_source, timings_s=run.timings, stats=stats,
                          view_graph=graph)
