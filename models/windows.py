"""Sliding-window tracking for training (`track_windows`, torch), on the scheduling of
`runtime.windows`.

The torch-free parts (window scheduling, the merge rule, LK seeding, the `TrackerBackend`
protocol and the numpy predictor `track_video`) live in `runtime.windows` so the runtime
needs no torch; they are re-exported here so ``from models.windows import ...`` keeps
working. `track_windows` runs the same schedule batched and differentiable.
"""

from __future__ import annotations

from runtime.windows import (
    INIT_MODES,
    TrackerBackend,
    TrackResult,
    _forward_pass,  # noqa: F401  (private, used by tests of the schedule)
    image_to_model,
    lk_seed,
    merge_window,
    model_to_image,
    to_gray,
    track_video,
    window_starts,
)

__all__ = ["INIT_MODES", "lk_seed", "to_gray", "window_starts", "merge_window",
           "TrackerBackend", "TrackResult", "track_windows", "track_video", "image_to_model",
           "model_to_image"]


def track_windows(model, frames, query_xy, query_t, *, return_all: bool = True) -> dict:
    """Differentiable sliding-window tracking for training (torch).

    model: `DatapTracker`; frames [B, T, 3, H, W] in [0, 1]; query_xy [B, N, 2] image px;
    query_t [B, N] int. Returns dict with per-window lists: ``starts``, ``coords``
    ([K, B, S, N, 2] each), ``vis_logit`` [B, S, N], ``dyn_logit`` [B, N], ``started``
    [B, S, N], plus the merged ``tracks`` [B, T, N, 2], ``vis`` [B, T, N] (probabilities)
    and ``dyn_logit_mean`` [B, N] (mean over the windows where a track had started), and
    ``image_size`` (W, H).
    """
    import torch

    cfg = model.config
    B, T = frames.shape[:2]
    N = query_xy.shape[1]
    H, W = frames.shape[-2:]
    fmaps = model.encode(frames)  # [B, T, C, h, w]
    query_feat = model.query_features(fmaps, query_t, query_xy)  # [B, N, C]
    coords = query_xy.detach().reshape(B, 1, N, 2).repeat(1, T, 1, 1)  # [B, T, N, 2]
    vis = torch.ones(B, T, N, dtype=frames.dtype, device=frames.device)  # [B, T, N]
    dyn = torch.full((B, N), 0.5, dtype=frames.dtype, device=frames.device)  # [B, N]
    dyn_sum = torch.zeros(B, N, dtype=frames.dtype, device=frames.device)
    dyn_cnt = torch.zeros(B, N, dtype=frames.dtype, device=frames.device)
    out = dict(starts=[], coords=[], vis_logit=[], dyn_logit=[], started=[])
    grays = ([to_gray(f) for f in frames.detach().cpu().numpy()]
             if cfg.window_init == "lk" else None)
    done = 0
    for start in window_starts(T, cfg.window, cfg.window_stride):
        end = min(start + cfg.window, T)
        if grays is not None and end > done:  # LK seeding on a numpy copy of the state
            seeded = coords.detach().cpu().numpy().copy()
            q_np = query_t.detach().cpu().numpy()
            for b in range(B):
                lk_seed(grays[b], seeded[b], q_np[b], done, end)
            coords = torch.from_numpy(seeded).to(coords)
        done = end
        q_rel = query_t - start  # [B, N]
        c_all, v_logit, d_logit = model.step(
            fmaps[:, start:end], query_feat, query_xy, q_rel, coords[:, start:end].detach(),
            vis[:, start:end].detach(), dyn.detach(), (W, H))
        frame = torch.arange(end - start, device=frames.device).reshape(1, -1, 1)  # [1, S, 1]
        started = frame >= q_rel[:, None]  # [B, S, N]
        active = started.any(1)  # [B, N]
        coords, vis = merge_window(coords.detach().clone(), vis.detach().clone(),
                                   c_all[-1].detach(), torch.sigmoid(v_logit).detach(),
                                   started.to(frames.dtype), start, end)
        dyn = torch.where(active, torch.sigmoid(d_logit).detach(), dyn)
        dyn_sum = dyn_sum + d_logit * active
        dyn_cnt = dyn_cnt + active
        for key, value in (("starts", start), ("coords", c_all), ("vis_logit", v_logit),
                           ("dyn_logit", d_logit), ("started", started)):
            out[key].append(value)
    out.update(tracks=coords, vis=vis, dyn_logit_mean=dyn_sum / dyn_cnt.clamp(min=1),
               image_size=(W, H))
    return out
