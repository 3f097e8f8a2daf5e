"""Depth quality of the built-in depth network on evaluation clips, per frame and consistent.

    python benchmarks/depth_quality.py [--checkpoint models/checkpoints/depth.pt]
        [--cache cache/geo_eval_256x192] [--clips 24] [--json benchmarks/results/depth_quality.json]

The checkpoint is exported to ONNX in a temporary folder (`models.depth.onnx_parts`, with a
manifest as `export.to_onnx` writes) and run through `runtime.depth.BuiltinDepth` at one
thread, as the product runs it (``--model-dir`` uses an existing exported folder instead).
Methods on every frame of each evaluation clip (never trained on):

- ``builtin``: per-frame predictions;
- ``builtin + consistent``: `runtime.depth_consistency.consistent_video_depth` on them,
  through the clip's ground-truth static tracks (an upper bound for what the tracker's
  tracks and dynamic labels give);
- ``constant`` and ``planar prior`` (inverse depth linear in the image row, a ground plane
  seen from a level camera): trivial baselines.

Metrics (`metrics.depth`): AbsRel and delta < 1.25 after per-frame least-squares scale and
shift alignment in inverse depth ("per-frame"), and after ONE scale for the whole clip
(median of gt / prediction over all its frames; "per-video"), which counts flicker, on all
pixels and on the static pixels only (ground-truth mover masks: what SfM and fusion use).
"Movers" (`metrics.depth.transferred_errors`): the per-frame alignment fitted on the static
pixels only and scored on the mover pixels (frames with at least 20 of each), as the fusion
aligns its depth to the static SfM points and converts the movers' depth with that fit;
log bias = the median log(aligned / gt) there (> 0: movers put too far).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import BenchmarkError, format_table, run_info, write_json  # noqa: E402
from metrics.depth import (  # noqa: E402
    abs_rel,
    align_prediction,
    delta1,
    depth_errors,
    transferred_errors,
)

ROOT = Path(__file__).resolve().parents[1]
METHODS = ("builtin", "builtin + consistent", "constant", "planar prior")
SCORES = ("abs_rel", "delta1", "video_abs_rel", "video_delta1", "static_video_abs_rel",
          "static_video_delta1", "mover_abs_rel", "mover_delta1", "mover_log_bias")


def export_depth(checkpoint: Path, folder: Path) -> None:
    """Write folder/depth.onnx and folder/manifest.json for the depth checkpoint."""
    import torch

    from models.depth import onnx_parts

    (part,) = onnx_parts(checkpoint)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(part.module, part.example_inputs, str(folder / "depth.onnx"),
                          input_names=part.input_names, output_names=part.output_names,
                          dynamic_axes=part.dynamic_axes, dynamo=False, opset_version=17)
    entry = dict(file="depth.onnx", sha256="", inputs=part.input_names,
                 outputs=part.output_names, meta=part.meta)
    (folder / "manifest.json").write_text(json.dumps(dict(format=1, models={"depth": entry})))


def video_errors(pred: np.ndarray, gt: np.ndarray,
                 valid: np.ndarray | None = None) -> dict[str, float]:
    """AbsRel / delta1 after one median scale for the whole clip (fitted and scored on valid
    pixels); pred, gt, valid [T, H, W]."""
    ok = np.isfinite(gt) & (gt > 0)
    if valid is not None:
        ok &= valid
    aligned = align_prediction(pred, gt, ok, align="scale")
    return {"abs_rel": abs_rel(aligned, gt, ok), "delta1": delta1(aligned, gt, ok)}


def evaluate_clip(clip: dict, provider) -> tuple[dict[str, dict], list[float]]:
    """Scores of every method on one clip, and the provider's seconds per frame."""
    from runtime.depth_consistency import consistent_video_depth

    frames, gt = clip["frames"], clip["depth"].astype(np.float64)
    T, H, W = gt.shape
    times, preds = [], []
    for frame in frames:
        t0 = time.perf_counter()
        preds.append(provider.predict(frame))
        times.append(time.perf_counter() - t0)
    builtin = np.stack(preds).astype(np.float64)
    consistent = consistent_video_depth(builtin, clip["tracks"], clip["visible"],
                                        1.0 - clip["dynamic"].astype(float), space="depth")
    rows = np.arange(H, dtype=np.float64)[:, None] * np.ones((1, W))
    planar = np.broadcast_to(1.0 / (rows + 0.1 * H), (T, H, W))  # depth of a plane: 1 / row
    constant = np.ones((T, H, W))
    movers = clip["masks"].astype(bool)
    out = {}
    for name, pred in zip(METHODS, (builtin, consistent, constant, planar), strict=True):
        per_frame = depth_errors(pred, gt)
        per_video = video_errors(pred, gt)
        static = video_errors(pred, gt, ~movers)
        moving = transferred_errors(pred, gt, ~movers, movers)
        out[name] = {"abs_rel": per_frame["abs_rel"], "delta1": per_frame["delta1"],
                     "video_abs_rel": per_video["abs_rel"], "video_delta1": per_video["delta1"],
                     "static_video_abs_rel": static["abs_rel"],
                     "static_video_delta1": static["delta1"],
                     "mover_abs_rel": moving["abs_rel"], "mover_delta1": moving["delta1"],
                     "mover_log_bias": moving["log_bias"], "mover_frames": moving["frames"]}
    return out, times


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=str(ROOT / "models/checkpoints/depth.pt"))
    parser.add_argument("--model-dir", help="exported folder with manifest.json and depth.onnx")
    parser.add_argument("--cache", default=str(ROOT / "cache/geo_eval_256x192"))
    parser.add_argument("--clips", type=int, default=24)
    parser.add_argument("--json", default=str(ROOT / "benchmarks/results/depth_quality.json"))
    args = parser.parse_args(argv)
    try:
        from models.data import list_cache, load_cached_clip
        from runtime.depth import BuiltinDepth

        paths = list_cache(args.cache)[:args.clips]
        if not paths:
            raise BenchmarkError(f"no cached clips in {args.cache}")
        with tempfile.TemporaryDirectory() as tmp:
            model_dir = Path(args.model_dir) if args.model_dir else Path(tmp)
            if not args.model_dir:
                if not Path(args.checkpoint).is_file():
                    raise BenchmarkError(f"checkpoint {args.checkpoint} does not exist")
                export_depth(Path(args.checkpoint), model_dir)
            provider = BuiltinDepth(model_dir, threads=1)
            per_clip, times = [], []
            for path in tqdm(paths, desc="clips"):
                clip = load_cached_clip(path)
                scores, t = evaluate_clip(clip, provider)
                per_clip.append(dict(seed=int(clip["seed"]), **scores))
                times += t
    except BenchmarkError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    rows = []
    for name in METHODS:
        row = {"method": name}
        for key in SCORES:  # the mover scores over the clips with movers (NaN elsewhere)
            values = [c[name][key] for c in per_clip if np.isfinite(c[name][key])]
            row[key] = float(np.mean(values)) if values else float("nan")
        row["clips_with_movers"] = sum(c[name]["mover_frames"] > 0 for c in per_clip)
        rows.append(row)
    ms = 1000 * float(np.median(times[1:] if len(times) > 1 else times))
    columns = [("method", "method", ""), ("abs_rel", "AbsRel (per-frame)", ".3f"),
               ("delta1", "delta1 (per-frame)", ".3f"), ("video_abs_rel", "AbsRel (per-video)",
                                                         ".3f"),
               ("video_delta1", "delta1 (per-video)", ".3f"),
               ("static_video_abs_rel", "AbsRel (per-video, static px)", ".3f"),
               ("static_video_delta1", "delta1 (per-video, static px)", ".3f"),
               ("mover_abs_rel", "AbsRel (movers, static fit)", ".3f"),
               ("mover_delta1", "delta1 (movers)", ".3f"),
               ("mover_log_bias", "log bias (movers)", "+.2f")]
    print(f"{len(per_clip)} clips x {clip['frames'].shape[0]} frames "
          f"({clip['frames'].shape[2]}x{clip['frames'].shape[1]}); built-in ONNX at 1 thread: "
          f"{ms:.1f} ms/frame (median, incl. resize and conversion)")
    print(format_table(rows, columns))
    write_json(args.json, dict(run=run_info(), checkpoint=args.checkpoint, clips=len(per_clip),
                               ms_per_frame_1thread=ms, methods=rows, per_clip=per_clip))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
