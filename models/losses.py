"""Training losses of the tracker (DATAP / CoTracker): Huber on positions over all
refinement passes (later passes weighted more, gamma^(K-1-k)), BCE on visibility and on
the dynamic label. Positions behind the camera (NaN ground truth) are masked out, and so
are occluded positions far outside the image (the network cannot see where they went)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["LossOptions", "tracking_loss"]


@dataclass(frozen=True)
class LossOptions:
    """Weights of the tracking losses."""

    gamma: float = 0.8  # pass k of K weighs gamma^(K-1-k)
    coords_weight: float = 0.1  # position errors are pixels (tens early on); keeps BCE heard
    huber_delta_px: float = 4.0  # Huber transition, image pixels
    occluded_weight: float = 0.2  # position loss weight of occluded (but in front) points
    offscreen_margin_px: float = 16.0  # occluded points further outside the image are ignored
    vis_weight: float = 2.0
    dyn_weight: float = 1.0


def tracking_loss(out: dict, gt_tracks: Tensor, gt_visible: Tensor, gt_dynamic: Tensor,
                  options: LossOptions | None = None) -> dict[str, Tensor]:
    """Losses of a `models.windows.track_windows` output.

    gt_tracks [B, T, N, 2] image px (NaN behind the camera), gt_visible [B, T, N] bool,
    gt_dynamic [B, N] bool. Returns scalar tensors: total, coords, vis, dyn.
    """
    opt = options or LossOptions()
    coord_terms, vis_terms, dyn_terms = [], [], []
    for start, coords, vis_logit, dyn_logit, started in zip(
            out["starts"], out["coords"], out["vis_logit"], out["dyn_logit"], out["started"],
            strict=True):
        K, B, S = coords.shape[:3]
        gt = gt_tracks[:, start:start + S]  # [B, S, N, 2]
        vis_gt = gt_visible[:, start:start + S].to(coords.dtype)  # [B, S, N]
        finite = torch.isfinite(gt).all(-1) & started  # [B, S, N]
        W, H = out["image_size"]
        m = opt.offscreen_margin_px
        gt0 = torch.nan_to_num(gt)
        near = ((gt0[..., 0] > -m) & (gt0[..., 0] < W - 1 + m) & (gt0[..., 1] > -m)
                & (gt0[..., 1] < H - 1 + m))  # [B, S, N]
        weight = (finite & near).to(coords.dtype) * (vis_gt + opt.occluded_weight * (1 - vis_gt))
        norm = weight.sum().clamp(min=1.0)
        for k in range(K):
            err = F.huber_loss(coords[k], gt0, reduction="none", delta=opt.huber_delta_px)
            coord_terms.append(opt.gamma ** (K - 1 - k) * (err.sum(-1) * weight).sum() / norm)
        fmask = finite.to(coords.dtype)
        bce = F.binary_cross_entropy_with_logits(vis_logit, vis_gt, reduction="none")
        vis_terms.append((bce * fmask).sum() / fmask.sum().clamp(min=1.0))
        active = started.any(1).to(coords.dtype)  # [B, N]
        dbce = F.binary_cross_entropy_with_logits(dyn_logit, gt_dynamic.to(coords.dtype),
                                                  reduction="none")
        dyn_terms.append((dbce * active).sum() / active.sum().clamp(min=1.0))
    n = len(out["starts"])
    coords_loss = torch.stack(coord_terms).sum() / n
    vis_loss = torch.stack(vis_terms).mean()
    dyn_loss = torch.stack(dyn_terms).mean()
    total = opt.coords_weight * coords_loss + opt.vis_weight * vis_loss + opt.dyn_weight * dyn_loss
    return dict(total=total, coords=coords_loss, vis=vis_loss, dyn=dyn_loss)
