"""`python -m sfm tracks.npz -o OUT`: global SfM on a saved tracks file.

Input npz keys: `tracks` [N, T, 2] pixels, `visible` [N, T], optional `dynamic` [N] or
[N, T] probabilities (static weight = 1 - dynamic), optional `width`, `height`.
Outputs in OUT: `poses_tum.txt` (camera-to-world, timestamp = frame / fps, registered
frames only), `cameras.json` (image size, intrinsics, registered flags, status),
`points.npz` (points, inlier flags, errors) and `options.json` (the resolved options).
Errors are one line on stderr and a non-zero exit code, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from sfm.errors import SfmError, SfmInputError
from sfm.pipeline import SKIPPABLE_STAGES, PipelineOptions, reconstruct
from sfm.scene import Reconstruction
from sfm.tum import write_tum

__all__ = ["main", "load_tracks_npz", "write_outputs"]

logger = logging.getLogger(__name__)


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise SfmInputError(f"--size: expected WxH (e.g. 640x480), got {text!r}") from None


def _parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise SfmInputError(f"--intrinsics: expected fx,fy,cx,cy, got {text!r}")
    return values  # type: ignore[return-value]


def load_tracks_npz(path: str | Path, size: tuple[int, int] | None = None):
    """Read a tracks file: returns tracks [N, T, 2], visible [N, T], static weight or None,
    and (width, height).

    Raises:
        SfmInputError: missing file or keys, or no image size anywhere.
    """
    path = Path(path)
    if not path.is_file():
        raise SfmInputError(f"{path}: no such file")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise SfmInputError(f"{path}: not a readable npz file ({exc})") from None
    for key in ("tracks", "visible"):
        if key not in data:
            raise SfmInputError(f"{path}: missing key {key!r} (has {', '.join(data.files)})")
    weight = None
    if "dynamic" in data:
        weight = 1.0 - np.asarray(data["dynamic"], dtype=np.float64)
    if size is None:
        if "width" in data and "height" in data:
            size = (int(data["width"]), int(data["height"]))
        else:
            raise SfmInputError(f"{path}: no 'width'/'height' keys; pass --size WxH")
    return np.asarray(data["tracks"]), np.asarray(data["visible"]), weight, size


def write_outputs(rec: Reconstruction, out_dir: str | Path, fps: float,
                  options: PipelineOptions) -> Path:
    """Write poses_tum.txt, cameras.json, points.npz and options.json under out_dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames = np.flatnonzero(rec.registered)
    write_tum(out / "poses_tum.txt", frames / fps, rec.world_from_cam[frames])
    cams = rec.camera.to_dict()
    cams.update({
        "num_frames": rec.num_frames, "fps": fps, "registered": rec.registered.tolist(),
        "status": rec.status, "message": rec.message, "focal_source": rec.focal_source,
        "timings_s": rec.timings_s, "stats": rec.stats,
    })
    (out / "cameras.json").write_text(json.dumps(cams, indent=2, default=float))
    np.savez_compressed(out / "points.npz", points=rec.points.astype(np.float32),
                        point_inlier=rec.point_inlier,
                        point_error_px=rec.point_error_px.astype(np.float32),
                        registered=rec.registered)
    (out / "options.json").write_text(json.dumps(options.to_dict(), indent=2))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sfm", description=__doc__.split("\n")[0])
    parser.add_argument("tracks", help="npz file with tracks, visible[, dynamic, width, height]")
    parser.add_argument("-o", "--out", required=True, help="output folder")
    parser.add_argument("--size", help="image size WxH when the npz has no width/height")
    parser.add_argument("--intrinsics", help="known fx,fy,cx,cy in pixels")
    parser.add_argument("--fps", type=float, default=24.0, help="frame rate of the timestamps")
    parser.add_argument("--skip", nargs="*", default=[], choices=SKIPPABLE_STAGES,
                        help="stages to skip")
    parser.add_argument("-v", "--verbose", action="store_true", help="log the stages")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.fps <= 0:
            raise SfmInputError(f"--fps must be positive, got {args.fps}")
        size = _parse_size(args.size) if args.size else None
        intr = _parse_intrinsics(args.intrinsics) if args.intrinsics else None
        tracks, visible, weight, size = load_tracks_npz(args.tracks, size)
        options = PipelineOptions(skip=tuple(args.skip))
        rec = reconstruct(tracks, visible, size, static_weight=weight, intrinsics=intr,
                          options=options)
        write_outputs(rec, args.out, args.fps, options)
    except SfmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    status = "" if rec.status == "ok" else f" [{rec.status}]"
    print(f"{rec.message}{status} -> {args.out}")
    return 0
