"""Point-cloud fusion on generated clips: accuracy and completeness of the static cloud,
distance of the dynamic points to their frame's movers, time per frame.

    python benchmarks/fusion.py --clips 8 --out benchmarks/results/fusion.json

What it measures is the fusion stage, not tracking: each evaluation clip
(synth.eval_seeds, 48 frames, 256x192 = the product's work resolution, 768 tracks) is
reconstructed by `sfm.reconstruct` from its ground-truth tracks (static_weight from the GT
dynamic labels, unknown focal). Clips whose SfM returns no metric reconstruction (status
'pure_rotation' / 'static_camera': nothing to scale depth to) are skipped and counted, and
clips whose SfM failed (see SfM pts below) are scored but left out of the summary; the next
eval seed is taken until --clips clips with a usable SfM result are done. SfM results are
cached under --cache.

Depth sources (rows):
- gt_affine: GT depth with a random scale and shift per frame (d = a_t z + b_t, a_t in
  [0.5, 2], b_t in +-20 % of the median depth): what per-frame alignment must undo;
- gt_distorted: gt_affine plus a smooth multiplicative distortion (+-5 %, a 4x3 random
  field, cubic upsampling) and 1 % per-pixel noise: a stand-in for a network's error;
- builtin: `runtime.depth.BuiltinDepth` on the frames, once runtime/assets/manifest.json
  lists a "depth" model (--depth builtin).

The fusion is the product's (`runtime.scene_fusion.fuse_inputs`): per-frame robust scale
and shift against the triangulated static points, dense dynamic masks from the labelled
tracks (GT labels here), TSDF of the static part, per-frame dynamic points. Then the SfM
cameras are Sim(3)-aligned to GT (Umeyama on the registered camera centres together with
the inlier triangulated static points, see sim3_to_gt) and the similarity is applied to the
cloud. GT surface: the GT depth back-projected with the GT poses (static pixels = ~masks,
every 2nd frame; all its pixels for accuracy, an even voxel sampling of 0.5 % of the median
depth for completeness). Lengths are reported in % of the clip's median GT depth:
- acc: median distance of our static points to the GT static surface (goal < 1 %);
- comp: fraction of GT static samples within 2 % of one of our points (goal > 70 %);
- dyn: median distance of the dynamic points of frame t to the GT mover surface of frame t;
  dyn_in: fraction of them within 2 %; dyn_comp: fraction of GT mover samples (every 2nd
  pixel) within 2 % of that frame's dynamic points;
- ms/frame: align + masks + fusion, wall time per frame (2-core shared CPU);
- SfM pts: median error of the triangulated static points after the Sim(3); above 5 % the
  clip counts as an SfM failure and is left out of the summary (listed per clip).

--render-synth PNG renders the first clip with movers (> 5 % of the pixels), --render-ply
OUTPUT_DIR --png PNG a saved run's points.ply, --render-seed SEED --png PNG one generated
clip (a z-buffered splat seen from behind and above the middle camera, and from above).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, replace  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import sfm  # noqa: E402
import synth  # noqa: E402
from benchmarks.common import (  # noqa: E402
    BenchmarkError,
    apply_overrides,
    format_table,
    run_info,
    write_json,
)
from metrics.cloud import (  # noqa: E402
    apply_sim3,
    nearest_distance,
    umeyama_sim3,
)
from runtime.depth_correction import CorrectionOptions  # noqa: E402
from runtime.fusion import FusionOptions, backproject, read_ply  # noqa: E402
from runtime.multiview_depth import ConsistencyOptions  # noqa: E402
from runtime.photometric_depth import PhotometricOptions  # noqa: E402
from runtime.scene_fusion import FusionInputs, fuse_inputs, mask_radius_for  # noqa: E402

log = logging.getLogger("fusion_bench")

NUM_FRAMES = 48
IMAGE_SIZE = (256, 192)
NUM_TRACKS = 768
MAX_EVAL_POINTS = 100_000  # accuracy from a random subset of our static points
SFM_FAILED_PCT = 5.0  # SfM points further off than this (% of median depth): SfM failed
STATIC_GT_EVERY = 2  # the static GT surface from every 2nd frame (all pixels of each)
DEPTH_SOURCES = ("gt_affine", "gt_distorted", "builtin")
MANIFEST = Path(__file__).resolve().parents[1] / "runtime" / "assets" / "manifest.json"


# --- inputs ------------------------------------------------------------------------------
def corrupt_depth(depth: np.ndarray, seed: int, distort: bool) -> np.ndarray:
    """GT depth [T, H, W] with a random scale and shift per frame (and, with distort, a
    smooth +-5 % multiplicative field and 1 % pixel noise): [T, H, W] float32."""
    rng = np.random.default_rng([seed, 77])
    T, H, W = depth.shape
    median = float(np.median(depth))
    out = np.empty_like(depth, dtype=np.float32)
    for t in range(T):
        z = depth[t].astype(np.float64)
        if distort:
            field = rng.uniform(-0.05, 0.05, (3, 4)).astype(np.float32)
            z = z * (1 + cv2.resize(field, (W, H), interpolation=cv2.INTER_CUBIC))
            z = z * (1 + rng.normal(0, 0.01, z.shape))
        scale = float(np.exp(rng.uniform(np.log(0.5), np.log(2.0))))
        shift = float(rng.uniform(-0.2, 0.2)) * median * scale
        out[t] = scale * z + shift
    return out


def builtin_depth(frames: np.ndarray) -> np.ndarray:
    """The shipped depth network on frames [T, H, W, 3]: [T, H, W] float32."""
    from runtime.depth import BuiltinDepth

    model = BuiltinDepth(threads=1)
    return np.stack([model.predict(f) for f in frames]).astype(np.float32)


def depth_model_listed() -> bool:
    """Whether runtime/assets/manifest.json lists a depth model."""
    try:
        manifest = json.loads(MANIFEST.read_text())
    except (OSError, ValueError):
        return False
    return "depth" in manifest.get("models", {})


def reconstruct_cached(clip, seed: int, cache: Path) -> dict:
    """SfM on the clip's GT tracks, cached in cache/sfm_<seed>.npz."""
    path = cache / f"sfm_{seed}.npz"
    if path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    start = time.perf_counter()
    try:
        rec = sfm.reconstruct(clip.tracks, clip.visible, clip.image_size,
                              static_weight=(~clip.dynamic).astype(np.float64))
        out = dict(status=np.array(rec.status), cam_from_world=rec.cam_from_world,
                   registered=rec.registered, points=rec.points, point_inlier=rec.point_inlier,
                   K=rec.camera.K)
    except sfm.SfmError as err:
        log.warning("seed %d: SfM failed: %s", seed, err)
        out = dict(status=np.array("failed"))
    out["seconds"] = np.float64(time.perf_counter() - start)
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")  # atomic: runs may share it
    np.savez_compressed(tmp, **out)
    tmp.replace(path)
    return out


# --- metrics -----------------------------------------------------------------------------
def gt_surface(clip, static: bool, stride: int = 1, every: int = 1) -> list[np.ndarray]:
    """Per frame (every n-th, the others empty), the GT points [M, 3] of the static scene
    (or the movers), every stride-th pixel."""
    out = []
    for t in range(clip.num_frames):
        if t % every:
            out.append(np.zeros((0, 3)))
            continue
        mask = ~clip.masks[t] if static else clip.masks[t]
        out.append(backproject(clip.depth[t], clip.K, clip.world_from_cam[t], mask, stride)[0])
    return out


def voxel_sample(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per occupied voxel (the first), [M, 3]."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(0)
    span = keys.max(0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
    _, first = np.unique(flat, return_index=True)
    return points[np.sort(first)]


def sim3_to_gt(clip, rec: dict, world_from_cam: np.ndarray
               ) -> tuple[float, np.ndarray, np.ndarray]:
    """Sim(3) taking the SfM result onto GT: Umeyama on the registered camera centres
    together with the inlier triangulated static points (GT: the tracks' 3D points).
    Centres alone are nearly collinear on sideways / forward paths, which leaves the
    rotation about the path free (11 deg off on eval seed 0); the points fix it."""
    registered = rec["registered"].astype(bool)
    ok = rec["point_inlier"].astype(bool) & ~clip.dynamic
    src = np.concatenate([world_from_cam[registered, :3, 3], rec["points"][ok]])
    dst = np.concatenate([clip.world_from_cam[registered, :3, 3],
                          clip.points_world[ok, 0].astype(np.float64)])
    return umeyama_sim3(src, dst)


def fusion_inputs(clip, rec: dict, depth: np.ndarray) -> FusionInputs:
    """What fusion needs for a generated clip, its SfM result and a depth [T, H, W]."""
    registered = rec["registered"].astype(bool)
    world_from_cam = np.full_like(rec["cam_from_world"], np.nan)
    world_from_cam[registered] = np.linalg.inv(rec["cam_from_world"][registered])
    return FusionInputs(
        frames=clip.frames, depth=depth, K=rec["K"], world_from_cam=world_from_cam,
        registered=registered, tracks=clip.tracks.astype(np.float64), visible=clip.visible,
        is_dynamic=clip.dynamic.astype(bool), sfm_points=rec["points"],
        point_ok=rec["point_inlier"].astype(bool), image_size=clip.image_size,
        mask_radius_px=mask_radius_for(clip.visible, clip.image_size))


def evaluate(clip, rec: dict, depth: np.ndarray, options: FusionOptions) -> dict:
    """Fuse one clip and score it (see the module docstring)."""
    inputs = fusion_inputs(clip, rec, depth)
    registered, world_from_cam = inputs.registered, inputs.world_from_cam
    start = time.perf_counter()
    cloud, _, fit = fuse_inputs(inputs, options)
    seconds = time.perf_counter() - start
    scale, R, t = sim3_to_gt(clip, rec, world_from_cam)
    static_pts = apply_sim3(cloud.static_points, scale, R, t)
    dyn_pts = apply_sim3(cloud.dynamic_points, scale, R, t)
    median = float(np.median(clip.depth))
    thr = 0.02 * median
    surface = np.concatenate(gt_surface(clip, static=True, every=STATIC_GT_EVERY))
    samples = voxel_sample(surface, 0.005 * median)
    rng = np.random.default_rng(0)
    sub = static_pts[rng.permutation(len(static_pts))[:MAX_EVAL_POINTS]]
    acc = float(np.median(nearest_distance(sub, surface))) if len(sub) else float("inf")
    comp = float(np.mean(nearest_distance(samples, static_pts) <= thr)) if len(sub) else 0.0
    ok = rec["point_inlier"].astype(bool) & ~clip.dynamic
    point_err = np.linalg.norm(apply_sim3(rec["points"][ok], scale, R, t)
                               - clip.points_world[ok, 0], axis=1)
    row = dict(seed=int(clip.meta.get("seed", -1)), difficulty=clip.meta.get("difficulty"),
               trajectory=clip.meta.get("trajectory"), registered=int(registered.sum()),
               aligned_frames=int(np.isfinite(fit[:, 0]).sum()),
               static_points=len(static_pts), dynamic_points=len(dyn_pts),
               acc_pct=100 * acc / median, comp_pct=100 * comp,
               ms_per_frame=1000 * seconds / clip.num_frames, median_depth=median,
               sfm_point_err_pct=100 * float(np.median(point_err)) / median)
    row["sfm_failed"] = bool(row["sfm_point_err_pct"] > SFM_FAILED_PCT)
    if clip.masks.any():
        movers = gt_surface(clip, static=False)
        mover_samples = gt_surface(clip, static=False, stride=2)
        dists, covered, total = [], 0, 0
        for f in range(clip.num_frames):
            ours = dyn_pts[cloud.dynamic_frame == f]
            if len(mover_samples[f]):
                total += len(mover_samples[f])
                covered += int((nearest_distance(mover_samples[f], ours) <= thr).sum())
            if len(ours):
                dists.append(nearest_distance(ours, movers[f]))
        d = np.concatenate(dists) if dists else np.zeros(0)
        row.update(dyn_pct=100 * float(np.median(d)) / median if len(d) else float("nan"),
                   dyn_in_pct=100 * float(np.mean(d <= thr)) if len(d) else float("nan"),
                   dyn_comp_pct=100 * covered / total if total else float("nan"))
    return row


def summarise(all_rows: list[dict]) -> dict:
    """Medians / means over the clips of one depth source whose SfM did not fail."""
    rows = [r for r in all_rows if not r["sfm_failed"]]
    def med(key: str) -> float:
        v = np.array([r[key] for r in rows if r.get(key) is not None], np.float64)
        v = v[np.isfinite(v)]
        return float(np.median(v)) if len(v) else float("nan")

    return dict(clips=len(rows), sfm_failed=len(all_rows) - len(rows), acc_pct=med("acc_pct"),
                comp_pct=med("comp_pct"),
                acc_mean_pct=float(np.mean([r["acc_pct"] for r in rows])),
                comp_mean_pct=float(np.mean([r["comp_pct"] for r in rows])),
                dyn_pct=med("dyn_pct"), dyn_in_pct=med("dyn_in_pct"),
                dyn_comp_pct=med("dyn_comp_pct"), ms_per_frame=med("ms_per_frame"),
                acc_goal_met=sum(r["acc_pct"] < 1 for r in rows),
                comp_goal_met=sum(r["comp_pct"] > 70 for r in rows))


# --- pictures ----------------------------------------------------------------------------
def render_points(points: np.ndarray, colors: np.ndarray, world_from_cam: np.ndarray,
                  K: np.ndarray, size: tuple[int, int], back: float, up: float = 0.3,
                  radius_px: int = 1, zoom: float = 1.0) -> np.ndarray:
    """[H, W, 3] uint8: points seen by a virtual camera behind (back x the median depth)
    and above a camera pose world_from_cam [4, 4] (z-buffered square splats)."""
    w, h = size
    cam_from_world = np.linalg.inv(world_from_cam)
    cam = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    median = float(np.median(cam[:, 2][cam[:, 2] > 0])) if (cam[:, 2] > 0).any() else 1.0
    tilt = np.arctan2(up, 1 + back)
    Rx = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    eye = np.array([0.0, -up * median, -back * median])
    view = (cam - eye) @ Rx.T  # pitched down by tilt, towards the scene
    z = view[:, 2]
    keep = z > 1e-6 * median
    view, z, colors = view[keep], z[keep], colors[keep]
    f = zoom * K[0, 0] * w / (2 * K[0, 2] + 1)
    u = np.round(f * view[:, 0] / z + (w - 1) / 2).astype(np.int64)
    v = np.round(f * view[:, 1] / z + (h - 1) / 2).astype(np.int64)
    image = np.full((h, w, 3), 255, np.uint8)
    zbuf = np.full((h, w), np.inf)
    order = np.argsort(-z)  # far first, near overwrite
    rgb = (np.clip(colors, 0, 1) * 255).astype(np.uint8)
    for dy in range(-radius_px, radius_px + 1):
        for dx in range(-radius_px, radius_px + 1):
            uu, vv = u[order] + dx, v[order] + dy
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            idx = order[ok]
            uu, vv = uu[ok], vv[ok]
            nearer = z[idx] < zbuf[vv, uu]
            zbuf[vv[nearer], uu[nearer]] = z[idx[nearer]]
            image[vv[nearer], uu[nearer]] = rgb[idx[nearer]]
    return image


def render_figure(path: Path, points: np.ndarray, colors: np.ndarray, frame_index: np.ndarray,
                  world_from_cam: np.ndarray, K: np.ndarray, frame: np.ndarray | None,
                  title: str, view_frame: int | None = None) -> None:
    """PNG: the input frame, the cloud (static + one frame's movers) from behind and above
    camera view_frame (default: the middle registered one), and every frame's dynamic
    points coloured by frame index over the faded static cloud."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = np.all(np.isfinite(world_from_cam), axis=(1, 2))
    mid = np.flatnonzero(ok)[ok.sum() // 2] if view_frame is None else view_frame
    size = (512, int(512 * K[1, 2] / K[0, 2]))
    dyn = frame_index >= 0
    snapshot = ~dyn | (frame_index == mid)  # static + the movers of the middle frame
    view = render_points(points[snapshot], colors[snapshot], world_from_cam[mid], K, size,
                         back=0.35, up=0.25, zoom=1.4)
    by_frame = 0.35 * colors + 0.65  # static: faded colours
    if dyn.any():
        cmap = plt.get_cmap("turbo")
        by_frame[dyn] = cmap(frame_index[dyn] / max(frame_index.max(), 1))[:, :3]
    trails = render_points(points, by_frame, world_from_cam[mid], K, size, back=0.35,
                           up=0.25, zoom=1.4)
    panels = [(view, f"fused cloud: static + dynamic points of frame {mid}"),
              (trails, "dynamic points of every frame, by frame (turbo); static faded")]
    if frame is not None:
        panels.insert(0, (frame, "input frame"))
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4.2))
    for ax, (img, name) in zip(axes, panels, strict=True):
        ax.imshow(img)
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render_saved(out_dir: Path, png: Path) -> None:
    """Render a saved run's points.ply (poses and K from its fusion inputs)."""
    from runtime.scene_fusion import load_fusion_inputs

    inputs = load_fusion_inputs(out_dir)
    cloud = read_ply(out_dir / "points.ply")
    if not len(cloud["positions"]) or not inputs.registered.any():
        raise BenchmarkError(f"{out_dir}: empty cloud or no registered frame: nothing to render")
    aligned = [t for t in range(inputs.frames.shape[0])
               if (out_dir / "depth" / f"{t:06d}.npy").is_file()
               and np.isfinite(np.load(out_dir / "depth" / f"{t:06d}.npy")).any()]
    usable = aligned or list(np.flatnonzero(inputs.registered))
    mid = int(usable[len(usable) // 2])
    frame_index = cloud.get("frame_index", np.full(len(cloud["positions"]), -1))
    render_figure(png, cloud["positions"].astype(np.float64), cloud["colors"], frame_index,
                  inputs.world_from_cam, inputs.K, inputs.frames[mid],
                  f"{out_dir.name}: {int((frame_index < 0).sum())} static + "
                  f"{int((frame_index >= 0).sum())} dynamic points, depth aligned in "
                  f"{len(aligned)} of {inputs.frames.shape[0]} frames", view_frame=mid)


def consistency_option(text: str | None, offsets: str | None = None
                       ) -> ConsistencyOptions | None:
    """--consistency: None (the default's), 'off', or 'REL_TOL,MIN_AGREEING[,avg][,median]'
    (median: the tolerance a fraction of the median depth);
    offsets: --consistency-offsets, a comma list (None: the default's)."""
    if text == "off":
        return None
    try:
        base = FusionOptions.consistency or ConsistencyOptions()
        if text is not None:
            parts = text.split(",")
            base = replace(base, rel_tol=float(parts[0]), min_agreeing=int(parts[1]),
                           average="avg" in parts[2:],
                           tol_of="median" if "median" in parts[2:] else "depth")
        if offsets is not None:
            base = replace(base, offsets=tuple(int(v) for v in offsets.split(",")))
        return base
    except (ValueError, IndexError) as err:
        raise BenchmarkError(f"--consistency {text!r} / offsets {offsets!r}: {err}") from None


# --- main --------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=8,
                        help="clips with a usable metric SfM result to evaluate")
    parser.add_argument("--max-seeds", type=int, default=40, help="eval seeds to try at most")
    parser.add_argument("--seed-start", type=int, default=None,
                        help="use the seeds from here on instead of the evaluation seeds "
                             "(e.g. 400: training-range seeds the networks never saw, to "
                             "choose settings without looking at the evaluation clips)")
    parser.add_argument("--depth", default="gt_affine,gt_distorted,auto",
                        help=f"comma list of {DEPTH_SOURCES} ('auto': builtin when listed)")
    parser.add_argument("--voxel-frac", type=float, default=FusionOptions.voxel_frac)
    parser.add_argument("--trunc-voxels", type=float, default=FusionOptions.trunc_voxels)
    parser.add_argument("--edge-rel", type=float, default=FusionOptions.edge_rel)
    parser.add_argument("--max-depth-frac", type=float, default=FusionOptions.max_depth_frac)
    parser.add_argument("--max-align-residual", type=float,
                        default=FusionOptions.max_align_residual)
    parser.add_argument("--mask-depth-rel", type=float, default=FusionOptions.mask_depth_rel)
    parser.add_argument("--mask-radius", type=float, default=None,
                        help="dynamic-mask radius in px (default: 2 track spacings)")
    parser.add_argument("--correction-sigma", type=float,
                        default=CorrectionOptions.sigma_spacings,
                        help="sparse-to-dense depth correction: spatial sigma in track "
                             "spacings; 0: scale and shift per frame only")
    parser.add_argument("--correction-depth-sigma", type=float,
                        default=CorrectionOptions.depth_sigma)
    parser.add_argument("--correction-prior", type=float,
                        default=CorrectionOptions.prior_points)
    parser.add_argument("--static-method", default=FusionOptions.static_method,
                        choices=("tsdf", "voxels"))
    parser.add_argument("--min-views", type=int, default=FusionOptions.min_views)
    parser.add_argument("--no-photometric", action="store_true",
                        help="no plane-sweep refinement of the aligned depth")
    parser.add_argument("--offsets", default=None,
                        help="plane sweep neighbour frames, comma list (default "
                             f"{','.join(map(str, PhotometricOptions.offsets))})")
    parser.add_argument("--prior-check-parallax", type=float,
                        default=PhotometricOptions.prior_check_parallax,
                        help="plane sweep: parallax of the matches that measure the prior's "
                             "error (0: off)")
    parser.add_argument("--propagate-sigma", type=float,
                        default=PhotometricOptions.propagate_sigma,
                        help="where the sweep's precise matches find the prior clearly "
                             "off, their correction spread over their surfaces with a "
                             "Gaussian of this fraction of the long side (0: off)")
    parser.add_argument("--consistency", default=None,
                        help="multi-view depth check before static fusion: "
                             "'off' or REL_TOL,MIN_AGREEING[,avg][,median] (median: of the "
                             "median depth; default: FusionOptions')")
    parser.add_argument("--max-static-frames", type=int,
                        default=FusionOptions.max_static_frames,
                        help="static cloud from at most this many evenly spaced frames (0: all)")
    parser.add_argument("--consistency-offsets", default=None,
                        help="neighbour frames of the depth check, comma list (default "
                             f"{','.join(map(str, ConsistencyOptions.offsets))})")
    parser.add_argument("--set", dest="settings", action="append", default=[],
                        metavar="SECTION.FIELD=VALUE",
                        help="override a FusionOptions field after the flags above, nested "
                             "with dots, value as JSON (e.g. photometric.best_of=3); "
                             "repeatable")
    parser.add_argument("--cache", type=Path, default=Path("runs/fusion_bench"))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/fusion.json"))
    parser.add_argument("--render-synth", type=Path, default=None,
                        help="also render the first clip with movers on > 5 %% of the pixels "
                             "(gt_distorted) to this PNG")
    parser.add_argument("--render-ply", type=Path, default=None,
                        help="only render OUTPUT_DIR/points.ply of a saved run to --png")
    parser.add_argument("--render-seed", type=int, default=None,
                        help="only render this generated clip (gt_distorted) to --png")
    parser.add_argument("--png", type=Path, default=None)
    parser.add_argument("-v", "--verbose", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(message)s")
    try:
        if args.render_ply is not None:
            if args.png is None:
                raise BenchmarkError("--render-ply needs --png")
            render_saved(args.render_ply, args.png)
            return 0
        options = FusionOptions(voxel_frac=args.voxel_frac, trunc_voxels=args.trunc_voxels,
                                edge_rel=args.edge_rel, mask_depth_rel=args.mask_depth_rel,
                                max_depth_frac=args.max_depth_frac,
                                max_align_residual=args.max_align_residual,
                                mask_radius_px=args.mask_radius,
                                correction=CorrectionOptions(
                                    sigma_spacings=args.correction_sigma,
                                    depth_sigma=args.correction_depth_sigma,
                                    prior_points=args.correction_prior)
                                if args.correction_sigma > 0 else None,
                                photometric=None if args.no_photometric
                                else PhotometricOptions(
                                    **({} if args.offsets is None else {"offsets": tuple(
                                        int(v) for v in args.offsets.split(","))}),
                                    prior_check_parallax=args.prior_check_parallax,
                                    propagate_sigma=args.propagate_sigma),
                                static_method=args.static_method, min_views=args.min_views,
                                max_static_frames=args.max_static_frames,
                                consistency=consistency_option(args.consistency,
                                                               args.consistency_offsets))
        options = apply_overrides(options, args.settings)
        if args.render_seed is not None:
            if args.png is None:
                raise BenchmarkError("--render-seed needs --png")
            clip = synth.generate_clip(args.render_seed, num_frames=NUM_FRAMES,
                                       image_size=IMAGE_SIZE, num_tracks=NUM_TRACKS)
            clip.meta.setdefault("seed", args.render_seed)
            render_synth(clip, reconstruct_cached(clip, args.render_seed, args.cache),
                         "gt_distorted", options, args.png)
            return 0
        sources = []
        for name in args.depth.split(","):
            if name == "auto":
                if depth_model_listed():
                    sources.append("builtin")
            elif name in DEPTH_SOURCES:
                sources.append(name)
            else:
                raise BenchmarkError(f"unknown depth source {name!r}; valid: {DEPTH_SOURCES}")
        rows: dict[str, list[dict]] = {s: [] for s in sources}
        skipped = []
        rendered = False
        seeds = (synth.eval_seeds(args.max_seeds) if args.seed_start is None
                 else range(args.seed_start, args.seed_start + args.max_seeds))
        for seed in seeds:
            if min(sum(not x["sfm_failed"] for x in r) for r in rows.values()) >= args.clips:
                break  # enough clips with a usable SfM result
            clip = synth.generate_clip(seed, num_frames=NUM_FRAMES, image_size=IMAGE_SIZE,
                                       num_tracks=NUM_TRACKS)
            clip.meta.setdefault("seed", seed)
            rec = reconstruct_cached(clip, seed, args.cache)
            status = str(rec["status"])
            if status != "ok":
                skipped.append(dict(seed=seed, trajectory=clip.meta.get("trajectory"),
                                    status=status))
                log.info("seed %d (%s): SfM status %s, skipped", seed,
                         clip.meta.get("trajectory"), status)
                continue
            for source in sources:
                if source == "builtin":
                    depth = builtin_depth(clip.frames)
                else:
                    depth = corrupt_depth(clip.depth, seed, distort=source == "gt_distorted")
                row = evaluate(clip, rec, depth, options)
                row["sfm_s"] = float(rec["seconds"])
                rows[source].append(row)
                log.info("%s %s", source, row)
            if args.render_synth is not None and not rendered and clip.masks.mean() > 0.05:
                src = "gt_distorted" if "gt_distorted" in sources else sources[0]
                render_synth(clip, rec, src, options, args.render_synth)
                rendered = True
    except BenchmarkError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cols = [("source", "depth", ""), ("clips", "clips", "d"), ("sfm_failed", "SfM failed", "d"),
            ("acc_pct", "acc %", ".2f"),
            ("comp_pct", "comp %", ".1f"), ("acc_goal_met", "acc<1%", "d"),
            ("comp_goal_met", "comp>70%", "d"), ("dyn_pct", "dyn %", ".2f"),
            ("dyn_in_pct", "dyn in 2% (%)", ".1f"), ("dyn_comp_pct", "dyn comp %", ".1f"),
            ("ms_per_frame", "ms/frame", ".0f")]
    summary = {s: summarise(r) for s, r in rows.items() if r}
    print(format_table([dict(source=s, **v) for s, v in summary.items()], cols))
    clip_cols = [("seed", "seed", "d"), ("difficulty", "difficulty", ""),
                 ("trajectory", "trajectory", ""), ("sfm_point_err_pct", "SfM pts %", ".2f"),
                 ("acc_pct", "acc %", ".2f"),
                 ("comp_pct", "comp %", ".1f"), ("dyn_pct", "dyn %", ".2f"),
                 ("dyn_comp_pct", "dyn comp %", ".1f"), ("ms_per_frame", "ms/frame", ".0f")]
    for s, r in rows.items():
        print(f"\n{s}, per clip:")
        print(format_table(r, clip_cols))
    if skipped:
        print(f"\nskipped (no metric SfM): {skipped}")
    write_json(args.out, dict(run=run_info(), options=asdict(options), num_frames=NUM_FRAMES,
                              image_size=IMAGE_SIZE, num_tracks=NUM_TRACKS, summary=summary,
                              clips=rows, skipped=skipped))
    return 0


def render_synth(clip, rec: dict, source: str, options: FusionOptions, png: Path) -> None:
    """Fuse the clip again and render it (see render_figure)."""
    depth = corrupt_depth(clip.depth, int(clip.meta["seed"]), distort=source == "gt_distorted")
    inputs = fusion_inputs(clip, rec, depth)
    world_from_cam = inputs.world_from_cam
    cloud, _, _ = fuse_inputs(inputs, options)
    pts, cols, frame = cloud.combined()
    render_figure(png, pts, cols, frame, world_from_cam, rec["K"],
                  clip.frames[clip.num_frames // 2],
                  f"generated clip {clip.meta['seed']} ({clip.meta.get('difficulty')}, "
                  f"{clip.meta.get('trajectory')}), depth: {source}")


if __name__ == "__main__":
    sys.exit(main())
