"""Filters on the view graph: they mark pairs invalid (with a reason), they estimate nothing."""

from __future__ import annotations

import logging

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from sfm.geometry import rotation_angle_deg
from sfm.scene import ViewGraph

__all__ = [
    "filter_pairs_by_inliers",
    "filter_pairs_by_rotation_error",
    "largest_connected_component",
    "track_inlier_ratio",
]

logger = logging.getLogger(__name__)


def filter_pairs_by_inliers(graph: ViewGraph, min_inliers: int, min_inlier_ratio: float) -> int:
    """Invalidate pairs with fewer than min_inliers inliers or a lower inlier ratio.

    The ratio is inliers over tested tracks. Returns the number of pairs invalidated.
    """
    count = 0
    for p in graph.valid_pairs():
        ratio = p.inlier_ratio
        if p.num_inliers < min_inliers:
            p.valid, p.reason = False, f"{p.num_inliers} inliers < {min_inliers}"
        elif ratio < min_inlier_ratio:
            p.valid, p.reason = False, f"inlier ratio {ratio:.2f} < {min_inlier_ratio}"
        else:
            continue
        count += 1
    return count


def filter_pairs_by_rotation_error(
    graph: ViewGraph, R_cam_from_world: np.ndarray, max_error_deg: float
) -> int:
    """Record each pair's disagreement with averaged rotations; invalidate those above the max.

    Args:
        graph: the view graph (pairs' R are cam2_from_cam1).
        R_cam_from_world: [T, 3, 3] averaged rotations (NaN rows for unregistered frames).
        max_error_deg: threshold in degrees.
    Returns:
        Number of pairs invalidated.
    """
    count = 0
    for p in graph.valid_pairs():
        R1, R2 = R_cam_from_world[p.frame1], R_cam_from_world[p.frame2]
        if not (np.isfinite(R1).all() and np.isfinite(R2).all()):
            continue
        p.rotation_error_deg = float(rotation_angle_deg(p.R.T @ R2 @ R1.T))
        if p.rotation_error_deg > max_error_deg:
            p.valid, p.reason = False, f"rotation error {p.rotation_error_deg:.2f} deg"
            count += 1
    if count:
        logger.info("rotation filter: %d pairs above %.1f deg", count, max_error_deg)
    return count


def largest_connected_component(graph: ViewGraph) -> np.ndarray:
    """[T] bool: the frames in the largest connected component of the valid pairs.

    A graph without valid pairs gives all False.
    """
    edges = graph.edges()
    T = graph.num_frames
    if len(edges) == 0:
        return np.zeros(T, bool)
    adj = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(T, T))
    _, labels = connected_components(adj, directed=False)
    in_graph = np.zeros(T, bool)
    in_graph[edges.ravel()] = True
    counts = np.bincount(labels[in_graph], minlength=labels.max() + 1)
    return (labels == np.argmax(counts)) & in_graph


def track_inlier_ratio(graph: ViewGraph, num_tracks: int) -> tuple[np.ndarray, np.ndarray]:
    """How often each track was an inlier of the valid pairs it was tested in.

    Args:
        graph: view graph whose pairs hold `tested_tracks` and `inlier_tracks`.
        num_tracks: N.
    Returns:
        ratio [N] float64 (NaN where never tested) and the number of tests [N] int64.
    """
    num_tested = np.zeros(num_tracks, np.int64)
    num_inlier = np.zeros(num_tracks, np.int64)
    for p in graph.valid_pairs():
        num_tested += np.bincount(p.tested_tracks, minlength=num_tracks)
        num_inlier += np.bincount(p.inlier_tracks, minlength=num_tracks)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(num_tested > 0, num_inlier / num_tested, np.nan)
    return ratio, num_tested

