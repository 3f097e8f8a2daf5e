"""Two-view relative pose: essential matrix with OpenCV's MAGSAC, and a rotation-only model.

Convention: the returned pose is cam2_from_cam1, x_cam2 = R @ x_cam1 + t, |t| = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sfm.geometry import bearings_from_pixels

__all__ = [
    "sampson_distance_px",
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
    #: ... and below this multiple of the median epipolar (Sampson) error too: under a pure
    #: rotation the two-dimensional rotation residual is about 1.8x the one-dimensional
    #: epipolar error; translation makes it grow, noise does not
    min_parallax_to_epipolar_ratio: float = 4.0
    min_inliers: int = 15
    #: re-fits of the rotation-only model on its own inliers (robust to outlier tracks)
    num_rotation_refits: int = 3


@dataclass
class RelativePose:
    """Result of `estimate_relative_pose`.

    - R: [3, 3] cam2_from_cam1 rotation; t: [3] unit direction (zeros when rotation_only).
    - inliers: [M] bool over the input correspondences.
    - parallax_px: median residual of the rotation-only fit over the inliers, pixels
      (what translation adds to a rotation, plus noise).
    - rotation_only: True when R comes from the rotation-only fit (too little parallax).
    - R_rotation: [3, 3] the rotation-only fit, kept for later re-classification.
    """

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    parallax_px: float
    rotation_only: bool
    R_rotation: np.ndarray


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


def rotation_parallax_px(
    x1: np.ndarray, x2: np.ndarray, R: np.ndarray, K: np.ndarray
) -> np.ndarray:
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


def sampson_distance_px(x1: np.ndarray, x2: np.ndarray, F: np.ndarray) -> np.ndarray:
    """First-order geometric (Sampson) distance of correspondences to F, pixels.

    Args:
        x1, x2: [M, 2] pixels. F: [3, 3] fundamental matrix with x2^T F x1 = 0.
    Returns:
        [M] float64 distances.
    """
    h1 = np.c_[x1, np.ones(len(x1))]
    h2 = np.c_[x2, np.ones(len(x2))]
    Fx1 = h1 @ F.T
    Ftx2 = h2 @ F
    num = np.abs(np.sum(h2 * Fx1, axis=1))
    den = np.sqrt(Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2)
    return num / np.maximum(den, 1e-300)


def _robust_rotation(x1: np.ndarray, x2: np.ndarray, K: np.ndarray, threshold_px: float,
                     num_refits: int) -> tuple[np.ndarray, np.ndarray]:
    """Rotation-only fit re-fitted on its inliers; returns R and the residuals [M] px."""
    b1 = bearings_from_pixels(x1, K)
    b2 = bearings_from_pixels(x2, K)
    R = rotation_from_bearings(b1, b2)
    res = rotation_parallax_px(x1, x2, R, K)
    for _ in range(num_refits):
        keep = res <= max(threshold_px, float(np.median(res)))
        if keep.sum() < 3:
            break
        R = rotation_from_bearings(b1[keep], b2[keep])
        res = rotation_parallax_px(x1, x2, R, K)
    return R, res


def estimate_relative_pose(
    x1: np.ndarray, x2: np.ndarray, K: np.ndarray, options: RelativePoseOptions | None = None
) -> RelativePose | None:
    """Relative pose of two views from pixel correspondences (MAGSAC essential matrix).

    The essential matrix comes from `cv2.findEssentialMat(..., cv2.USAC_MAGSAC)` and is
    decomposed by `cv2.recoverPose` (cheirality). A rotation-only model is fitted to the
    inliers' bearings too; when its median residual (the parallax) is below
    `min_parallax_px` or below `min_parallax_to_epipolar_ratio` times the median epipolar
    error, the translation is not observable: R is the rotation-only fit and t is zero.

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
    try:
        E, mask = cv2.findEssentialMat(x1, x2, K, method=cv2.USAC_MAGSAC, prob=opts.confidence,
                                       threshold=opts.max_epipolar_error_px,
                                       maxIters=opts.max_iterations)
    except cv2.error:  # USAC asserts when it finds no model (degenerate point sets)
        return None
    if E is None or mask is None or E.shape[0] < 3:
        return None
    E = E[:3]
    inl = mask.ravel().astype(bool)
    if inl.sum() < opts.min_inliers:
        return None
    R_rot, res_rot = _robust_rotation(x1[inl], x2[inl], K, 3.0 * opts.max_epipolar_error_px,
                                      opts.num_rotation_refits)
    parallax = float(np.median(res_rot))
    Kinv = np.linalg.inv(K)
    epipolar = float(np.median(sampson_distance_px(x1[inl], x2[inl], Kinv.T @ E @ Kinv)))
    if parallax < max(opts.min_parallax_px, opts.min_parallax_to_epipolar_ratio * epipolar):
        return RelativePose(R=R_rot, t=np.zeros(3), inliers=inl, parallax_px=parallax,
                            rotation_only=True, R_rotation=R_rot)
    mask_pose = inl.astype(np.uint8)[:, None].copy()
    # distanceThresh: the default (50 baselines) drops every point of a short video baseline
    _, R, t, mask_pose, _ = cv2.recoverPose(E, x1, x2, K, distanceThresh=1e9,
                                            mask=mask_pose)
    inl_pose = mask_pose.ravel().astype(bool)
    if inl_pose.sum() < opts.min_inliers:
        return None
    t = t.ravel() / max(np.linalg.norm(t), 1e-12)
    return RelativePose(R=R, t=t, inliers=inl_pose, parallax_px=parallax, rotation_only=False,
                        R_rotation=R_rot)
