"""SfM on ground-truth tracks: accuracy on evaluation clips, BA speed against Ceres, scaling.

    python benchmarks/sfm_gt_tracks.py --json out/sfm_gt_tracks.json

1. Accuracy: on `--clips` evaluation clips (synth.eval_seeds, render=False, 48-120 frames),
   GT tracks get 0.5 px Gaussian noise, 5% of the tracks become random walks and 10% of
   the dynamic tracks are labelled static (sfm.synthetic.corrupt_tracks). `sfm.reconstruct`
   runs with unknown intrinsics; ATE (Sim(3), metrics.pose via evo) relative to the GT
   trajectory's extent, focal error, registration; and two oracle floors: the ATE that BA
   reaches from the ground truth on the truly static tracks of the same noisy input, with
   the true intrinsics held and with the focal and principal point free (what any
   estimator can hope for at that noise and track count, with known / unknown intrinsics;
   see `oracle_floor`).
2. BA speed: our BA (scipy least_squares) and pycolmap.bundle_adjustment (Ceres) on the
   same problem -- the pipeline's BA input on one clip: same points, observations, initial
   values, Huber loss of the same scale, one round without outlier removal -- time and final
   cost (0.5 sum rho, the same formula for both).
3. BA scaling: frames 50..300 and tracks 1,000..20,000, from GT perturbed (0.1 deg, 1% of
   the scene depth, focal +3%) with noisy tracks, both solvers.
4. The whole SfM stage on a 300-frame clip with 5,000 tracks.

Falls back to sfm.synthetic scenes (same attributes) when `synth` is not importable.
BLAS is limited to one thread (see sfm.threads); Ceres uses its default thread count.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see sfm.threads

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import sfm.pipeline as pipeline  # noqa: E402
from sfm import PipelineOptions, reconstruct  # noqa: E402
from sfm.bundle_adjustment import (  # noqa: E402
    BAProblem,
    BundleAdjustmentOptions,
    bundle_adjust,
    robust_cost,  # noqa: E402
)
from sfm.geometry import invert_poses, posed_frames, poses_from_rt, so3_exp  # noqa: E402
from sfm.scene import Camera, Observations  # noqa: E402
from sfm.synthetic import corrupt_tracks, make_synthetic_clip  # noqa: E402

logger = logging.getLogger("sfm_gt_tracks")


# --- clips -------------------------------------------------------------------------------
def _synth():
    try:
        import synth

        synth.generate_clip  # noqa: B018
        return synth
    except (ImportError, AttributeError):
        return None


def eval_clips(n: int, num_tracks: int) -> list:
    """n evaluation clips with 48-120 frames (synth's eval seeds, else sfm.synthetic)."""
    synth = _synth()
    clips = []
    if synth is None:
        logger.warning("synth not importable: using sfm.synthetic scenes")
        motions = ["orbit", "sideways", "forward", "handheld"]
        for k in range(n):
            clips.append(
                make_synthetic_clip(
                    k, num_frames=48 + 9 * k, num_tracks=num_tracks, motion=motions[k % 4]
                )
            )
        return clips
    for seed in synth.eval_seeds(n):
        clip = synth.generate_clip(seed, render=False, num_tracks=num_tracks)
        if not 48 <= clip.num_frames <= 120:
            clip = synth.generate_clip(
                seed,
                render=False,
                num_tracks=num_tracks,
                num_frames=int(np.clip(clip.num_frames, 48, 120)),
            )
        clips.append(clip)
    return clips


def clip_meta(clip) -> dict:
    meta = getattr(clip, "meta", {}) or {}
    return {k: meta.get(k) for k in ("seed", "trajectory", "difficulty")}


def extent(world_from_cam: np.ndarray) -> float:
    c = world_from_cam[:, :3, 3]
    return float(np.max(np.linalg.norm(c[:, None] - c[None], axis=-1))) if len(c) > 1 else 0.0


def pose_errors(gt: np.ndarray, est: np.ndarray, registered: np.ndarray, fps: float) -> dict:
    """ATE (Sim(3)) and RPE via metrics.pose (evo); a local Umeyama if it is missing."""
    ts = np.arange(len(gt)) / fps
    try:
        from metrics.pose import pose_metrics

        m = pose_metrics(ts, gt, ts[registered], est[registered])
        return {
            "ate": m.ate,
            "rpe_trans": m.rpe_trans,
            "rpe_rot_deg": m.rpe_rot_deg,
            "ate_source": "metrics.pose",
        }
    except ImportError:
        return {"ate": _umeyama_ate(gt, est, registered), "ate_source": "umeyama"}


def _umeyama_ate(gt: np.ndarray, est: np.ndarray, registered: np.ndarray) -> float:
    """RMS camera-centre error after a Sim(3) Umeyama alignment of the registered frames."""
    src, dst = est[registered, :3, 3], gt[registered, :3, 3]
    mu_s, mu_d = src.mean(0), dst.mean(0)
    U, D, Vt = np.linalg.svd((dst - mu_d).T @ (src - mu_s) / len(src))
    S = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    var = ((src - mu_s) ** 2).sum()
    if var <= 0:
        return float("nan")
    s = np.trace(np.diag(D) @ S) / var * len(src)
    al = s * (src - mu_s) @ (U @ S @ Vt).T + mu_d
    return float(np.sqrt(((al - dst) ** 2).sum(1).mean()))


def rotation_errors_deg(gt: np.ndarray, est: np.ndarray, registered: np.ndarray) -> dict:
    """Camera rotation errors after the best global rotation (no translation needed).

    A Sim(3) alignment of camera centres is degenerate when the centres hardly move (a
    rotation-heavy or nearly static clip: evo raises, ATE is NaN); the orientations are
    still comparable. R_a = argmin sum |R_a R_est_i - R_gt_i|_F (projection of
    sum R_gt_i R_est_i^T onto SO(3)), then the angle of R_gt_i^T R_a R_est_i per frame.
    """
    from sfm.geometry import rotation_angle_deg

    Rg, Re = gt[registered, :3, :3], est[registered, :3, :3]
    if len(Rg) == 0:
        return {"rot_err_mean_deg": float("nan"), "rot_err_max_deg": float("nan")}
    U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", Rg, Re))
    Ra = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    err = rotation_angle_deg(np.swapaxes(Rg, 1, 2) @ (Ra[None] @ Re))
    return {"rot_err_mean_deg": float(err.mean()), "rot_err_max_deg": float(err.max())}


def oracle_floor(clip, xy: np.ndarray, outlier: np.ndarray,
                 free_intrinsics: bool = False) -> tuple[float, float]:
    """ATE (same units as pose_errors) and focal error (%) that BA reaches from the ground
    truth (poses, points and intrinsics) on the truly static tracks of the same noisy input
    (no random walks, no mislabelled movers): about the best any estimator can do on this
    clip at this noise level and track count.

    free_intrinsics False: the true intrinsics held (the floor with known intrinsics). True:
    focal and principal point refined too, without a prior (the maximum-likelihood solution
    nearest the truth: the floor with unknown intrinsics). Both run to convergence (no stall
    rule, up to 300 steps, inner point iterations): along the flat focal / principal-point
    valley the default BA stops early.

    Args:
        clip: an evaluation clip. xy: [N, T, 2] the noisy tracks the benchmark gave the
            pipeline. outlier: [N] bool, the random-walk tracks.
        free_intrinsics: refine focal and principal point instead of holding the truth.
    Returns:
        (ATE, focal error in percent of the true focal).
    """
    from sfm.inputs import parse_intrinsics, prepare_tracks

    static = ~np.asarray(clip.dynamic, bool) & ~outlier
    ts = prepare_tracks(xy, clip.visible, clip.image_size, static.astype(np.float64))
    obs = ts.observations(ts.static_weight > 0.5)
    cfw = invert_poses(clip.world_from_cam)
    P = np.asarray(clip.points_world, np.float64)
    with np.errstate(invalid="ignore"):
        X = np.nanmean(P, axis=1) if P.ndim == 3 else P  # static points do not move
    cam = parse_intrinsics(clip.K, *clip.image_size)
    opts = BundleAdjustmentOptions(refine_focal=free_intrinsics,
                                   refine_principal_point=free_intrinsics,
                                   principal_point_prior=0.0, stall_tolerance=0.0,
                                   max_iterations=300, inner_point_iterations=1)
    ba = bundle_adjust(cfw[:, :3, :3], cfw[:, :3, 3], X, cam, obs, 0, opts)
    est = invert_poses(poses_from_rt(ba.R, ba.t))
    everyone = np.ones(clip.num_frames, bool)
    ate = pose_errors(clip.world_from_cam, est, everyone, clip.fps)["ate"]
    ate = ate if np.isfinite(ate) else _umeyama_ate(clip.world_from_cam, est, everyone)
    return ate, 100 * (ba.camera.fx / clip.K[0, 0] - 1)


def run_accuracy(clips: list, seed: int, only: list[int] | None = None) -> list[dict]:
    """One row per clip (only: the clip indices to run; each keeps its own corruption seed)."""
    rows = []
    for k, clip in enumerate(clips):
        if only is not None and k not in only:
            continue
        xy, labels, outlier = corrupt_tracks(
            clip.tracks, clip.visible, clip.dynamic, clip.image_size, seed=seed + k
        )
        t0, c0 = time.perf_counter(), time.process_time()
        rec = reconstruct(xy, clip.visible, clip.image_size, static_weight=1.0 - labels)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        ext = extent(clip.world_from_cam)
        depth = float(
            np.median(
                np.linalg.norm(clip.points_world[:, 0] - clip.world_from_cam[0, :3, 3], axis=1)
            )
        )
        translates = ext > 0.01 * depth
        row = {
            **clip_meta(clip),
            "frames": clip.num_frames,
            "tracks": int(len(clip.tracks)),
            "status": rec.status,
            "registered": int(rec.registered.sum()),
            "translates": bool(translates),
            "extent": ext,
            "focal_err_pct": 100 * (rec.camera.fx / clip.K[0, 0] - 1),
            "time_s": wall,
            "cpu_s": cpu,
            "timings_s": rec.timings_s,
            "focal_px": rec.camera.fx,
            "principal_point_err_px": [rec.camera.cx - clip.K[0, 2], rec.camera.cy - clip.K[1, 2]],
            "num_rejected_tracks": rec.stats.get("num_rejected_tracks"),
            # which self-calibration paths ran (None: not on this clip)
            "camera_refit": rec.stats.get("camera_refit"),
            "focal_hypotheses": rec.stats.get("focal_hypotheses"),
        }
        row["extent_over_depth"] = ext / depth
        row["all_registered"] = bool(rec.registered.all())
        if rec.status in ("ok", "pure_rotation") and rec.registered.sum() >= 3:
            row.update(
                rotation_errors_deg(clip.world_from_cam, rec.world_from_cam, rec.registered)
            )
        if rec.status == "ok" and rec.registered.sum() >= 3:
            row.update(
                pose_errors(clip.world_from_cam, rec.world_from_cam, rec.registered, clip.fps)
            )
            if not np.isfinite(row["ate"]):  # evo's alignment refused: local Umeyama
                row["ate_evo_failed"] = True
                row["ate"] = _umeyama_ate(clip.world_from_cam, rec.world_from_cam,
                                          rec.registered)
            row["ate_pct_extent"] = 100 * row["ate"] / ext if ext > 0 else float("nan")
        if ext > 0:
            row["oracle_ate_pct_extent"] = 100 * oracle_floor(clip, xy, outlier)[0] / ext
            ate_free, focal_free = oracle_floor(clip, xy, outlier, free_intrinsics=True)
            row["oracle_free_ate_pct_extent"] = 100 * ate_free / ext
            row["oracle_free_focal_err_pct"] = focal_free
        rows.append(row)
        logger.info("clip %d: %s", k, row)
    return rows


# --- BA problems and Ceres --------------------------------------------------------------
def capture_ba_problem(clip, seed: int) -> tuple:
    """The pipeline's BA input on a corrupted clip: (R, t, points, camera, obs, root)."""
    xy, labels, _ = corrupt_tracks(
        clip.tracks, clip.visible, clip.dynamic, clip.image_size, seed=seed
    )
    captured = {}

    def grab(R, t, points, camera, obs, root, *args, **kwargs):
        captured["problem"] = (R.copy(), t.copy(), points.copy(), camera, obs, root)
        raise _Captured

    original = pipeline.bundle_adjust
    pipeline.bundle_adjust = grab
    try:
        reconstruct(xy, clip.visible, clip.image_size, static_weight=1.0 - labels)
    except _Captured:
        pass
    finally:
        pipeline.bundle_adjust = original
    return captured["problem"]


class _Captured(Exception):
    pass


def perturbed_problem(clip, seed: int) -> tuple:
    """GT poses and points perturbed, noisy static tracks, focal +3%."""
    rng = np.random.default_rng(seed)
    cfw = invert_poses(clip.world_from_cam)
    R, t = cfw[:, :3, :3].copy(), cfw[:, :3, 3].copy()
    X = clip.points_world[:, 0].astype(np.float64)
    depth = float(np.median(np.linalg.norm(X - clip.world_from_cam[0, :3, 3], axis=1)))
    R[1:] = so3_exp(np.radians(0.1) * rng.normal(size=(len(R) - 1, 3))) @ R[1:]
    t[1:] += 0.01 * depth * rng.normal(size=(len(R) - 1, 3))
    X += 0.01 * depth * rng.normal(size=X.shape)
    keep = clip.visible & ~clip.dynamic[:, None]
    track, frame = np.nonzero(keep)
    xy = clip.tracks[track, frame].astype(np.float64) + rng.normal(0, 0.5, (len(track), 2))
    obs = Observations(track, frame, xy, np.ones(len(track)))
    cam = Camera.centred(clip.width, clip.height, 1.03 * clip.K[0, 0])
    return R, t, X, cam, obs, 0


def _active(problem) -> Observations:
    R, t, X, cam, obs, root = problem
    posed = posed_frames(R, t)
    ok = posed[obs.frame] & np.isfinite(X[obs.track]).all(axis=1) & (obs.weight > 0)
    counts = np.bincount(obs.track[ok], minlength=len(X))
    ok &= counts[obs.track] >= 2
    return obs.subset(ok)


def run_ours(problem, loss: str, scale: float, max_iterations: int) -> dict:
    R, t, X, cam, _, root = problem
    obs = _active(problem)
    opts = BundleAdjustmentOptions(
        loss=loss, loss_scale_px=scale, num_rounds=1, max_iterations=max_iterations
    )
    t0, c0 = time.perf_counter(), time.process_time()
    res = bundle_adjust(R, t, X, cam, obs, root, opts)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "time_s": wall,
        "cpu_s": cpu,
        "initial_cost": res.initial_cost,
        "final_cost": res.final_cost,
        "iterations": res.num_evaluations,
        "focal_px": res.camera.fx,
        "observations": len(obs),
    }


def run_ceres(problem, loss: str, scale: float, max_iterations: int) -> dict | None:
    try:
        import pycolmap
    except ImportError:
        return None
    R, t, X, cam, _, root = problem
    obs = _active(problem)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(
            model="SIMPLE_PINHOLE",
            width=cam.width,
            height=cam.height,
            params=[cam.fx, cam.cx, cam.cy],
            camera_id=1,
        )
    )
    order = np.lexsort((obs.track, obs.frame))
    fr, tr, xy = obs.frame[order], obs.track[order], obs.xy[order]
    frames = np.unique(fr)
    starts = np.searchsorted(fr, frames)
    ends = np.r_[starts[1:], len(fr)]
    elements: dict[int, list] = {}
    for f, s, e in zip(frames, starts, ends, strict=True):
        img = pycolmap.Image(name=f"{f:06d}", keypoints=xy[s:e], camera_id=1, image_id=int(f) + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(R[f]), t[f]))
        for k, j in enumerate(tr[s:e]):
            elements.setdefault(int(j), []).append((int(f) + 1, k))
    ids = {}
    for j, els in elements.items():
        track = pycolmap.Track()
        for image_id, k in els:
            track.add_element(image_id, k)
        ids[j] = rec.add_point3D(X[j], track)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = True
    opts.refine_principal_point = False
    opts.refine_extra_params = False
    opts.print_summary = False
    opts.ceres.loss_function_type = {
        "huber": pycolmap.LossFunctionType.HUBER,
        "linear": pycolmap.LossFunctionType.TRIVIAL,
        "soft_l1": pycolmap.LossFunctionType.SOFT_L1,
        "cauchy": pycolmap.LossFunctionType.CAUCHY,
    }[loss]
    opts.ceres.loss_function_scale = scale
    opts.ceres.solver_options.max_num_iterations = max_iterations
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.set_constant_rig_from_world_pose(int(root) + 1)
    adjuster = pycolmap.create_default_bundle_adjuster(opts, config, rec)
    t0, c0 = time.perf_counter(), time.process_time()
    summary = adjuster.solve()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    # final cost with our formula from Ceres' solution
    R2, t2 = R.copy(), t.copy()
    for image_id, image in rec.images.items():
        pose = image.cam_from_world()
        R2[image_id - 1] = pose.rotation.matrix()
        t2[image_id - 1] = pose.translation
    X2 = X.copy()
    for j, pid in ids.items():
        X2[j] = rec.point3D(pid).xyz
    f2 = float(rec.camera(1).params[0])
    cam2 = Camera(cam.width, cam.height, f2, f2, cam.cx, cam.cy)
    tracks = np.unique(obs.track)
    prob = BAProblem(R2, obs, np.unique(np.r_[obs.frame, root]), root, tracks, cam2, False, False)
    cost = robust_cost(prob.errors(prob.pack(t2, X2, cam2), t2), loss, scale)
    report = summary.ceres_summary if hasattr(summary, "ceres_summary") else None
    iterations = None
    if report is not None and hasattr(report, "iterations"):
        iterations = len(report.iterations)
    return {
        "time_s": wall,
        "cpu_s": cpu,
        "final_cost": cost,
        "iterations": iterations,
        "focal_px": f2,
        "observations": len(obs),
    }


def compare(problem, loss: str, scale: float, max_iterations: int) -> dict:
    ours = run_ours(problem, loss, scale, max_iterations)
    ceres = run_ceres(problem, loss, scale, max_iterations)
    row = {"ours": ours, "ceres": ceres}
    if ceres is not None:
        row["time_ratio"] = ours["time_s"] / ceres["time_s"]
        row["cpu_ratio"] = ours["cpu_s"] / ceres["cpu_s"]
        row["cost_rel_diff"] = (ours["final_cost"] - ceres["final_cost"]) / ceres["final_cost"]
    return row


def scaling_clip(frames: int, tracks: int, seed: int):
    synth = _synth()
    if synth is None:
        return make_synthetic_clip(seed, num_frames=frames, num_tracks=tracks, motion="orbit")
    return synth.generate_clip(
        seed, render=False, num_frames=frames, num_tracks=tracks, trajectory="orbit"
    )


# --- report ------------------------------------------------------------------------------
def _fmt(v, spec=".3f"):
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return format(v, spec) if isinstance(v, float) else str(v)


def print_tables(result: dict) -> None:
    acc = result.get("accuracy", [])
    if acc:
        print("\n## Accuracy (unknown intrinsics; 0.5 px noise, 5% random walks, 10% mislabels)")
        print(
            "| seed | trajectory | difficulty | frames | extent / depth | status | registered "
            "| ATE % extent | floor %, true K | floor %, free K (focal err %) "
            "| rot. err. mean / max deg | focal err % | time s |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in acc:
            print(
                f"| {r['seed']} | {r['trajectory']} | {r['difficulty']} | {r['frames']} | "
                f"{_fmt(r.get('extent_over_depth'))} | "
                f"{r['status']} | {r['registered']}/{r['frames']} | "
                f"{_fmt(r.get('ate_pct_extent'))} | {_fmt(r.get('oracle_ate_pct_extent'))} | "
                f"{_fmt(r.get('oracle_free_ate_pct_extent'))} "
                f"({_fmt(r.get('oracle_free_focal_err_pct'), '+.2f')}) | "
                f"{_fmt(r.get('rot_err_mean_deg'))} / "
                f"{_fmt(r.get('rot_err_max_deg'))} | {_fmt(r['focal_err_pct'], '+.2f')} | "
                f"{_fmt(r['time_s'], '.1f')} |"
            )
    for key, title in (("ba_compare", "BA vs Ceres on the pipeline's BA problem"),):
        if key in result:
            r = result[key]
            print(f"\n## {title}")
            _print_compare([("pipeline problem", r)])
    if "ba_scaling" in result:
        print("\n## BA scaling (GT perturbed, both solvers)")
        _print_compare(
            [(f"{r['frames']} frames x {r['tracks']} tracks", r) for r in result["ba_scaling"]]
        )
    if "full_sfm_300x5000" in result:
        r = result["full_sfm_300x5000"]
        print(
            f"\n## Whole SfM, 300 frames x 5000 tracks: {r['time_s']:.1f} s wall, "
            f"{r.get('cpu_s', float('nan')):.1f} s CPU "
            f"({r['status']}, {r['registered']}/300 registered, "
            f"ATE {_fmt(r.get('ate_pct_extent'))}% of extent)"
        )
        print("stages: " + ", ".join(f"{k} {v:.1f}s" for k, v in r["timings_s"].items()))


def _print_compare(rows: list) -> None:
    print(
        "| problem | obs | ours s (cpu) | Ceres s (cpu) | ratio wall (cpu) | ours cost "
        "| Ceres cost | rel. diff |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, r in rows:
        o, c = r["ours"], r["ceres"] or {}
        print(
            f"| {name} | {o['observations']} | {o['time_s']:.2f} ({o['cpu_s']:.2f}) | "
            f"{_fmt(c.get('time_s'), '.2f')} ({_fmt(c.get('cpu_s'), '.2f')}) | "
            f"{_fmt(r.get('time_ratio'), '.1f')} ({_fmt(r.get('cpu_ratio'), '.1f')}) | "
            f"{o['final_cost']:.6g} | {_fmt(c.get('final_cost'), '.6g')} | "
            f"{_fmt(r.get('cost_rel_diff'), '.1e')} |"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--clips", type=int, default=8)
    p.add_argument("--tracks", type=int, default=1024, help="tracks per evaluation clip")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", type=int, nargs="+", default=None, metavar="INDEX",
                   help="accuracy on these clip indices only (0-based; same seeds as a full run)")
    p.add_argument("--json", default="out/sfm_gt_tracks.json")
    p.add_argument(
        "--parts",
        nargs="*",
        default=["accuracy", "compare", "scaling", "full"],
        choices=["accuracy", "compare", "scaling", "full"],
    )
    p.add_argument("--scaling-frames", type=int, nargs="*", default=[50, 100, 200, 300])
    p.add_argument("--scaling-tracks", type=int, nargs="*", default=[1000, 5000, 20000])
    p.add_argument(
        "--scaling-base",
        type=int,
        nargs=2,
        default=[100, 1000],
        metavar=("FRAMES", "TRACKS"),
        help="fixed size of the other axis",
    )
    p.add_argument("--max-iterations", type=int, default=100)
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    result: dict = {
        "command": " ".join(sys.argv),
        "options": PipelineOptions().to_dict(),
        "synth": _synth() is not None,
    }
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)

    def save():
        out.write_text(json.dumps(result, indent=2, default=float))

    clips = eval_clips(args.clips, args.tracks) if {"accuracy", "compare"} & set(args.parts) else []
    if "accuracy" in args.parts:
        result["accuracy"] = run_accuracy(clips, args.seed, args.only)
        save()
    if "compare" in args.parts:
        problem = capture_ba_problem(clips[0], args.seed)
        result["ba_compare"] = compare(problem, "huber", 1.0, args.max_iterations)
        save()
    if "scaling" in args.parts:
        rows = []
        base_f, base_n = args.scaling_base
        sizes = [(f, base_n) for f in args.scaling_frames]
        sizes += [(base_f, n) for n in args.scaling_tracks if (base_f, n) not in sizes]
        for frames, tracks in sizes:
            clip = scaling_clip(frames, tracks, args.seed + 7)
            row = compare(perturbed_problem(clip, args.seed), "huber", 1.0, args.max_iterations)
            row.update(frames=frames, tracks=tracks)
            rows.append(row)
            logger.info("scaling %s", row)
            result["ba_scaling"] = rows
            save()
    if "full" in args.parts:
        clip = scaling_clip(300, 5000, args.seed + 11)
        xy, labels, _ = corrupt_tracks(
            clip.tracks, clip.visible, clip.dynamic, clip.image_size, seed=args.seed
        )
        t0, c0 = time.perf_counter(), time.process_time()
        rec = reconstruct(xy, clip.visible, clip.image_size, static_weight=1.0 - labels)
        row = {
            "time_s": time.perf_counter() - t0,
            "cpu_s": time.process_time() - c0,
            "load_average": os.getloadavg(),
            "status": rec.status,
            "registered": int(rec.registered.sum()),
            "timings_s": rec.timings_s,
            "focal_err_pct": 100 * (rec.camera.fx / clip.K[0, 0] - 1),
        }
        if rec.status == "ok":
            row.update(
                pose_errors(clip.world_from_cam, rec.world_from_cam, rec.registered, clip.fps)
            )
            row["ate_pct_extent"] = 100 * row["ate"] / extent(clip.world_from_cam)
        result["full_sfm_300x5000"] = row
        save()
    print_tables(result)
    print(f"\nJSON: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
