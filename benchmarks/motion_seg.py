"""Motion segmentation benchmark: the DATAP ablation of dynamic-track prediction, side by side.

    python -m benchmarks.motion_seg [--clips 24] [--queries 256] [--threads 1]
        [--checkpoint models/checkpoints/segmentation.pt]
        [--depth-checkpoint models/checkpoints/depth.pt] [--no-real]

Variants (each on the same tracker outputs; the tracker runs once per clip, cached under
``runs/motion_seg_cache/``):

- (a) ``tracker``: the tracker's own dynamic probability, through a logistic calibration
  fitted on training clips (raw, it rarely exceeds 0.5);
- (b) ``head_no_depth``: + the segmentation head without depth channels, fused;
- (c) ``head_frame_depth``: + per-frame depth (the built-in network, each frame alone);
- (d) ``head_consistent_depth``: + consistent video depth
  (`runtime.depth_consistency.consistent_video_depth`, static weight = 1 - tracker prob);
- ``head_only_consistent``: (d)'s head alone (logit > 0), no fusion with the tracker;
- ``epipolar``: `runtime.motion_classical` (USAC MAGSAC F per frame pair, median Sampson
  residual), its threshold chosen for the best F1 on the same training clips as the fusion.

Without a built-in depth checkpoint, (c) and (d) fall back to the generator's depth corrupted
like a monocular network (`models.train_seg.corrupt_depth`; recorded as ``depth_source``)
on the generated clips, and are not run on the real clips.

Data: the generated evaluation clips of ``cache/geo_eval_256x192`` (labels: the generator's
per-track dynamic flag; micro-averaged over all tracks of all clips); DAVIS
(``../shared/data/real/davis``, label = inside the main-object mask at the query frame, a
3 px band around the mask boundary not scored; precision of predicted-dynamic tracks is
the meaningful number as secondary movers are not masked); static-camera clips
(``../shared/data/real/static_camera``: labels from median-background subtraction, which
is reliable because the camera does not move: "moving" = inside the eroded foreground at
the query frame, "background" = outside the foreground dilated by 10 px; reported: the
rate of moving tracks called dynamic and of background tracks called static).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.common import (
    foreground_mask,
    format_table,
    run_info,
    still_camera_regions,
    write_json,
)
from metrics import binary_scores

log = logging.getLogger(__name__)

REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
CACHE = Path("runs/motion_seg_cache")
VARIANTS = ("tracker", "head_no_depth", "head_frame_depth", "head_consistent_depth",
            "head_only_consistent", "epipolar")


def _scores(pred: np.ndarray, gt: np.ndarray) -> dict:
    s = binary_scores(pred.astype(bool), gt.astype(bool))
    return dict(precision=s.precision, recall=s.recall, f1=s.f1, iou=s.iou, tracks=int(gt.size),
                dynamic_gt=int(gt.sum()), dynamic_pred=int(pred.sum()))


def _best_threshold(scores: np.ndarray, gt: np.ndarray) -> float:
    """The threshold on scores with the best F1 on (scores, gt)."""
    scores = np.nan_to_num(scores, nan=0.0)
    best, best_f1 = 1.0, -1.0
    for th in np.quantile(scores, np.linspace(0.3, 0.99, 70)):
        f1 = binary_scores(scores > th, gt).f1
        if f1 > best_f1:
            best, best_f1 = float(th), f1
    return best


class Predictors:
    """The head (torch, with the runtime's windows and fusion rule) and the depth sources."""

    def __init__(self, checkpoint: str, depth_checkpoint: str, threads: int) -> None:
        import torch

        from models.segmentation import load_segmenter

        torch.set_num_threads(threads)
        self.torch = torch
        self.model = load_segmenter(checkpoint) if checkpoint else None  # None: tracks only
        self.fusion = self.model.config.fusion if self.model is not None else {}
        self.threads = threads
        self.depth_model = None
        if Path(depth_checkpoint).is_file():
            from models.depth import load_depth_model

            self.depth_model = load_depth_model(depth_checkpoint)
        self.depth_source = "builtin" if self.depth_model is not None else "gt_corrupt"

    def head(self, tracks, visible, depth_at_tracks, size) -> np.ndarray:
        """Head logits [N] over windows (`runtime.segmentation.head_logits`)."""
        from runtime.segmentation import head_logits

        def run(f, v):
            with self.torch.inference_mode():
                return self.model(self.torch.from_numpy(f), self.torch.from_numpy(v)).numpy()

        cfg = self.model.config
        return head_logits(run, tracks, visible, depth_at_tracks, size, window=cfg.window,
                           stride=cfg.window_stride)

    def frame_depth(self, frames: np.ndarray) -> np.ndarray | None:
        """Per-frame depth [T, H, W] of the built-in network (None without a checkpoint)."""
        if self.depth_model is None:
            return None
        from models.depth import predict_depth

        return predict_depth(frames, self.depth_model)


def _variants(pred: Predictors, tr: dict, size, depth_frame, depth_consistent,
              epi_threshold: float) -> dict[str, np.ndarray]:
    """Boolean predictions [n] of every variant on one clip's tracker outputs."""
    from runtime.motion_classical import epipolar_dynamic_scores
    from runtime.seg_features import sample_depth
    from runtime.segmentation import DYNAMIC_THRESHOLD, fuse_dynamic

    tracks, visible, p_tr = tr["tracks"], tr["visible"], tr["dynamic_prob"]
    out = {"tracker": fuse_dynamic(None, p_tr, pred.fusion["tracker_only"]) > DYNAMIC_THRESHOLD}
    h = pred.head(tracks, visible, None, size)
    out["head_no_depth"] = fuse_dynamic(h, p_tr, pred.fusion["no_depth"]) > DYNAMIC_THRESHOLD
    if depth_frame is not None:
        h = pred.head(tracks, visible, sample_depth(depth_frame, tracks), size)
        out["head_frame_depth"] = fuse_dynamic(h, p_tr, pred.fusion["depth"]) > DYNAMIC_THRESHOLD
        h = pred.head(tracks, visible, sample_depth(depth_consistent, tracks), size)
        out["head_consistent_depth"] = (fuse_dynamic(h, p_tr, pred.fusion["depth"])
                                        > DYNAMIC_THRESHOLD)
        out["head_only_consistent"] = h > 0
    scores = epipolar_dynamic_scores(tracks, visible, size)
    out["epipolar"] = np.nan_to_num(scores, nan=0.0) > epi_threshold
    return out


def _consistent(depth_frame: np.ndarray, tr: dict, space: str) -> np.ndarray:
    from runtime.depth_consistency import consistent_video_depth

    d = depth_frame if space == "depth" else 1.0 / np.maximum(depth_frame, 1e-6)
    return consistent_video_depth(d, tr["tracks"], tr["visible"],
                                  static_weight=1.0 - tr["dynamic_prob"], space=space)


def _generated(pred: Predictors, n_clips: int, queries: int, epi_threshold: float) -> dict:
    from models.data import list_cache, load_cached_clip
    from models.train_seg import corrupt_depth, tracker_outputs

    paths = list_cache("cache/geo_eval_256x192")[:n_clips]
    preds = {k: [] for k in VARIANTS}
    gts, per_clip = [], []
    for i, path in enumerate(paths):
        tr = tracker_outputs(path, queries, threads=pred.threads)
        clip = load_cached_clip(path)
        H, W = clip["frames"].shape[1:3]
        if pred.depth_source == "builtin":
            depth = pred.frame_depth(clip["frames"])
            cons = _consistent(depth, tr, "depth")
        else:
            depth = corrupt_depth(clip["depth"], np.random.default_rng(900 + i), per_frame=0.15)
            cons = _consistent(depth, tr, "inverse_depth")
        out = _variants(pred, tr, (W, H), depth, cons, epi_threshold)
        for k, v in out.items():
            preds[k].append(v)
        gts.append(tr["dynamic_gt"])
        per_clip.append(dict(clip=path.stem, **{k: binary_scores(v, tr["dynamic_gt"]).f1
                                                 for k, v in out.items()}))
        log.info("%s %s", path.stem, {k: round(v, 3) for k, v in per_clip[-1].items()
                                      if k != "clip"})
    gt = np.concatenate(gts)
    return dict(clips=len(paths), per_clip_f1=per_clip,
                variants={k: _scores(np.concatenate(v), gt) for k, v in preds.items() if v})


def _calibrate_epipolar(pred: Predictors, queries: int, n_clips: int = 16) -> float:
    """Best-F1 epipolar threshold on the training clips held out for the fusion fit."""
    from models.data import list_cache
    from models.train_seg import tracker_outputs
    from runtime.motion_classical import epipolar_dynamic_scores

    scores, gts = [], []
    for path in list_cache("cache/geo_train_256x192")[-n_clips:]:
        tr = tracker_outputs(path, queries, threads=pred.threads)
        scores.append(epipolar_dynamic_scores(tr["tracks"], tr["visible"], (256, 192)))
        gts.append(tr["dynamic_gt"])
    return _best_threshold(np.concatenate(scores), np.concatenate(gts))


def _read_video(path: Path, start: int, count: int, step: int, scale: float) -> np.ndarray:
    """Frames [count, H, W, 3] uint8 RGB: every step-th frame from start, resized by scale."""
    cap = cv2.VideoCapture(str(path))
    frames, index = [], 0
    while len(frames) < count:
        ok, frame = cap.read()
        if not ok:
            break
        if index >= start and (index - start) % step == 0:
            frame = cv2.resize(frame, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        index += 1
    cap.release()
    return np.stack(frames)


def _grid_queries(mask: np.ndarray, n_grid: tuple[int, int], n_inside: int,
                  rng: np.random.Generator) -> np.ndarray:
    """Queries [n, 3] (t=0, x, y): a regular grid plus n_inside points inside mask [H, W]."""
    H, W = mask.shape
    xs = np.linspace(8, W - 9, n_grid[0])
    ys = np.linspace(8, H - 9, n_grid[1])
    grid = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    yy, xx = np.nonzero(mask)
    if yy.size:
        pick = rng.choice(yy.size, size=min(n_inside, yy.size), replace=False)
        grid = np.concatenate([grid, np.stack([xx[pick], yy[pick]], 1).astype(np.float64)])
    return np.concatenate([np.zeros((len(grid), 1)), grid], 1).astype(np.float32)


def _real_tracks(name: str, frames: np.ndarray, queries: np.ndarray, threads: int) -> dict:
    """Tracker outputs on a real clip (cached under CACHE, per checkpoint)."""
    from models.predictor import checkpoint_tag

    path = CACHE / f"{name}_{len(frames)}f_{len(queries)}q_{checkpoint_tag()}.npz"
    if path.exists():
        with np.load(path) as data:
            return {k: data[k] for k in data.files}
    from models.predictor import predict_tracks

    result = predict_tracks(frames, queries, num_threads=threads)
    out = dict(tracks=result.tracks.astype(np.float32), visible=result.visible.astype(bool),
               dynamic_prob=result.dynamic.astype(np.float32), queries=queries)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **out)
    return out


def _real_clip_predictions(pred: Predictors, name: str, frames: np.ndarray, queries: np.ndarray,
                           epi_threshold: float) -> tuple[dict, dict]:
    tr = _real_tracks(name, frames, queries, pred.threads)
    if pred.model is None:  # --prepare: tracker outputs only
        return {}, tr
    H, W = frames.shape[1:3]
    depth = pred.frame_depth(frames)
    cons = _consistent(depth, tr, "depth") if depth is not None else None
    return _variants(pred, tr, (W, H), depth, cons, epi_threshold), tr


def _davis(pred: Predictors, epi_threshold: float, max_frames: int = 48) -> dict:
    root = REAL / "davis"
    rows = {}
    for seq in sorted(p.name for p in root.iterdir() if (p / "frames").is_dir()):
        names = sorted((root / seq / "frames").glob("*.jpg"))[:max_frames]
        frames = np.stack([cv2.cvtColor(cv2.resize(cv2.imread(str(p)), (427, 240),
                                                   interpolation=cv2.INTER_AREA),
                                        cv2.COLOR_BGR2RGB) for p in names])
        mask0 = cv2.imread(str(root / seq / "masks" / names[0].with_suffix(".png").name), 0)
        mask0 = cv2.resize(mask0, (427, 240), interpolation=cv2.INTER_NEAREST) > 127
        inner = cv2.erode(mask0.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        outer = cv2.dilate(mask0.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
        queries = _grid_queries(inner, (20, 12), 64, np.random.default_rng(0))
        out, tr = _real_clip_predictions(pred, f"davis_{seq}", frames, queries, epi_threshold)
        q = np.round(queries[:, 1:]).astype(int)
        label = inner[q[:, 1], q[:, 0]]
        scored = label | ~outer[q[:, 1], q[:, 0]]
        if not out:
            continue
        rows[seq] = {k: _scores(v[scored], label[scored]) for k, v in out.items()}
        log.info("davis %s %s", seq, {k: round(v["f1"], 3) for k, v in rows[seq].items()})
    return rows


STATIC_CLIPS = {"vtest.avi": 0.5, "box.mp4": 0.5, "cup.mp4": 0.5}


def _static_camera(pred: Predictors, epi_threshold: float, count: int = 40, step: int = 2) -> dict:
    root = REAL / "static_camera"
    rows = {}
    for name, scale in STATIC_CLIPS.items():
        if not (root / name).exists():
            continue
        overview = _read_video(root / name, 0, 10 ** 6, 5, scale)  # every 5th frame
        background = np.median(overview, axis=0).astype(np.float32)
        areas = [foreground_mask(f, background).mean() for f in overview]
        start = int(np.argmax(areas)) * 5  # the busiest moment of the video
        start = max(0, min(start, len(overview) * 5 - count * step - 1))
        frames = _read_video(root / name, start, count, step, scale)
        inner, outer = still_camera_regions(foreground_mask(frames[0], background))
        queries = _grid_queries(inner, (20, 15), 64, np.random.default_rng(0))
        out, _ = _real_clip_predictions(pred, f"static_{Path(name).stem}_{start}", frames,
                                        queries, epi_threshold)
        if not out:
            continue
        q = np.round(queries[:, 1:]).astype(int)
        moving, bg = inner[q[:, 1], q[:, 0]], ~outer[q[:, 1], q[:, 0]]
        rows[name] = {k: dict(moving_called_dynamic=float(v[moving].mean()) if moving.any()
                              else float("nan"),
                              background_called_static=float((~v[bg]).mean()),
                              moving_tracks=int(moving.sum()), background_tracks=int(bg.sum()),
                              start_frame=start)
                      for k, v in out.items()}
        log.info("static %s %s", name, rows[name]["head_no_depth"])
    return rows


def main(argv: list[str] | None = None) -> int:
    """CLI (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=24)
    parser.add_argument("--queries", type=int, default=256)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--checkpoint", default="models/checkpoints/segmentation.pt")
    parser.add_argument("--depth-checkpoint", default="models/checkpoints/depth.pt")
    parser.add_argument("--no-real", action="store_true", help="skip DAVIS and static_camera")
    parser.add_argument("--out", default="benchmarks/results/motion_seg.json")
    parser.add_argument("--prepare", action="store_true",
                        help="only run (and cache) the tracker on the real clips")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    t0 = time.time()
    if args.prepare:
        pred = Predictors("", args.depth_checkpoint, args.threads)
        _davis(pred, 0.0)
        _static_camera(pred, 0.0)
        return 0
    pred = Predictors(args.checkpoint, args.depth_checkpoint, args.threads)
    epi_threshold = _calibrate_epipolar(pred, args.queries)
    gen = _generated(pred, args.clips, args.queries, epi_threshold)
    result = dict(run=run_info(), checkpoint=args.checkpoint, depth_source=pred.depth_source,
                  fusion=pred.fusion, epipolar_threshold_px=epi_threshold, generated=gen)
    cols = [("variant", "variant", "s"), ("precision", "P", ".3f"), ("recall", "R", ".3f"),
            ("f1", "F1", ".3f"), ("iou", "IoU", ".3f")]
    print(f"\nGenerated eval clips: {gen['clips']} clips, {args.queries} tracker queries each, "
          f"depth for (c)/(d): {pred.depth_source}")
    print(format_table([dict(variant=k, **v) for k, v in gen["variants"].items()], cols))
    if not args.no_real:
        result["davis"] = _davis(pred, epi_threshold)
        for seq, rows in result["davis"].items():
            print(f"\nDAVIS {seq} (label: main-object mask at frame 0)")
            print(format_table([dict(variant=k, **v) for k, v in rows.items()], cols))
        result["static_camera"] = _static_camera(pred, epi_threshold)
        scols = [("variant", "variant", "s"), ("moving_called_dynamic", "moving->dyn", ".3f"),
                 ("background_called_static", "bg->static", ".3f")]
        for name, rows in result["static_camera"].items():
            print(f"\nstatic camera {name}")
            print(format_table([dict(variant=k, **v) for k, v in rows.items()], scols))
    result["seconds"] = time.time() - t0
    write_json(args.out, result)
    print(f"\nwrote {args.out} ({result['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
