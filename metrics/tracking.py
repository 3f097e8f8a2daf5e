"""TAP-Vid point-tracking metrics (Doersch et al., NeurIPS 2022): OA, <delta^x_avg, AJ.

Written from the paper's definitions. Coordinates are first rescaled from the image
size (W, H) to 256 x 256, as in the benchmark. With thresholds delta in {1, 2, 4, 8, 16}
pixels (at 256 x 256), over the evaluated (point, frame) entries of one clip:

- OA: fraction of entries whose predicted visibility equals the GT visibility.
- <delta^x: among GT-visible entries, the fraction whose predicted position is strictly
  closer than delta to the GT (predicted visibility is ignored); averaged over delta.
- Jaccard at delta: TP / (TP + FP + FN) with TP = GT-visible, predicted visible and
  within delta; FP = predicted visible and (GT-occluded or not within delta);
  FN = GT-visible and (predicted occluded or not within delta). AJ averages over delta.

Query modes: "first" evaluates the frames after each point's query frame, "strided" all
frames except the query frame. The counts are pooled over all points and frames of the
clip (TAP-Vid computes one value per video, then averages videos). A ratio whose
denominator is zero (e.g. no GT-visible entry) is NaN. Non-finite predicted positions
count as not within any threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["QUERY_MODES", "TAPVID_RESOLUTION", "THRESHOLDS_PX", "TapVidMetrics", "tapvid_metrics"]

QUERY_MODES = ("first", "strided")
THRESHOLDS_PX = (1, 2, 4, 8, 16)  # at TAPVID_RESOLUTION
TAPVID_RESOLUTION = (256, 256)  # (W, H) the coordinates are rescaled to


@dataclass(frozen=True)
class TapVidMetrics:
    """TAP-Vid scores of one clip; per-threshold tuples follow THRESHOLDS_PX."""

    occlusion_accuracy: float  # OA in [0, 1]
    pts_within: tuple[float, ...]  # <delta^x per threshold
    average_pts_within: float  # <delta^x_avg
    jaccard: tuple[float, ...]  # Jaccard per threshold
    average_jaccard: float  # AJ
    num_evaluated: int  # evaluated (point, frame) entries
    num_visible: int  # of those, GT-visible

    def to_dict(self) -> dict[str, float | int]:
        """Flat dict: occlusion_accuracy, pts_within_1 ... pts_within_16, average_*, jaccard_*."""
        out: dict[str, float | int] = {"occlusion_accuracy": self.occlusion_accuracy}
        for thresh, value in zip(THRESHOLDS_PX, self.pts_within, strict=True):
            out[f"pts_within_{thresh}"] = value
        out["average_pts_within"] = self.average_pts_within
        for thresh, value in zip(THRESHOLDS_PX, self.jaccard, strict=True):
            out[f"jaccard_{thresh}"] = value
        out["average_jaccard"] = self.average_jaccard
        out["num_evaluated"] = self.num_evaluated
        out["num_visible"] = self.num_visible
        return out


def _ratio(numerator: int, denominator: int) -> float:
    return numerator / denominator if denominator else math.nan


def _evaluation_mask(query_frame: np.ndarray, num_frames: int, query_mode: str) -> np.ndarray:
    """Entries to evaluate [N, T] bool for query_frame [N]."""
    frames = np.arange(num_frames)[None, :]  # [1, T]
    queries = query_frame[:, None]  # [N, 1]
    if query_mode == "first":
        return frames > queries
    return frames != queries


def _check_inputs(
    gt_tracks: np.ndarray,
    gt_visible: np.ndarray,
    pred_tracks: np.ndarray,
    pred_visible: np.ndarray,
    query_frame: np.ndarray,
) -> None:
    if gt_tracks.ndim != 3 or gt_tracks.shape[2] != 2:
        raise ValueError(f"gt_tracks: expected shape [N, T, 2], got {gt_tracks.shape}")
    n, t = gt_tracks.shape[:2]
    if pred_tracks.shape != (n, t, 2):
        raise ValueError(f"pred_tracks: expected shape [{n}, {t}, 2], got {pred_tracks.shape}")
    for name, array in (("gt_visible", gt_visible), ("pred_visible", pred_visible)):
        if array.shape != (n, t):
            raise ValueError(f"{name}: expected shape [{n}, {t}], got {array.shape}")
        if array.dtype != np.bool_:
            raise TypeError(f"{name}: expected dtype bool, got {array.dtype}")
    if query_frame.shape != (n,):
        raise ValueError(f"query_frame: expected shape [{n}], got {query_frame.shape}")
    if not np.issubdtype(query_frame.dtype, np.integer):
        raise TypeError(f"query_frame: expected an integer dtype, got {query_frame.dtype}")
    if n and (query_frame.min() < 0 or query_frame.max() >= t):
        raise ValueError(f"query_frame: values must lie in [0, {t}), got {query_frame}")


def tapvid_metrics(
    gt_tracks: np.ndarray,
    gt_visible: np.ndarray,
    pred_tracks: np.ndarray,
    pred_visible: np.ndarray,
    query_frame: np.ndarray,
    image_size: tuple[int, int],
    *,
    query_mode: str = "first",
) -> TapVidMetrics:
    """TAP-Vid OA, <delta^x and AJ of one clip.

    gt_tracks, pred_tracks: [N, T, 2] pixels, x then y, in an image of image_size (W, H).
    gt_visible, pred_visible: [N, T] bool, True where the point is visible.
    query_frame: [N] int, frame index of each point's query.
    query_mode: "first" (frames after the query) or "strided" (all but the query frame).
    """
    if query_mode not in QUERY_MODES:
        raise ValueError(f"query_mode must be one of {QUERY_MODES}, got {query_mode!r}")
    width, height = image_size
    if width <= 0 or height <= 0:
        raise ValueError(f"image_size: expected positive (W, H), got {image_size}")
    gt_tracks = np.asarray(gt_tracks, dtype=float)
    pred_tracks = np.asarray(pred_tracks, dtype=float)
    gt_visible = np.asarray(gt_visible)
    pred_visible = np.asarray(pred_visible)
    query_frame = np.asarray(query_frame)
    _check_inputs(gt_tracks, gt_visible, pred_tracks, pred_visible, query_frame)

    scale = np.array(TAPVID_RESOLUTION, dtype=float) / np.array([width, height], dtype=float)
    sq_dist = np.sum(np.square((pred_tracks - gt_tracks) * scale), axis=-1)  # [N, T]
    sq_dist = np.where(np.isfinite(sq_dist), sq_dist, np.inf)
    evaluated = _evaluation_mask(query_frame, gt_tracks.shape[1], query_mode)  # [N, T]
    gt_vis = gt_visible & evaluated
    pred_vis = pred_visible & evaluated
    num_visible = int(np.count_nonzero(gt_vis))

    agree = np.count_nonzero((gt_visible == pred_visible) & evaluated)
    occlusion_accuracy = _ratio(int(agree), int(np.count_nonzero(evaluated)))
    pts_within, jaccard = [], []
    for thresh in THRESHOLDS_PX:
        within = sq_dist < thresh**2  # [N, T]
        pts_within.append(_ratio(int(np.count_nonzero(within & gt_vis)), num_visible))
        tp = int(np.count_nonzero(within & gt_vis & pred_vis))
        fp = int(np.count_nonzero(pred_vis & ~(gt_vis & within)))
        fn = num_visible - tp
        jaccard.append(_ratio(tp, tp + fp + fn))
    return TapVidMetrics(
        occlusion_accuracy=occlusion_accuracy,
        pts_within=tuple(pts_within),
        average_pts_within=float(np.mean(pts_within)),
        jaccard=tuple(jaccard),
        average_jaccard=float(np.mean(jaccard)),
        num_evaluated=int(np.count_nonzero(evaluated)),
        num_visible=num_visible,
    )
