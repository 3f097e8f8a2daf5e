"""Training of the built-in depth network (`models.depth.DepthNet`) on cached generator clips.

    python -m models.train_depth --out runs/depth_v1 [--resume] [--threads 1]
        [--device cpu|cuda] [--steps N] [--init-from models/checkpoints/depth.pt]
        [--mover-weight W] [--lr LR] [--warmup-steps N] [--max-minutes M [--schedule-by-time]]

Data: frames and z-depth of the clips in ``cache_dir`` (clips cached with ``--geometry``),
re-listed as the cache grows; evaluation clips (``val_dir``) are only validated on.
Augmentations: horizontal flip, random zoom crop, colour jitter, noise.
Loss (on log-depth): shift-invariant L1 (the residual minus its per-image median, i.e. depth
up to scale; optionally the largest ``trim`` fraction dropped, as MiDaS does for noisy
labels: off by default, the generator's depth is exact and trimming hid the far backdrop) plus
``grad_weight`` x multi-scale gradient matching of the residual. ``mover_weight`` weighs the
L1 on the pixels of moving objects (the cache's mover masks) against the static ones: the
fusion converts the movers' depth with the static pixels' fit, so their offset from the
static scene is what counts there, and at a few per cent of the pixels they barely move an
unweighted loss. ``init_from`` starts from saved weights (a fine-tune, fresh optimizer and
schedule); ``max_minutes`` stops training after that much wall time (a CPU budget), and
with ``schedule_by_time`` the cosine follows the time spent instead of the steps.

Writes ``config.json``, ``log.jsonl`` (train rows; ``"kind": "val"`` rows with AbsRel and
delta1 after per-frame inverse-depth scale/shift alignment, see `metrics.depth`),
``checkpoints/last.pt`` (every few minutes, on SIGTERM / SIGINT and at the end),
``checkpoints/best.pt`` (lowest validation AbsRel, kept for reference) and
``checkpoints/weights.pt`` (`models.depth.save_depth_model` of the final weights, at the end).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from metrics.depth import depth_errors

from .checkpoint_io import dataclass_from_dict, save_state_atomic, start_from
from .data import list_cache, load_cached_clip
from .depth import DepthNet, DepthNetConfig, predict_depth, save_depth_model
from .train_loop import (
    BatchPrefetcher,
    StopFlag,
    TimeBudget,
    TrainLog,
    adamw_with_schedule,
    clipped_step,
    override_field,
)

__all__ = ["DepthTrainConfig", "depth_loss", "augment_batch", "validate_depth", "train", "main"]

log = logging.getLogger(__name__)


@dataclass
class DepthTrainConfig:
    """Everything a depth training run depends on (written to OUT/config.json)."""

    out: str = "runs/depth"
    steps: int = 4000
    batch_size: int = 8
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    min_lr_ratio: float = 0.05
    grad_clip: float = 1.0
    grad_weight: float = 0.5
    grad_scales: int = 4
    trim: float = 0.0  # exact ground truth: trimming (MiDaS, noisy labels) drops the far dome
    mover_weight: float = 1.0
    init_from: str = ""  # weights (`models.depth.save_depth_model`) to fine-tune from
    max_minutes: float = 0.0  # 0: no time limit
    schedule_by_time: bool = False  # with max_minutes: the cosine ends when the time does
    seed: int = 0
    device: str = "cpu"
    threads: int = 1
    cache_dir: str = "cache/geo_train_256x192"
    val_dir: str = "cache/geo_eval_256x192"
    val_clips: int = 4
    val_frames: int = 6  # frames per validation clip (evenly spaced)
    val_every: int = 250
    log_every: int = 20
    checkpoint_minutes: float = 5.0
    rescan_every: int = 100
    data_workers: int = 0  # processes making batches ahead (0: in the training loop)
    frames_per_clip: int = 12  # frames of each training clip kept in memory (evenly spaced)
    flip_prob: float = 0.5
    zoom_prob: float = 0.5
    zoom_min: float = 0.7  # smallest crop side, as a fraction of the image
    jitter: float = 0.2
    noise_sigma: float = 0.01
    model: DepthNetConfig = field(default_factory=DepthNetConfig)


def _config_from_dict(data: dict) -> DepthTrainConfig:
    return dataclass_from_dict(DepthTrainConfig, data, nested={
        "model": lambda d: dataclass_from_dict(DepthNetConfig, d)})


def _gradient_loss(residual: torch.Tensor, valid: torch.Tensor, scales: int) -> torch.Tensor:
    """Multi-scale gradient matching: residual, valid [B, H, W] -> scalar."""
    total = residual.new_zeros(())
    r, v = residual[:, None], valid[:, None].float()  # [B, 1, H, W]
    for k in range(scales):
        if k:
            r = F.avg_pool2d(r * v, 2) / F.avg_pool2d(v, 2).clamp_min(1e-6)
            v = (F.avg_pool2d(v, 2) > 0.99).float()
        gx = (r[..., :, 1:] - r[..., :, :-1]).abs() * v[..., :, 1:] * v[..., :, :-1]
        gy = (r[..., 1:, :] - r[..., :-1, :]).abs() * v[..., 1:, :] * v[..., :-1, :]
        total = total + (gx.sum() + gy.sum()) / v.sum().clamp_min(1.0)
    return total / scales


def depth_loss(pred_log: torch.Tensor, gt_depth: torch.Tensor, trim: float = 0.0,
               grad_weight: float = 0.5, grad_scales: int = 4,
               weight: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Shift-invariant log-depth loss. pred_log [B, H, W] log-depth, gt_depth [B, H, W] metres
    (non-finite or <= 0 = invalid), weight [B, H, W] >= 0 per-pixel weights of the L1 term
    (None: ones; the per-image shift stays the unweighted median) -> {"total", "ssi",
    "grad"} scalars."""
    valid = torch.isfinite(gt_depth) & (gt_depth > 0)
    gt_log = torch.log(torch.where(valid, gt_depth, torch.ones_like(gt_depth)))
    r = pred_log - gt_log  # [B, H, W]
    B = r.shape[0]
    flat, vflat = r.reshape(B, -1), valid.reshape(B, -1)
    big = torch.finfo(r.dtype).max
    med = torch.where(vflat, flat, torch.full_like(flat, float("nan"))).nanmedian(1).values
    med = torch.nan_to_num(med, 0.0)
    r = (r - med.reshape(B, 1, 1).detach()) * valid
    err = r.abs().reshape(B, -1)
    err = torch.where(vflat, err, torch.full_like(err, -big))
    n = vflat.sum(1)  # [B]
    keep = (n.float() * (1 - trim)).long().clamp_min(1)
    top, order = err.sort(1)  # ascending; invalid first (as -big)
    idx = torch.arange(err.shape[1], device=err.device)[None]
    lo = (err.shape[1] - n)[:, None]
    use = ((idx >= lo) & (idx < lo + keep[:, None])).to(r.dtype)
    if weight is not None:
        use = use * weight.reshape(B, -1).to(r.dtype).gather(1, order)
    ssi = (top * use).sum() / use.sum().clamp_min(1e-12)
    grad = _gradient_loss(r, valid, grad_scales)
    return dict(total=ssi + grad_weight * grad, ssi=ssi, grad=grad)


def augment_batch(frames: np.ndarray, depth: np.ndarray, rng: np.random.Generator,
                  cfg: DepthTrainConfig, masks: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """frames [B, H, W, 3] uint8, depth [B, H, W], masks [B, H, W] bool (movers; None: none)
    -> (images [B, 3, H, W] float32 in [0, 1], depth [B, H, W] float32, masks [B, H, W]
    bool), with flips, zoom crops, colour jitter and noise (masks cropped as the depth)."""
    import cv2

    B, H, W = depth.shape
    imgs = np.empty((B, H, W, 3), np.float32)
    deps = np.empty((B, H, W), np.float32)
    moving = np.zeros((B, H, W), bool)
    for b in range(B):
        img = frames[b].astype(np.float32) / 255.0
        d = depth[b].astype(np.float32)
        m = np.zeros((H, W), np.uint8) if masks is None else masks[b].astype(np.uint8)
        if rng.random() < cfg.flip_prob:
            img, d, m = img[:, ::-1], d[:, ::-1], m[:, ::-1]
        if rng.random() < cfg.zoom_prob:
            f = rng.uniform(cfg.zoom_min, 1.0)
            h, w = int(round(H * f)), int(round(W * f))
            y0, x0 = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
            img = cv2.resize(np.ascontiguousarray(img[y0:y0 + h, x0:x0 + w]), (W, H),
                             interpolation=cv2.INTER_LINEAR)
            d = cv2.resize(np.ascontiguousarray(d[y0:y0 + h, x0:x0 + w]), (W, H),
                           interpolation=cv2.INTER_NEAREST)
            m = cv2.resize(np.ascontiguousarray(m[y0:y0 + h, x0:x0 + w]), (W, H),
                           interpolation=cv2.INTER_NEAREST)
        if cfg.jitter > 0:
            j = cfg.jitter
            gray = img.mean(2, keepdims=True)
            sat = 1.0 + rng.uniform(-j, j)
            img = gray + (img - gray) * sat
            mean = img.mean()
            img = (img - mean) * (1.0 + rng.uniform(-j, j)) + mean + 0.5 * rng.uniform(-j, j)
            img = img * (1.0 + rng.uniform(-j, j, size=(1, 1, 3)))
            img = np.clip(img, 0, 1) ** np.exp(rng.uniform(-j, j))
        if cfg.noise_sigma > 0:
            img = img + rng.normal(0, cfg.noise_sigma, img.shape)
        imgs[b] = np.clip(img, 0, 1)
        deps[b] = d
        moving[b] = m > 0
    return np.ascontiguousarray(imgs.transpose(0, 3, 1, 2)), deps, moving


def validate_depth(model: DepthNet, clips: list[dict], frames: int) -> dict[str, float]:
    """Mean AbsRel / delta1 (per-frame inverse-depth scale/shift alignment) on `frames` evenly
    spaced frames of each clip."""
    was = model.training
    model.eval()
    rows = []
    for clip in clips:
        idx = np.linspace(0, len(clip["frames"]) - 1, frames).round().astype(int)
        pred = predict_depth(clip["frames"][idx], model)
        rows.append(depth_errors(pred, clip["depth"][idx].astype(np.float32)))
    model.train(was)
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def _save(path: Path, model, optimizer, scheduler, step: int, rng, cfg, best: float) -> None:
    save_state_atomic(path, dict(
        config=asdict(model.config), train_config=asdict(cfg), model=model.state_dict(),
        optimizer=optimizer.state_dict(), scheduler=scheduler.state_dict(), step=step,
        best_abs_rel=best, numpy_rng=rng.bit_generator.state, torch_rng=torch.get_rng_state()))


def _load_train_clip(path: Path, keep: int) -> dict[str, np.ndarray]:
    clip = load_cached_clip(path)
    idx = np.linspace(0, len(clip["frames"]) - 1, keep).round().astype(int)
    return dict(frames=clip["frames"][idx], depth=clip["depth"][idx],
                masks=clip["masks"][idx].astype(bool))


class _DepthBatches:
    """One augmented batch a call: (images, depth, mover masks, clips listed), from random
    frames of random cached clips, loaded on first use (`frames_per_clip` of each); the
    cache is re-listed every `rescan_every` calls, as a generator may be adding clips."""

    def __init__(self, cfg: DepthTrainConfig) -> None:
        self.cfg = cfg
        self.loaded: dict[Path, dict[str, np.ndarray]] = {}
        self.paths: list[Path] = []
        self.calls = 0

    def __call__(self, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        cfg = self.cfg
        if not self.paths or self.calls % cfg.rescan_every == 0:
            self.paths = [p for p in list_cache(cfg.cache_dir) if p.exists()]
            if not self.paths:
                raise FileNotFoundError(f"no cached clips in {cfg.cache_dir}")
        self.calls += 1
        frames, depths, masks = [], [], []
        for _ in range(cfg.batch_size):
            path = self.paths[int(rng.integers(len(self.paths)))]
            if path not in self.loaded:
                self.loaded[path] = _load_train_clip(path, cfg.frames_per_clip)
            clip = self.loaded[path]
            t = int(rng.integers(len(clip["frames"])))
            frames.append(clip["frames"][t])
            depths.append(clip["depth"][t])
            masks.append(clip["masks"][t])
        imgs, deps, moving = augment_batch(np.stack(frames), np.stack(depths), rng, cfg,
                                           np.stack(masks))
        return imgs, deps, moving, len(self.paths)


def train(cfg: DepthTrainConfig, resume: bool = False) -> Path:
    """Run (or continue, with resume) training; returns the path of the final weights."""
    out = Path(cfg.out)
    ckpt_path = out / "checkpoints" / "last.pt"
    best_path = out / "checkpoints" / "best.pt"
    state = None
    if resume and ckpt_path.exists():
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        log.info("resuming from %s at step %d", ckpt_path, state["step"])
    torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=2))
    torch.manual_seed(cfg.seed)
    model = DepthNet(cfg.model).to(device)
    budget = TimeBudget(cfg.max_minutes, cfg.schedule_by_time)
    optimizer, scheduler = adamw_with_schedule(model, cfg, budget)
    rng = np.random.default_rng(cfg.seed)
    step, best = 0, math.inf
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step, best = int(state["step"]), float(state["best_abs_rel"])
        rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])
    elif cfg.init_from:
        from .depth import load_depth_model

        start_from(model, load_depth_model(cfg.init_from), cfg.init_from)
        log.info("fine-tuning from %s", cfg.init_from)
    val_clips = [load_cached_clip(p) for p in list_cache(cfg.val_dir)[:cfg.val_clips]]
    stop = StopFlag()
    last_ckpt, t_start = time.time(), time.time()
    logf = (out / "log.jsonl").open("a")
    model.train()
    bar = tqdm(total=cfg.steps, initial=step, desc="train depth", mininterval=30)
    train_log = TrainLog(logf)
    batches = _DepthBatches(cfg)
    prefetch = (BatchPrefetcher(batches, cfg.data_workers, cfg.seed + step)
                if cfg.data_workers > 0 else None)
    while step < cfg.steps and not stop.requested and budget.left():
        t0 = time.time()
        imgs, deps, moving, num_clips = prefetch.next() if prefetch else batches(rng)
        pred = model(torch.from_numpy(imgs).to(device))
        weight = None
        if cfg.mover_weight != 1.0:
            weight = torch.from_numpy(1.0 + (cfg.mover_weight - 1.0) * moving.astype(np.float32))
            weight = weight.to(device)
        losses = depth_loss(pred, torch.from_numpy(deps).to(device), cfg.trim, cfg.grad_weight,
                            cfg.grad_scales, weight)
        grad_norm = clipped_step(model, optimizer, losses["total"], cfg.grad_clip)
        scheduler.step()
        step += 1
        bar.update(1)
        train_log.add(losses, time.time() - t0)
        if step % cfg.log_every == 0:
            train_log.write(step=step, lr=scheduler.get_last_lr()[0], grad_norm=grad_norm,
                            clips=num_clips, wall_s=time.time() - t_start)
        if val_clips and (step % cfg.val_every == 0 or step == cfg.steps):
            t_val = time.time()
            scores = validate_depth(model, val_clips, cfg.val_frames)
            logf.write(json.dumps(dict(kind="val", step=step, val_s=time.time() - t_val,
                                       wall_s=time.time() - t_start, **scores)) + "\n")
            logf.flush()
            log.info("val step %d: %s", step, {k: round(v, 4) for k, v in scores.items()})
            if scores["abs_rel"] < best:
                best = scores["abs_rel"]
                _save(best_path, model, optimizer, scheduler, step, rng, cfg, best)
        if time.time() - last_ckpt > cfg.checkpoint_minutes * 60:
            _save(ckpt_path, model, optimizer, scheduler, step, rng, cfg, best)
            last_ckpt = time.time()
    bar.close()
    if prefetch:
        prefetch.close()
    _save(ckpt_path, model, optimizer, scheduler, step, rng, cfg, best)
    # The final (end of the cosine schedule) weights, not best.pt: a few validation clips are
    # too noisy to select on (depth_v1: best.pt at step 2000 was worse on all 24 eval clips).
    weights = out / "checkpoints" / "weights.pt"
    save_depth_model(model, weights, step=step, best_abs_rel=best)
    logf.close()
    log.info("stopped at step %d; weights %s", step, weights)
    return weights


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description="Train the built-in depth network.")
    parser.add_argument("--out", required=True)
    parser.add_argument("--steps", type=int)
    parser.add_argument("--device", choices=("cpu", "cuda"))
    parser.add_argument("--threads", type=int)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--init-from", help="fine-tune from these weights (a new run)")
    parser.add_argument("--mover-weight", type=float, help="L1 weight of mover pixels")
    parser.add_argument("--lr", type=float)
    parser.add_argument("--warmup-steps", type=int)
    parser.add_argument("--max-minutes", type=float, help="stop after this much wall time")
    parser.add_argument("--schedule-by-time", action="store_true",
                        help="with --max-minutes: the learning-rate cosine follows the time")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override any DepthTrainConfig field (batch_size=16)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    stored = Path(args.out) / "config.json"
    cfg = (_config_from_dict(json.loads(stored.read_text())) if args.resume and stored.exists()
           else DepthTrainConfig())
    overrides = {k: v for k, v in (("steps", args.steps), ("device", args.device),
                                   ("threads", args.threads), ("init_from", args.init_from),
                                   ("mover_weight", args.mover_weight), ("lr", args.lr),
                                   ("warmup_steps", args.warmup_steps),
                                   ("max_minutes", args.max_minutes),
                                   ("schedule_by_time", args.schedule_by_time or None))
                 if v is not None}
    cfg = replace(cfg, out=args.out, **overrides)
    for item in args.set:
        cfg = override_field(cfg, item)
    train(cfg, resume=args.resume)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
