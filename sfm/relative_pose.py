"""Two-view relative pose: essential matrix with OpenCV's MAGSAC, and a rotation-only model.

Convention: the returned pose is cam2_from_cam1, x_cam2 = R @ x_cam1 + t, |t| = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sfm.geometry import bearings_from_pixels

__all__ = [
    "RelativePoseOptions",
    "RelativePose",
    "estimate_relative_pose",
    "rotation_from_bearings",
    "rotation_parallax_px",
]


@dataclass
class RelativePoseOptions:
    """Robust essential-matrix estimation of one pair."""

    #: MAGSAC threshold on the epipolar (Sampson) error, pixels
    max_epipolar_error_px: float = 1.0
    confidence: float = 0.999
    max_iterations: int = 1000
    #: below this median rotation-compensated parallax the pair is treated as a pure rotation
    min_parallax_px: float = 1.5
    min_inliers: int = 15


@dataclass
class RelativePose:
    """Result of `estimate_relative_pose`.

    - R: [3, 3] cam2_from_cam1 rotation; t: [3] unit direction (zeros when rotation_only).
    - inliers: [M] bool over the input correspondences.
    - parallax_px: median rotation-compensated parallax of the inliers, pixels.
    - rotation_only: True when R comes from the rotation-only fit (too little parallax).
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    parallax_px: float
    rotation_only: bool


def rotation_from_bearings(
    b1: np.ndarray, b2: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Least-squares rotation with b2 ~= R @ b1 (Kabsch / orthogonal Procrustes).

    Args:
        b1, b2: [M, 3] unit bearing vectors in camera 1 and camera 2.
        weights: [M] non-negative weights, default ones.
    Returns:
        [3, 3] float64 rotation cam2_from_cam1.
    """
    b1 = np.asarray(b1, dtype=np.float64)
    b2 = np.asarray(b2, dtype=np.float64)
    if b1.ndim != 2 or b1.shape[1] != 3 or b1.shape != b2.shape:
        raise ValueError(f"b1, b2: expected equal shapes [M, 3], got {b1.shape}, {b2.shape}")
    w = np.ones(len(b1)) if weights is None else np.asarray(weights, dtype=np.float64)
    H = (b1 * w[:, None]).T @ b2  # sum w b1 b2^T
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def rotation_parallax_px(x1: np.ndarray, x2: np.ndarray, R: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Distance in image 2 between x2 and x1 moved by the rotation R alone (infinite homography).

    Args:
        x1, x2: [M, 2] pixels in frames 1 and 2. R: [3, 3] cam2_from_cam1. K: [3, 3].
    Returns:
        [M] float64 pixels (inf where the rotated ray points backwards).
    """
    H = K @ R @ np.linalg.inv(K)
    p = np.c_[x1, np.ones(len(x1))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = p[:, :2] / p[:, 2:3]
        d = np.linalg.norm(proj - x2, axis=1)
    return np.where(p[:, 2] > 0, d, np.inf)


def estimate_relative_pose(
    x1: np.ndarray, x2: np.ndarray, K: np.ndarray, options: RelativePoseOptions | None = None
) -> RelativePose | None:
    """Relative pose of two views from pixel correspondences (MAGSAC essential matrix).

    The essential matrix comes from `cv2.findEssentialMat(..., cv2.USAC_MAGSAC)` and is
    decomposed by `cv2.recoverPose` (cheirality). When the inliers' median parallax after
    removing the rotation is below `min_parallax_px`, the translation is not observable:
    the rotation is re-fitted on the inliers' bearings alone and t is zero.

    Args:
        x1, x2: [M, 2] pixels in frames 1 and 2 (same track order).
        K: [3, 3] intrinsics shared by both frames.
        options: thresholds; defaults to `RelativePoseOptions()`.
    Returns:
        A RelativePose, or None when no model with `min_inliers` inliers was found.
    """
    opts = options or RelativePoseOptions()
    x1 = np.ascontiguousarray(x1, dtype=np.float64)
    x2 = np.ascontiguousarray(x2, dtype=np.float64)
    if x1.ndim != 2 or x1.shape[1] != 2 or x1.shape != x2.shape:
        raise ValueError(f"x1, x2: expected equal shapes [M, 2], got {x1.shape}, {x2.shape}")
    if len(x1) < max(opts.min_inliers, 5):
        return None
    E, mask = cv2.findEssentialMat(x1, x2, K, method=cv2.USAC_MAGSAC, prob=opts.confidence,
                                   threshold=opts.max_epipolar_error_px,
                                   maxIters=opts.max_iterations)
    if E is None or mask is None or E.shape[0] < 3:
        return None
    E = E[:3]
    inl = mask.ravel().astype(bool)
    if inl.sum() < opts.min_inliers:
        return None
    b1 = bearings_from_pixels(x1[inl], K)
    b2 = bearings_from_pixels(x2[inl], K)
    R_rot = rotation_from_bearings(b1, b2)
    parallax = float(np.median(rotation_parallax_px(x1[inl], x2[inl], R_rot, K)))
    if parallax < opts.min_parallax_px:
        return RelativePose(R=R_rot, t=np.zeros(3), inliers=inl, parallax_px=parallax,
                            rotation_only=True)
    mask_pose = inl.astype(np.uint8)[:, None].copy()
    _, R, t, mask_pose = cv2.recoverPose(E, x1, x2, K, mask=mask_pose)
    inl_pose = mask_pose.ravel().astype(bool)
    if inl_pose.sum() < opts.min_inliers:
        return None
    parallax = float(np.median(rotation_parallax_px(x1[inl_pose], x2[inl_pose], R, K)))
    t = t.ravel() / max(np.linalg.norm(t), 1e-12)
    return RelativePose(R=R, t=t, inliers=inl_pose, parallax_px=parallax, rotation_only=False)
