"""End to end: datap-run, its ablations and COLMAP (incremental, global) on the same frames.

    python benchmarks/end_to_end.py [--clips N] [--frames 48] [--variants ...] [--skip-colmap]
        [--real kitti06,static,davis,clips] [--json PATH]

Every method reads the same frames folder (generated clips: `synth.write_clip` frames/;
videos: frames extracted once into the work folder), with unknown intrinsics. Variants:
- datap: `runtime.Pipeline` with PipelineOptions defaults (in-process; the model sessions
  are created inside the timed run, as `datap-run` does), threads set by --threads;
- baseline: LK tracks + epipolar segmentation + our SfM, no depth;
- no_depth: our tracker + learned segmentation, no depth;
- depth: + built-in depth, per-frame; consistent_depth: + consistent depth (= datap);
- colmap_global / colmap_incremental: `benchmarks.colmap_peer`, one thread, fixed seeds.
Variants with identical options are run once. A missing model (depth / segmentation head)
makes a row "n/a (model missing)"; any other exception makes a failed row with the error.

Reported per clip and per group: ATE, RPE trans / rot (Sim(3), `metrics.pose_metrics`),
registered fraction, failure (< 80 % registered), wall time, the runtime's depth agreement
(median correlation of the SfM's and the depth network's log depth; <= 0 is flagged by
`datap-run`); for static-camera clips the
camera-centre spread relative to the scene depth; for DAVIS and in-the-wild clips success
and a preview picture (docs/images/e2e_*.png); on the generated clips (their movers' masks)
and DAVIS (the main object's) the dynamic precision and recall of our labels, and of the
segmentation's own labels before the tracks the SfM found moving were added (`_seg`).
"""

from __future__ import annotations

import argparse
import functools
import logging
import math
import os
import sys
import time
import traceback
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as a script: make the project root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import (  # noqa: E402
    Column,
    foreground_mask,
    format_table,
    list_frames,
    run_info,
    still_camera_regions,
    write_json,
)
from metrics.pose import MIN_REGISTERED_FRACTION, pose_metrics, trajectory_extent  # noqa: E402
from runtime.feature_tracks import FeatureTrackOptions  # noqa: E402
from sfm.tum import read_tum  # noqa: E402

__all__ = [
    "AGGREGATE_COLUMNS",
    "CLIP_COLUMNS",
    "COLMAP_VARIANTS",
    "GROUPS",
    "OUR_VARIANTS",
    "REAL_SETS",
    "STATIC_SPREAD_MAX",
    "aggregate_rows",
    "all_goals",
    "camera_centre_spread",
    "dynamic_precision",
    "dynamic_recall",
    "goal_checks",
    "goal_subject",
    "main",
    "pose_row",
    "run_ours",
]

log = logging.getLogger("end_to_end")

ROOT = Path(__file__).resolve().parents[1]
REAL_DIR = ROOT.parent / "shared" / "data" / "real"

# name -> PipelineOptions fields on top of the defaults (unknown intrinsics everywhere).
# Every variant names its tracker and segmentation, so the rows keep their meaning when
# the product's defaults change ("default" is whatever datap-run does without options).
_DATAP = dict(tracker="datap", segmentation="learned")
OUR_VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "datap": dict(_DATAP, depth="builtin", consistent_depth=True),
    # the network's own positions, without the LK refinement at the input resolution
    "datap_no_refine": dict(_DATAP, depth="builtin", consistent_depth=True, refine=None),
    "baseline": dict(tracker="lk", segmentation="epipolar", depth="none"),
    "no_depth": dict(_DATAP, depth="none"),
    "depth": dict(_DATAP, depth="builtin", consistent_depth=False),
    "consistent_depth": dict(_DATAP, depth="builtin", consistent_depth=True),
    "no_still_test": dict(static_camera_test=None),  # the default without runtime.static_camera
    # feature tracks (runtime.feature_tracks) on every clip / on none (default: where the
    # tracker's tracks are short)
    "feature_tracks": dict(feature_tracks=FeatureTrackOptions(min_short_fraction=0.0)),
    "no_feature_tracks": dict(feature_tracks=None),
}
COLMAP_VARIANTS = ("colmap_global", "colmap_incremental")
DEFAULT_VARIANTS = (*OUR_VARIANTS, *COLMAP_VARIANTS)
GROUPS = ("static", "few_movers", "many_movers", "mover_dominated", "kitti06",
          "static_camera", "davis", "clips")
REAL_SETS = ("kitti06", "static", "davis", "clips")
STATIC_SPREAD_MAX = 0.02  # camera-centre spread / scene depth above this: the camera "moved"
NA_MODEL = "n/a (model missing)"


# --------------------------------------------------------------------------- pure parts
def camera_centre_spread(world_from_cam: np.ndarray, points_world: np.ndarray) -> float:
    """RMS distance of the camera centres from their mean, divided by the median distance
    of the scene points from that mean: 0 for a camera that does not move.

    world_from_cam: [K, 4, 4] camera-to-world poses of the registered frames (NaN rows are
    skipped); points_world: [M, 3] scene points in the same frame (NaN rows skipped).
    Returns NaN without finite poses, or with a moving camera and no finite points.
    """
    poses = np.asarray(world_from_cam, float)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"world_from_cam must be [K, 4, 4], got {poses.shape}")
    points = np.asarray(points_world, float).reshape(-1, 3)
    centres = poses[:, :3, 3]
    centres = centres[np.isfinite(centres).all(1)]
    if not len(centres):
        return math.nan
    mean = centres.mean(0)
    spread = float(np.sqrt(((centres - mean) ** 2).sum(1).mean()))
    if spread == 0.0:
        return 0.0
    points = points[np.isfinite(points).all(1)]
    if not len(points):
        return math.nan
    depth = float(np.median(np.linalg.norm(points - mean, axis=1)))
    return spread / depth if depth > 0 else math.nan


def _on_mask(tracks: np.ndarray, visible: np.ndarray, is_dynamic: np.ndarray,
             masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every visible sample: whether it lies on the mask, and whether its track is
    called dynamic ([S] bool each); arguments as in `dynamic_precision`."""
    tracks = np.asarray(tracks, float)
    visible = np.asarray(visible, bool)
    is_dynamic = np.asarray(is_dynamic, bool)
    masks = np.asarray(masks, bool)
    N, T = visible.shape
    if tracks.shape != (N, T, 2) or is_dynamic.shape != (N,) or masks.shape[0] != T:
        raise ValueError(f"shapes disagree: tracks {tracks.shape}, visible {visible.shape}, "
                         f"is_dynamic {is_dynamic.shape}, masks {masks.shape}")
    H, W = masks.shape[1:]
    n, t = np.nonzero(visible)
    x = np.clip(np.rint(tracks[n, t, 0]).astype(int), 0, W - 1)
    y = np.clip(np.rint(tracks[n, t, 1]).astype(int), 0, H - 1)
    return masks[t, y, x], is_dynamic[n]


def dynamic_precision(tracks: np.ndarray, visible: np.ndarray, is_dynamic: np.ndarray,
                      masks: np.ndarray) -> tuple[float, int]:
    """Share of the visible samples of the tracks called dynamic that lie on the mask, and
    how many tracks were called dynamic.

    tracks: [N, T, 2] pixels, x then y, in the masks' pixels; visible: [N, T] bool;
    is_dynamic: [N] bool; masks: [T, H, W] bool (the moving object). NaN when no visible
    sample of a dynamic track exists.
    """
    on, dyn = _on_mask(tracks, visible, is_dynamic, masks)
    return (float(on[dyn].mean()) if dyn.any() else math.nan), int(np.sum(is_dynamic))


def dynamic_recall(tracks: np.ndarray, visible: np.ndarray, is_dynamic: np.ndarray,
                   masks: np.ndarray) -> float:
    """Share of the visible track samples on the mask whose track is called dynamic (NaN
    when no visible sample lies on it); arguments as in `dynamic_precision`."""
    on, dyn = _on_mask(tracks, visible, is_dynamic, masks)
    return float(dyn[on].mean()) if on.any() else math.nan


def _moved(moving_after_sfm: np.ndarray | None, num_tracks: int) -> np.ndarray:
    """[num_tracks] bool: the tracks the SfM found moving (none when not given)."""
    if moving_after_sfm is None:
        return np.zeros(num_tracks, bool)
    return np.asarray(moving_after_sfm, bool)


def mask_rows(tracks: np.ndarray, visible: np.ndarray, is_dynamic: np.ndarray,
              masks: np.ndarray, moving_after_sfm: np.ndarray | None) -> dict[str, Any]:
    """A row's dynamic precision and recall against the masks, and the same for the
    segmentation's own labels (before the tracks the SfM found moving were added) when
    there were such tracks."""
    row: dict[str, Any] = {}
    row["dyn_precision"], row["tracks_dynamic"] = dynamic_precision(tracks, visible,
                                                                    is_dynamic, masks)
    row["dyn_recall"] = dynamic_recall(tracks, visible, is_dynamic, masks)
    moved = _moved(moving_after_sfm, len(is_dynamic))
    row["tracks_moving_after_sfm"] = int(moved.sum())
    seg = np.asarray(is_dynamic, bool) & ~moved
    row["dyn_precision_seg"] = dynamic_precision(tracks, visible, seg, masks)[0]
    row["dyn_recall_seg"] = dynamic_recall(tracks, visible, seg, masks)
    return row


def pose_row(gt_t: np.ndarray, gt_poses: np.ndarray, est_t: np.ndarray,
             est_poses: np.ndarray) -> dict[str, Any]:
    """Pose columns of one run: ate, ate_pct (of the GT extent), rpe_trans, rpe_rot_deg,
    registered_fraction, registered ("k/T"), failed. Poses [K, 4, 4] camera-to-world."""
    m = pose_metrics(gt_t, gt_poses, est_t, est_poses, align="sim3")
    extent = trajectory_extent(gt_poses)
    return dict(ate=m.ate, ate_pct=100.0 * m.ate / extent if extent > 0 else math.nan,
                rpe_trans=m.rpe_trans, rpe_rot_deg=m.rpe_rot_deg,
                registered_fraction=m.registered_fraction,
                registered=f"{m.num_registered}/{m.num_frames}", failed=bool(m.failed),
                gt_extent=extent)


def _finite(values: Iterable[Any]) -> list[float]:
    return [float(v) for v in values if isinstance(v, int | float) and math.isfinite(v)]


def _median(values: Iterable[Any]) -> float:
    vals = _finite(values)
    return float(np.median(vals)) if vals else math.nan


def aggregate_rows(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per (group, variant): clips, n/a, failures, success rate, medians of ATE,
    ATE %, RPE trans, RPE rot and spread over the runs that did not fail, mean registered
    fraction, median dynamic precision and recall (also of the segmentation's own labels),
    total and median wall seconds."""
    out = []
    keys = list(dict.fromkeys((r["group"], r["variant"]) for r in rows))
    for group, variant in keys:
        sel = [r for r in rows if r["group"] == group and r["variant"] == variant]
        ran = [r for r in sel if not r.get("na")]
        ok = [r for r in ran if r.get("failed") is False]
        out.append(dict(
            group=group, variant=variant, clips=len(sel), na=len(sel) - len(ran),
            failures=sum(1 for r in ran if r.get("failed")),
            failures_str=f"{sum(1 for r in ran if r.get('failed'))}/{len(ran)}",
            ate=_median(r.get("ate") for r in ok), ate_pct=_median(r.get("ate_pct") for r in ok),
            rpe_trans=_median(r.get("rpe_trans") for r in ok),
            rpe_rot_deg=_median(r.get("rpe_rot_deg") for r in ok),
            registered_fraction=(float(np.mean(_finite(r.get("registered_fraction")
                                                       for r in ran)))
                                 if _finite(r.get("registered_fraction") for r in ran)
                                 else math.nan),
            spread=_median(r.get("spread") for r in ran),
            dyn_precision=_median(r.get("dyn_precision") for r in ran),
            dyn_recall=_median(r.get("dyn_recall") for r in ran),
            dyn_precision_seg=_median(r.get("dyn_precision_seg") for r in ran),
            dyn_recall_seg=_median(r.get("dyn_recall_seg") for r in ran),
            wall_s=float(sum(_finite(r.get("wall_s") for r in ran))) if ran else math.nan,
            wall_s_median=_median(r.get("wall_s") for r in ran),
        ))
    return out


def _rows_of(rows: Sequence[Mapping[str, Any]], group: str, variant: str) -> dict[str, Mapping]:
    return {r["clip"]: r for r in rows if r["group"] == group and r["variant"] == variant
            and not r.get("na")}


def _paired_ate(ours: Mapping[str, Mapping], peer: Mapping[str, Mapping]) -> tuple[float, float,
                                                                                   int]:
    """Median ATE % of ours and of the peer over the clips where neither failed."""
    both = [c for c in ours if c in peer and ours[c].get("failed") is False
            and peer[c].get("failed") is False]
    return (_median(ours[c].get("ate_pct") for c in both),
            _median(peer[c].get("ate_pct") for c in both), len(both))


def _ate_goal(rows, group, ours_name, peers: Sequence[str], factor: float,
              goal: str) -> dict[str, Any]:
    ours = _rows_of(rows, group, ours_name)
    best = None
    for peer in peers:  # the better mapper: lower median ATE % over the clips both did
        peer_rows = _rows_of(rows, group, peer)
        if not peer_rows:
            continue
        o, p, n = _paired_ate(ours, peer_rows)
        if n and (best is None or p < best[2]):
            best = (peer, o, p, n)
    if not ours:
        return dict(group=group, goal=goal, ours=ours_name, met=None,
                    detail=f"{ours_name}: no runs (n/a)")
    if best is None:
        return dict(group=group, goal=goal, ours=ours_name, met=None,
                    detail="no clip where both ours and COLMAP succeeded")
    peer, o, p, n = best
    met = bool(o <= factor * p)
    return dict(group=group, goal=goal, ours=ours_name, peer=peer, met=met,
                detail=f"median ATE {o:.3g} vs {factor:g} x {peer} {p:.3g} "
                       f"({'% of extent' if group != 'kitti06' else '% of extent'}, {n} clips "
                       "both succeeded)")


def goal_checks(rows: Sequence[Mapping[str, Any]], ours: str = "datap") -> list[dict[str, Any]]:
    """The issue's goals, each met (True / False) or None (not measurable), with a detail.

    mover_dominated: median ATE % <= 1/3 of the better COLMAP mapper's (clips both did),
    and ours fails on no clip where that mapper fails; static, few_movers: ATE % no worse
    than colmap_global; kitti06: ATE no worse than the better COLMAP mapper; every group
    with COLMAP rows: total wall time below colmap_global's on the same clips."""
    goals: list[dict[str, Any]] = []
    groups = list(dict.fromkeys(r["group"] for r in rows))
    for group in groups:
        if group == "mover_dominated":
            g = _ate_goal(rows, group, ours, COLMAP_VARIANTS, 1 / 3,
                          "ATE <= 1/3 of the better COLMAP mapper")
            goals.append(g)
            mine = _rows_of(rows, group, ours)
            peer = _rows_of(rows, group, g.get("peer") or "colmap_global")
            colmap_failed = [c for c, r in peer.items() if r.get("failed")]
            if mine:
                bad = [c for c in colmap_failed if c in mine and mine[c].get("failed")]
                goals.append(dict(group=group, goal="no failure where COLMAP fails", ours=ours,
                                  met=not bad, detail=f"COLMAP failed on {len(colmap_failed)}, "
                                  f"ours also on {len(bad)}" + (f": {', '.join(bad)}" if bad
                                                                else "")))
        elif group in ("static", "few_movers"):
            goals.append(_ate_goal(rows, group, ours, ("colmap_global",), 1.0,
                                   "ATE no worse than COLMAP global"))
        elif group == "kitti06":
            goals.append(_ate_goal(rows, group, ours, COLMAP_VARIANTS, 1.0,
                                   "ATE no worse than COLMAP"))
        mine = _rows_of(rows, group, ours)
        glob = _rows_of(rows, group, "colmap_global")
        common = [c for c in mine if c in glob]
        if common:
            o = sum(_finite(mine[c].get("wall_s") for c in common))
            p = sum(_finite(glob[c].get("wall_s") for c in common))
            goals.append(dict(group=group, goal="wall time below COLMAP global", ours=ours,
                              peer="colmap_global", met=bool(o < p),
                              detail=f"{o:.0f} s vs {p:.0f} s on {len(common)} clips"))
    return goals


def all_goals(rows: Sequence[Mapping[str, Any]], subject: str) -> list[dict[str, Any]]:
    """`goal_checks` for the subject, and for the baseline too when it ran."""
    goals = goal_checks(rows, subject)
    if subject != "baseline" and any(r["variant"] == "baseline" and not r.get("na")
                                     for r in rows):
        goals += goal_checks(rows, "baseline")
    return goals


def goal_subject(rows: Sequence[Mapping[str, Any]], preferred: str = "default") -> str:
    """The variant the goals are checked on: `preferred` (what datap-run does without
    options, as the issue asks), else the first of datap, consistent_depth, depth,
    no_depth, baseline that ran."""
    for name in (preferred, "datap", "consistent_depth", "depth", "no_depth", "baseline"):
        if any(r["variant"] == name and not r.get("na") for r in rows):
            return name
    return preferred


# --------------------------------------------------------------------------- runners
@dataclass
class ClipInput:
    """One clip as every method sees it: a frames folder plus what scores it."""

    group: str
    name: str
    frames_dir: Path
    fps: float
    gt_tum: Path | None = None  # camera-to-world GT poses
    masks_dir: Path | None = None  # DAVIS masks, named like the frames (png)
    video: Path | None = None  # static-camera clips: the source video (for its background)
    colmap_options: dict[str, Any] | None = None


def _pipeline_options(variant: str, threads: int | None):
    from runtime import PipelineOptions

    return PipelineOptions(threads=threads, **OUR_VARIANTS[variant])


def save_tracks(path: Path, result, clip: ClipInput) -> None:
    """The SfM's inputs of one run (tracks, visibility, the segmentation's dynamic
    probabilities and decisions, before the SfM's relabel; image size, fps, the GT
    trajectory's path; how many feature tracks were added) for
    `benchmarks/sfm_saved_tracks.py`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    moved = _moved(result.moving_after_sfm, len(result.is_dynamic))
    dynamic = (result.dynamic if result.segmentation_dynamic is None
               else result.segmentation_dynamic)
    tmp = path.with_name(path.name + ".partial.npz")
    np.savez_compressed(tmp, tracks=result.tracks, visible=result.visible,
                        dynamic=dynamic, is_dynamic=result.is_dynamic & ~moved,
                        image_size=np.array(result.image_size), fps=result.fps,
                        gt_tum=str(Path(clip.gt_tum).resolve()) if clip.gt_tum is not None else "",
                        clip=clip.name, group=clip.group,
                        feature_tracks=int(result.info.get("feature_tracks", 0)))
    tmp.replace(path)


def run_ours(variant: str, clip: ClipInput, threads: int | None = 1,
             preview_path: Path | None = None, tracks_dir: Path | None = None
             ) -> dict[str, Any]:
    """One of OUR_VARIANTS on one clip: its row (never raises for a pipeline error); the
    SfM's inputs saved in tracks_dir when given (`save_tracks`)."""
    from runtime import Pipeline
    from runtime.sessions import ModelsMissingError

    row: dict[str, Any] = dict(group=clip.group, clip=clip.name, variant=variant, na=False,
                               note="")
    start = time.perf_counter()
    try:
        result = Pipeline(_pipeline_options(variant, threads)).run(
            clip.frames_dir, fps=clip.fps, progress=False)
    except ModelsMissingError as err:
        row.update(na=True, failed=None, status="n/a", note=NA_MODEL, error=str(err))
        return row
    except Exception as err:  # any pipeline error is a failed row, with its message
        log.error("%s on %s raised: %s", variant, clip.name, err)
        row.update(failed=True, status="error", wall_s=time.perf_counter() - start,
                   note=f"error: {type(err).__name__}: {err}", error=traceback.format_exc())
        return row
    row["wall_s"] = time.perf_counter() - start
    if tracks_dir is not None:
        save_tracks(tracks_dir / f"{clip.name}_{variant}.npz", result, clip)
    row.update(status=result.status, time_s=dict(result.timings_s),
               focal_px=result.intrinsics[0],
               tracks_dynamic=int(result.is_dynamic.sum()), tracks=int(len(result.is_dynamic)),
               tracks_moving_after_sfm=int(_moved(result.moving_after_sfm,
                                                  len(result.is_dynamic)).sum()),
               segmentation=result.info.get("segmentation"),
               sfm_time_s=result.info.get("sfm_timings_s"),
               depth_agreement=result.info.get("depth_agreement"))
    if "segmentation_fallback" in result.info:
        row["note"] = "segmentation: epipolar (learned head missing)"
    reg = np.flatnonzero(result.registered)
    T = result.num_frames
    if clip.gt_tum is not None:
        gt_t, gt_poses = read_tum(clip.gt_tum)
        row.update(pose_row(gt_t, gt_poses, reg / clip.fps, result.world_from_cam[reg]))
    else:
        frac = len(reg) / T if T else 0.0
        row.update(registered=f"{len(reg)}/{T}", registered_fraction=frac,
                   failed=bool(frac < MIN_REGISTERED_FRACTION))
    if clip.group == "static_camera":
        pts = result.sfm_points if len(result.points) == 0 else result.points
        row["spread"] = camera_centre_spread(result.world_from_cam[reg], pts)
        row["failed"] = not (row["spread"] <= STATIC_SPREAD_MAX)
        if clip.video is not None:
            row.update(still_camera_rates(result, clip))
    if clip.masks_dir is not None:
        masks = _read_masks(clip.frames_dir, clip.masks_dir, result.image_size)
        row.update(mask_rows(result.tracks, result.visible, result.is_dynamic, masks,
                             result.moving_after_sfm))
    if clip.group in ("davis", "clips"):  # success: no error and >= 80 % registered
        row["success"] = not row["failed"]
    if preview_path is not None and result.preview_frame is not None:
        _save_preview(result.preview(), preview_path)
        row["preview"] = str(preview_path.relative_to(ROOT) if preview_path.is_relative_to(ROOT)
                             else preview_path)
    return row


@functools.lru_cache(maxsize=4)
def _median_background(video: Path, width: int, height: int) -> np.ndarray:
    """[height, width, 3] float32 median of every 5th frame of video (BGR), once per clip
    and size (every variant's row of a clip needs it)."""
    import cv2

    cap = cv2.VideoCapture(str(video))
    sample, i = [], 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        if i % 5 == 0:
            sample.append(cv2.resize(frame, (width, height), interpolation=cv2.INTER_AREA))
        i += 1
    cap.release()
    return np.median(np.stack(sample), axis=0).astype(np.float32)


def still_camera_rates(result, clip: ClipInput) -> dict[str, Any]:
    """Static-camera labels as benchmarks/motion_seg.py makes them: the foreground of the
    first frame against the video's median background (every 5th frame); tracks starting
    in frame 0 inside the eroded foreground are moving, those outside it dilated by 10 px
    background. Returns the rates of moving tracks called dynamic and of background tracks
    called static, and both counts."""
    import cv2

    first = cv2.imread(str(clip.frames_dir / list_frames(clip.frames_dir)[0]))
    h, w = first.shape[:2]
    inner, outer = still_camera_regions(
        foreground_mask(first, _median_background(clip.video, w, h)))
    W, H = result.image_size
    start = result.query_frame == 0
    xy = np.round(result.tracks[start, 0] * [w / W, h / H]).astype(int)
    ok = (xy[:, 0] >= 0) & (xy[:, 0] < w) & (xy[:, 1] >= 0) & (xy[:, 1] < h)
    xy, dyn = xy[ok], result.is_dynamic[start][ok]
    moving, bg = inner[xy[:, 1], xy[:, 0]], ~outer[xy[:, 1], xy[:, 0]]
    return dict(moving_called_dynamic=float(dyn[moving].mean()) if moving.any() else math.nan,
                background_called_static=float((~dyn[bg]).mean()) if bg.any() else math.nan,
                moving_tracks=int(moving.sum()), background_tracks=int(bg.sum()))


def _read_masks(frames_dir: Path, masks_dir: Path, size: tuple[int, int]) -> np.ndarray:
    """[T, H, W] bool masks for the frames of frames_dir (same stem, .png), at size (W, H)."""
    import cv2

    out = []
    for name in list_frames(frames_dir):
        m = cv2.imread(str(masks_dir / (Path(name).stem + ".png")), cv2.IMREAD_GRAYSCALE)
        if m is None:
            m = np.zeros(size[::-1], np.uint8)
        if m.shape[::-1] != tuple(size):
            m = cv2.resize(m, tuple(size), interpolation=cv2.INTER_NEAREST)
        out.append(m > 127)
    return np.stack(out)


def _save_preview(image: np.ndarray, path: Path, max_width: int = 960) -> None:
    import cv2

    h, w = image.shape[:2]
    if w > max_width:
        image = cv2.resize(image, (max_width, round(h * max_width / w)),
                           interpolation=cv2.INTER_AREA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image[:, :, ::-1])


def run_colmap_both(clip: ClipInput, work_dir: Path, mappers: Sequence[str]) -> list[dict]:
    """COLMAP rows (colmap_global / colmap_incremental) of one clip; features are shared,
    and each mapper's wall time includes them."""
    from benchmarks import colmap_peer as cp

    options = cp.ColmapOptions(**(clip.colmap_options or {}))
    names = [m.removeprefix("colmap_") for m in mappers]
    rows = []
    start = time.perf_counter()
    try:
        features = cp.extract_and_match(clip.frames_dir, work_dir, options)
    except Exception as err:
        log.error("COLMAP features on %s raised: %s", clip.name, err)
        return [dict(group=clip.group, clip=clip.name, variant=f"colmap_{m}", na=False,
                     failed=True, status="error", wall_s=time.perf_counter() - start,
                     note=f"error: {err}") for m in names]
    for mapper in names:
        row: dict[str, Any] = dict(group=clip.group, clip=clip.name, variant=f"colmap_{mapper}",
                                   na=False, note="")
        if clip.group == "static_camera":  # need the points, not only the poses
            start = time.perf_counter()
            try:
                rec, _, _ = cp.map_frames(features, clip.frames_dir, work_dir / mapper, mapper,
                                          options)
            except Exception as err:
                rec, row["note"] = None, f"error: {err}"
            row["wall_s"] = features.extract_s + features.match_s + time.perf_counter() - start
            if rec is None:
                idx, poses, pts = np.zeros(0, int), np.zeros((0, 4, 4)), np.zeros((0, 3))
            else:
                idx, poses = cp.registered_poses(rec, features.image_names)
                pts = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
            T = len(features.image_names)
            row.update(registered=f"{len(idx)}/{T}", registered_fraction=len(idx) / T,
                       spread=camera_centre_spread(poses, pts) if len(idx) else math.nan)
            row["failed"] = not (row["spread"] <= STATIC_SPREAD_MAX)
            row["status"] = "ok" if len(idx) else "no model"
            rows.append(row)
            continue
        res = cp.run_colmap(clip.frames_dir, work_dir, mapper, fps=clip.fps, gt_tum=clip.gt_tum,
                            options=options, features=features, clip=clip.name)
        row["wall_s"] = res.total_s
        row["status"] = "error" if res.error else ("ok" if res.num_registered else "no model")
        if res.error:
            row["note"] = f"error: {res.error}"
        if res.metrics is not None:
            m = res.metrics
            row.update(ate=m.ate, rpe_trans=m.rpe_trans, rpe_rot_deg=m.rpe_rot_deg,
                       registered_fraction=m.registered_fraction,
                       registered=f"{m.num_registered}/{m.num_frames}", failed=res.failed,
                       gt_extent=res.gt_extent,
                       ate_pct=100 * m.ate / res.gt_extent if res.gt_extent else math.nan)
        else:
            row.update(registered=f"{res.num_registered}/{res.num_frames}",
                       registered_fraction=res.registered_fraction, failed=res.failed)
        if clip.group in ("davis", "clips"):
            row["success"] = not res.failed
        rows.append(row)
    return rows


# --------------------------------------------------------------------------- clip inputs
def generated_clips(n: int, num_frames: int, work_dir: Path) -> list[ClipInput]:
    """The first n evaluation clips, written (once) under work_dir/synth/."""
    import synth

    out = []
    for i, seed in enumerate(synth.eval_seeds(n)):
        difficulty = synth.DIFFICULTIES[i % len(synth.DIFFICULTIES)]
        clip_dir = work_dir / "synth" / f"{difficulty}_{seed}_{num_frames}"
        if not (clip_dir / "gt_poses_tum.txt").is_file():
            clip = synth.generate_clip(seed, num_frames=num_frames, image_size=(320, 240))
            if clip.meta.get("difficulty", difficulty) != difficulty:
                difficulty = clip.meta["difficulty"]
            synth.write_clip(clip, clip_dir, video=False)
        out.append(ClipInput(difficulty, f"{difficulty}_{seed}", clip_dir / "frames", 24.0,
                             clip_dir / "gt_poses_tum.txt", masks_dir=clip_dir / "masks"))
    return out


def extract_video(video: Path, out_dir: Path, num_frames: int, stride: int,
                  max_long_side: int = 640) -> Path:
    """Every stride-th frame (at most num_frames) of video as PNGs in out_dir (once)."""
    import cv2

    if out_dir.is_dir() and len(list(out_dir.glob("*.png"))) >= 2:
        return out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    cap = cv2.VideoCapture(str(video))
    i = kept = 0
    while kept < num_frames:
        ok, frame = cap.read()
        if not ok:
            break
        if i % stride == 0:
            h, w = frame.shape[:2]
            if max(h, w) > max_long_side:
                s = max_long_side / max(h, w)
                frame = cv2.resize(frame, (round(w * s), round(h * s)),
                                   interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(out_dir / f"{kept:06d}.png"), frame)
            kept += 1
        i += 1
    cap.release()
    if kept < 2:
        raise RuntimeError(f"{video}: could not read frames")
    return out_dir


def link_frames(src: Path, out_dir: Path, num_frames: int, stride: int = 1) -> Path:
    """A folder of symlinks to every stride-th of the first frames of src (at most
    num_frames)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for name in list_frames(src)[::stride][:num_frames]:
        link = out_dir / name
        if not link.exists():
            link.symlink_to((src / name).resolve())
    return out_dir


def real_clips(sets: Sequence[str], num_frames: int, work_dir: Path,
               real_dir: Path = REAL_DIR) -> list[ClipInput]:
    """The real clips of the named REAL_SETS (static-camera videos: every 3rd frame)."""
    out = []
    for name in sets:
        if name == "kitti06":
            d = real_dir / "kitti06"
            out.append(ClipInput("kitti06", "kitti06", d / "image_l", 10.0,
                                 d / "gt_poses_tum.txt",
                                 colmap_options=dict(init_max_forward_motion=1.0)))
        elif name == "static":
            for video in sorted((real_dir / "static_camera").iterdir()):
                frames = extract_video(video, work_dir / "static_camera" / video.stem,
                                       num_frames, stride=3)
                out.append(ClipInput("static_camera", video.stem, frames, 10.0, video=video))
        elif name == "davis":
            for seq in sorted((real_dir / "davis").iterdir()):
                frames = link_frames(seq / "frames", work_dir / "davis" / seq.name, num_frames)
                out.append(ClipInput("davis", seq.name, frames, 24.0, masks_dir=seq / "masks"))
        elif name == "clips":
            for video in sorted((real_dir / "clips").glob("*.mp4")):
                frames = extract_video(video, work_dir / "clips" / video.stem, num_frames, 1)
                out.append(ClipInput("clips", video.stem, frames, 30.0))
        else:
            raise ValueError(f"real set must be one of {REAL_SETS}, got {name!r}")
    return out


def _select_clips(clips: list[ClipInput], only: str | None) -> list[ClipInput]:
    if not only:
        return clips
    wanted = set(only.split(","))
    return [c for c in clips if c.name in wanted or c.group in wanted]


# --------------------------------------------------------------------------- tables
CLIP_COLUMNS: tuple[Column, ...] = (
    ("clip", "clip", ""), ("variant", "method", ""), ("status", "status", ""),
    ("registered", "registered", ""), ("ate", "ATE", ".4f"), ("ate_pct", "ATE %", ".2f"),
    ("rpe_trans", "RPE trans", ".4f"), ("rpe_rot_deg", "RPE rot (deg)", ".3f"),
    ("failed_str", "failed", ""), ("dyn_precision", "dyn. P", ".2f"),
    ("dyn_recall", "dyn. R", ".2f"), ("depth_agreement", "depth agreement", "+.2f"),
    ("wall_s", "wall (s)", ".1f"), ("note", "note", ""),
)
STATIC_COLUMNS: tuple[Column, ...] = (
    ("clip", "clip", ""), ("variant", "method", ""), ("status", "status", ""),
    ("registered", "registered", ""), ("spread", "centre spread / depth", ".4f"),
    ("failed_str", "moved?", ""), ("moving_called_dynamic", "moving -> dynamic", ".3f"),
    ("background_called_static", "background -> static", ".3f"), ("wall_s", "wall (s)", ".1f"),
    ("note", "note", ""),
)
REAL_COLUMNS: tuple[Column, ...] = (
    ("clip", "clip", ""), ("variant", "method", ""), ("status", "status", ""),
    ("registered", "registered", ""), ("success_str", "success", ""),
    ("dyn_precision", "dynamic precision", ".3f"), ("dyn_recall", "dynamic recall", ".3f"),
    ("tracks_dynamic", "dynamic tracks", ""),
    ("tracks_moving_after_sfm", "of them found moving by the SfM", ""),
    ("depth_agreement", "depth agreement", "+.2f"), ("wall_s", "wall (s)", ".1f"),
    ("preview", "preview", ""), ("note", "note", ""),
)
AGGREGATE_COLUMNS: tuple[Column, ...] = (
    ("group", "group", ""), ("variant", "method", ""), ("clips", "clips", ""),
    ("failures_str", "failed", ""), ("registered_fraction", "registered (mean)", ".2f"),
    ("ate_pct", "ATE % (median)", ".2f"), ("ate", "ATE (median)", ".4f"),
    ("rpe_trans", "RPE trans (median)", ".4f"), ("rpe_rot_deg", "RPE rot deg (median)", ".3f"),
    ("spread", "spread (median)", ".4f"), ("dyn_precision", "dyn. precision", ".3f"),
    ("dyn_recall", "dyn. recall", ".3f"), ("wall_s", "wall total (s)", ".0f"),
    ("goal", "goal met?", ""),
)
GOAL_COLUMNS: tuple[Column, ...] = (
    ("group", "group", ""), ("goal", "goal", ""), ("ours", "ours", ""), ("met_str", "met?", ""),
    ("detail", "detail", ""),
)


def _yes_no(value: Any) -> str:
    return "-" if value is None else ("yes" if value else "no")


def _display(row: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(row)
    out["failed_str"] = "n/a" if row.get("na") else _yes_no(row.get("failed"))
    out["success_str"] = "n/a" if row.get("na") else _yes_no(row.get("success"))
    out["met_str"] = {None: "n/a", True: "yes", False: "**no**"}.get(row.get("met"), "-")
    frac = row.get("registered_fraction")
    why = ""
    if row.get("failed") and isinstance(frac, float) and frac >= MIN_REGISTERED_FRACTION \
            and row.get("group") not in ("static_camera",) and not _finite([row.get("ate")]) \
            and row.get("gt_extent"):
        why = "degenerate poses (no Sim(3) alignment: camera centres collapsed)"
    elif row.get("status") == "ok" and frac == 0.0:
        why = "status ok, but no frame registered"
    note = "; ".join(x for x in (row.get("note"), why) if x)
    note = " ".join(note.split())  # one line in a table
    out["note"] = note if len(note) <= 140 else note[:137] + "..."
    return out


def render_tables(rows: Sequence[Mapping[str, Any]], aggregate: Sequence[Mapping[str, Any]],
                  goals: Sequence[Mapping[str, Any]], subject: str) -> str:
    """Markdown: a table per group, the aggregate with a goal column, the goals."""
    parts = []
    shown = [r for r in rows if "(same run as" not in (r.get("note") or "")]
    aggregate = [a for a in aggregate if any(r["variant"] == a["variant"] for r in shown)]
    for group in dict.fromkeys(r["group"] for r in shown):
        sel = [_display(r) for r in shown if r["group"] == group]
        cols = (STATIC_COLUMNS if group == "static_camera" else
                REAL_COLUMNS if group in ("davis", "clips") else CLIP_COLUMNS)
        parts.append(f"#### {group}\n\n{format_table(sel, cols)}")
    agg = []
    for a in aggregate:
        mine = [g for g in goals if g["group"] == a["group"] and g["ours"] == a["variant"]]
        goal = "; ".join(f"{g['goal']}: {_display(g)['met_str']}" for g in mine) or "-"
        agg.append(dict(a, goal=goal))
    parts.append(f"#### aggregate (goals checked on `{subject}`)\n\n"
                 f"{format_table(agg, AGGREGATE_COLUMNS)}")
    if goals:
        parts.append("#### goals\n\n" + format_table([_display(g) for g in goals],
                                                     GOAL_COLUMNS))
    return "\n\n".join(parts)


# --------------------------------------------------------------------------- script
def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--clips", type=int, default=20, help="generated evaluation clips "
                   "(difficulties cycle static, few, many, mover-dominated; default 20)")
    p.add_argument("--frames", type=int, default=48, help="frames per clip (default 48)")
    p.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS),
                   help=f"of {', '.join(DEFAULT_VARIANTS)} (default: all)")
    p.add_argument("--skip-colmap", action="store_true", help="no COLMAP rows")
    p.add_argument("--real", default="kitti06,static,davis,clips",
                   help=f"comma-separated of {','.join(REAL_SETS)}, or 'none'")
    p.add_argument("--only", default=None, help="comma-separated clip names or groups to run")
    p.add_argument("--threads", type=int, default=1,
                   help="onnxruntime threads of our pipeline (default 1, as COLMAP's)")
    p.add_argument("--json", type=Path, default=ROOT / "benchmarks/results/end_to_end.json")
    p.add_argument("--markdown", type=Path, default=None,
                   help="also write the tables here (default: next to the JSON, .md)")
    p.add_argument("--work-dir", type=Path, default=ROOT / "out/end_to_end")
    p.add_argument("--images", type=Path, default=ROOT / "docs/images",
                   help="previews go here as e2e_<clip>.png")
    p.add_argument("--save-tracks", type=Path, default=None, metavar="DIR",
                   help="save each of our runs' SfM inputs here as <clip>_<variant>.npz, "
                        "for benchmarks/sfm_saved_tracks.py")
    p.add_argument("--from-json", type=Path, nargs="+", default=None,
                   help="run nothing: combine the rows of these result files (later files "
                        "replace earlier rows of the same clip and method), print, write")
    return p.parse_args(argv)


def _manifest_models() -> list[str]:
    try:
        from runtime.sessions import load_manifest

        return sorted(load_manifest().get("models", {}))
    except Exception as err:  # the report says why instead
        return [f"manifest unreadable: {err}"]


def main(argv: Sequence[str] | None = None) -> int:
    """Script entry: run everything, print the tables, write JSON (+ markdown)."""
    args = _parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(message)s",
                        datefmt="%H:%M:%S")
    log.setLevel(logging.INFO)
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        os.environ.setdefault(name, "1")
    bad = [v for v in args.variants if v not in DEFAULT_VARIANTS]
    if bad:
        print(f"error: unknown variant(s) {bad}; valid: {', '.join(DEFAULT_VARIANTS)}",
              file=sys.stderr)
        return 2
    sets = [] if args.real in ("", "none") else args.real.split(",")
    if [s for s in sets if s not in REAL_SETS]:
        print(f"error: --real takes {','.join(REAL_SETS)} or none", file=sys.stderr)
        return 2
    ours = [v for v in args.variants if v in OUR_VARIANTS]
    mappers = [] if args.skip_colmap else [v for v in args.variants if v in COLMAP_VARIANTS]
    if mappers:
        import pycolmap

        pycolmap.logging.minloglevel = 2
    if args.from_json:
        return _combine(args)
    clips = generated_clips(args.clips, args.frames, args.work_dir) if args.clips else []
    clips = _select_clips(clips + real_clips(sets, args.frames, args.work_dir), args.only)
    rows: list[dict[str, Any]] = []
    payload_base = dict(benchmark="end_to_end", models_in_manifest=_manifest_models(),
                        options=dict(frames=args.frames, threads=args.threads,
                                     variants=args.variants, real=sets, clips=args.clips,
                                     our_variants={v: asdict(_pipeline_options(v, args.threads))
                                                   for v in ours}))

    def save() -> None:
        agg = aggregate_rows(rows)
        subject = goal_subject(rows)
        goals = all_goals(rows, subject)
        write_json(args.json, dict(payload_base, run=run_info(), goal_subject=subject,
                                   rows=rows, aggregate=agg, goals=goals),
                   default=str)
        md = args.markdown or args.json.with_suffix(".md")
        md.write_text(render_tables(rows, agg, goals, subject) + "\n")

    for k, clip in enumerate(clips):
        log.info("[%d/%d] %s (%s)", k + 1, len(clips), clip.name, clip.group)
        done: dict[str, dict] = {}
        for variant in ours:
            key = repr(_pipeline_options(variant, args.threads))
            if key in done:  # identical options: one run
                row = dict(done[key], variant=variant)
                row["note"] = (row.get("note", "") + f" (same run as {done[key]['variant']})"
                               ).strip()
            else:
                preview = (args.images / f"e2e_{clip.name}.png"
                           if clip.group in ("davis", "clips", "static_camera")
                           and not any("preview" in r for r in done.values()) else None)
                row = run_ours(variant, clip, args.threads, preview, args.save_tracks)
                done[key] = row
            log.info("  %-18s %s", variant, _brief(row))
            rows.append(row)
            save()
        if mappers:
            for row in run_colmap_both(clip, args.work_dir / "colmap" / clip.name, mappers):
                log.info("  %-18s %s", row["variant"], _brief(row))
                rows.append(row)
            save()
    save()
    subject = goal_subject(rows)
    print(render_tables(rows, aggregate_rows(rows), all_goals(rows, subject), subject))
    log.info("wrote %s", args.json)
    return 0


def _combine(args: argparse.Namespace) -> int:
    """--from-json: merge earlier runs' rows, print the tables, write JSON + markdown."""
    import json

    merged: dict[tuple, dict] = {}
    runs = []
    for path in args.from_json:
        data = json.loads(Path(path).read_text())
        runs.append(dict(file=str(path), run=data.get("run"), options=data.get("options"),
                         models_in_manifest=data.get("models_in_manifest")))
        for row in data.get("rows", []):
            merged[(row["group"], row["clip"], row["variant"])] = row
    order = {g: i for i, g in enumerate(GROUPS)}
    rank = {v: i for i, v in enumerate(DEFAULT_VARIANTS)}
    rows = sorted(merged.values(), key=lambda r: (order.get(r["group"], 99), r["clip"],
                                                   rank.get(r["variant"], 99)))
    subject = goal_subject(rows)
    agg, goals = aggregate_rows(rows), all_goals(rows, subject)
    write_json(args.json, dict(benchmark="end_to_end", combined_from=runs, run=run_info(),
                               goal_subject=subject, rows=rows, aggregate=agg, goals=goals))
    text = render_tables(rows, agg, goals, subject)
    (args.markdown or args.json.with_suffix(".md")).write_text(text + "\n")
    print(text)
    return 0


def _brief(row: Mapping[str, Any]) -> str:
    if row.get("na"):
        return NA_MODEL
    bits = [str(row.get("status")), str(row.get("registered", ""))]
    for key in ("ate_pct", "spread", "dyn_precision", "wall_s"):
        v = row.get(key)
        if isinstance(v, float) and math.isfinite(v):
            bits.append(f"{key}={v:.3g}")
    if row.get("note"):
        bits.append(str(row["note"])[:120])
    return " ".join(bits)


if __name__ == "__main__":
    sys.exit(main())
