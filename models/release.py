"""The committed checkpoint: export from a training run, and the reference numbers that
`tests/models/test_checkpoint.py` reproduces.

    python -m models.release runs/tracker_v1/checkpoints/last.pt

copies the full training state (model, optimizer, step, RNG; a few MB, so training can
resume from the committed file alone) to ``models/checkpoints/datap_tracker.pt`` and writes
``datap_tracker_expected.json`` next to it: validation scores and a track checksum on one
fixed small evaluation clip (`REFERENCE_CLIP`).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import torch

from .evaluate import clip_scores
from .predictor import DEFAULT_CHECKPOINT, TorchBackend, load_tracker
from .tracker import DatapTracker
from .windows import track_video

__all__ = ["REFERENCE_CLIP", "reference_scores", "expected_path", "export_checkpoint", "main"]

log = logging.getLogger(__name__)

# eval seed 1 ("few_movers"), small enough for a unit test
REFERENCE_CLIP = dict(seed=1_000_000_001, num_frames=12, image_size=(256, 192), num_tracks=96,
                      dynamic_query_fraction=0.3)


def expected_path(checkpoint: str | Path = DEFAULT_CHECKPOINT) -> Path:
    """The JSON with the reference numbers of a checkpoint."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.stem + "_expected.json")


def reference_scores(model: DatapTracker) -> dict[str, float]:
    """delta_avg, OA, AJ, dynamic F1 and mean |track| on REFERENCE_CLIP (1 thread, fp32)."""
    import synth

    opts = dict(REFERENCE_CLIP)
    clip = synth.generate_clip(opts.pop("seed"), **opts)
    qf = clip.query_frame.astype(np.int64)
    n = qf.shape[0]
    queries = np.concatenate([qf[:, None].astype(np.float32),
                              clip.tracks[np.arange(n), qf]], 1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = track_video(clip.frames, queries, TorchBackend(model, clip.image_size),
                          backward=True)
    finally:
        torch.set_num_threads(threads)
    scores = clip_scores(res, clip.tracks, clip.visible, clip.dynamic, qf, clip.image_size)
    scores["mean_abs_track_px"] = float(np.abs(res.tracks).mean())
    scores["mean_visibility"] = float(res.visibility.mean())
    return scores


def export_checkpoint(src: str | Path, dst: str | Path = DEFAULT_CHECKPOINT) -> dict:
    """Copy training checkpoint src to dst and write its reference numbers; returns them."""
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dst)
    state = torch.load(dst, map_location="cpu", weights_only=False)
    scores = reference_scores(load_tracker(dst))
    payload = dict(step=int(state.get("step", -1)), reference_clip=REFERENCE_CLIP, scores=scores)
    expected_path(dst).write_text(json.dumps(payload, indent=2) + "\n")
    log.info("exported %s (step %s): %s", dst, payload["step"], scores)
    return payload


def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m models.release SRC [--out DST]``."""
    parser = argparse.ArgumentParser(description="Export the tracker checkpoint.")
    parser.add_argument("src")
    parser.add_argument("--out", default=str(DEFAULT_CHECKPOINT))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    export_checkpoint(args.src, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
