"""The whole dynamic scene as points: video depth aligned to the SfM reconstruction per
frame, the static part fused into one cloud, the dynamic part kept per frame.

Works at the "work" resolution the depth maps are stored at (the tracker's input size);
K is the camera scaled to it. `save_fusion_inputs` writes what fusing again needs into a
run's output folder (`python -m runtime.fuse` reads it back):

- fusion_inputs.npz: frames [T, h, w, 3] uint8 RGB (work resolution), depth [T, h, w]
  float16 relative depth (larger = farther; one unknown scale and shift per frame), K
  [3, 3] at work resolution, world_from_cam [T, 4, 4] (NaN rows: not registered),
  registered [T], tracks [N, T, 2] float32 in WORK pixels, visible [N, T], is_dynamic
  [N], sfm_points [N, 3] (NaN where none), point_ok [N] (points to align depth to),
  work_size (w, h), image_size (W, H) of the input, mask_radius_px (dynamic-mask radius);
- depth/000000.npy ...: per-frame aligned depth [h, w] float32 in SfM units, NaN where the
  frame could not be aligned (z-depth along the camera axis, camera K above).

Conventions: pixels x right / y down, pixel centres on
integers, OpenCV camera axes, `world_from_cam` camera-to-world, depth = z-depth.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from sfm.parallel import parallel_map

from .dense_labels import dynamic_mask
from .depth_correction import (
    CorrectionOptions,
    correct_depth,
    correct_depth_with_confidence,
    sample_nearest,
)
from .fusion import (
    FusionOptions,
    Progress,
    align_depth_scale_shift,
    clean_cloud,
    dynamic_points,
    fuse_static,
    fuse_static_points,
    median_depth,
)
from .multiview_depth import CheckedDepths
from .photometric_depth import posed_depth_frames, refine_depth_photometric

__all__ = ["SceneCloud", "FusionInputs", "FusionInputsMissing", "FUSION_INPUTS_FILE",
           "DEPTH_DIR", "SUSPECT_DEPTH_AGREEMENT", "align_frame_depths", "aligned_sigma",
           "depth_agreement", "frame_points", "inputs_depth_agreement", "dynamic_masks",
           "fuse_scene", "fuse_inputs", "fusion_passes", "static_fusion_frames",
           "mask_radius_for", "save_fusion_inputs", "load_fusion_inputs", "save_depth_maps"]

MIN_ALIGN_POINTS = 8  # static points a frame needs for its scale and shift
FUSION_INPUTS_FILE = "fusion_inputs.npz"
DEPTH_DIR = "depth"
MASK_RADIUS_SPACINGS = 3.0  # dynamic-mask radius, in track spacings (benchmarks/fusion.py)


class FusionInputsMissing(FileNotFoundError):
    """The output folder has no fusion inputs (the run was not saved with --save-depth)."""


@dataclass
class SceneCloud:
    """Fused points: static [M, 3] with colours [M, 3] in [0, 1]; dynamic [K, 3] with
    colours and the frame index [K] each was seen in."""

    static_points: np.ndarray
    static_colors: np.ndarray
    dynamic_points: np.ndarray
    dynamic_colors: np.ndarray
    dynamic_frame: np.ndarray

    def combined(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All points [M+K, 3], colours, and frame index [M+K] (-1 for static points)."""
        frame = np.concatenate([np.full(len(self.static_points), -1, np.int32),
                                self.dynamic_frame.astype(np.int32)])
        return (np.concatenate([self.static_points, self.dynamic_points]),
                np.concatenate([self.static_colors, self.dynamic_colors]), frame)


def frame_points(tracks: np.ndarray, visible: np.ndarray, static_points: np.ndarray,
                 point_ok: np.ndarray, cam_from_world: np.ndarray, t: int
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Frame t's trusted static SfM points as (pixels xy [M, 2], z-depth [M]) in front of
    the camera; tracks [N, T, 2], visible [N, T], static_points [N, 3] (NaN: none),
    point_ok [N], cam_from_world [T, 4, 4] (NaN rows: not registered: no points)."""
    if not np.all(np.isfinite(cam_from_world[t])):
        return np.zeros((0, 2)), np.zeros(0)
    idx = np.flatnonzero(point_ok & visible[:, t] & np.all(np.isfinite(static_points), 1))
    z = static_points[idx] @ cam_from_world[t, 2, :3] + cam_from_world[t, 2, 3]
    front = z > 0
    return tracks[idx[front], t].astype(np.float64), z[front]


def _held_out_error(frame: np.ndarray, xy: np.ndarray, z: np.ndarray,
                    correction: CorrectionOptions | None) -> float:
    """Median |log(z / depth)| at sparse points a frame's depth was not corrected with:
    every other point, the depth corrected towards the rest (correction None: at all the
    points, which two numbers per frame hardly overfit)."""
    if correction is not None:
        frame = correct_depth(frame, xy[0::2], z[0::2], correction)
        xy, z = xy[1::2], z[1::2]
    d = sample_nearest(frame, xy)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = np.abs(np.log(z / d))
    r = r[np.isfinite(r)]
    return float(np.median(r)) if len(r) else float("nan")


def aligned_sigma(aligned: np.ndarray, xy: np.ndarray, z: np.ndarray, fit: np.ndarray,
                  correction: CorrectionOptions | None) -> np.ndarray:
    """Uncertainty [h, w] (log depth) of one aligned depth map: the held-out error with the
    correction where the correction is confident, that of scale and shift alone where no
    point reaches (fit: the frame's row of `align_frame_depths`; xy [M, 2], z [M]: its
    points)."""
    plain = float(fit[4])
    if correction is None or not np.isfinite(fit[3]):
        return np.full(aligned.shape, plain)
    _, confidence = correct_depth_with_confidence(aligned, xy, z, correction)
    return np.sqrt(confidence * fit[3] ** 2 + (1 - confidence) * plain ** 2)


#: a run whose median `depth_agreement` is at or below this is flagged: on 18 generated
#: reconstructions it flags 2, both wrong paths (4.5 and 10.6 % ATE); the built-in network
#: is weaker on real video (KITTI 06, a right path, scores -0.00)
SUSPECT_DEPTH_AGREEMENT = -0.2


def depth_agreement(depths: np.ndarray, tracks: np.ndarray, visible: np.ndarray,
                    static_points: np.ndarray, point_ok: np.ndarray,
                    cam_from_world: np.ndarray) -> np.ndarray:
    """Per frame [T], the correlation of log depth between the SfM's static points and the
    depth maps under them (NaN with fewer than MIN_ALIGN_POINTS points); arguments as in
    `align_frame_depths`.

    A monocular network orders near and far well even where its scale is off, so a
    reconstruction whose depth order runs against it is suspect: of the 18 generated
    end-to-end clips reconstructed in the eleventh session, the three that scored below zero
    (-0.74, -0.31, -0.07) had wrong paths (10.6, 4.5, 20.8 % ATE); the others scored +0.27 or
    more, though that includes wrong paths too (6-10 % ATE). The built-in network is weaker
    on real video, so a low score there may be the depth's fault."""
    T = depths.shape[0]
    out = np.full(T, np.nan)
    for t in range(T):
        xy, z = frame_points(tracks, visible, static_points, point_ok, cam_from_world, t)
        d = sample_nearest(depths[t], xy) if len(z) else np.zeros(0)
        ok = np.isfinite(d) & (d > 0)
        if ok.sum() < MIN_ALIGN_POINTS:
            continue
        a, b = np.log(z[ok]), np.log(d[ok])
        if a.std() > 0 and b.std() > 0:
            out[t] = float(np.corrcoef(a, b)[0, 1])
    return out


def align_frame_depths(depths: np.ndarray, tracks: np.ndarray, visible: np.ndarray,
                       static_points: np.ndarray, point_ok: np.ndarray,
                       cam_from_world: np.ndarray, max_rel_residual: float = 0.0,
                       correction: CorrectionOptions | None = None, workers: int = 1
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's depth scaled and shifted onto the SfM depth of its static points.

    depths [T, h, w] relative depth (larger = farther); tracks [N, T, 2] in the depth maps'
    pixels; visible [N, T]; static_points [N, 3] world points (NaN where none); point_ok [N]
    points to trust; cam_from_world [T, 4, 4] (NaN rows: not registered).
    max_rel_residual: a frame whose aligned depth misses its points' SfM depth by more
    than this (median of |aligned - z| / z) stays unaligned, as if it had too few points
    (0: every fit is kept).
    correction: after the fit, the depth is corrected towards the inlier points' SfM depth
    by `runtime.depth_correction.correct_depth` (None: scale and shift only).
    workers: frames aligned in this many forked processes (`sfm.parallel`; same result).
    Returns aligned depth [T, h, w] float32 (NaN where a frame could not be aligned or the
    result is not in front of the camera) and per frame [T, 5]: scale, shift, points used,
    and the depth's error at held-out points (median |log(z / depth)|, see
    `_held_out_error`) with the correction (NaN without one) and with scale and shift only.
    """
    T = depths.shape[0]
    aligned = np.full(depths.shape, np.nan, np.float32)
    fit = np.full((T, 5), np.nan)

    def align(t: int) -> tuple[np.ndarray, tuple] | None:
        """Frame t's aligned depth [h, w] and its fit row, None when it cannot be aligned."""
        xy, z = frame_points(tracks, visible, static_points, point_ok, cam_from_world, t)
        if len(z) < MIN_ALIGN_POINTS:
            return None
        d = sample_nearest(depths[t], xy)
        ok = np.isfinite(d)
        if ok.sum() < MIN_ALIGN_POINTS:
            return None
        scale, shift, inlier = align_depth_scale_shift(d[ok], z[ok])
        if not scale > 0:
            return None
        residual = np.median(np.abs(scale * d[ok] + shift - z[ok]) / z[ok])
        if max_rel_residual > 0 and not residual <= max_rel_residual:
            return None
        frame = scale * depths[t].astype(np.float64) + shift
        frame = np.where(frame > 0, frame, np.nan)
        used = np.flatnonzero(ok)[inlier]
        plain = _held_out_error(frame, xy[used], z[used], None)
        corrected = np.nan
        if correction is not None:
            corrected = _held_out_error(frame, xy[used], z[used], correction)
            frame = correct_depth(frame, xy[used], z[used], correction)
        return frame.astype(np.float32), (scale, shift, len(used), corrected, plain)

    for t, done in enumerate(parallel_map(align, range(T), workers, 4)):
        if done is not None:
            aligned[t], fit[t] = done
    return aligned, fit


def dynamic_masks(tracks: np.ndarray, visible: np.ndarray, is_dynamic: np.ndarray,
                  image_size: tuple[int, int], radius_px: float,
                  depths: np.ndarray | None = None, depth_rel: float = 0.05) -> np.ndarray:
    """[T, h, w] bool dynamic regions from labelled tracks ([N, T, 2] in work pixels,
    visible [N, T], is_dynamic [N] bool), see `runtime.dense_labels.dynamic_mask`;
    depths [T, h, w] (optional): labels then follow depth edges (depth_rel)."""
    T = tracks.shape[1]
    return np.stack([dynamic_mask(tracks[visible[:, t], t], is_dynamic[visible[:, t]],
                                  image_size, radius_px,
                                  None if depths is None or not np.isfinite(depths[t]).any()
                                  else depths[t], depth_rel) for t in range(T)])


def mask_radius_for(visible: np.ndarray, work_size: tuple[int, int]) -> float:
    """Dynamic-mask radius in work pixels: MASK_RADIUS_SPACINGS x the mean spacing of the
    tracks visible per frame (visible [N, T]; work_size (w, h))."""
    per_frame = max(float(np.mean(np.sum(visible, axis=0))), 1.0)
    w, h = work_size
    return MASK_RADIUS_SPACINGS * max(float(np.sqrt(w * h / per_frame)), 2.0)


def static_fusion_frames(usable: np.ndarray, max_frames: int) -> np.ndarray | None:
    """Indices [K] of at most max_frames evenly spaced usable frames (usable [T] bool), the
    first and last among them; None when every frame may be used (max_frames 0, or no
    more usable frames than that)."""
    frames = np.flatnonzero(usable)
    if max_frames <= 0 or len(frames) <= max_frames:
        return None
    pick = np.unique(np.round(np.linspace(0, len(frames) - 1, max_frames)).astype(np.int64))
    return frames[pick]


def fuse_scene(frames: np.ndarray, aligned_depths: np.ndarray, dyn_masks: np.ndarray,
               K: np.ndarray, world_from_cam: np.ndarray,
               options: FusionOptions | None = None,
               progress: Progress | None = None,
               static_depths: np.ndarray | CheckedDepths | None = None,
               static_frames: np.ndarray | None = None, workers: int = 1) -> SceneCloud:
    """Static cloud plus per-frame dynamic points of a reconstructed clip.

    frames [T, h, w, 3] uint8 RGB; aligned_depths [T, h, w] (NaN = none); dyn_masks
    [T, h, w] bool; K [3, 3] at the work resolution; world_from_cam [T, 4, 4];
    static_depths [T, h, w]: the depth the static part is fused from, when it is not
    aligned_depths (the multi-view check drops movers, whose points come from
    aligned_depths). static_frames [K]: the static part from these frames only
    (static_depths then holds theirs, [K, h, w]). progress(n) after each frame of each
    pass (2 T in all with dynamic points, else T). workers: processes for the voxel
    integration (same result).
    """
    options = options or FusionOptions()
    static_depths = aligned_depths if static_depths is None else static_depths
    # NaN depth is skipped per frame inside: no whole-clip masks or copies here (1,000
    # frames of 480x360 take 0.17 GB per bool mask, 0.7 GB per float32 copy)
    median = median_depth(aligned_depths)
    if options.static_method == "voxels":
        fuse = partial(fuse_static_points, workers=workers)
    else:
        fuse = fuse_static
    if static_frames is None:
        static_pts, static_col = fuse(frames, static_depths, ~dyn_masks, K, world_from_cam,
                                      options, progress, median=median)
    else:
        if len(static_depths) != len(static_frames):
            raise ValueError(f"static_depths holds {len(static_depths)} frames for "
                             f"{len(static_frames)} static_frames")
        static_pts, static_col = fuse(frames[static_frames], static_depths,
                                      ~dyn_masks[static_frames], K,
                                      world_from_cam[static_frames], options, progress,
                                      median=median)
        if progress is not None:
            progress(len(frames) - len(static_frames))
    if len(static_pts) and np.isfinite(median):
        static_pts, static_col = clean_cloud(static_pts, static_col,
                                             options.voxel_frac * median, options)
    if options.dynamic:
        dyn_pts, dyn_col, dyn_frame = dynamic_points(
            frames, aligned_depths, dyn_masks, K, world_from_cam, options, progress)
    else:
        dyn_pts, dyn_col, dyn_frame = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int32)
    return SceneCloud(np.asarray(static_pts, np.float64), np.asarray(static_col, np.float64),
                      dyn_pts, dyn_col, dyn_frame)


@dataclass
class FusionInputs:
    """What fusion needs, at work resolution (see the module docstring for the shapes)."""

    frames: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    world_from_cam: np.ndarray
    registered: np.ndarray
    tracks: np.ndarray
    visible: np.ndarray
    is_dynamic: np.ndarray
    sfm_points: np.ndarray
    point_ok: np.ndarray
    image_size: tuple[int, int]
    mask_radius_px: float

    @property
    def work_size(self) -> tuple[int, int]:
        """(w, h) of the work frames."""
        return int(self.frames.shape[2]), int(self.frames.shape[1])


def fusion_passes(options: FusionOptions) -> int:
    """How many times `fuse_inputs` reports each frame to its progress callback."""
    return 1 + int(options.dynamic) + int(options.photometric is not None)


def _cameras_and_static_points(inputs: FusionInputs) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world [T, 4, 4] (NaN rows: not registered) and the trusted static points [N]."""
    cam_from_world = np.full_like(inputs.world_from_cam, np.nan)
    ok = np.all(np.isfinite(inputs.world_from_cam), axis=(1, 2)) & inputs.registered
    cam_from_world[ok] = np.linalg.inv(inputs.world_from_cam[ok])
    return cam_from_world, inputs.point_ok & ~inputs.is_dynamic


def inputs_depth_agreement(inputs: FusionInputs) -> np.ndarray:
    """`depth_agreement` [T] of the fusion inputs' (unaligned) depth with their SfM points."""
    cam_from_world, static_ok = _cameras_and_static_points(inputs)
    return depth_agreement(inputs.depth, inputs.tracks, inputs.visible, inputs.sfm_points,
                           static_ok, cam_from_world)


def fuse_inputs(inputs: FusionInputs, options: FusionOptions | None = None,
                progress: Progress | None = None, workers: int = 1
                ) -> tuple[SceneCloud, np.ndarray, np.ndarray]:
    """Align, mask and fuse: (cloud, aligned depth [T, h, w], per-frame fit [T, 5] of
    `align_frame_depths`). options.mask_radius_px overrides the saved radius; workers:
    processes for the alignment and the plane sweep (same result)."""
    options = options or FusionOptions()
    cam_from_world, static_ok = _cameras_and_static_points(inputs)
    ok = np.all(np.isfinite(cam_from_world), axis=(1, 2))
    aligned, fit = align_frame_depths(inputs.depth, inputs.tracks,
                                      inputs.visible, inputs.sfm_points,
                                      static_ok, cam_from_world,
                                      options.max_align_residual, options.correction,
                                      workers=workers)
    radius = options.mask_radius_px or inputs.mask_radius_px
    masks = dynamic_masks(inputs.tracks, inputs.visible, inputs.is_dynamic, inputs.work_size,
                          radius, aligned if options.mask_depth_rel > 0 else None,
                          options.mask_depth_rel or 1.0)
    world_from_cam = np.where(ok[:, None, None], inputs.world_from_cam, np.nan)
    static_frames = None
    if options.max_static_frames > 0:
        static_frames = static_fusion_frames(posed_depth_frames(aligned, world_from_cam)[0],
                                             options.max_static_frames)
    refine_only = None
    if static_frames is not None:
        refine_only = np.zeros(len(aligned), bool)
        refine_only[static_frames] = True
    if options.photometric is not None:
        points = [frame_points(inputs.tracks, inputs.visible, inputs.sfm_points, static_ok,
                               cam_from_world, t) for t in range(len(aligned))]

        # recomputed per frame (one more 15 ms correction) rather than kept from the
        # alignment: a [T, h, w] confidence would be 0.7 GB at 1,000 frames of 480x360
        def prior_sigma(t: int) -> np.ndarray:
            return aligned_sigma(aligned[t], *points[t], fit[t], options.correction)

        aligned, _ = refine_depth_photometric(inputs.frames, aligned, inputs.K,
                                              world_from_cam, masks, options.photometric,
                                              points=points, prior_sigma=prior_sigma,
                                              progress=progress, in_place=True,
                                              workers=workers, only=refine_only)
    # the static frames' depths (a copy of at most max_static_frames of them), checked
    # against each other: neighbours in the check are neighbours among them
    static_depths = aligned if static_frames is None else aligned[static_frames]
    static_poses = world_from_cam if static_frames is None else world_from_cam[static_frames]
    if options.consistency is not None:  # the median only where the tolerance needs it
        median = median_depth(aligned) if options.consistency.tol_of == "median" else None
        static_depths = CheckedDepths(static_depths, inputs.K, static_poses,
                                      options.consistency, median)
    cloud = fuse_scene(inputs.frames, aligned, masks, inputs.K, world_from_cam, options,
                       progress, static_depths=static_depths, static_frames=static_frames,
                       workers=workers)
    return cloud, aligned, fit


def save_depth_maps(out_dir: str | Path, aligned: np.ndarray) -> Path:
    """Write aligned depth [T, h, w] as out_dir/depth/000000.npy ... (float32, NaN = none),
    each file through a temporary name and a rename; returns the depth folder."""
    folder = Path(out_dir) / DEPTH_DIR
    folder.mkdir(parents=True, exist_ok=True)
    for t, frame in enumerate(aligned):
        tmp = folder / f".{t:06d}.tmp.npy"
        np.save(tmp, np.asarray(frame, np.float32))
        os.replace(tmp, folder / f"{t:06d}.npy")
    for stale in folder.glob("*.npy"):  # frames of an earlier, longer run
        if stale.stem.isdigit() and int(stale.stem) >= len(aligned):
            stale.unlink()
    return folder


def save_fusion_inputs(result, out_dir: str | Path) -> None:
    """Write fusion_inputs.npz and depth/*.npy of a `runtime.results.Result` (see the
    module docstring) into out_dir; nothing is written when the result holds no depth."""
    from .windows import image_to_model

    out_dir = Path(out_dir)
    if result.depth_maps is None or result.work_frames is None or result.work_K is None:
        return
    frames = np.asarray(result.work_frames, np.uint8)
    work_size = (int(frames.shape[2]), int(frames.shape[1]))
    image_size = tuple(int(v) for v in result.image_size)
    tracks = image_to_model(result.tracks, image_size, work_size).astype(np.float32)
    sfm_points = np.asarray(result.sfm_points, np.float64)
    point_ok = getattr(result, "sfm_point_inlier", None)
    if point_ok is None:
        point_ok = np.all(np.isfinite(sfm_points), axis=1)
    radius = result.info.get("mask_radius_px") if isinstance(result.info, dict) else None
    if radius is None:
        radius = mask_radius_for(result.visible, work_size)
    np.savez_compressed(
        out_dir / FUSION_INPUTS_FILE, format=np.int32(1), frames=frames,
        depth=np.asarray(result.depth_maps, np.float16), K=np.asarray(result.work_K, np.float64),
        world_from_cam=np.asarray(result.world_from_cam, np.float64),
        registered=np.asarray(result.registered, bool), tracks=tracks,
        visible=np.asarray(result.visible, bool), is_dynamic=np.asarray(result.is_dynamic, bool),
        sfm_points=sfm_points, point_ok=np.asarray(point_ok, bool),
        work_size=np.array(work_size), image_size=np.array(image_size),
        mask_radius_px=np.float64(radius))
    if result.aligned_depth is not None:
        save_depth_maps(out_dir, result.aligned_depth)


def load_fusion_inputs(out_dir: str | Path) -> FusionInputs:
    """Read what `save_fusion_inputs` wrote; FusionInputsMissing when it is not there,
    ValueError when the file is not a fusion-inputs file."""
    path = Path(out_dir) / FUSION_INPUTS_FILE
    if not path.is_file():
        raise FusionInputsMissing(f"{out_dir}: no {FUSION_INPUTS_FILE}; run datap-run with "
                                  "--save-depth")
    try:
        with np.load(path) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not readable ({err})") from err
    needed = ("frames", "depth", "K", "world_from_cam", "registered", "tracks", "visible",
              "is_dynamic", "sfm_points", "point_ok", "image_size", "mask_radius_px")
    missing = [k for k in needed if k not in data]
    if missing:
        raise ValueError(f"{path}: missing {', '.join(missing)}")
    T = data["frames"].shape[0]
    if data["depth"].shape != data["frames"].shape[:3] or data["tracks"].shape[1:] != (T, 2):
        raise ValueError(f"{path}: frames {data['frames'].shape}, depth {data['depth'].shape} "
                         f"and tracks {data['tracks'].shape} do not fit together")
    return FusionInputs(
        frames=data["frames"], depth=data["depth"].astype(np.float32), K=data["K"],
        world_from_cam=data["world_from_cam"], registered=data["registered"].astype(bool),
        tracks=data["tracks"].astype(np.float64), visible=data["visible"].astype(bool),
        is_dynamic=data["is_dynamic"].astype(bool), sfm_points=data["sfm_points"],
        point_ok=data["point_ok"].astype(bool),
        image_size=tuple(int(v) for v in data["image_size"]),
        mask_radius_px=float(data["mask_radius_px"]))
