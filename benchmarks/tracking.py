"""Point-tracking benchmark: the DATAP tracker against OpenCV pyramidal Lucas-Kanade.

    python benchmarks/tracking.py [--checkpoint PATH] [--clips 20] [--tracks 256]
        [--json out/tracking/benchmark.json] [--skip-synth] [--skip-real] [--skip-speed]
        [--skip-model] [--ablation] [--tune-lk]

- Generated evaluation clips (eval seeds, never trained on; read from the clip cache
  ``cache/eval_256x192`` when present, else generated): TAP-Vid delta_avg, OA, AJ ("first"
  query mode: frames after each query) for both trackers, track-level dynamic F1 for ours.
  "ours" is the network with its LK refinement at the input resolution
  (`runtime.lk_refine`, chosen on training clips); "ours_network" the network's own
  positions (the ablation; same visibility and dynamic outputs).
- Real data: BADJA joints on DAVIS camel / dog (evaluated at the annotated frames) and the
  four mgtv corners (1920x1080, resized for the model, scored in input pixels): delta_avg
  for both trackers (and the median error in input pixels).
- Speed on CPU: microseconds per frame per track for 1,024 tracks on a 48-frame 320x240
  clip, for the model (end to end: resize, encoder, windows) and for LK.

LK baseline: chained frame to frame from each query (forward; backward too for frames
before a query), a forward-backward check deciding visibility (`LKOptions`). ``--tune-lk``
grid-searches window size, pyramid levels and the check's threshold on training clips
and prints the best setting; the defaults below are its result (72 settings, 6 training
clips, 256 queries each, ranked by delta_avg + AJ: window 21, 2 levels, 4 px, sticky;
non-sticky tracking gives +1.6 points delta_avg but -2.9 AJ).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

if __package__ in (None, ""):  # run as a script: make the project root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import Column, format_table, run_info, write_json  # noqa: E402
from metrics.tracking import tapvid_metrics  # noqa: E402
from runtime.gain import compensate_frames  # noqa: E402
from runtime.lk_refine import RefineOptions  # noqa: E402

__all__ = ["LKOptions", "lk_track", "eval_synthetic", "eval_badja", "eval_mgtv", "speed", "main"]

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
EVAL_CACHE = ROOT / "cache" / "eval_256x192"
MODEL_SIZE = (256, 192)  # (W, H) model input for the generated clips (their native size)
# "ours" is the network with its LK refinement at the input resolution (runtime.lk_refine);
# "ours_network" the network's own positions (same visibility and dynamic outputs)
REFINE = RefineOptions()
REAL_MODEL_SIZE = (320, 180)  # (W, H) model input for the 16:9 real videos


@dataclass(frozen=True)
class LKOptions:
    """OpenCV pyramidal LK, chained frame to frame, with a forward-backward check."""

    win_size: int = 21
    max_level: int = 2
    fb_threshold_px: float = 4.0  # forward-backward error above this marks the point occluded
    sticky: bool = True  # True: a point that fails the check once stays lost (not updated)
    iterations: int = 30
    epsilon: float = 0.01
    gain_compensation: bool = True  # frames rescaled to their predecessor's brightness


def _lk_pass(
    gray: list[np.ndarray], query_t: np.ndarray, query_xy: np.ndarray, opt: LKOptions
) -> tuple[np.ndarray, np.ndarray]:
    """Forward pass: positions [N, T, 2] and visibility [N, T] for frames >= query."""
    T, N = len(gray), query_t.shape[0]
    H, W = gray[0].shape
    tracks = np.full((N, T, 2), np.nan, np.float32)
    visible = np.zeros((N, T), bool)
    pos = query_xy.astype(np.float32).copy()
    alive = np.ones(N, bool)
    params = dict(
        winSize=(opt.win_size, opt.win_size),
        maxLevel=opt.max_level,
        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, opt.iterations, opt.epsilon),
    )
    for t in range(T):
        started = query_t <= t
        tracks[started, t] = pos[started]
        visible[started, t] = alive[started]
        visible[query_t == t, t] = True
        if t + 1 == T:
            break
        idx = np.flatnonzero(started & (alive | (not opt.sticky)))
        if idx.size == 0:
            continue
        p0 = pos[idx].reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(gray[t], gray[t + 1], p0, None, **params)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(gray[t + 1], gray[t], p1, None, **params)
        p1, back = p1.reshape(-1, 2), back.reshape(-1, 2)
        fb = np.linalg.norm(back - p0.reshape(-1, 2), axis=1)
        inside = (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
        ok = (st[:, 0] == 1) & (st2[:, 0] == 1) & (fb < opt.fb_threshold_px) & inside
        moved = st[:, 0] == 1
        pos[idx[moved]] = p1[moved]
        alive[idx] = ok if not opt.sticky else alive[idx] & ok
    return tracks, visible


def lk_track(
    frames: np.ndarray,
    queries: np.ndarray,
    options: LKOptions | None = None,
    *,
    backward: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """LK tracks [N, T, 2] (pixels, x then y) and visibility [N, T] of queries [N, 3]
    (t, x, y) in frames [T, H, W, 3] uint8 RGB. Frames before a query are tracked backwards
    when backward is True, else they hold the query position and are marked not visible."""
    opt = options or LKOptions()
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]
    if opt.gain_compensation:
        gray = compensate_frames(gray)
    query_t = np.round(queries[:, 0]).astype(np.int64)
    tracks, visible = _lk_pass(gray, query_t, queries[:, 1:3], opt)
    T = len(gray)
    before = np.arange(T)[None] < query_t[:, None]  # [N, T]
    if backward and np.any(query_t > 0):
        back = np.flatnonzero(query_t > 0)
        tb, vb = _lk_pass(gray[::-1], T - 1 - query_t[back], queries[back, 1:3], opt)
        tb, vb = tb[:, ::-1], vb[:, ::-1]
        sel = before[back]
        tracks[back] = np.where(sel[..., None], tb, tracks[back])
        visible[back] = np.where(sel, vb, visible[back])
    else:
        tracks = np.where(before[..., None], queries[:, None, 1:3], tracks)
        visible = visible & ~before
    return tracks.astype(np.float32), visible


# ----------------------------------------------------------------------------- data


def _eval_clip(seed: int) -> dict[str, np.ndarray]:
    from models.data import CacheOptions, generate_cache, load_cached_clip

    path = generate_cache(EVAL_CACHE, [seed], CacheOptions(), progress=False)[0]
    return load_cached_clip(path)


def _subset(clip: dict, num_tracks: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    N = clip["tracks"].shape[0]
    idx = np.sort(rng.choice(N, size=min(num_tracks, N), replace=False))
    tracks, visible = clip["tracks"][idx], clip["visible"][idx]
    qf = clip["query_frame"][idx].astype(np.int64)
    queries = np.concatenate([qf[:, None].astype(np.float32), tracks[np.arange(idx.size), qf]], 1)
    return tracks, visible, clip["dynamic"][idx].astype(bool), qf, queries


def _scores(gt_tracks, gt_visible, pred_tracks, pred_visible, qf, size) -> dict[str, float]:
    gt_vis = gt_visible & np.isfinite(gt_tracks).all(-1)
    m = tapvid_metrics(
        np.nan_to_num(gt_tracks),
        gt_vis,
        pred_tracks,
        pred_visible,
        qf.astype(np.int64),
        size,
        query_mode="first",
    )
    err = np.linalg.norm(pred_tracks - gt_tracks, axis=-1)
    evaluated = gt_vis & (np.arange(gt_tracks.shape[1])[None] > qf[:, None])
    return dict(
        delta_avg=m.average_pts_within,
        oa=m.occlusion_accuracy,
        aj=m.average_jaccard,
        median_err_px=float(np.median(err[evaluated])) if evaluated.any() else np.nan,
    )


# ------------------------------------------------------------------------ benchmarks


def eval_synthetic(backend, num_clips: int, num_tracks: int, lk: LKOptions | None,
                   init: str | None = None) -> dict:
    """Mean scores of both trackers (LK skipped when lk is None) over the first num_clips
    evaluation clips; init: the model's window initialisation (None: as trained)."""
    import synth
    from models.evaluate import dynamic_auc, dynamic_f1
    from models.windows import track_video
    from runtime.lk_refine import refine_tracks

    rows = {"ours": [], "ours_network": [], "lk": []}
    for seed in tqdm(synth.eval_seeds(num_clips), desc="eval clips"):
        clip = _eval_clip(seed)
        tracks, visible, dynamic, qf, queries = _subset(clip, num_tracks, seed)
        H, W = clip["frames"].shape[1:3]
        if lk is not None:
            lk_t, lk_v = lk_track(clip["frames"], queries, lk, backward=False)
            rows["lk"].append(_scores(tracks, visible, lk_t, lk_v, qf, (W, H)))
        if backend is not None:
            res = track_video(clip["frames"], queries, backend, backward=False, init=init)
            refined = refine_tracks(clip["frames"], res.tracks, res.visible, qf,
                                    backend.input_size, REFINE)
            for name, xy in (("ours", refined), ("ours_network", res.tracks)):
                row = _scores(tracks, visible, xy, res.visible, qf, (W, H))
                row["dyn_f1"] = (dynamic_f1(res.dynamic > 0.5, dynamic) if dynamic.any()
                                 else np.nan)
                row["dyn_auc"] = dynamic_auc(res.dynamic, dynamic)
                rows[name].append(row)
    return {k: _mean(v) for k, v in rows.items() if v}


def _mean(rows: list[dict]) -> dict:
    out = {
        k: float(np.nanmean([r[k] for r in rows]))
        if any(np.isfinite(r[k]) for r in rows)
        else np.nan
        for k in rows[0]
    }
    out["clips"] = len(rows)
    return out


def _read_jpgs(folder: Path) -> np.ndarray:
    paths = sorted(folder.glob("*.jpg"))
    return np.stack([cv2.imread(str(p), cv2.IMREAD_COLOR)[:, :, ::-1] for p in paths])


def _real_scores(frames, points, vis, frame_ids, predict) -> dict[str, float]:
    """Track each point from its first visible annotated frame; score at annotated frames.

    points [P, F, 2] input px, vis [P, F], frame_ids [F] video frame numbers."""
    keep = vis.any(1)
    points, vis = points[keep], vis[keep]
    q_idx = vis.argmax(1)  # first visible annotated frame
    queries = np.concatenate(
        [frame_ids[q_idx][:, None].astype(np.float32), points[np.arange(points.shape[0]), q_idx]], 1
    )
    pred_t, pred_v = predict(frames, queries)
    H, W = frames.shape[1:3]
    return _scores(points, vis, pred_t[:, frame_ids], pred_v[:, frame_ids], q_idx, (W, H))


def _predictors(backend, lk: LKOptions) -> dict:
    from models.windows import track_video
    from runtime.lk_refine import refine_tracks

    out = {"lk": lambda f, q: lk_track(f, q, lk)}
    if backend is not None:
        last: dict = {}  # the network runs once per clip for both of our rows

        def network(f, q):
            key = (id(f), q.tobytes())
            if last.get("key") != key:
                last.update(key=key, res=track_video(f, q, backend, backward=True))
            return last["res"]

        def ours(f, q):
            res = network(f, q)
            refined = refine_tracks(f, res.tracks, res.visible, np.round(q[:, 0]).astype(int),
                                    backend.input_size, REFINE)
            return refined, res.visible

        def ours_network(f, q):
            res = network(f, q)
            return res.tracks, res.visible

        out["ours"] = ours
        out["ours_network"] = ours_network
    return out


def eval_badja(backend, lk: LKOptions) -> dict:
    """delta_avg etc. per tracker on BADJA camel and dog (DAVIS frames, 854x480)."""
    out = {}
    for seq in ("camel", "dog"):
        data = np.load(REAL / "badja" / f"{seq}_tracks.npz")
        frames = _read_jpgs(REAL / "davis" / seq / "frames")
        for name, predict in _predictors(backend, lk).items():
            out.setdefault(name, {})[seq] = _real_scores(
                frames, data["points"], data["visible"], data["frames"].astype(np.int64), predict
            )
    return out


def _read_video(path: Path) -> np.ndarray:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame[:, :, ::-1])
    cap.release()
    return np.stack(frames)


def eval_mgtv(backend, lk: LKOptions) -> dict:
    """Scores per tracker on the 4 mgtv corners (1920x1080; model input resized)."""
    data = np.load(REAL / "mgtv" / "tracks.npz")
    frames = _read_video(REAL / "mgtv" / "baseline.mp4")
    ids = data["frames"].astype(np.int64)
    return {
        name: {"mgtv": _real_scores(frames, data["points"], data["visible"], ids, predict)}
        for name, predict in _predictors(backend, lk).items()
    }


def speed(backend, lk: LKOptions, threads: int, repeats: int = 1) -> dict:
    """Microseconds per frame per track, 1,024 tracks (queries at frame 0), 48 frames 320x240."""
    import torch

    import synth
    from models.windows import track_video

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    clip = synth.generate_clip(
        synth.eval_seeds(1)[0], num_frames=48, image_size=(320, 240), num_tracks=1024, render=True
    )
    T, N = clip.frames.shape[0], 1024
    rng = np.random.default_rng(0)
    queries = np.stack([np.zeros(N), rng.uniform(0, 319, N), rng.uniform(0, 239, N)], 1)
    queries = queries.astype(np.float32)
    out = {}
    if backend is not None:
        size = backend.input_size
        backend.input_size = (320, 240)
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            track_video(clip.frames, queries, backend, backward=False, refine=REFINE)
            best = min(best, time.perf_counter() - t0)
        backend.input_size = size
        out["ours"] = dict(us_per_frame_track=best / (T * N) * 1e6, total_s=best)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        lk_track(clip.frames, queries, lk, backward=False)
        best = min(best, time.perf_counter() - t0)
    out["lk"] = dict(us_per_frame_track=best / (T * N) * 1e6, total_s=best)
    return out


def tune_lk(num_clips: int = 6, num_tracks: int = 256) -> tuple[LKOptions, list[dict]]:
    """Grid search of LKOptions on training clips (training seeds); best by delta_avg + AJ."""
    import synth
    from models.data import CacheOptions, generate_cache, load_cached_clip

    cache = ROOT / "cache" / "train_256x192"
    paths = generate_cache(
        cache, [synth.train_seed(i) for i in range(num_clips)], CacheOptions(), progress=False
    )
    clips = [load_cached_clip(p) for p in paths]
    grid = [
        LKOptions(win_size=w, max_level=lv, fb_threshold_px=fb, sticky=s)
        for w in (11, 15, 21, 31)
        for lv in (2, 3, 4)
        for fb in (1.0, 2.0, 4.0)
        for s in (False, True)
    ]
    results = []
    for opt in tqdm(grid, desc="lk grid"):
        rows = []
        for i, clip in enumerate(clips):
            tracks, visible, _, qf, queries = _subset(clip, num_tracks, i)
            H, W = clip["frames"].shape[1:3]
            t, v = lk_track(clip["frames"], queries, opt, backward=False)
            rows.append(_scores(tracks, visible, t, v, qf, (W, H)))
        results.append(dict(options=asdict(opt), **_mean(rows)))
    best = max(results, key=lambda r: r["delta_avg"] + r["aj"])
    return LKOptions(**best["options"]), results


COLUMNS: list[Column] = [
    ("data", "data", ""),
    ("tracker", "tracker", ""),
    ("delta_avg", "delta_avg", ".3f"),
    ("oa", "OA", ".3f"),
    ("aj", "AJ", ".3f"),
    ("median_err_px", "median err px", ".2f"),
    ("dyn_f1", "dyn F1", ".3f"),
    ("dyn_auc", "dyn AUC", ".3f"),
    ("us_per_frame_track", "us/frame/track", ".1f"),
]


def main(argv: list[str] | None = None) -> int:
    """CLI entry point (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="tracker weights (default: committed)")
    parser.add_argument("--clips", type=int, default=20)
    parser.add_argument("--tracks", type=int, default=256, help="queries per generated clip")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", default=str(ROOT / "out" / "tracking" / "benchmark.json"))
    parser.add_argument("--skip-synth", action="store_true")
    parser.add_argument("--skip-real", action="store_true")
    parser.add_argument("--skip-speed", action="store_true")
    parser.add_argument("--ablation", action="store_true",
                        help="also run the model with the other window initialisation")
    parser.add_argument("--skip-model", action="store_true", help="LK only")
    parser.add_argument("--tune-lk", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    import torch

    from models.predictor import DEFAULT_CHECKPOINT, TorchBackend, load_tracker

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    lk = LKOptions()
    payload: dict = {"run": run_info({"torch": torch.__version__, "opencv": cv2.__version__})}
    if args.tune_lk:
        lk, grid = tune_lk()
        payload["lk_grid"] = grid
        log.info("best LK setting: %s", lk)
    payload["lk_options"] = asdict(lk)
    backend = None
    if not args.skip_model:
        ckpt = args.checkpoint or DEFAULT_CHECKPOINT
        model = load_tracker(ckpt)
        payload["checkpoint"] = str(ckpt)
        backend = TorchBackend(model, MODEL_SIZE)
    rows = []
    if not args.skip_synth:
        synth_scores = eval_synthetic(backend, args.clips, args.tracks, lk)
        payload["synthetic"] = synth_scores
        for name, s in synth_scores.items():
            rows.append(dict(data=f"synth eval x{s['clips']}", tracker=name, **s))
    if args.ablation and backend is not None:
        trained = backend.window_init
        other = "copy" if trained == "lk" else "lk"
        s = eval_synthetic(backend, args.clips, args.tracks, None, init=other)["ours"]
        payload["ablation"] = {f"ours_init_{other}": s, "trained_init": trained}
        rows.append(dict(data=f"synth eval x{s['clips']}", tracker=f"ours, {other} init", **s))
    if not args.skip_real:
        real_backend = None if backend is None else TorchBackend(backend.model, REAL_MODEL_SIZE)
        real = eval_badja(real_backend, lk)
        for name, scores in eval_mgtv(real_backend, lk).items():
            real.setdefault(name, {}).update(scores)
        payload["real"] = real
        for name, per_seq in real.items():
            for seq, s in per_seq.items():
                rows.append(dict(data=seq, tracker=name, **s))
    if not args.skip_speed:
        sp = speed(backend, lk, args.threads)
        payload["speed"] = sp
        for name, s in sp.items():
            rows.append(dict(data="speed 48f 320x240 1024 tr", tracker=name, **s))
    rows.sort(key=lambda r: (r["data"], r["tracker"]))
    table = format_table(rows, COLUMNS)
    print(table)
    payload["table"] = table
    write_json(args.json, payload)
    log.info("wrote %s", args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
