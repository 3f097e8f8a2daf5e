"""Camera pose metrics via evo: ATE and RPE after Umeyama alignment, registered fraction.

Equivalent to `evo_ape tum gt est -as` (translation RMSE) and `evo_rpe tum gt est -as`
(delta = 1 frame, translation and rotation-angle RMSE), both with Sim(3) alignment.

Convention: poses are `world_from_cam` [T, 4, 4] (camera-to-world, TUM order), timestamps
in seconds. The estimate is aligned to the ground truth; errors are in GT units (metres
for KITTI). RPE pairs are consecutive *associated* poses, as in evo: where the estimate
skips frames, a pair spans the gap.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.core.geometry import GeometryException
from evo.core.trajectory import PoseTrajectory3D
from scipy.spatial.distance import pdist

from sfm.tum import read_tum

__all__ = [
    "ALIGNMENTS",
    "MIN_REGISTERED_FRACTION",
    "PoseMetrics",
    "pose_metrics",
    "pose_metrics_from_tum",
    "trajectory_extent",
]

logger = logging.getLogger(__name__)

ALIGNMENTS = ("sim3", "se3", "none")
MIN_REGISTERED_FRACTION = 0.8  # the project's rule: fewer registered poses than this is a failure
MIN_MATCHED_POSES = 3  # below this the metrics are NaN and the run counts as failed


@dataclass(frozen=True)
class PoseMetrics:
    """Pose errors of one estimated trajectory against its ground truth."""

    ate: float  # RMSE of camera-centre error after alignment, GT units
    rpe_trans: float  # RMSE of relative translation error, consecutive pairs, GT units
    rpe_rot_deg: float  # RMSE of relative rotation angle error, consecutive pairs, degrees
    registered_fraction: float  # num_registered / num_frames
    failed: bool  # registered_fraction < 0.8, too few poses, or a degenerate alignment
    num_registered: int  # estimated poses associated with a GT pose
    num_frames: int  # GT poses

    def to_dict(self) -> dict[str, float | int | bool]:
        """Plain dict of all fields (floats may be NaN)."""
        return asdict(self)


def _check_poses(name: str, timestamps: np.ndarray, world_from_cam: np.ndarray) -> None:
    if timestamps.ndim != 1:
        raise ValueError(f"{name} timestamps: expected shape [T], got {timestamps.shape}")
    if world_from_cam.shape != (len(timestamps), 4, 4):
        raise ValueError(
            f"{name} world_from_cam: expected shape [{len(timestamps)}, 4, 4], "
            f"got {world_from_cam.shape}"
        )
    if len(np.unique(timestamps)) != len(timestamps):
        raise ValueError(f"{name} timestamps: duplicates are not allowed")


def _trajectory(timestamps: np.ndarray, world_from_cam: np.ndarray) -> PoseTrajectory3D:
    order = np.argsort(timestamps)
    return PoseTrajectory3D(poses_se3=list(world_from_cam[order]), timestamps=timestamps[order])


def _rmse(metric: evo_metrics.PE, data: tuple[PoseTrajectory3D, PoseTrajectory3D]) -> float:
    metric.process_data(data)
    return float(metric.get_statistic(evo_metrics.StatisticsType.rmse))


def pose_metrics(
    gt_timestamps: np.ndarray,
    gt_world_from_cam: np.ndarray,
    est_timestamps: np.ndarray,
    est_world_from_cam: np.ndarray,
    *,
    align: str = "sim3",
    max_time_diff_s: float = 0.01,
    min_registered_fraction: float = MIN_REGISTERED_FRACTION,
) -> PoseMetrics:
    """ATE / RPE of an estimate against GT: timestamps [T] s, world_from_cam [T, 4, 4].

    Poses are associated by nearest timestamp within `max_time_diff_s` (evo.core.sync,
    evo's default 0.01 s). `align` is one of "sim3" (default, evo `-as`), "se3" (`-a`) or
    "none". Fewer than 3 associated poses, or a degenerate alignment (e.g. all camera
    centres on one point), give NaN errors and failed=True instead of raising.
    """
    if align not in ALIGNMENTS:
        raise ValueError(f"align must be one of {ALIGNMENTS}, got {align!r}")
    gt_timestamps = np.asarray(gt_timestamps, dtype=float)
    est_timestamps = np.asarray(est_timestamps, dtype=float)
    gt_world_from_cam = np.asarray(gt_world_from_cam, dtype=float)
    est_world_from_cam = np.asarray(est_world_from_cam, dtype=float)
    _check_poses("gt", gt_timestamps, gt_world_from_cam)
    _check_poses("est", est_timestamps, est_world_from_cam)
    num_frames = len(gt_timestamps)

    def result(num_registered: int, errors: tuple[float, float, float]) -> PoseMetrics:
        fraction = num_registered / num_frames if num_frames else 0.0
        failed = bool(np.isnan(errors).any()) or fraction < min_registered_fraction
        return PoseMetrics(*errors, fraction, failed, num_registered, num_frames)

    nan = (math.nan, math.nan, math.nan)
    if num_frames == 0 or len(est_timestamps) == 0:
        return result(0, nan)
    traj_gt = _trajectory(gt_timestamps, gt_world_from_cam)
    traj_est = _trajectory(est_timestamps, est_world_from_cam)
    try:
        traj_gt, traj_est = sync.associate_trajectories(traj_gt, traj_est, max_diff=max_time_diff_s)
    except sync.SyncException:
        return result(0, nan)
    num_registered = traj_est.num_poses  # associate_trajectories returned copies
    if num_registered < MIN_MATCHED_POSES:
        return result(num_registered, nan)

    if align != "none":
        try:
            traj_est.align(traj_gt, correct_scale=align == "sim3")
        except GeometryException as error:
            logger.warning("pose alignment failed (%s): metrics are NaN", error)
            return result(num_registered, nan)
    data = (traj_gt, traj_est)
    relation = evo_metrics.PoseRelation
    frames = evo_metrics.Unit.frames
    ate = _rmse(evo_metrics.APE(relation.translation_part), data)
    rpe_t = _rmse(evo_metrics.RPE(relation.translation_part, 1, frames), data)
    rpe_r = _rmse(evo_metrics.RPE(relation.rotation_angle_deg, 1, frames), data)
    return result(num_registered, (ate, rpe_t, rpe_r))


def pose_metrics_from_tum(
    gt_path: str | Path, est_path: str | Path, **kwargs: float | str
) -> PoseMetrics:
    """`pose_metrics` on two TUM files (camera-to-world); kwargs as in `pose_metrics`."""
    gt_t, gt_poses = _read_tum_or_empty(gt_path)
    est_t, est_poses = _read_tum_or_empty(est_path)
    return pose_metrics(gt_t, gt_poses, est_t, est_poses, **kwargs)


def _read_tum_or_empty(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """`read_tum`, except that a file without pose lines gives zero poses."""
    lines = Path(path).read_text().splitlines()
    if not any(line.strip() and not line.lstrip().startswith("#") for line in lines):
        return np.zeros(0), np.zeros((0, 4, 4))
    return read_tum(path)


def trajectory_extent(world_from_cam: np.ndarray) -> float:
    """Largest distance between two camera centres of world_from_cam [T, 4, 4] (0 if T < 2)."""
    world_from_cam = np.asarray(world_from_cam, dtype=float)
    if world_from_cam.ndim != 3 or world_from_cam.shape[1:] != (4, 4):
        raise ValueError(f"world_from_cam: expected shape [T, 4, 4], got {world_from_cam.shape}")
    if len(world_from_cam) < 2:
        return 0.0
    return float(pdist(world_from_cam[:, :3, 3]).max())
