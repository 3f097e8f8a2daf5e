"""Runtime speed: the tracker on onnxruntime (the shipped `runtime/assets`) against PyTorch
eager on the same weights, per window and per encoded frame.

    python benchmarks/runtime_speed.py [--checkpoint CKPT] [--models DIR] [--threads 1 2]
        [--repeats 7] [--tracks 1024] [--json benchmarks/results/runtime_speed.json]

One window is S = 8 frames (the model's window) of a generated evaluation clip at the
model input (256x192) with 1,024 tracks, fed exactly as `runtime.windows.track_video`
feeds it (LK-seeded positions, query features sampled at the query frames); the encoder
runs the window's frames in one batch of 8 and is reported per frame. Both backends take
the same numpy inputs through the `TrackerBackend` methods (`models.predictor.TorchBackend`,
`runtime.sessions.OnnxTracker`), their calls alternate (so a busy shared machine slows both
alike) and the table gives the median and the fastest of the repeats, plus the largest
|onnx - torch| of the outputs.

With --pipeline-clips N, datap-run (default settings, a child process, its own peak
RSS from os.wait4) and COLMAP's global mapper (pycolmap; features, matching and mapping)
run on the same N generated 48-frame 320x240 clips; --memory-video adds one long video
(the issue's 1,000 frames of 640x480) for the peak memory.

    python benchmarks/runtime_speed.py --skip-tracker --pipeline-clips 4 \
        --memory-video long.mp4 --json benchmarks/results/runtime_pipeline.json
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.common import format_table, run_info, write_json  # noqa: E402

COLUMNS = [("part", "part", ""), ("threads", "threads", ""), ("shape", "input", ""),
           ("torch_ms", "torch eager ms (median)", ".1f"), ("torch_min_ms", "torch min", ".1f"),
           ("onnx_ms", "onnxruntime ms (median)", ".1f"), ("onnx_min_ms", "onnx min", ".1f"),
           ("speedup", "torch / onnx", ".2f"), ("max_diff", "max |onnx - torch|", ".1e")]


def window_inputs(backend, num_tracks: int, seed: int) -> dict[str, np.ndarray]:
    """Frames and one window's step inputs from generated clip `seed` at backend.input_size,
    as `runtime.windows.track_video` builds them (query features through backend)."""
    import synth
    from runtime.windows import lk_seed, to_gray

    S = backend.window
    clip = synth.generate_clip(seed, num_frames=S, image_size=tuple(backend.input_size),
                               num_tracks=num_tracks, dynamic_query_fraction=0.3)
    frames = clip.frames.astype(np.float32).transpose(0, 3, 1, 2) / 255.0  # [S, 3, H, W]
    fmaps = backend.encode(frames)  # [S, C, h, w]
    qt = clip.query_frame.astype(np.int64)  # [N]
    qxy = clip.tracks[np.arange(qt.size), qt].astype(np.float32)  # [N, 2]
    coords = np.repeat(qxy[None], S, axis=0)  # [S, N, 2]
    lk_seed(to_gray(clip.frames), coords, qt, 0, S)
    return dict(frames=frames, fmaps=fmaps, query_feat=backend.query_features(fmaps, qt, qxy),
                query_xy=qxy, query_t=qt, coords=coords, vis=np.ones((S, qt.size), np.float32),
                dyn=np.full(qt.size, 0.5, np.float32))


def time_pair(calls: dict[str, Callable[[], object]], repeats: int) -> dict[str, list[float]]:
    """Seconds of each call over `repeats` rounds after one warm-up, calls alternating."""
    for call in calls.values():
        call()
    times: dict[str, list[float]] = {name: [] for name in calls}
    for _ in range(repeats):
        for name, call in calls.items():
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    return times


def _max_diff(a, b) -> float:
    """Largest absolute difference over matching arrays (tuples compared element-wise)."""
    a = a if isinstance(a, tuple | list) else (a,)
    b = b if isinstance(b, tuple | list) else (b,)
    return max(float(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)).max())
               for x, y in zip(a, b, strict=True))


def tracker_rows(checkpoint: Path, model_dir: Path | None, threads: int, repeats: int,
                 num_tracks: int, seed: int) -> list[dict]:
    """Encoder (per frame) and window rows for one thread count."""
    import torch

    from models.predictor import TorchBackend, load_tracker
    from runtime.sessions import OnnxTracker

    torch.set_num_threads(threads)
    onnx = OnnxTracker(model_dir, threads=threads)
    ref = TorchBackend(load_tracker(checkpoint), onnx.input_size, encode_batch=onnx.window)
    x = window_inputs(ref, num_tracks, seed)
    S, N = x["coords"].shape[:2]
    step_args = [x[k] for k in ("fmaps", "query_feat", "query_xy", "query_t", "coords", "vis",
                                "dyn")]
    rows = []
    W, H = onnx.input_size
    for part, calls, per in (
            ("encoder (per frame)", dict(torch=lambda: ref.encode(x["frames"]),
                                         onnx=lambda: onnx.encode(x["frames"])), S),
            (f"window step (K={onnx.iterations})", dict(torch=lambda: ref.step(*step_args),
                                                        onnx=lambda: onnx.step(*step_args)), 1)):
        t = time_pair(calls, repeats)
        diff = _max_diff(calls["onnx"](), calls["torch"]())
        med = {k: 1e3 * float(np.median(v)) / per for k, v in t.items()}
        low = {k: 1e3 * float(np.min(v)) / per for k, v in t.items()}
        shape = f"{S} frames {W}x{H}" + ("" if per > 1 else f", {N} tracks")
        rows.append(dict(part=part, threads=threads, shape=shape, torch_ms=med["torch"],
                         torch_min_ms=low["torch"], onnx_ms=med["onnx"], onnx_min_ms=low["onnx"],
                         speedup=med["torch"] / med["onnx"], max_diff=diff, repeats=repeats))
    return rows


def _tree_pss_mb(pid: int) -> float:
    """Proportional set size (MB) of a process and its descendants: pages the forked
    workers share with their parent count once in all, unlike a sum of RSS."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            for line in Path(f"/proc/{p}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += float(line.split()[1]) / 1024
                    break
            todo += [int(c) for c in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except (OSError, ValueError):
            continue  # gone meanwhile, or not Linux
    return total


def run_datap(source: Path, out_dir: Path, extra: list[str]) -> dict:
    """datap-run on one clip in a child process: wall s, its peak RSS (MB), the peak
    proportional set size of it and its worker processes (sampled every 0.5 s), exit code."""
    cmd = [sys.executable, "-c", "from runtime.cli import main; raise SystemExit(main())",
           str(source), "-o", str(out_dir), "--quiet", *extra]
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak_pss = [0.0]
    done = threading.Event()

    def sample() -> None:
        while not done.wait(0.5):
            peak_pss[0] = max(peak_pss[0], _tree_pss_mb(proc.pid))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    stderr = proc.stderr.read() if proc.stderr else ""
    # ru_maxrss: the largest of this child and its waited-for workers, not their sum
    _, status, usage = os.wait4(proc.pid, 0)
    done.set()
    sampler.join()
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - start
    row = dict(wall_s=wall, peak_mb=usage.ru_maxrss / 1024, peak_pss_mb=peak_pss[0],
               exit_code=proc.returncode)
    if proc.returncode != 0:
        row["note"] = stderr.strip().splitlines()[-1][:200] if stderr.strip() else "failed"
    return row


def pipeline_rows(args: argparse.Namespace) -> list[dict]:
    """End-to-end rows: datap-run (default settings) vs COLMAP's global mapper, wall time
    on the same frames, and datap-run's peak memory; plus one long video when given."""
    rows: list[dict] = []
    work = Path(args.pipeline_work)
    if args.pipeline_clips:
        from benchmarks.end_to_end import generated_clips, run_colmap_both

        for clip in generated_clips(args.pipeline_clips, 48, work):
            ours = run_datap(clip.frames_dir, work / "datap" / clip.name,
                             ["--fps", str(clip.fps)])
            rows.append(dict(system="datap-run", clip=clip.name, **ours))
            shutil.rmtree(work / "colmap" / clip.name, ignore_errors=True)
            peer = run_colmap_both(clip, work / "colmap" / clip.name, ["colmap_global"])[0]
            rows.append(dict(system="COLMAP global", clip=clip.name, wall_s=peer["wall_s"],
                             peak_mb=float("nan"), note=peer.get("status", "")))
            print(f"{clip.name}: datap-run {ours['wall_s']:.1f} s, COLMAP global "
                  f"{peer['wall_s']:.1f} s", flush=True)
    if args.memory_video is not None:
        ours = run_datap(Path(args.memory_video), work / "datap" / "memory_video", [])
        rows.append(dict(system="datap-run", clip=Path(args.memory_video).name, **ours))
    return rows


PIPELINE_COLUMNS = [("system", "system", ""), ("clip", "clip", ""),
                    ("wall_s", "wall s", ".1f"), ("peak_mb", "peak RSS MB", ".0f"),
                    ("peak_pss_mb", "peak PSS MB (with workers)", ".0f"),
                    ("exit_code", "exit", ""), ("note", "note", "")]


def main(argv: list[str] | None = None) -> int:
    """Run the measurements, print the tables, write JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path,
                        default=ROOT / "models" / "checkpoints" / "datap_tracker.pt")
    parser.add_argument("--models", type=Path, default=None,
                        help="exported models (default: runtime/assets)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--tracks", type=int, default=1024)
    parser.add_argument("--seed", type=int, default=1_000_000_001, help="generated clip")
    parser.add_argument("--json", type=Path,
                        default=ROOT / "benchmarks" / "results" / "runtime_speed.json")
    parser.add_argument("--skip-tracker", action="store_true",
                        help="only the end-to-end rows")
    parser.add_argument("--pipeline-clips", type=int, default=0,
                        help="generated 48-frame 320x240 clips for datap-run vs COLMAP global")
    parser.add_argument("--memory-video", type=Path, default=None,
                        help="a long video for datap-run's peak memory (e.g. 1,000 frames "
                             "of 640x480)")
    parser.add_argument("--pipeline-work", type=Path, default=ROOT / "runs" / "runtime_speed")
    args = parser.parse_args(argv)
    import cv2
    import onnxruntime
    import torch

    from export.manifest import sha256_file
    from runtime.sessions import load_manifest

    cv2.setNumThreads(1)
    manifest = load_manifest(args.models)
    if manifest["checkpoint"]["sha256"] != sha256_file(args.checkpoint):
        print(f"warning: {args.models or 'runtime/assets'} was not exported from "
              f"{args.checkpoint}; the two backends run different weights", file=sys.stderr)
    load_before = os.getloadavg()
    rows = []
    for threads in [] if args.skip_tracker else args.threads:
        rows += tracker_rows(args.checkpoint, args.models, threads, args.repeats, args.tracks,
                             args.seed)
    load_after = os.getloadavg()
    if rows:
        print(format_table(rows, COLUMNS))
    print(f"load average (1 min) before / after: {load_before[0]:.1f} / {load_after[0]:.1f} "
          f"on {os.cpu_count()} CPUs")
    pipeline = pipeline_rows(args)
    if pipeline:
        print(format_table(pipeline, PIPELINE_COLUMNS))
    write_json(args.json, dict(
        run=run_info({"torch": torch.__version__, "onnxruntime": onnxruntime.__version__}),
        load_average_1min=[load_before[0], load_after[0]], checkpoint=str(args.checkpoint),
        manifest_checkpoint_sha256=manifest["checkpoint"]["sha256"], rows=rows,
        pipeline_rows=pipeline))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
