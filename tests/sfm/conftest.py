"""Shared helpers for the sfm tests: similarity alignment and pose errors."""

from __future__ import annotations

import numpy as np
import pytest

from sfm.geometry import rotation_angle_deg


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising |dst - (s R src + t)|^2 for [K, 3] point sets."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    s_c, d_c = src - mu_s, dst - mu_d
    U, D, Vt = np.linalg.svd(d_c.T @ s_c / len(src))
    S = np.eye(3)
    S[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ S @ Vt
    scale = np.trace(np.diag(D) @ S) / (s_c**2).sum() * len(src)
    return float(scale), R, mu_d - scale * R @ mu_s


def pose_errors(world_from_cam_est: np.ndarray, world_from_cam_gt: np.ndarray):
    """Sim(3)-align estimated camera centres to the truth.

    Returns (max rotation error deg, max centre error / trajectory extent, RMS centre
    error / extent).
    """
    c_est, c_gt = world_from_cam_est[:, :3, 3], world_from_cam_gt[:, :3, 3]
    s, R, t = umeyama(c_est, c_gt)
    aligned = (s * (R @ c_est.T)).T + t
    extent = np.linalg.norm(c_gt.max(0) - c_gt.min(0))
    err = np.linalg.norm(aligned - c_gt, axis=1)
    rot = rotation_angle_deg(np.swapaxes(R @ world_from_cam_est[:, :3, :3], 1, 2)
                             @ world_from_cam_gt[:, :3, :3])
    return float(rot.max()), float(err.max() / extent), float(np.sqrt((err**2).mean()) / extent)


@pytest.fixture
def align():
    """The pose_errors helper as a fixture."""
    return pose_errors
