"""`datap-run`: camera poses, intrinsics and a point cloud from one video.

The stages land one issue at a time; until the trained tracker ships, `--demo`
runs what exists (the SfM stage, on the generator's ground-truth tracks) on the
bundled synthetic clip and says plainly what is missing.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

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
    """Generate the demo clip and run the stages that exist on it, writing out_dir."""
    import cv2

    import sfm
    import synth
    from sfm.cli import write_outputs

    from .outputs import atomic_output_dir
    from .preview import preview_image

    start = time.perf_counter()
    clip = synth.generate_clip(DEMO_SEED, **DEMO_OPTIONS)
    print(f"demo clip: {clip.num_frames} frames {clip.width}x{clip.height}, "
          f"{len(clip.meta['movers'])} moving objects ({time.perf_counter() - start:.1f} s)")
    with atomic_output_dir(out_dir) as staging:
        synth.write_clip(clip, staging / "clip")
        # Until the tracker and the segmentation head ship, the generator's own tracks and
        # dynamic labels stand in for them, so what runs for real here is the SfM stage.
        start = time.perf_counter()
        options = sfm.PipelineOptions()
        rec = sfm.reconstruct(clip.tracks, clip.visible, clip.image_size,
                              static_weight=(~clip.dynamic).astype(float), options=options)
        sfm_s = time.perf_counter() - start
        write_outputs(rec, staging, clip.fps, options)
        np.savez_compressed(staging / "tracks.npz", tracks=clip.tracks, visible=clip.visible,
                            dynamic=clip.dynamic.astype(np.float32),
                            query_frame=clip.query_frame)
        mid = clip.num_frames // 2
        shown = clip.visible[:, mid]
        picture = preview_image(clip.frames[mid], clip.tracks[shown, mid],
                                clip.dynamic[shown].astype(float), rec.world_from_cam,
                                rec.points[rec.point_inlier])
        cv2.imwrite(str(staging / "preview.png"), picture[:, :, ::-1])
        true_focal = float(clip.K[0, 0])
        summary = dict(frames=clip.num_frames, registered=int(rec.registered.sum()),
                       status=rec.status, focal_px=rec.camera.fx, true_focal_px=true_focal,
                       static_points=int(rec.point_inlier.sum()), sfm_s=sfm_s,
                       tracks_source="generator ground truth (stand-in for the tracker)",
                       not_yet=list(NOT_YET))
        (staging / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"SfM on the clip's ground-truth tracks: {summary['registered']}/{clip.num_frames} "
          f"frames registered, focal {rec.camera.fx:.1f} px (true {true_focal:.1f}), "
          f"{summary['static_points']} static points, {sfm_s:.1f} s ({rec.status})")
    print(f"outputs in {out_dir}: poses_tum.txt, cameras.json, points.npz, tracks.npz, "
          "preview.png, summary.json, clip/ (the generated video and its ground truth)")
    print("not there yet: " + "; ".join(NOT_YET))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of `datap-run`; returns the exit code."""
    parser = argparse.ArgumentParser(prog="datap-run", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input", nargs="?", help="video file or folder of images")
    parser.add_argument("--demo", action="store_true", help="run on the bundled demo clip")
    parser.add_argument("-o", "--output", type=Path, default=None, help="output directory")
    parser.add_argument("-v", "--verbose", action="store_true", help="log every stage")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(message)s")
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
