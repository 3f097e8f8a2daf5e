"""Binary dynamic-label scores: precision, recall, F1 and IoU of boolean predictions.

The same function scores per-track labels [N] and per-pixel masks [T, H, W]: both arrays
are flattened.

Convention for empty sets: a ratio whose denominator is zero is NaN (undefined), never
0 or 1. So precision is NaN when nothing is predicted dynamic, recall is NaN when
nothing is dynamic in the ground truth, and F1 = 2 TP / (2 TP + FP + FN) and
IoU = TP / (TP + FP + FN) are NaN only when both are empty (a static scene correctly
called static). The counts are returned as well, so a caller can apply another rule.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["BinaryScores", "binary_scores"]


@dataclass(frozen=True)
class BinaryScores:
    """Scores of a boolean prediction against a boolean ground truth."""

    precision: float  # TP / (TP + FP); NaN when nothing is predicted positive
    recall: float  # TP / (TP + FN); NaN when the ground truth has no positive
    f1: float  # 2 TP / (2 TP + FP + FN); NaN when both are empty
    iou: float  # TP / (TP + FP + FN); NaN when both are empty
    tp: int
    fp: int
    fn: int
    tn: int

    def to_dict(self) -> dict[str, float | int]:
        """Plain dict of all fields (floats may be NaN)."""
        return asdict(self)


def _ratio(numerator: int, denominator: int) -> float:
    return numerator / denominator if denominator else math.nan


def binary_scores(pred: np.ndarray, gt: np.ndarray) -> BinaryScores:
    """Precision / recall / F1 / IoU of pred vs gt: bool arrays of one shape, e.g. [N] or [T, H, W].

    Both must have dtype bool (convert 0/255 masks with `mask > 0` first), so that
    probabilities or labels are not silently thresholded.
    """
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    for name, array in (("pred", pred), ("gt", gt)):
        if array.dtype != np.bool_:
            raise TypeError(f"{name}: expected dtype bool, got {array.dtype}")
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must have the same shape, got {pred.shape} and {gt.shape}")
    pred = pred.ravel()
    gt = gt.ravel()
    tp = int(np.count_nonzero(pred & gt))
    fp = int(np.count_nonzero(pred & ~gt))
    fn = int(np.count_nonzero(~pred & gt))
    tn = pred.size - tp - fp - fn
    return BinaryScores(
        precision=_ratio(tp, tp + fp),
        recall=_ratio(tp, tp + fn),
        f1=_ratio(2 * tp, 2 * tp + fp + fn),
        iou=_ratio(tp, tp + fp + fn),
        tp=tp,
        fp=fp,
        fn=fn,
        tn=tn,
    )
