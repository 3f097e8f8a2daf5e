"""Point-cloud metrics, pure numpy / scipy: Sim(3) alignment of camera centres (Umeyama),
accuracy and completeness of a reconstructed cloud against a ground-truth surface."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["umeyama_sim3", "apply_sim3", "nearest_distance", "accuracy_completeness"]


def umeyama_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ scale * R @ src + t (Umeyama 1991).

    src, dst: [M, 3] corresponding points (M >= 3, not all on one point). Returns scale,
    R [3, 3] (a rotation, det +1) and t [3]. ValueError when src has no spread.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"src and dst must be [M >= 3, 3] of one shape, got {src.shape} "
                         f"and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    var = float(((src - mu_s) ** 2).sum() / len(src))
    if var <= 1e-24:
        raise ValueError("src points have no spread: the similarity is undefined")
    U, D, Vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s) / len(src))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / var)
    return scale, R, mu_d - scale * R @ mu_s


def apply_sim3(points: np.ndarray, scale: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """scale * R @ p + t for points [M, 3]."""
    return scale * np.asarray(points, np.float64) @ R.T + t


def nearest_distance(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """[M] distance of each of points [M, 3] to its nearest reference point [R, 3]."""
    if len(reference) == 0:
        return np.full(len(points), np.inf)
    if len(points) == 0:
        return np.zeros(0)
    return cKDTree(reference).query(points, workers=1)[0]


def accuracy_completeness(points: np.ndarray, gt_surface: np.ndarray, gt_samples: np.ndarray,
                          threshold: float) -> tuple[float, float]:
    """(accuracy, completeness) of a cloud against a GT surface.

    accuracy: median distance of points [M, 3] to the densely sampled GT surface
    gt_surface [R, 3]; completeness: fraction of gt_samples [S, 3] (an even sampling of the
    surface) with one of points within threshold. Empty cloud: (inf, 0).
    """
    if len(points) == 0:
        return float("inf"), 0.0
    accuracy = float(np.median(nearest_distance(points, gt_surface)))
    completeness = float(np.mean(nearest_distance(gt_samples, points) <= threshold))
    return accuracy, completeness
