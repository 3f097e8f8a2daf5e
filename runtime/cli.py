"""`datap-run`: camera poses, intrinsics and the point cloud of a dynamic scene from one video.

    datap-run clip.mp4                 # writes clip_datap/ next to the video
    datap-run frames/ --fps 24 -o out  # a folder of images
    datap-run --demo                   # the bundled generated clip, compared to its truth

Exit codes: 0 done; 1 internal error (a bug: please report it); 2 unusable input, or an
output folder that cannot be written (checked before any work): one line says why, nothing
is written; 3 written, but the camera does not move, so there is no 3D reconstruction.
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

from .outputs import OutputDirError, check_output_dir

log = logging.getLogger("datap")

# The bundled default: a deterministic generated clip (evaluation split: several movers,
# the camera moving forward), so the demo needs no data files and carries no third-party
# licence. It is clip many_movers_1000000006 of the end-to-end benchmark.
DEMO_SEED = 1_000_000_006
DEMO_OPTIONS = dict(num_frames=48, image_size=(320, 240), num_tracks=256)

EXIT_INTERNAL_ERROR = 1
EXIT_USER_ERROR = 2
EXIT_NO_MOTION = 3


class UserError(Exception):
    """A problem with the user's input: reported as one line, exit code 2."""


def _parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4 or not (values[0] > 0 and values[1] > 0):
        raise UserError(f"--intrinsics: expected fx,fy,cx,cy in pixels (fx, fy > 0), got {text!r}")
    return values  # type: ignore[return-value]


def _moving_note(summary: dict) -> str:
    """', N of them found moving by the SfM' when the relabel found any."""
    n = summary.get("tracks_moving_after_sfm", 0)
    return f", {n} of them found moving by the SfM" if n else ""


def _print_summary(result, out: Path) -> None:
    s = result.summary()
    times = ", ".join(f"{k} {v:.1f} s" for k, v in s["time_s"].items())
    print(f"{s['frames']} frames, {s['registered']} registered ({result.status}); "
          f"focal {s['focal_px']:.1f} px; tracks {s['tracks']} "
          f"({s['tracks_static']} static, {s['tracks_dynamic']} dynamic"
          f"{_moving_note(s)}); "
          f"{s['points']} points ({s['points_dynamic']} dynamic)")
    print(f"time: {times}")
    if result.status != "ok":
        print(f"note: {result.message}")
    agreement = s.get("depth_agreement")
    if result.depth_suspect:
        print(f"warning: the reconstruction's near-far order disagrees with the depth network "
              f"(median correlation {agreement:+.2f}): one of them is wrong; check the camera "
              "path in preview.png")
    if s.get("focal_held_free_fov_deg"):
        print(f"note: bundle adjustment took the focal to a "
              f"{s['focal_held_free_fov_deg'][0]:.1f} deg view, outside the plausible range; "
              "it is held at the self-calibration's estimate, which may be off (pass "
              "--intrinsics if you know them)")
    hyp = s.get("sfm_focal_hypotheses")
    if hyp and "scores" in hyp:
        kept = hyp["kept"]
        print(f"note: two focal lengths fit the first frames about equally well; the "
              f"reconstruction ran from {hyp['start_px'][0]:.0f} and {hyp['start_px'][1]:.0f} "
              f"px and kept the one that fits every static track better (ended at "
              f"{hyp['focal_px'][kept]:.0f} px against {hyp['focal_px'][1 - kept]:.0f} px)")
    retry = s.get("sfm_retry")
    if retry and retry["kept"]:
        first = {"pure_rotation": "found no camera translation",
                 "error": "reconstructed nothing"}.get(
            retry["first_status"],
            f"registered {retry['first_registered']} of {s['frames']} frames")
        print(f"note: the first reconstruction {first}; a second one with relaxed frame-pair "
              f"thresholds registered {retry['retry_registered']} of {s['frames']} and was "
              "kept (such paths are less certain: check the camera path in preview.png)")
    if s.get("static_cloud") == "sfm_points":
        print("note: no frame's depth fits the reconstruction; the static cloud is the "
              "triangulated tracks only")
    print(f"outputs in {out}")


def _run_demo(args: argparse.Namespace, options) -> int:
    """Generate the demo clip, run the whole pipeline on its frames, compare to the truth."""
    import synth

    from .pipeline import Pipeline

    out = check_output_dir(args.output) if args.output else Path(
        tempfile.mkdtemp(prefix="datap-demo-"))
    start = time.perf_counter()
    clip = synth.generate_clip(DEMO_SEED, **DEMO_OPTIONS)
    print(f"demo clip: {clip.num_frames} frames {clip.width}x{clip.height}, "
          f"{len(clip.meta['movers'])} moving objects ({time.perf_counter() - start:.1f} s)")
    result = Pipeline(options).run(clip.frames, fps=clip.fps, progress=not args.quiet)
    result.save(out, video=args.video, save_depth=args.save_depth)
    synth.write_clip(clip, out / "clip")
    truth = _compare_to_truth(result, clip)
    (out / "ground_truth_comparison.json").write_text(json.dumps(truth, indent=2))
    _print_summary(result, out)
    if "ate" in truth:
        print(f"against the generator's truth: ATE {truth['ate']:.4f} m "
              f"({100 * truth['ate'] / truth['trajectory_extent']:.2f} % of the path), "
              f"focal {result.intrinsics[0]:.1f} px (true {truth['true_focal_px']:.1f} px)")
    else:
        print(f"(install evo for the ATE against the truth; focal {result.intrinsics[0]:.1f} px, "
              f"true {truth['true_focal_px']:.1f} px)")
    print(f"the generated clip and its ground truth: {out / 'clip'}")
    return EXIT_NO_MOTION if result.status == "static_camera" else 0


def _compare_to_truth(result, clip) -> dict:
    """ATE (Sim(3), evo) and focal error of a demo result against the generator's truth."""
    truth: dict = dict(true_focal_px=float(clip.K[0, 0]), focal_px=result.intrinsics[0])
    try:  # evo is a test dependency, not a runtime one
        from metrics import pose_metrics, trajectory_extent
    except ImportError:
        return truth
    t = np.arange(clip.num_frames) / clip.fps
    reg = result.registered
    if reg.sum() >= 3:
        m = pose_metrics(t, clip.world_from_cam, t[reg], result.world_from_cam[reg])
        truth.update(m.to_dict(), trajectory_extent=trajectory_extent(clip.world_from_cam))
    return truth


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `datap-run`."""
    parser = argparse.ArgumentParser(prog="datap-run", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input", nargs="?", help="video file or folder of images")
    parser.add_argument("--demo", action="store_true", help="run on the bundled demo clip")
    parser.add_argument("-o", "--output", type=Path, default=None,
                        help="output folder (default: <input>_datap next to the input)")
    parser.add_argument("--fps", type=float, default=None,
                        help="frame rate of an image folder (default 30) or to override a video's")
    parser.add_argument("--intrinsics", default=None, help="known fx,fy,cx,cy in input pixels")
    parser.add_argument("--max-frames", type=int, default=None, help="use at most this many")
    parser.add_argument("--stride", type=int, default=1, help="use every n-th frame")
    parser.add_argument("--resize", type=int, default=None,
                        help="shrink frames to this long side when reading (results stay in "
                             "input pixels)")
    parser.add_argument("--depth-model", default=None,
                        help="your own ONNX monocular depth model (MiDaS/DPT/Depth-Anything "
                             "style) instead of the built-in one; 'none' for no depth")
    parser.add_argument("--segmentation", default=None,
                        choices=("learned", "epipolar", "tracker"),
                        help="how moving tracks are found: the learned depth-aware head, the "
                             "epipolar test, or the tracker's own head (default: epipolar "
                             "with --tracker lk, learned with --tracker datap)")
    parser.add_argument("--tracker", default="lk", choices=("datap", "lk"),
                        help="classical pyramidal LK (default: on our benchmarks its tracks "
                             "give better poses than the current DATAP checkpoint) or the "
                             "DATAP network")
    parser.add_argument("--no-refine", action="store_true",
                        help="with --tracker datap: keep the network's positions (by default "
                             "LK at the frames' resolution sharpens them)")
    parser.add_argument("--tracks", type=int, default=768, help="tracks alive at a time")
    parser.add_argument("--no-still-test", action="store_true",
                        help="do not test whether the camera is still (by default, when the "
                             "background does not move at all, every track that moves is "
                             "dynamic)")
    parser.add_argument("--keep-labels", action="store_true",
                        help="keep the segmentation's labels as they are (by default, after "
                             "the SfM, static-labelled tracks that no static point explains "
                             "under the reconstructed cameras, among others that move, are "
                             "labelled dynamic: a mover the camera follows)")
    parser.add_argument("--feature-tracks", default="auto", choices=("auto", "always", "off"),
                        help="add SIFT feature tracks to the tracker's: they follow the near "
                             "field of forward motion (driving, walking ahead) that LK loses. "
                             "auto (default): when most of the tracker's tracks last two "
                             "frames or fewer")
    parser.add_argument("--fast-fusion", action="store_true",
                        help="fuse the aligned depth as it is: no plane sweep against "
                             "neighbour frames (about 0.2-0.4 s a frame less; a less "
                             "accurate cloud)")
    parser.add_argument("--max-static-frames", type=int, default=0,
                        help="fuse the static cloud from at most this many evenly spaced "
                             "frames (0: every frame; on a 1,000-frame clip 300 fuses in "
                             "half the time, a sparser cloud)")
    parser.add_argument("--threads", type=int, default=None,
                        help="CPU cores to use: onnxruntime threads and worker processes "
                             "(default: all)")
    parser.add_argument("--video", action="store_true", help="also write tracks.mp4")
    parser.add_argument("--save-depth", action="store_true",
                        help="also write the aligned depth maps and what `python -m "
                             "runtime.fuse` needs to fuse again with other settings")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    parser.add_argument("-v", "--verbose", action="store_true", help="log every stage")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of `datap-run`; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(message)s")
    from .depth import DepthModelError
    from .feature_tracks import FeatureTrackOptions
    from .fusion import FusionOptions
    from .pipeline import Pipeline, PipelineOptions
    from .sessions import ModelsMissingError
    from .video import InputError

    try:
        if args.threads is not None and args.threads < 1:
            raise UserError(f"--threads must be at least 1, got {args.threads}")
        if args.tracks < 16:
            raise UserError(f"--tracks must be at least 16, got {args.tracks}")
        if args.max_static_frames < 0:
            raise UserError(f"--max-static-frames must be >= 0 (0: every frame), got "
                            f"{args.max_static_frames}")
        if args.resize is not None and args.resize < 64:
            raise UserError(f"--resize must be at least 64 pixels, got {args.resize}")
        depth = args.depth_model or "builtin"
        depth_file = depth.partition(":")[2] if ":" in depth and not Path(depth).exists() else depth
        if depth not in ("builtin", "none") and not Path(depth_file).is_file():
            raise UserError(f"--depth-model {depth_file}: no such file")
        options = PipelineOptions(
            num_tracks=args.tracks, tracker=args.tracker, threads=args.threads, depth=depth,
            segmentation=args.segmentation or ("learned" if args.tracker == "datap"
                                               else "epipolar"),
            intrinsics=_parse_intrinsics(args.intrinsics) if args.intrinsics else None,
            resize_long_side=args.resize,
            **({"static_camera_test": None} if args.no_still_test else {}),
            **({"refine": None} if args.no_refine else {}),
            **({"relabel": None} if args.keep_labels else {}),
            feature_tracks={"auto": FeatureTrackOptions(), "off": None,
                            "always": FeatureTrackOptions(min_short_fraction=0.0)
                            }[args.feature_tracks],
            fusion=FusionOptions(max_static_frames=args.max_static_frames,
                                 **({"photometric": None} if args.fast_fusion else {})))
        if args.demo:
            return _run_demo(args, options)
        if args.input is None:
            raise UserError("give a video file or image folder, or --demo")
        source = Path(args.input)
        out = args.output or source.parent / f"{source.stem or source.name}_datap"
        check_output_dir(out)  # before minutes of work, not after
        result = Pipeline(options).run(source, fps=args.fps, stride=args.stride,
                                       max_frames=args.max_frames, progress=not args.quiet)
        result.save(out, video=args.video, save_depth=args.save_depth)
        _print_summary(result, out)
        return EXIT_NO_MOTION if result.status == "static_camera" else 0
    except (UserError, InputError, OutputDirError, ModelsMissingError,
            DepthModelError) as err:
        print(f"datap-run: error: {err}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("datap-run: interrupted; nothing was written", file=sys.stderr)
        return 130
    except Exception as err:  # a bug, not the user's fault: say so, keep the details
        if args.verbose:
            raise
        print(f"datap-run: internal error ({type(err).__name__}: {err}); nothing was written. "
              "Run again with -v for the details and please report it.", file=sys.stderr)
        return EXIT_INTERNAL_ERROR


if __name__ == "__main__":
    sys.exit(main())
