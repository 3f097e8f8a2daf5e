"""Training data: a disk cache of generated clips and random training samples drawn from it.

Generating a 24-frame 256x192 clip costs about a second of one core, so clips are
generated once into ``cache/<name>/clip_<seed>.npz`` (by ``python -m models.data`` in
the background, or up front) and each is reused many times with random query subsets,
temporal crops and flips, and colour jitter.

Sample layout (one training example; T frames, N tracks, H x W pixels):
- frames: [T, 3, H, W] float32 in [0, 1], RGB
- tracks: [T, N, 2] float32 pixels (x, y), OpenCV pixel-centre convention; NaN where the
  point is behind the camera (masked out of the loss)
- visible: [T, N] bool
- dynamic: [N] bool
- query_frame: [N] int64
"""

from __future__ import annotations

import argparse
import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

__all__ = ["CacheOptions", "SampleOptions", "clip_arrays", "geometry_arrays", "generate_cache",
           "list_cache", "load_cached_clip", "make_sample", "main"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CacheOptions:
    """What each cached clip holds (passed to ``synth.generate_clip``)."""

    num_frames: int = 24
    image_size: tuple[int, int] = (256, 192)  # (W, H)
    num_tracks: int = 1024
    dynamic_query_fraction: float = 0.3
    geometry: bool = False  # also store depth, mover masks, K and camera poses


@dataclass(frozen=True)
class SampleOptions:
    """How one training sample is drawn from a cached clip."""

    num_frames: int = 16  # temporal crop length (<= the clip's frames)
    num_tracks: int = 256  # queries per sample
    flip_time_prob: float = 0.5  # play the crop backwards
    flip_lr_prob: float = 0.5  # mirror the image horizontally
    jitter: float = 0.15  # colour jitter strength (brightness / contrast / per-channel gain)
    noise_sigma: float = 0.01  # additive Gaussian noise, in [0, 1] intensity units
    min_visible: int = 2  # a track needs this many visible frames inside the crop


def clip_arrays(clip) -> dict[str, np.ndarray]:
    """The arrays of a ``synth.Clip`` the tracker needs (frames [T,H,W,3] uint8, tracks [N,T,2],
    visible [N,T], dynamic [N], query_frame [N])."""
    return dict(frames=clip.frames, tracks=clip.tracks.astype(np.float32),
                visible=clip.visible.astype(bool), dynamic=clip.dynamic.astype(bool),
                query_frame=clip.query_frame.astype(np.int64))


def geometry_arrays(clip) -> dict[str, np.ndarray]:
    """The ground-truth geometry of a ``synth.Clip`` for the depth and segmentation models:
    depth [T,H,W] float16 z-depth (scene units), masks [T,H,W] bool (movers), K [3,3],
    world_from_cam [T,4,4] float32 (camera-to-world, OpenCV axes)."""
    return dict(depth=clip.depth.astype(np.float16), masks=clip.masks.astype(bool),
                K=clip.K.astype(np.float32), world_from_cam=clip.world_from_cam.astype(np.float32))


def _clip_path(cache_dir: Path, seed: int) -> Path:
    return cache_dir / f"clip_{seed:010d}.npz"


def generate_cache(cache_dir: str | Path, seeds: list[int], options: CacheOptions | None = None,
                   *, progress: bool = True, workers: int = 1) -> list[Path]:
    """Generate the clips of `seeds` into cache_dir (skipping ones already there); returns paths.

    Each file is written to a temporary name and renamed, so a reader never sees a partial clip
    and an interrupted run resumes where it stopped. workers > 1: that many forked processes,
    one clip each at a time (a trainer reading the cache can start before they finish).
    """
    options = options or CacheOptions()
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    paths = [_clip_path(cache_dir, seed) for seed in seeds]
    todo = [(seed, path) for seed, path in zip(seeds, paths, strict=True) if not path.exists()]
    bar = tqdm(total=len(seeds), initial=len(seeds) - len(todo), desc="clips",
               disable=not progress)
    if workers > 1 and len(todo) > 1:
        import multiprocessing

        with multiprocessing.get_context("fork").Pool(workers, initializer=_one_thread) as pool:
            for _ in pool.imap_unordered(_write_clip_job, [(s, p, options) for s, p in todo]):
                bar.update(1)
    else:
        for seed, path in todo:
            _write_clip(seed, path, options)
            bar.update(1)
    bar.close()
    return paths


def _one_thread() -> None:
    import cv2

    cv2.setNumThreads(1)  # one process a core: OpenCV's own threads would only compete


def _write_clip_job(job: tuple[int, Path, CacheOptions]) -> None:
    _write_clip(*job)


def _write_clip(seed: int, path: Path, options: CacheOptions) -> None:
    import synth  # imported here: the cache readers do not need the generator

    clip = synth.generate_clip(seed, num_frames=options.num_frames,
                               image_size=tuple(options.image_size),
                               num_tracks=options.num_tracks,
                               dynamic_query_fraction=options.dynamic_query_fraction)
    tmp = path.with_suffix(".tmp.npz")
    arrays = clip_arrays(clip)
    if options.geometry:
        arrays.update(geometry_arrays(clip))
    np.savez(tmp, seed=np.int64(seed), **arrays)
    os.replace(tmp, path)


def list_cache(cache_dir: str | Path) -> list[Path]:
    """Sorted complete clip files in cache_dir."""
    return sorted(p for p in Path(cache_dir).glob("clip_*.npz") if not p.name.endswith(".tmp.npz"))


def load_cached_clip(path: str | Path) -> dict[str, np.ndarray]:
    """Arrays of one cached clip (see `clip_arrays`)."""
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def make_sample(clip: dict[str, np.ndarray], rng: np.random.Generator,
                options: SampleOptions | None = None) -> dict[str, np.ndarray]:
    """One random training sample (layout in the module docstring) from a cached clip."""
    options = options or SampleOptions()
    frames, tracks, visible = clip["frames"], clip["tracks"], clip["visible"]
    T_all, H, W = frames.shape[:3]
    T = min(options.num_frames, T_all)
    t0 = int(rng.integers(0, T_all - T + 1))
    frames = frames[t0:t0 + T]  # [T, H, W, 3]
    tracks = tracks[:, t0:t0 + T]  # [N, T, 2]
    visible = visible[:, t0:t0 + T]  # [N, T]
    dynamic = clip["dynamic"]
    if rng.random() < options.flip_time_prob:
        frames, tracks, visible = frames[::-1], tracks[:, ::-1], visible[:, ::-1]
    if rng.random() < options.flip_lr_prob:
        frames = frames[:, :, ::-1]
        tracks = tracks.copy()
        tracks[..., 0] = (W - 1) - tracks[..., 0]  # pixel centres: x -> W - 1 - x
    # Query: a random visible frame of each track inside the crop.
    counts = visible.sum(1)
    ok = np.flatnonzero(counts >= options.min_visible)
    if ok.size == 0:
        ok = np.flatnonzero(counts >= 1)
    chosen = rng.choice(ok, size=min(options.num_tracks, ok.size), replace=False)
    if chosen.size < options.num_tracks:  # pad by repetition so batches keep a fixed N
        chosen = np.concatenate([chosen, rng.choice(chosen, options.num_tracks - chosen.size)])
    tracks, visible, dynamic = tracks[chosen], visible[chosen], dynamic[chosen]
    # Bias queries towards early frames (as in TAP-Vid "first") but allow any visible frame.
    scores = rng.random(visible.shape) * visible  # [N, T]
    scores = scores + visible * (rng.random((visible.shape[0], 1)) < 0.5) * (
        1.0 - np.arange(T)[None, :] / T)
    query_frame = scores.argmax(1).astype(np.int64)
    img = frames.astype(np.float32) / 255.0
    if options.jitter > 0:
        j = options.jitter
        gain = 1.0 + rng.uniform(-j, j, size=(1, 1, 1, 3))
        contrast = 1.0 + rng.uniform(-j, j)
        bright = rng.uniform(-j, j) * 0.5
        mean = img.mean()
        img = (img - mean) * contrast + mean + bright
        img = img * gain
    if options.noise_sigma > 0:
        img = img + rng.normal(0, options.noise_sigma, img.shape).astype(np.float32)
    img = np.clip(img, 0.0, 1.0).astype(np.float32)
    return dict(frames=np.ascontiguousarray(img.transpose(0, 3, 1, 2)),  # [T, 3, H, W]
                tracks=np.ascontiguousarray(tracks.transpose(1, 0, 2)).astype(np.float32),
                visible=np.ascontiguousarray(visible.T),  # [T, N]
                dynamic=dynamic.astype(bool), query_frame=query_frame)


def main(argv: list[str] | None = None) -> int:
    """CLI: ``python -m models.data --out cache/train --start 0 --count 400``."""
    import synth

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="cache folder")
    parser.add_argument("--start", type=int, default=0, help="first training-seed index")
    parser.add_argument("--count", type=int, default=400)
    parser.add_argument("--eval", action="store_true", help="use evaluation seeds instead")
    parser.add_argument("--frames", type=int, default=CacheOptions.num_frames)
    parser.add_argument("--geometry", action="store_true",
                        help="also store depth, mover masks, K and poses (depth/segmentation)")
    parser.add_argument("--workers", type=int, default=1, help="generator processes")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if args.eval:
        seeds = synth.eval_seeds(args.start + args.count)[args.start:]
    else:
        seeds = [synth.train_seed(i) for i in range(args.start, args.start + args.count)]
    options = CacheOptions(num_frames=args.frames, geometry=args.geometry)
    log.info("generating %d clips into %s with %s", len(seeds), args.out, asdict(options))
    generate_cache(args.out, seeds, options, workers=args.workers)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
