"""Relative-depth metrics: AbsRel and delta < 1.25 after per-frame scale/shift alignment.

Alignment convention (as in the MiDaS / DPT evaluations): the prediction is converted to
inverse depth and fitted to the ground-truth inverse depth by least squares (one scale and
one shift per frame, over the valid pixels), the aligned inverse depth is clamped to at least
1 / max_depth and converted back to depth, and the errors are taken in depth. Least squares in
inverse depth is not dominated by the far pixels (a far backdrop contributes tiny values),
unlike least squares in depth. ``align="scale"`` instead fits one median scale in depth (for
predictions known to be depth up to scale), ``align="none"`` uses the prediction as is.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ALIGN_MODES", "align_prediction", "abs_rel", "delta1", "depth_errors",
           "transferred_errors"]

ALIGN_MODES = ("inverse_depth", "scale", "none")


def _check(pred: np.ndarray, gt: np.ndarray) -> None:
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} must have the same shape")


def align_prediction(pred_depth: np.ndarray, gt_depth: np.ndarray, valid: np.ndarray | None = None,
                     align: str = "inverse_depth", max_depth: float | None = None) -> np.ndarray:
    """pred_depth, gt_depth: [H, W] depths (pred: larger = farther, any scale) -> the aligned
    prediction [H, W] in the units of gt (see the module docstring for the modes).

    valid: [H, W] bool pixels to fit on (default: finite gt > 0 and finite pred > 0).
    max_depth: clamp of the aligned depth (default: the largest valid gt depth).
    """
    _check(pred_depth, gt_depth)
    if align not in ALIGN_MODES:
        raise ValueError(f"align must be one of {ALIGN_MODES}, got {align!r}")
    pred = np.asarray(pred_depth, np.float64)
    gt = np.asarray(gt_depth, np.float64)
    ok = np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred > 0)
    if valid is not None:
        ok &= valid
    if not ok.any():
        raise ValueError("no valid pixels to align on")
    max_depth = float(gt[ok].max()) if max_depth is None else float(max_depth)
    if align == "none":
        return pred
    if align == "scale":
        return pred * np.median(gt[ok] / pred[ok])
    x, y = 1.0 / pred[ok], 1.0 / gt[ok]
    A = np.stack([x, np.ones_like(x)], 1)
    (s, t), *_ = np.linalg.lstsq(A, y, rcond=None)
    inv = s / np.where(np.isfinite(pred) & (pred > 0), pred, np.inf) + t
    return 1.0 / np.maximum(inv, 1.0 / max_depth)


def abs_rel(pred_depth: np.ndarray, gt_depth: np.ndarray, valid: np.ndarray | None = None) -> float:
    """mean |pred - gt| / gt over valid pixels (no alignment; [H, W] or any shape)."""
    _check(pred_depth, gt_depth)
    ok = np.isfinite(gt_depth) & (gt_depth > 0) if valid is None else valid
    return float(np.mean(np.abs(pred_depth[ok] - gt_depth[ok]) / gt_depth[ok]))


def delta1(pred_depth: np.ndarray, gt_depth: np.ndarray, valid: np.ndarray | None = None,
           threshold: float = 1.25) -> float:
    """Fraction of valid pixels with max(pred/gt, gt/pred) < threshold (no alignment)."""
    _check(pred_depth, gt_depth)
    ok = np.isfinite(gt_depth) & (gt_depth > 0) if valid is None else valid
    p, g = np.maximum(pred_depth[ok], 1e-12), gt_depth[ok]
    return float(np.mean(np.maximum(p / g, g / p) < threshold))


def depth_errors(pred_depth: np.ndarray, gt_depth: np.ndarray, align: str = "inverse_depth",
                 valid: np.ndarray | None = None) -> dict[str, float]:
    """Mean over frames of AbsRel and delta1 after per-frame alignment.

    pred_depth, gt_depth: [T, H, W] (or [H, W]) depths; valid: same shape bool or None.
    Returns {"abs_rel", "delta1"}.
    """
    _check(pred_depth, gt_depth)
    pred = pred_depth[None] if pred_depth.ndim == 2 else pred_depth
    gt = gt_depth[None] if gt_depth.ndim == 2 else gt_depth
    vals = None if valid is None else (valid[None] if valid.ndim == 2 else valid)
    rels, d1s = [], []
    for t in range(len(pred)):
        v = None if vals is None else vals[t]
        g = gt[t].astype(np.float64)
        ok = np.isfinite(g) & (g > 0) if v is None else v & np.isfinite(g) & (g > 0)
        aligned = align_prediction(pred[t], g, ok, align)
        rels.append(abs_rel(aligned, g, ok))
        d1s.append(delta1(aligned, g, ok))
    return {"abs_rel": float(np.mean(rels)), "delta1": float(np.mean(d1s))}


def transferred_errors(pred_depth: np.ndarray, gt_depth: np.ndarray, fit_on: np.ndarray,
                       score_on: np.ndarray, align: str = "inverse_depth",
                       min_pixels: int = 20) -> dict[str, float]:
    """Errors where the alignment was not fitted: per frame, the prediction aligned on the
    fit_on pixels (e.g. static ones, as SfM points align the depth in fusion) and scored on
    the score_on pixels (e.g. movers), averaged over frames with min_pixels of each.

    pred_depth, gt_depth: [T, H, W] depths; fit_on, score_on: [T, H, W] bool.
    Returns {"abs_rel", "delta1", "log_bias" (median log(aligned / gt): > 0 = too far),
    "frames"}; NaN scores when no frame qualifies.
    """
    _check(pred_depth, gt_depth)
    rels, d1s, biases = [], [], []
    for t in range(len(pred_depth)):
        g = gt_depth[t].astype(np.float64)
        good = np.isfinite(g) & (g > 0) & np.isfinite(pred_depth[t]) & (pred_depth[t] > 0)
        fit, score = good & fit_on[t], good & score_on[t]
        if fit.sum() < min_pixels or score.sum() < min_pixels:
            continue
        aligned = align_prediction(pred_depth[t], g, fit, align)
        rels.append(abs_rel(aligned, g, score))
        d1s.append(delta1(aligned, g, score))
        biases.append(float(np.median(np.log(np.maximum(aligned[score], 1e-12) / g[score]))))
    if not rels:
        nan = float("nan")
        return {"abs_rel": nan, "delta1": nan, "log_bias": nan, "frames": 0}
    return {"abs_rel": float(np.mean(rels)), "delta1": float(np.mean(d1s)),
            "log_bias": float(np.median(biases)), "frames": len(rels)}
