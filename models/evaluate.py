"""Validation of the tracker on generated clips: TAP-Vid metrics and track-level dynamic F1."""

from __future__ import annotations

import math

import numpy as np

from metrics.tracking import tapvid_metrics

from .windows import TrackResult

__all__ = ["dynamic_f1", "dynamic_auc", "clip_scores", "mean_scores"]


def dynamic_f1(pred: np.ndarray, gt: np.ndarray) -> float:
    """F1 of predicted dynamic tracks pred [N] bool against gt [N] bool (NaN if both empty)."""
    tp = int(np.count_nonzero(pred & gt))
    fp = int(np.count_nonzero(pred & ~gt))
    fn = int(np.count_nonzero(~pred & gt))
    return 2 * tp / (2 * tp + fp + fn) if (2 * tp + fp + fn) else math.nan


def dynamic_auc(prob: np.ndarray, gt: np.ndarray) -> float:
    """ROC AUC of dynamic probabilities prob [N] against gt [N] bool (NaN if one class only)."""
    from scipy.stats import rankdata

    pos, neg = int(np.count_nonzero(gt)), int(np.count_nonzero(~gt))
    if pos == 0 or neg == 0:
        return math.nan
    ranks = rankdata(prob)
    return float((ranks[gt].sum() - pos * (pos + 1) / 2) / (pos * neg))


def clip_scores(result: TrackResult, gt_tracks: np.ndarray, gt_visible: np.ndarray,
                gt_dynamic: np.ndarray | None, query_frame: np.ndarray,
                image_size: tuple[int, int]) -> dict[str, float]:
    """delta_avg, OA, AJ ("first" query mode) and dynamic F1 of one clip.

    gt_tracks [N, T, 2] px (NaN behind the camera counts as occluded), gt_visible [N, T],
    gt_dynamic [N] or None, query_frame [N]; image_size (W, H).
    """
    gt_vis = gt_visible & np.isfinite(gt_tracks).all(-1)
    m = tapvid_metrics(np.nan_to_num(gt_tracks), gt_vis, result.tracks, result.visible,
                       query_frame.astype(np.int64), image_size, query_mode="first")
    out = dict(delta_avg=m.average_pts_within, oa=m.occlusion_accuracy, aj=m.average_jaccard)
    if gt_dynamic is not None:
        out["dyn_f1"] = dynamic_f1(result.dynamic > 0.5, gt_dynamic.astype(bool))
        out["dyn_auc"] = dynamic_auc(result.dynamic, gt_dynamic.astype(bool))
    return out


def mean_scores(rows: list[dict[str, float]]) -> dict[str, float]:
    """Mean of each key over rows, ignoring NaN."""
    keys = rows[0].keys() if rows else []
    return {k: float(np.nanmean([r[k] for r in rows])) for k in keys}
