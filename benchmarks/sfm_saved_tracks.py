"""The SfM alone on saved tracks: the same inputs for every SfM change, without tracking again.

    python benchmarks/end_to_end.py --clips 20 --variants default --skip-colmap --real none \
        --save-tracks runs/tracks          # once: every run's SfM inputs, <clip>_<variant>.npz
    python benchmarks/sfm_saved_tracks.py runs/tracks [--set section.field=value ...]
        [--only NAME,...] [--workers 1] [--json PATH]

Each file holds what `datap-run` handed its SfM (tracks and visibility in input pixels, the
dynamic probabilities and decisions, weighed as `runtime.pipeline.sfm_static_weight` does)
and the clip's GT trajectory. `--set` overrides `sfm.PipelineOptions` fields (nested with
dots, values as JSON: `--set bundle_adjustment.inner_point_iterations=1`). Reported per clip
and in total: status, registered frames, ATE / ATE % of the GT extent (Sim(3), as
`benchmarks/end_to_end.py`), failure (< 80 % registered), focal, SfM and BA seconds, and
whether the SfM ran a second time with relaxed thresholds (`sfm.retry`) and kept it.

The labels saved are the segmentation's, before the SfM's relabel (`PipelineOptions.relabel`
in `runtime`): a rerun with the same code repeats the run's SfM. Files saved before the
twenty-second session hold the relabelled labels (and float32 probabilities): their reruns
are a second SfM, not a repeat; compare SfM variants with each other on the same files.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as a script: make the project root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import (  # noqa: E402
    BenchmarkError,
    Column,
    apply_overrides,
    format_table,
    run_info,
    write_json,
)
from benchmarks.end_to_end import pose_row  # noqa: E402
from metrics.pose import MIN_REGISTERED_FRACTION  # noqa: E402
from runtime.pipeline import sfm_static_weight, with_feature_track_settings  # noqa: E402
from sfm.pipeline import PipelineOptions  # noqa: E402
from sfm.tum import read_tum  # noqa: E402

__all__ = ["apply_overrides", "load_saved", "run_saved", "summarise"]

COLUMNS: list[Column] = [
    ("clip", "clip", ""), ("status", "status", ""), ("registered", "registered", ""),
    ("ate_pct", "ATE %", ".2f"), ("failed", "failed", ""), ("focal_px", "focal px", ".1f"),
    ("sfm_s", "SfM s", ".1f"), ("ba_s", "BA s", ".1f"), ("retry", "retry", ""),
]


def load_saved(path: Path) -> dict[str, Any]:
    """One saved file (`benchmarks.end_to_end.save_tracks`) as a dict of arrays and fields."""
    with np.load(path, allow_pickle=False) as data:
        saved = {k: data[k] for k in data.files}
    for key in ("fps", "gt_tum", "clip", "group"):
        saved[key] = saved[key].item()
    # files saved before the thirty-second session have no feature tracks
    saved["feature_tracks"] = int(saved["feature_tracks"]) if "feature_tracks" in saved else 0
    saved["image_size"] = tuple(int(v) for v in saved["image_size"])
    return saved


def run_saved(saved: dict[str, Any], options: PipelineOptions) -> dict[str, Any]:
    """The SfM on one saved clip: its row (an SfM error is a failed row, not an exception)."""
    import sfm

    weight = sfm_static_weight(saved["is_dynamic"], saved["dynamic"])
    if saved["feature_tracks"]:  # as the run's SfM had it
        options = with_feature_track_settings(options)
    row: dict[str, Any] = dict(clip=saved["clip"], group=saved["group"])
    start = time.perf_counter()
    try:
        rec = sfm.reconstruct(saved["tracks"].astype(np.float64), saved["visible"],
                              saved["image_size"], static_weight=weight, options=options)
    except sfm.SfmError as err:
        row.update(status=f"error: {err}", failed=True, sfm_s=time.perf_counter() - start)
        return row
    row.update(status=rec.status, sfm_s=time.perf_counter() - start,
               ba_s=rec.timings_s.get("bundle_adjustment"), focal_px=float(rec.camera.fx),
               timings_s=dict(rec.timings_s), retry=_retry_outcome(rec.stats.get("retry")))
    reg = np.flatnonzero(rec.registered)
    if saved["gt_tum"]:
        gt_t, gt_poses = read_tum(saved["gt_tum"])
        row.update(pose_row(gt_t, gt_poses, reg / saved["fps"], rec.world_from_cam[reg]))
    else:
        row.update(registered=f"{len(reg)}/{rec.num_frames}",
                   failed=bool(len(reg) < MIN_REGISTERED_FRACTION * rec.num_frames))
    return row


def _retry_outcome(info: dict[str, Any] | None) -> str:
    """'kept' / 'not kept' for a run the SfM tried again (sfm.retry), '-' for one it did not."""
    if info is None:
        return "-"
    return "kept" if info.get("kept") else "not kept"


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Totals: clips, failures, median ATE % and clips under 1 % over the runs that did not
    fail, total SfM and BA seconds."""
    ok = [r for r in rows if not r.get("failed", True)]
    ates = [r["ate_pct"] for r in ok
            if isinstance(r.get("ate_pct"), float) and math.isfinite(r["ate_pct"])]
    return dict(clips=len(rows), failures=len(rows) - len(ok),
                median_ate_pct=float(np.median(ates)) if ates else None,
                under_1pct=sum(a < 1.0 for a in ates),
                sfm_s=float(sum(r.get("sfm_s") or 0.0 for r in rows)),
                ba_s=float(sum(r.get("ba_s") or 0.0 for r in rows)))


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("tracks_dir", type=Path, help="folder of <clip>_<variant>.npz files")
    p.add_argument("--set", dest="settings", action="append", default=[],
                   metavar="SECTION.FIELD=VALUE", help="override a PipelineOptions field")
    p.add_argument("--only", default=None, help="comma-separated parts of file names to run")
    p.add_argument("--workers", type=int, default=1,
                   help="processes for the SfM's parallel parts (default 1)")
    p.add_argument("--json", type=Path, default=None, help="write rows and totals here")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Script entry: run the SfM on every saved file, print the table, write JSON."""
    args = _parse_args(argv)
    try:
        options = apply_overrides(PipelineOptions(workers=args.workers), args.settings)
        files = sorted(args.tracks_dir.glob("*.npz"))
        if args.only:
            wanted = args.only.split(",")
            files = [f for f in files if any(w in f.name for w in wanted)]
        if not files:
            raise BenchmarkError(f"{args.tracks_dir}: no saved tracks (*.npz) to run")
    except BenchmarkError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    rows = []
    for k, path in enumerate(files):
        row = run_saved(load_saved(path), options)
        rows.append(row)
        print(f"[{k + 1}/{len(files)}] {row['clip']}: {row['status']} {row.get('registered')} "
              f"ATE {row.get('ate_pct', math.nan) or math.nan:.2f} % SfM {row['sfm_s']:.1f} s",
              flush=True)
    totals = summarise(rows)
    print(format_table(rows, COLUMNS))
    print(json.dumps(totals))
    if args.json:
        write_json(args.json, dict(benchmark="sfm_saved_tracks", run=run_info(),
                                   settings=args.settings, rows=rows, totals=totals))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
