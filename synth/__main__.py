"""`python -m synth OUT --seed S [...]`: write one generated clip to disk."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from runtime.outputs import atomic_output_dir, check_output_dir

from .clip import write_clip
from .generate import DIFFICULTIES, ClipOptions, generate_clip
from .trajectories import TRAJECTORY_KINDS


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH such as 384x288, got {text!r}") from None
    return width, height


def main(argv: list[str] | None = None) -> int:
    """Generate a clip and write it under OUT; returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m synth", description=__doc__)
    parser.add_argument("out", type=Path, help="output directory (created; must not exist)")
    parser.add_argument("--seed", type=int, required=True, help="scene seed (eval seeds >= 1e9)")
    parser.add_argument("--frames", type=int, default=None, help="number of frames (24-120)")
    parser.add_argument("--size", type=_size, default=None, help="image size WxH")
    parser.add_argument("--tracks", type=int, default=1024, help="number of GT tracks")
    parser.add_argument("--difficulty", choices=DIFFICULTIES, default=None)
    parser.add_argument("--trajectory", choices=TRAJECTORY_KINDS, default=None)
    parser.add_argument("--dynamic-fraction", type=float, default=None,
                        help="share of track queries drawn on moving objects")
    parser.add_argument("--no-photometric", action="store_true",
                        help="no exposure flicker, noise or motion blur")
    parser.add_argument("--no-video", action="store_true", help="skip video.mp4")
    parser.add_argument("--force", action="store_true", help="replace OUT if it exists")
    args = parser.parse_args(argv)
    if args.out.exists() and not args.force:
        print(f"error: {args.out} exists (use --force to replace it)", file=sys.stderr)
        return 2
    try:
        options = ClipOptions(num_frames=args.frames, image_size=args.size,
                              num_tracks=args.tracks, difficulty=args.difficulty,
                              trajectory=args.trajectory,
                              dynamic_query_fraction=args.dynamic_fraction,
                              photometric=not args.no_photometric)
        options.check()
        check_output_dir(args.out)  # before the clip is generated, not after
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    clip = generate_clip(args.seed, options)
    with atomic_output_dir(args.out) as staging:  # a failure leaves nothing half-written
        write_clip(clip, staging, video=not args.no_video)
    meta = clip.meta
    print(f"{args.out}: seed {args.seed} ({meta['split']}), {clip.num_frames} frames "
          f"{clip.width}x{clip.height}, {meta['difficulty']}, {meta['trajectory']} camera, "
          f"{len(meta['movers'])} movers, {len(clip.tracks)} tracks "
          f"({clip.dynamic.mean():.0%} dynamic) in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
