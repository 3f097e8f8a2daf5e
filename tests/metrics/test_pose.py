"""Tests for metrics.pose: ATE / RPE with evo, registered fraction, failure rule, extent."""

import math

import numpy as np
import pytest
from evo.core import metrics as evo_metrics
from evo.core.trajectory import PoseTrajectory3D
from evo.main_ape import ape
from evo.main_rpe import rpe
from scipy.spatial.transform import Rotation

from metrics.pose import pose_metrics, pose_metrics_from_tum, trajectory_extent
from sfm.tum import write_tum


def _poses(centres: np.ndarray, rotations: np.ndarray | None = None) -> np.ndarray:
    """world_from_cam [T, 4, 4] from centres [T, 3] and rotations [T, 3, 3]."""
    poses = np.tile(np.eye(4), (len(centres), 1, 1))
    poses[:, :3, 3] = centres
    if rotations is not None:
        poses[:, :3, :3] = rotations
    return poses


def _helix(num_frames: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """GT timestamps [T] (frame / 10) and a non-planar camera path with turning cameras."""
    t = np.arange(num_frames) / 10.0
    angle = np.linspace(0.0, 2.0, num_frames)
    centres = np.stack([np.cos(angle), np.sin(angle), 0.3 * angle], axis=1)
    rotations = Rotation.from_euler("xyz", np.stack([angle, 0.5 * angle, -angle], 1)).as_matrix()
    return t, _poses(centres, rotations)


def _sim3(poses: np.ndarray, scale: float, rotation: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """The same cameras expressed in a world changed by x -> scale * rotation @ x + shift."""
    out = poses.copy()
    out[:, :3, :3] = rotation @ poses[:, :3, :3]
    out[:, :3, 3] = scale * poses[:, :3, 3] @ rotation.T + shift
    return out


SQUARE = np.array([[1.0, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]])


def test_sim3_offset_gives_zero_errors():
    t, gt = _helix()
    rotation = Rotation.from_euler("zyx", [40, -25, 70], degrees=True).as_matrix()
    est = _sim3(gt, 3.7, rotation, np.array([5.0, -2.0, 11.0]))
    result = pose_metrics(t, gt, t, est)
    assert result.ate < 1e-9
    assert result.rpe_trans < 1e-9
    assert result.rpe_rot_deg < 1e-5
    assert result.registered_fraction == 1.0
    assert result.num_registered == result.num_frames == len(t)
    assert not result.failed


def test_se3_alignment_does_not_correct_scale():
    t, gt = _helix()
    est = _sim3(gt, 2.0, np.eye(3), np.zeros(3))
    assert pose_metrics(t, gt, t, est, align="sim3").ate < 1e-9
    assert pose_metrics(t, gt, t, est, align="se3").ate > 0.1


@pytest.mark.parametrize(
    "align, scale",
    [("sim3", 1.0 / (1.0 + 0.1**2)), ("se3", 1.0), ("none", 1.0)],
)
def test_known_perturbation_gives_hand_computed_errors(align, scale):
    # Cameras on a square, shifted +-d along z alternately: the mean and the cross-covariance
    # are unchanged, so the best rotation is identity and (Sim(3)) the scale is 1 / (1 + d^2).
    d = 0.1
    t = np.arange(4) / 10.0
    gt = _poses(SQUARE)
    est = _poses(SQUARE + np.array([[0, 0, d], [0, 0, -d], [0, 0, d], [0, 0, -d]]))
    result = pose_metrics(t, gt, t, est, align=align)
    # each aligned centre: scale * (y + e) - y, norm^2 = (scale - 1)^2 + scale^2 d^2
    assert result.ate == pytest.approx(math.sqrt((scale - 1) ** 2 + scale**2 * d**2), abs=1e-12)
    # each consecutive step: side (-1, 1, 0) or similar of norm^2 2, z error 2d
    rpe_trans = math.sqrt(2 * (scale - 1) ** 2 + 4 * scale**2 * d**2)
    assert result.rpe_trans == pytest.approx(rpe_trans, abs=1e-12)
    assert result.rpe_rot_deg == pytest.approx(0.0, abs=1e-6)
    if align == "sim3":
        assert result.ate == pytest.approx(d / math.sqrt(1 + d**2), abs=1e-12)


def test_rotation_perturbation_gives_rpe_rot_only():
    t, gt = _helix(21)
    est = gt.copy()
    est[10, :3, :3] = est[10, :3, :3] @ Rotation.from_rotvec([0, 0, 2.0], degrees=True).as_matrix()
    result = pose_metrics(t, gt, t, _sim3(est, 0.5, np.eye(3), np.ones(3)))
    assert result.ate < 1e-9
    # pairs (9, 10) and (10, 11) are off by 2 degrees, the other 18 pairs by 0
    assert result.rpe_rot_deg == pytest.approx(math.sqrt(2 * 2.0**2 / 20), abs=1e-6)


def test_matches_evo_ape_and_rpe():
    t, gt = _helix(40)
    rng = np.random.default_rng(0)
    est = _sim3(gt, 0.3, Rotation.from_rotvec([0.2, -0.4, 1.0]).as_matrix(), np.ones(3))
    est[:, :3, 3] += rng.normal(scale=0.01, size=(40, 3))
    noise = Rotation.from_rotvec(rng.normal(scale=0.01, size=(40, 3))).as_matrix()
    est[:, :3, :3] = est[:, :3, :3] @ noise
    result = pose_metrics(t, gt, t, est)

    def reference(function, relation, **kwargs):
        ref = PoseTrajectory3D(poses_se3=list(gt), timestamps=t)
        est_traj = PoseTrajectory3D(poses_se3=list(est), timestamps=t)
        out = function(ref, est_traj, relation, align=True, correct_scale=True, **kwargs)
        return out.stats["rmse"]

    relation = evo_metrics.PoseRelation
    frames = {"delta": 1, "delta_unit": evo_metrics.Unit.frames}
    assert result.ate == pytest.approx(reference(ape, relation.translation_part), rel=1e-12)
    assert result.rpe_trans == pytest.approx(
        reference(rpe, relation.translation_part, **frames), rel=1e-12
    )
    assert result.rpe_rot_deg == pytest.approx(
        reference(rpe, relation.rotation_angle_deg, **frames), rel=1e-12
    )
    assert result.ate > 1e-3  # the noise is visible


@pytest.mark.parametrize("num_dropped, failed", [(10, False), (11, True)])
def test_registered_fraction_and_failure_rule(num_dropped, failed):
    t, gt = _helix(50)
    keep = np.sort(np.random.default_rng(1).permutation(50)[num_dropped:])
    result = pose_metrics(t, gt, t[keep], gt[keep])
    assert result.num_registered == 50 - num_dropped
    assert result.registered_fraction == pytest.approx((50 - num_dropped) / 50)
    assert result.failed is failed
    assert result.ate < 1e-9  # the registered poses themselves are exact


def test_association_by_timestamp_ignores_unmatched_and_unsorted_poses():
    t, gt = _helix(20)
    est_t = np.concatenate([t[::-1], [100.0, 101.0]])  # reversed, plus two unknown stamps
    est = np.concatenate([gt[::-1], gt[:2]])
    result = pose_metrics(t, gt, est_t, est)
    assert result.num_registered == 20
    assert result.ate < 1e-9


@pytest.mark.parametrize("num_est", [0, 1, 2])
def test_too_few_poses_give_nan_and_failed(num_est):
    t, gt = _helix(10)
    result = pose_metrics(t, gt, t[:num_est], gt[:num_est])
    assert result.failed
    assert result.num_registered == num_est
    assert math.isnan(result.ate) and math.isnan(result.rpe_trans)
    assert math.isnan(result.rpe_rot_deg)


def test_no_matching_timestamp_gives_nan_and_failed():
    t, gt = _helix(10)
    result = pose_metrics(t, gt, t + 0.05, gt)
    assert result.failed and result.num_registered == 0 and math.isnan(result.ate)


def test_degenerate_alignment_gives_nan_and_failed():
    t, gt = _helix(10)
    est = _poses(np.zeros((10, 3)))  # every camera at one point
    result = pose_metrics(t, gt, t, est)
    assert result.failed and result.num_registered == 10 and math.isnan(result.ate)


def test_tum_files_match_arrays(tmp_path):
    t, gt = _helix(25)
    est = _sim3(gt, 2.0, np.eye(3), np.zeros(3))
    est[3, :3, 3] += [0.05, 0.0, 0.0]
    write_tum(tmp_path / "gt.txt", t, gt)
    write_tum(tmp_path / "est.txt", t[1:], est[1:])
    from_files = pose_metrics_from_tum(tmp_path / "gt.txt", tmp_path / "est.txt")
    from_arrays = pose_metrics(t, gt, t[1:], est[1:])
    for key, value in from_arrays.to_dict().items():
        assert from_files.to_dict()[key] == pytest.approx(value, rel=1e-6, abs=1e-9)
    assert from_files.num_registered == 24


def test_empty_tum_estimate_is_a_failure(tmp_path):
    t, gt = _helix(5)
    write_tum(tmp_path / "gt.txt", t, gt)
    (tmp_path / "est.txt").write_text("# nothing registered\n")
    result = pose_metrics_from_tum(tmp_path / "gt.txt", tmp_path / "est.txt")
    assert result.failed and result.num_registered == 0 and result.num_frames == 5


def test_to_dict_has_all_fields():
    t, gt = _helix(5)
    assert set(pose_metrics(t, gt, t, gt).to_dict()) == {
        "ate",
        "rpe_trans",
        "rpe_rot_deg",
        "registered_fraction",
        "failed",
        "num_registered",
        "num_frames",
    }


def test_errors():
    t, gt = _helix(5)
    with pytest.raises(ValueError, match="sim3"):
        pose_metrics(t, gt, t, gt, align="umeyama")
    with pytest.raises(ValueError, match=r"\[5, 4, 4\]"):
        pose_metrics(t, gt[:, :3], t, gt)
    with pytest.raises(ValueError, match="duplicates"):
        pose_metrics(t, gt, np.zeros(5), gt)


def test_trajectory_extent_is_largest_centre_distance():
    assert trajectory_extent(_poses(SQUARE)) == pytest.approx(2.0)
    assert trajectory_extent(_poses(np.array([[0.0, 0, 0], [3, 4, 0], [1, 1, 0]]))) == 5.0
    assert trajectory_extent(_poses(np.zeros((1, 3)))) == 0.0
    with pytest.raises(ValueError, match=r"\[T, 4, 4\]"):
        trajectory_extent(np.eye(4))
