"""TUM trajectory files: `timestamp tx ty tz qx qy qz qw`, camera-to-world, one line a frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["write_tum", "read_tum"]


def write_tum(path: str | Path, timestamps: np.ndarray, world_from_cam: np.ndarray) -> None:
    """Write camera-to-world poses [T, 4, 4] as TUM lines `t tx ty tz qx qy qz qw`."""
    quats = Rotation.from_matrix(world_from_cam[:, :3, :3]).as_quat()  # x, y, z, w
    with open(path, "w") as f:
        for t, pose, q in zip(timestamps, world_from_cam, quats, strict=True):
            values = " ".join(f"{v:.9f}" for v in (*pose[:3, 3], *q))
            f.write(f"{t:.6f} {values}\n")


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM file: returns timestamps [T] and camera-to-world poses [T, 4, 4]."""
    rows = np.loadtxt(path, comments="#", ndmin=2)
    if rows.shape[1] != 8:
        raise ValueError(f"{path}: expected 8 columns per TUM line, got {rows.shape[1]}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    return rows[:, 0], poses
