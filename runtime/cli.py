"""`datap-run`: camera poses, intrinsics and a point cloud from one video.

The stages land one issue at a time; until the trained tracker ships, `--demo`
runs what exists on a bundled synthetic clip and says plainly what is missing.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

log = logging.getLogger("datap")

# The bundled default: a deterministic generated clip (evaluation split, a few movers),
# so the demo needs no data files and carries no third-party licence.
DEMO_SEED = 1_000_000_001
DEMO_OPTIONS = dict(num_frames=48, image_size=(384, 288), num_tracks=1024,
                    difficulty="few_movers", trajectory="sideways")


# What the pipeline cannot do yet; each issue that lands removes its line.
NOT_YET = (
    "trained DATAP tracker (issue 4)",
    "motion segmentation and depth (issue 5)",
    "ONNX runtime pipeline from a video to poses (issue 6)",
    "dense point cloud fusion (issue 7)",
)


class UserError(Exception):
    """A problem with the user's input: reported as one line, exit code 2."""


def _run_demo(out_dir: Path) -> int:
    import synth

    start = time.perf_counter()
    clip = synth.generate_clip(DEMO_SEED, **DEMO_OPTIONS)
    synth.write_clip(clip, out_dir)
    print(f"demo clip: {clip.num_frames} frames {clip.width}x{clip.height}, "
          f"{len(clip.meta['movers'])} moving objects, written to {out_dir} "
          f"({time.perf_counter() - start:.1f} s)")
    print("not there yet: " + "; ".join(NOT_YET))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of `datap-run`; returns the exit code."""
    parser = argparse.ArgumentParser(prog="datap-run", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input", nargs="?", help="video file or folder of images")
    parser.add_argument("--demo", action="store_true", help="run on the bundled demo clip")
    parser.add_argument("-o", "--output", type=Path, default=None, help="output directory")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if args.demo:
            out = args.output or Path(tempfile.mkdtemp(prefix="datap-demo-"))
            return _run_demo(out)
        if args.input is None:
            raise UserError("give a video file or image folder, or --demo")
        if not Path(args.input).exists():
            raise UserError(f"{args.input}: no such file or folder")
        raise UserError("running on your own video needs the trained tracker, which this "
                        "version does not ship yet; try `datap-run --demo`")
    except UserError as err:
        print(f"datap-run: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
