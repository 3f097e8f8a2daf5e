"""Fuse a saved run again with other settings, without tracking again.

    python -m runtime.fuse OUTPUT_DIR [--voxel-frac 0.005] [--trunc-voxels 4] [--no-dynamic]

OUTPUT_DIR is a `datap-run ... --save-depth` output folder (it holds fusion_inputs.npz);
points.ply, static.ply, dynamic.ply and depth/*.npy are rewritten, each through a
temporary file and a rename, and summary.json gets the new point counts.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sfm.parallel import default_workers

from .depth_correction import CorrectionOptions
from .fusion import FusionOptions, write_ply
from .multiview_depth import ConsistencyOptions
from .photometric_depth import PhotometricOptions
from .scene_fusion import (
    FusionInputsMissing,
    SceneCloud,
    fuse_inputs,
    fusion_passes,
    load_fusion_inputs,
    save_depth_maps,
)

__all__ = ["main", "write_clouds"]


def write_clouds(out_dir: str | Path, cloud: SceneCloud) -> None:
    """Write points.ply (static + dynamic, frame_index -1 for static), static.ply and
    dynamic.ply (with frame_index) into out_dir, each through a temporary name and a rename
    (no reader ever sees a half-written file)."""
    out_dir = Path(out_dir)
    points, colors, frame = cloud.combined()
    files = {"points.ply": (points, colors, frame),
             "static.ply": (cloud.static_points, cloud.static_colors, None),
             "dynamic.ply": (cloud.dynamic_points, cloud.dynamic_colors, cloud.dynamic_frame)}
    temps = []
    try:
        for name, (p, c, f) in files.items():
            tmp = out_dir / f".{name[:-4]}.tmp{os.getpid()}.ply"
            temps.append((tmp, out_dir / name))
            write_ply(tmp, p, c, f)
        for tmp, final in temps:
            os.replace(tmp, final)
    finally:
        for tmp, _ in temps:
            tmp.unlink(missing_ok=True)


def _update_summary(out_dir: Path, cloud: SceneCloud, options: FusionOptions,
                    aligned_frames: int) -> None:
    """New point counts and fusion settings in summary.json (when there is one)."""
    path = out_dir / "summary.json"
    if not path.is_file():
        return
    try:
        summary = json.loads(path.read_text())
    except ValueError:
        return
    summary.update(points=int(len(cloud.static_points) + len(cloud.dynamic_points)),
                   points_dynamic=int(len(cloud.dynamic_points)),
                   depth_aligned_frames=aligned_frames, fusion_options=asdict(options))
    tmp = path.with_name(f".summary.tmp{os.getpid()}.json")
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, path)


def _parser() -> argparse.ArgumentParser:
    d = FusionOptions()
    p = argparse.ArgumentParser(prog="python -m runtime.fuse",
                                description="Fuse a saved datap run again with other settings.")
    p.add_argument("output_dir", type=Path, help="a datap-run output folder (--save-depth)")
    p.add_argument("--voxel-frac", type=float, default=d.voxel_frac,
                   help="voxel size (TSDF or voxel means) as a fraction of the median depth")
    p.add_argument("--trunc-voxels", type=float, default=d.trunc_voxels,
                   help="TSDF truncation in voxels")
    p.add_argument("--static-method", default=d.static_method, choices=("tsdf", "voxels"),
                   help="static cloud: Open3D TSDF, or voxel means of the back-projected "
                        "depth seen by at least --min-views frames")
    p.add_argument("--min-views", type=int, default=d.min_views,
                   help="voxels: frames a voxel needs")
    p.add_argument("--max-depth-frac", type=float, default=d.max_depth_frac,
                   help="ignore depth beyond this x the median depth")
    p.add_argument("--max-align-residual", type=float, default=d.max_align_residual,
                   help="skip frames whose aligned depth misses the SfM points by more than "
                        "this (median relative error; 0: fuse every frame)")
    p.add_argument("--edge-rel", type=float, default=d.edge_rel,
                   help="drop pixels at depth jumps larger than this x depth (0: keep all)")
    p.add_argument("--mask-radius", type=float, default=None,
                   help="dynamic-mask radius in work pixels (default: the saved one)")
    p.add_argument("--mask-depth-rel", type=float, default=d.mask_depth_rel,
                   help="dynamic masks follow depth edges (relative depth per mask radius; "
                        "0: image distance only)")
    p.add_argument("--dynamic-stride", type=int, default=d.dynamic_stride_px,
                   help="keep every n-th pixel of the dynamic regions")
    p.add_argument("--outlier-std", type=float, default=d.outlier_std_ratio,
                   help="statistical outlier removal: std ratio")
    p.add_argument("--no-dynamic", action="store_true", help="static cloud only")
    p.add_argument("--no-photometric", action="store_true",
                   help="no plane-sweep refinement of the aligned depth against "
                        "neighbour frames (faster, less accurate)")
    p.add_argument("--propagate-sigma", type=float,
                   default=PhotometricOptions.propagate_sigma,
                   help="where the sweep's precise matches find the network's depth clearly "
                        "off, correct it on their whole surface, spread this fraction of "
                        "the image's long side (0: only the matched pixels)")
    p.add_argument("--consistency-tol", type=float,
                   default=d.consistency.rel_tol if d.consistency else 0.0,
                   help="fuse only static depth that neighbour frames' depth confirms to "
                        "within this relative difference (0: no check)")
    p.add_argument("--consistency-views", type=int,
                   default=d.consistency.min_agreeing if d.consistency else 2,
                   help="neighbour frames that must confirm a pixel's depth")
    p.add_argument("--correction-sigma", type=float,
                   default=d.correction.sigma_spacings if d.correction else 0.0,
                   help="correct each aligned depth map towards its static SfM points: "
                        "spatial sigma in track spacings (0: scale and shift only)")
    p.add_argument("--max-static-frames", type=int, default=d.max_static_frames,
                   help="static cloud from at most this many evenly spaced frames (0: all)")
    p.add_argument("--no-depth-maps", action="store_true",
                   help="do not rewrite depth/*.npy")
    p.add_argument("--threads", type=int, default=None,
                   help="CPU cores for the depth alignment and plane sweep (default: all)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status (0 ok, 2 unusable input)."""
    args = _parser().parse_args(argv)
    out_dir: Path = args.output_dir
    try:
        if not out_dir.is_dir():
            raise ValueError(f"{out_dir}: no such output folder")
        if args.threads is not None and args.threads < 1:
            raise ValueError(f"--threads must be at least 1, got {args.threads}")
        options = FusionOptions(voxel_frac=args.voxel_frac, trunc_voxels=args.trunc_voxels,
                                static_method=args.static_method, min_views=args.min_views,
                                max_depth_frac=args.max_depth_frac,
                                max_align_residual=args.max_align_residual,
                                edge_rel=args.edge_rel,
                                mask_radius_px=args.mask_radius,
                                mask_depth_rel=args.mask_depth_rel,
                                dynamic_stride_px=args.dynamic_stride,
                                outlier_std_ratio=args.outlier_std,
                                dynamic=not args.no_dynamic,
                                max_static_frames=args.max_static_frames,
                                correction=(CorrectionOptions(
                                    sigma_spacings=args.correction_sigma)
                                    if args.correction_sigma != 0 else None),
                                photometric=None if args.no_photometric
                                else PhotometricOptions(propagate_sigma=args.propagate_sigma),
                                consistency=(ConsistencyOptions(
                                    rel_tol=args.consistency_tol,
                                    min_agreeing=args.consistency_views)
                                    if args.consistency_tol > 0 else None))
        inputs = load_fusion_inputs(out_dir)
    except (FusionInputsMissing, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    T = inputs.frames.shape[0]
    with tqdm(total=T * fusion_passes(options), desc="fuse", unit="frame",
              disable=args.quiet, leave=False) as bar:
        cloud, aligned, fit = fuse_inputs(inputs, options, progress=bar.update,
                                          workers=args.threads or default_workers())
    aligned_frames = int(np.isfinite(fit[:, 0]).sum())
    write_clouds(out_dir, cloud)
    if not args.no_depth_maps:
        save_depth_maps(out_dir, aligned)
    _update_summary(out_dir, cloud, options, aligned_frames)
    if not args.quiet:
        print(f"{out_dir}: {len(cloud.static_points)} static + {len(cloud.dynamic_points)} "
              f"dynamic points ({aligned_frames} of {T} frames aligned)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
