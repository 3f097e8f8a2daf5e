"""`Pipeline`: from frames to poses, intrinsics, labelled tracks and the scene's points.

    >>> from runtime import Pipeline, PipelineOptions
    >>> result = Pipeline(PipelineOptions(threads=2)).run("clip.mp4")
    >>> result.world_from_cam, result.intrinsics, result.is_dynamic, result.points
    >>> result.save("clip_datap/")

Stages, each timed: (1) track: frames are streamed, each resized once to the tracker's
input size, encoded once, tracked window by window through onnxruntime
(`runtime.streaming`), and passed to the depth model; (2) segment: which tracks move
(the learned head on tracks + depth, fused with the tracker's own prediction, or the
classical epipolar test); (3) sfm: global SfM on the static tracks (`sfm.reconstruct`);
(4) fuse: depth aligned to the reconstruction and fused into one cloud. No global state:
each Pipeline holds its own onnxruntime sessions and thread count. Never imports torch.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

import sfm
from sfm.parallel import default_workers

from .feature_tracks import FeatureTracker, FeatureTrackOptions
from .fusion import FusionOptions
from .lk_backend import LkTracker
from .lk_refine import RefineOptions
from .results import Result
from .scene_fusion import (
    FusionInputs,
    fuse_inputs,
    fusion_passes,
    inputs_depth_agreement,
    mask_radius_for,
)
from .sessions import ModelsMissingError, OnnxTracker
from .static_camera import StaticCameraOptions, detect_static_camera
from .streaming import StreamOptions, StreamTracks, track_stream
from .video import MIN_FRAMES, InputError, fit_long_side, open_frames
from .windows import image_to_model

__all__ = ["Pipeline", "PipelineOptions", "SEGMENTATION_MODES", "TRACKERS", "InputError",
           "sfm_static_weight", "wants_feature_tracks", "with_feature_track_settings"]

log = logging.getLogger(__name__)

SEGMENTATION_MODES = ("learned", "epipolar", "tracker")
TRACKERS = ("datap", "lk")
LK_LONG_SIDE = 480  # the classical tracker works on frames shrunk to this long side
#: ... but with at least this short side: KITTI's 1226x370 frames would shrink to 480x145,
#: where LK's tracks cost the SfM (KITTI 06 end to end: ATE 0.090 m at 480x145, 0.058 m at
#: 795x240; docs/benchmarks.md, twenty-ninth and thirtieth sessions)
LK_MIN_SHORT_SIDE = 240


#: the track rejection's noise floor with feature tracks (`with_feature_track_settings`),
#: pixels: its noise level is a median over tracks (one noise level for all); SIFT's
#: subpixel tracks put it at 0.15 px beside LK's and the test then rejected 2,241 of 18,388
#: KITTI tracks, the LK ones (ATE 0.027 m against 0.023 m with this floor;
#: docs/benchmarks.md, thirty-second session)
FEATURE_MIN_SIGMA_PX = 1.0


def lk_work_size(read_size: tuple[int, int]) -> tuple[int, int]:
    """The classical tracker's frame size (W, H) for frames of read_size (W, H): long side
    LK_LONG_SIDE, short side at least LK_MIN_SHORT_SIDE, never larger than read_size."""
    size = fit_long_side(read_size, LK_LONG_SIDE)
    if min(size) >= LK_MIN_SHORT_SIDE:
        return size
    # the long side that gives the short side LK_MIN_SHORT_SIDE (fit_long_side never enlarges)
    return fit_long_side(read_size, round(max(read_size) * LK_MIN_SHORT_SIDE / min(read_size)))


@dataclass(frozen=True)
class PipelineOptions:
    """Settings of one run; every field has a working default.

    num_tracks: about this many tracks alive at a time. tracker: "lk" (OpenCV pyramidal
    LK) or "datap" (the network, through onnxruntime). The defaults (LK tracks, epipolar
    segmentation) are the combination that gives the best poses in docs/benchmarks.md
    ("End to end") with the current checkpoints; the DATAP tracker with the learned head
    is one option away. threads: CPU cores to use (onnxruntime intra-op threads, and
    processes for the SfM's focal search and view graph and the fusion's depth alignment
    and plane sweep; None: all cores).
    depth: "builtin", "none", or the path of a user ONNX depth model. consistent_depth:
    align each frame's depth to its neighbours through the static tracks before use.
    segmentation: one of SEGMENTATION_MODES. intrinsics: known (fx, fy, cx, cy) in input
    pixels, else the focal length is estimated. model_dir: the exported models (default:
    the ones shipped in the package). fuse: build the cloud. resize_long_side: frames are
    shrunk to this long side as they are read (less memory and decoding work on big
    videos); results are still reported in input pixels. static_camera_test: before
    segmentation, test whether the camera is still (runtime.static_camera); if so, every
    track that moves is dynamic.
    refine: with the network tracker, sharpen its positions by LK on the frames as read
    (runtime.lk_refine; the network works at 256x192); None: the network's positions.
    relabel: after the SfM, static-labelled tracks that no static point explains under
    the reconstructed cameras, among others that move, are labelled dynamic
    (`sfm.unexplained_tracks`: a mover the camera follows); None: the segmentation's
    labels are final. The SfM itself never sees the change; the labels written out, the
    preview and the fusion's dynamic masks do.
    feature_tracks: add SIFT tracks (`runtime.feature_tracks`, on the work frames) to the
    tracker's where its tracks are short (`wants_feature_tracks`): they follow forward
    motion's near field where LK loses it (KITTI 06); None: never. When they are added,
    the SfM runs as `with_feature_track_settings` says.
    """

    num_tracks: int = 768
    tracker: str = "lk"
    threads: int | None = None
    depth: str = "builtin"
    consistent_depth: bool = True
    segmentation: str = "epipolar"
    dynamic_threshold: float = 0.5
    intrinsics: tuple[float, float, float, float] | None = None
    model_dir: str | None = None
    fuse: bool = True
    resample: bool = True
    resize_long_side: int | None = None  # shrink frames when reading; results in input px
    fusion: FusionOptions = FusionOptions()
    static_camera_test: StaticCameraOptions | None = StaticCameraOptions()
    refine: RefineOptions | None = RefineOptions()
    relabel: sfm.UnexplainedTrackOptions | None = sfm.UnexplainedTrackOptions()
    feature_tracks: FeatureTrackOptions | None = FeatureTrackOptions()

    def __post_init__(self) -> None:
        if self.tracker not in TRACKERS:
            raise ValueError(f"tracker must be one of {TRACKERS}, got {self.tracker!r}")
        if self.segmentation not in SEGMENTATION_MODES:
            raise ValueError(f"segmentation must be one of {SEGMENTATION_MODES}, "
                             f"got {self.segmentation!r}")
        if not 0 < self.dynamic_threshold < 1:
            raise ValueError(f"dynamic_threshold must be in (0, 1), got {self.dynamic_threshold}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"threads must be at least 1, got {self.threads}")
        if self.intrinsics is not None and (len(self.intrinsics) != 4
                                            or not all(v > 0 for v in self.intrinsics[:2])):
            raise ValueError(f"intrinsics must be (fx, fy, cx, cy) with fx, fy > 0, "
                             f"got {self.intrinsics}")


def _as_frame_source(source, fps: float | None, stride: int, max_frames: int | None,
                     resize_long_side: int | None):
    """(iterable of [h, w, 3] uint8 RGB frames, frame count, fps, input size (W, H), size
    the frames are delivered at (w, h), name)."""
    if isinstance(source, (str, Path)):
        frames = open_frames(source, fps=fps, stride=stride, max_frames=max_frames,
                             resize_long_side=resize_long_side)
        info = frames.info
        return frames, len(frames), info.fps, info.input_size, info.output_size, str(source)
    arrays = list(source) if not isinstance(source, np.ndarray) else source
    if isinstance(arrays, np.ndarray) and arrays.ndim in (3, 4):
        arrays = list(arrays)
    if not isinstance(arrays, Sequence) or not len(arrays):
        raise InputError("frames: give a path, a [T, H, W(, 3)] array or a list of images")
    arrays = arrays[::stride][:max_frames]
    shapes = {a.shape[:2] for a in arrays}
    if len(shapes) > 1:
        raise InputError(f"frames have different sizes: {sorted(shapes)[:3]}")
    if len(arrays) < MIN_FRAMES:
        raise InputError(f"{len(arrays)} frame(s); at least {MIN_FRAMES} are needed")
    h, w = arrays[0].shape[:2]
    if min(h, w) < 16:
        raise InputError(f"frames are {w}x{h} pixels; at least 16x16 are needed")
    read_size = fit_long_side((w, h), resize_long_side)

    def rgb(a: np.ndarray) -> np.ndarray:
        a = np.asarray(a)
        if a.dtype != np.uint8:
            a = (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)
        a = np.repeat(a[..., None], 3, -1) if a.ndim == 2 else a[..., :3]
        if (w, h) != read_size:
            a = cv2.resize(a, read_size, interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(a)

    return (rgb(a) for a in arrays), len(arrays), float(fps or 30.0), (w, h), read_size, "frames"


def with_feature_track_settings(opts: sfm.PipelineOptions) -> sfm.PipelineOptions:
    """opts for the SfM of tracks that feature tracks were added to: the track rejection's
    noise level never below FEATURE_MIN_SIGMA_PX, and the principal point held at the
    image centre. Feature tracks are added where the tracker's tracks are short, forward
    motion mostly; there a principal point offset and a pitch or yaw of every camera look
    alike, and on KITTI 06 a free cy went 26 px from the truth (183 -> 158 px), pitching
    every camera by 2 deg: ATE 0.0191 m, RPE 0.050 m; held: 0.0179 m, RPE 0.020 m
    (COLMAP, which holds it too: 0.0180 m, 0.022 m)."""
    rejection = opts.track_rejection
    floor = max(rejection.min_sigma_px, FEATURE_MIN_SIGMA_PX)
    return replace(opts, track_rejection=replace(rejection, min_sigma_px=floor),
                   refine_principal_point=False)


def wants_feature_tracks(visible: np.ndarray, options: FeatureTrackOptions | None) -> bool:
    """Whether to add feature tracks to tracks whose visibility is visible [N, T]: options
    None: never; else when at least options.min_short_fraction of them (0: always) are
    seen on two frames or fewer, the tracker losing the scene as soon as it finds it."""
    if options is None:
        return False
    if options.min_short_fraction <= 0:
        return True
    seen = visible.sum(axis=1)
    return bool(len(seen)) and float(np.mean(seen <= 2)) >= options.min_short_fraction


def feature_tracks_of(frames: np.ndarray, options: FeatureTrackOptions
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Feature tracks ([M, T, 2] pixels of frames, visible [M, T]) of frames [T, h, w, 3]
    uint8 RGB."""
    tracker = FeatureTracker(options)
    for frame in frames:
        tracker.add(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY))
    return tracker.tracks()


def _with_feature_tracks(stream: StreamTracks, tracks: np.ndarray, visible: np.ndarray
                         ) -> StreamTracks:
    """stream with feature tracks [M, T, 2] (its pixels) and visible [M, T] appended after
    its own: visibility 0/1, dynamic probability 0 (the segmentation decides), query
    frame the first visible one."""
    return StreamTracks(
        tracks=np.concatenate([stream.tracks, tracks.astype(np.float32)]),
        visible=np.concatenate([stream.visible, visible]),
        visibility=np.concatenate([stream.visibility, visible.astype(np.float32)]),
        dynamic=np.concatenate([stream.dynamic, np.zeros(len(tracks), np.float32)]),
        query_frame=np.concatenate([stream.query_frame,
                                    visible.argmax(axis=1).astype(np.int64)]))


def _focal_hypotheses_in(hypotheses: dict, scale: float) -> dict:
    """The SfM's focal hypotheses (sfm.pipeline stats) with their focals, SfM pixels, times
    scale: in input pixels, as the reported intrinsics."""
    out = dict(hypotheses)
    for key in ("start_px", "focal_px"):
        if key in out:
            out[key] = [round(float(f) * scale, 2) for f in out[key]]
    return out


def sfm_static_weight(is_dynamic: np.ndarray, dynamic: np.ndarray) -> np.ndarray:
    """The SfM's weight of each track (is_dynamic [N] bool, dynamic [N] probability):
    0 where it was labelled dynamic, else its static probability; [N] float64."""
    return np.where(is_dynamic, 0.0, 1.0 - np.asarray(dynamic, np.float64))


def _scale_intrinsics(intrinsics: tuple[float, float, float, float], from_size: tuple[int, int],
                      to_size: tuple[int, int]) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a camera in from_size pixels, for the image resized to to_size
    (OpenCV pixel centres)."""
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    fx, fy, cx, cy = intrinsics
    return fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5


def _scale_camera(intrinsics: tuple[float, float, float, float], from_size: tuple[int, int],
                  to_size: tuple[int, int]) -> np.ndarray:
    """[3, 3] K of `_scale_intrinsics`."""
    fx, fy, cx, cy = _scale_intrinsics(intrinsics, from_size, to_size)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _scale_xy(xy: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """Pixel coordinates [..., 2] between two sizes of one image (OpenCV pixel centres)."""
    return image_to_model(xy, from_size, to_size)


class Pipeline:
    """The whole job on one clip; see the module docstring. Sessions are created on first
    use and reused by later runs of the same Pipeline.

    tracker / depth / segmenter: bring your own component instead of the shipped ONNX one
    (a `runtime.windows.TrackerBackend`, a `runtime.depth.DepthProvider`, an object with
    the `OnnxSegmenter.predict` signature).
    """

    def __init__(self, options: PipelineOptions | None = None, *, tracker=None, depth=None,
                 segmenter=None) -> None:
        self.options = options or PipelineOptions()
        self._tracker = tracker
        self._depth = depth
        self._segmenter = segmenter

    # --- models, created lazily so that a Pipeline is cheap to make -------------------
    def tracker(self, read_size: tuple[int, int] = (640, 480)):
        """The tracker of this pipeline (the classical one is made for the frame size)."""
        if self._tracker is not None:
            return self._tracker
        if self.options.tracker == "lk":
            return LkTracker(lk_work_size(read_size))
        self._tracker = OnnxTracker(self.options.model_dir, threads=self.options.threads)
        return self._tracker

    def depth_provider(self):
        """The depth model of this pipeline (see `runtime.depth`)."""
        if self._depth is None:
            from .depth import BuiltinDepth, make_depth_provider

            if self.options.depth == "builtin":
                self._depth = BuiltinDepth(self.options.model_dir, threads=self.options.threads)
            else:
                self._depth = make_depth_provider(self.options.depth, threads=self.options.threads)
        return self._depth

    def segmenter(self):
        """The learned motion-segmentation head of this pipeline, or None if not shipped."""
        if self._segmenter is None:
            from .segmentation import OnnxSegmenter

            self._segmenter = OnnxSegmenter(self.options.model_dir, threads=self.options.threads)
        return self._segmenter

    # --- the run ------------------------------------------------------------------------
    def run(self, source, *, fps: float | None = None, stride: int = 1,
            max_frames: int | None = None, progress: bool = True) -> Result:
        """Reconstruct one clip: source is a video path, an image folder, a [T, H, W(, 3)]
        array or a list of [H, W(, 3)] images (uint8, or float in [0, 1]). Raises
        InputError for unusable input (one line, for people)."""
        opts = self.options
        timings: dict[str, float] = {}
        info: dict = {}
        frames, T, fps, input_size, read_size, name = _as_frame_source(
            source, fps, stride, max_frames, opts.resize_long_side)
        tracker = self.tracker(read_size)
        work_size = tuple(tracker.input_size)
        depth = self.depth_provider()
        # filled in place, one frame at a time: lists plus a final np.stack would hold
        # every frame twice at the peak (1,000 frames of 480x360: 0.5 GB each time)
        store: dict[str, np.ndarray] = {}
        received = [0]
        preview: list[np.ndarray] = []
        bar = tqdm(total=T, desc="track", unit="frame", disable=not progress, leave=False)

        def on_frame(t: int, frame: np.ndarray, small: np.ndarray) -> None:
            if "work" not in store:
                store["work"] = np.empty((T,) + small.shape, np.uint8)
            store["work"][t] = small
            received[0] = t + 1
            d = depth.predict(frame)
            if d is not None:
                if "depth" not in store:
                    store["depth"] = np.empty((T,) + small.shape[:2], np.float16)
                store["depth"][t] = cv2.resize(d.astype(np.float32), work_size,
                                               interpolation=cv2.INTER_AREA)
            if t == T // 2:
                preview.append(frame.copy())
            bar.update(1)

        start = time.perf_counter()
        try:
            # LK tracks are not refined: they are LK already
            refine = None if isinstance(tracker, LkTracker) else opts.refine
            stream = track_stream(frames, T, tracker, on_frame=on_frame,
                                  options=StreamOptions(num_tracks=opts.num_tracks,
                                                        resample=opts.resample),
                                  refine=refine)
        finally:
            bar.close()
        if stream.tracks.shape[0] < 8:
            raise InputError(f"{name}: almost nothing to track ({stream.tracks.shape[0]} points "
                             "found): the frames look untextured or blank")
        n = received[0]
        work = store["work"][:n]  # [T, h, w, 3]
        info["feature_tracks"] = 0
        if wants_feature_tracks(stream.visible, opts.feature_tracks):
            feature_xy, feature_visible = feature_tracks_of(work, opts.feature_tracks)
            stream = _with_feature_tracks(stream, _scale_xy(feature_xy, work_size, read_size),
                                          feature_visible)
            info["feature_tracks"] = int(len(feature_xy))
        timings["track"] = time.perf_counter() - start
        # float16 as stored: a float32 copy of 1,000 frames of 480x360 held through the SfM
        # is 0.7 GB; fusion reads one frame at a time
        depth_maps = store.pop("depth")[:n] if "depth" in store else None
        tracks_work = _scale_xy(stream.tracks, read_size, work_size)  # [N, T, 2]

        start = time.perf_counter()
        dyn_prob, seg_mode = self._segment(stream, tracks_work, depth_maps, read_size,
                                           work_size, info)
        timings["segment"] = time.perf_counter() - start
        is_dynamic = dyn_prob >= opts.dynamic_threshold

        start = time.perf_counter()
        rec = self._sfm(stream, is_dynamic, dyn_prob, read_size, input_size, progress,
                        feature_tracks=info["feature_tracks"] > 0)
        timings["sfm"] = time.perf_counter() - start
        start = time.perf_counter()
        moving = self._moving_after_sfm(stream, is_dynamic, rec)
        seg_prob = np.asarray(dyn_prob, np.float64)
        is_dynamic = is_dynamic | moving
        dyn_prob = np.where(moving, 1.0, dyn_prob)
        info["tracks_moving_after_sfm"] = int(moving.sum())
        timings["segment"] += time.perf_counter() - start  # it is segmentation, done late

        camera = rec.camera
        intrinsics = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy))
        start = time.perf_counter()
        points = np.zeros((0, 3))
        colors = np.zeros((0, 3))
        frame_index = np.zeros(0, np.int32)
        aligned = None
        work_K = _scale_camera(intrinsics, read_size, work_size)
        if opts.fuse and depth_maps is not None and rec.status == "ok":
            points, colors, frame_index, aligned = self._fuse(
                work, depth_maps, tracks_work, stream, is_dynamic, rec, work_K, input_size,
                work_size, info, progress)
        elif rec.status == "ok":  # no depth: the cloud is the triangulated static tracks
            points, colors = _triangulated_cloud(rec)
            frame_index = np.full(len(points), -1, np.int32)
        timings["fuse"] = time.perf_counter() - start
        # Back to input pixels (the frames may have been shrunk when read).
        intrinsics = _scale_intrinsics(intrinsics, read_size, input_size)
        tracks = _scale_xy(stream.tracks, read_size, input_size)
        info.update(source=name, segmentation=seg_mode, depth=getattr(depth, "name", "none"),
                    focal_source=rec.focal_source, sfm_timings_s=rec.timings_s,
                    work_size=list(work_size))
        if rec.stats.get("focal_held"):  # BA's free focal left the plausible range
            info["focal_held_free_fov_deg"] = [round(h["fov_deg"], 2)
                                               for h in rec.stats["focal_held"]]
        if rec.stats.get("retry"):  # the first SfM run failed; see sfm.retry
            retry = rec.stats["retry"]
            info["sfm_retry"] = {"kept": retry["kept"], "first_status": retry["first"]["status"],
                                 "first_registered": retry["first"]["registered"],
                                 "retry_status": retry["status"],
                                 "retry_registered": retry["registered"],
                                 "seconds": round(retry["seconds"], 3)}
        if rec.stats.get("focal_hypotheses"):  # the SfM also ran from a second focal
            info["sfm_focal_hypotheses"] = _focal_hypotheses_in(
                rec.stats["focal_hypotheses"], input_size[0] / read_size[0])
        return Result(image_size=tuple(input_size), fps=fps, world_from_cam=rec.world_from_cam,
                      registered=rec.registered, intrinsics=intrinsics, status=rec.status,
                      message=rec.message, tracks=tracks, visible=stream.visible,
                      dynamic=dyn_prob.astype(np.float32), is_dynamic=is_dynamic,
                      query_frame=stream.query_frame, points=points, colors=colors,
                      frame_index=frame_index, sfm_points=rec.points,
                      sfm_point_inlier=rec.point_inlier, timings_s=timings,
                      info=info, preview_frame=preview[0] if preview else None,
                      work_frames=work, work_K=work_K, depth_maps=depth_maps,
                      aligned_depth=aligned, moving_after_sfm=moving,
                      segmentation_dynamic=seg_prob)

    def _segment(self, stream, tracks_work: np.ndarray, depth_maps: np.ndarray | None,
                 input_size: tuple[int, int], work_size: tuple[int, int],
                 info: dict) -> tuple[np.ndarray, str]:
        """[N] dynamic probability of each track, and the mode that produced it."""
        if self.options.static_camera_test is not None:
            # in the pixels the tracker worked at: its drift is a fraction of those
            still = detect_static_camera(tracks_work, stream.visible, work_size,
                                         self.options.static_camera_test)
            info["static_camera_test"] = still.to_dict()
            if still.still:
                log.info("still camera: %.0f %% of the long tracks do not move; the %d that "
                         "do are dynamic", 100 * still.fraction, int(still.dynamic.sum()))
                return still.dynamic.astype(np.float64), "static_camera"
        mode = self.options.segmentation
        if mode == "tracker":
            return stream.dynamic, mode
        if mode == "learned":
            try:
                segmenter = self.segmenter()
            except ModelsMissingError as err:
                log.warning("no learned segmentation head (%s); using the epipolar test", err)
                info["segmentation_fallback"] = str(err)
                mode = "epipolar"
        if mode == "epipolar":
            from .motion_classical import classify_epipolar

            moving = classify_epipolar(stream.tracks, stream.visible, input_size)
            return moving.astype(np.float64), mode
        depth_at = None
        if depth_maps is not None:
            from .seg_features import sample_depth

            if self.options.consistent_depth:
                from .depth_consistency import consistent_video_depth

                depth_maps[:] = consistent_video_depth(depth_maps, tracks_work, stream.visible,
                                                       1.0 - stream.dynamic)
            depth_at = sample_depth(depth_maps, tracks_work)
        prob = segmenter.predict(tracks_work, stream.visible, depth_at, work_size,
                                 stream.dynamic)
        return np.asarray(prob, np.float64), mode

    def _sfm(self, stream, is_dynamic: np.ndarray, dyn_prob: np.ndarray,
             read_size: tuple[int, int], input_size: tuple[int, int],
             progress: bool, feature_tracks: bool = False) -> sfm.Reconstruction:
        """Global SfM on the tracks labelled static, in the pixels frames were read at
        (feature_tracks: see `_sfm_options`)."""
        intrinsics = self.options.intrinsics
        if intrinsics is not None:
            intrinsics = _scale_intrinsics(intrinsics, input_size, read_size)
        weight = sfm_static_weight(is_dynamic, dyn_prob)
        if (weight > 0).sum() < 8:
            raise InputError("almost every track moves with the scene: nothing static to "
                             "reconstruct the camera from")
        bar = tqdm(total=100, desc="sfm", disable=not progress, leave=False, unit="%")

        shown = {"stage": None, "n": -1}

        def report(stage: str, fraction: float) -> bool:
            # BA reports at every residual evaluation: redraw only on a visible change
            n = int(100 * fraction)
            if stage != shown["stage"] or n != shown["n"]:
                shown.update(stage=stage, n=n)
                bar.set_postfix_str(stage, refresh=False)
                bar.n = n
                bar.refresh()
            return True

        try:
            return sfm.reconstruct(stream.tracks, stream.visible, read_size,
                                   static_weight=weight, intrinsics=intrinsics,
                                   options=self._sfm_options(feature_tracks), progress=report)
        except sfm.SfmInputError as err:
            raise InputError(f"cannot reconstruct this clip: {err}") from err
        except sfm.SfmError as err:
            raise InputError(f"no camera motion could be recovered: {err}") from err
        finally:
            bar.close()

    def _moving_after_sfm(self, stream, is_dynamic: np.ndarray,
                          rec: sfm.Reconstruction) -> np.ndarray:
        """[N] bool: static-labelled tracks the reconstruction cannot explain (all False
        with options.relabel None, or without a metric reconstruction: a rotation-only
        one cannot explain parallax)."""
        opts = self.options.relabel
        if opts is None or rec.status != "ok":
            return np.zeros(len(is_dynamic), bool)
        return sfm.unexplained_tracks(stream.tracks, stream.visible, ~is_dynamic,
                                      rec.cam_from_world, rec.camera.K, rec.point_inlier,
                                      rec.camera.k1, opts)

    def _sfm_options(self, feature_tracks: bool = False) -> sfm.PipelineOptions:
        """The SfM's options: its defaults and this run's workers; with feature_tracks (the
        run added feature tracks) as `with_feature_track_settings` changes them."""
        opts = sfm.PipelineOptions(workers=self._workers())
        return with_feature_track_settings(opts) if feature_tracks else opts

    def _workers(self) -> int:
        """Processes for the parallel parts of the SfM and the fusion."""
        return self.options.threads or default_workers()

    def _fuse(self, work: np.ndarray, depth_maps: np.ndarray, tracks_work: np.ndarray, stream,
              is_dynamic: np.ndarray, rec: sfm.Reconstruction, K: np.ndarray,
              input_size: tuple[int, int], work_size: tuple[int, int], info: dict,
              progress: bool = False):
        """Aligned depth fused into (points [M, 3], colours [M, 3], frame index [M]), and
        the aligned depth [T, h, w]."""
        radius = mask_radius_for(stream.visible, work_size)
        info["mask_radius_px"] = radius
        inputs = FusionInputs(frames=work, depth=depth_maps, K=K, world_from_cam=rec.world_from_cam,
                              registered=rec.registered, tracks=tracks_work,
                              visible=stream.visible, is_dynamic=is_dynamic,
                              sfm_points=rec.points, point_ok=rec.point_inlier,
                              image_size=input_size, mask_radius_px=radius)
        total = len(work) * fusion_passes(self.options.fusion)
        with tqdm(total=total, desc="fuse", unit="frame", disable=not progress,
                  leave=False) as bar:
            cloud, aligned, fit = fuse_inputs(inputs, self.options.fusion,
                                              progress=bar.update, workers=self._workers())
        info["depth_aligned_frames"] = int(np.isfinite(fit[:, 0]).sum())
        agreement = inputs_depth_agreement(inputs)
        scored = agreement[np.isfinite(agreement)]
        info["depth_agreement"] = round(float(np.median(scored)), 3) if scored.size else None
        if len(cloud.static_points) == 0 and rec.point_inlier.any():
            # no frame's depth fits the SfM points (the depth or the reconstruction is
            # wrong; see depth_agreement): the static cloud is the triangulated tracks,
            # as without depth, rather than empty
            info["static_cloud"] = "sfm_points"
            points, colors = _triangulated_cloud(rec)
            cloud = replace(cloud, static_points=points, static_colors=colors)
        return (*cloud.combined(), aligned)


def _triangulated_cloud(rec: sfm.Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """The static cloud without usable depth: the inlier triangulated tracks [M, 3], grey
    colours [M, 3]."""
    points = rec.points[rec.point_inlier]
    return points, np.full((len(points), 3), 0.6)
