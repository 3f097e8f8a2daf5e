"""Evaluation metrics, torch-free: camera poses (evo), dynamic labels, TAP-Vid tracking."""

from metrics.pose import (
    ALIGNMENTS,
    MIN_REGISTERED_FRACTION,
    PoseMetrics,
    pose_metrics,
    pose_metrics_from_tum,
    trajectory_extent,
)
from metrics.segmentation import BinaryScores, binary_scores
from metrics.tracking import (
    QUERY_MODES,
    TAPVID_RESOLUTION,
    THRESHOLDS_PX,
    TapVidMetrics,
    tapvid_metrics,
)

__all__ = [
    "ALIGNMENTS",
    "MIN_REGISTERED_FRACTION",
    "QUERY_MODES",
    "TAPVID_RESOLUTION",
    "THRESHOLDS_PX",
    "BinaryScores",
    "PoseMetrics",
    "TapVidMetrics",
    "binary_scores",
    "pose_metrics",
    "pose_metrics_from_tum",
    "tapvid_metrics",
    "trajectory_extent",
]
