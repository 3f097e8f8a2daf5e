"""COLMAP peer: SIFT + matching + incremental and global (GLOMAP) mapping via pycolmap.

Library use: `run_clip(clip_dir, work_dir)` runs feature extraction and matching once and
then every mapper on the same database, returning one `ColmapResult` a mapper;
`run_colmap(frames_dir, work_dir, mapper=...)` is the same for a bare frames folder.
Script use:

    python benchmarks/colmap_peer.py CLIP_DIR [CLIP_DIR ...] [--json OUT.json]

A clip folder holds `frames/*.png|jpg` (or KITTI's `image_l/`, or `--frames-subdir`),
`gt_poses_tum.txt` (camera-to-world TUM, timestamps frame / fps) and optionally
`intrinsics.json` with "fps". One camera is shared by all frames, intrinsics unknown
(SIMPLE_RADIAL, focal length initialised to 1.2 x the larger image side). The largest
reconstruction is kept; its poses are written as TUM (timestamp = frame index / fps,
the frame index being the position in the sorted frame names) and scored with
`metrics.pose_metrics` (Sim(3)-aligned ATE / RPE).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pycolmap

if __package__ in (None, ""):  # run as a script: make the project root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import (  # noqa: E402
    BenchmarkError,
    Column,
    clip_fps,
    find_frames_dir,
    format_table,
    list_frames,
    run_info,
    write_json,
)
from metrics.pose import (  # noqa: E402
    MIN_REGISTERED_FRACTION,
    PoseMetrics,
    pose_metrics,
    trajectory_extent,
)
from sfm.tum import read_tum, write_tum  # noqa: E402

__all__ = [
    "MAPPERS",
    "MATCHERS",
    "TABLE_COLUMNS",
    "ColmapOptions",
    "ColmapResult",
    "FeatureStage",
    "extract_and_match",
    "main",
    "map_frames",
    "registered_poses",
    "run_clip",
    "run_colmap",
    "table_row",
]

logger = logging.getLogger(__name__)

MAPPERS = ("incremental", "global")
MATCHERS = ("sequential", "exhaustive")
GT_TUM_NAME = "gt_poses_tum.txt"


@dataclass(frozen=True)
class ColmapOptions:
    """Settings of the COLMAP run; defaults are COLMAP's own except threads and seed."""

    matcher: str = "sequential"  # one of MATCHERS
    sequential_overlap: int = 10  # neighbours matched per frame (COLMAP default)
    camera_model: str = "SIMPLE_RADIAL"  # one camera for all frames
    max_num_features: int = 8192  # SIFT features per image
    # incremental mapper's initial pair (COLMAP defaults); KITTI's forward motion registers
    # nothing with them, it needs init_max_forward_motion=1.0 (see docs/benchmarks.md)
    init_min_tri_angle_deg: float = 16.0
    init_max_forward_motion: float = 0.95
    # COLMAP threads. More are faster but not repeatable: parallel extraction numbers the
    # images in the order they finish, and the mappers' results depend on that numbering.
    num_threads: int = 1
    random_seed: int = 0  # RANSAC in matching, and the mappers

    def __post_init__(self) -> None:
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher must be one of {MATCHERS}, got {self.matcher!r}")


@dataclass(frozen=True)
class FeatureStage:
    """The output of extraction + matching, shared by the mappers."""

    database_path: Path
    image_names: tuple[str, ...]  # sorted; position = frame index
    extract_s: float
    match_s: float


@dataclass(frozen=True)
class ColmapResult:
    """One mapper on one clip: registration, pose metrics (when GT is given) and timing."""

    clip: str
    mapper: str
    num_frames: int
    num_registered: int  # images with a pose in the largest reconstruction
    num_models: int  # reconstructions COLMAP returned
    num_points3d: int  # in the largest reconstruction
    metrics: PoseMetrics | None  # None without ground truth
    gt_extent: float | None  # largest distance between GT camera centres, GT units
    extract_s: float
    match_s: float
    mapping_s: float
    est_tum_path: str | None  # TUM poses of the registered frames
    error: str | None = None  # an exception raised by COLMAP, if any
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def total_s(self) -> float:
        """Extraction + matching + mapping seconds."""
        return self.extract_s + self.match_s + self.mapping_s

    @property
    def registered_fraction(self) -> float:
        """Registered frames / frames (of the GT poses when GT is given)."""
        if self.metrics is not None:
            return self.metrics.registered_fraction
        return self.num_registered / self.num_frames if self.num_frames else 0.0

    @property
    def failed(self) -> bool:
        """An error, else `metrics.failed`, else the project's rule (registered fraction < 0.8)."""
        if self.error is not None:
            return True
        if self.metrics is not None:
            return self.metrics.failed
        return self.registered_fraction < MIN_REGISTERED_FRACTION

    def to_dict(self) -> dict[str, Any]:
        """Flat record for tables and JSON: metrics fields inline, derived fields included."""
        out = asdict(self)
        out.pop("metrics")
        out.update(self.metrics.to_dict() if self.metrics is not None else {})
        out.update(
            total_s=self.total_s,
            registered_fraction=self.registered_fraction,
            failed=self.failed,
        )
        return out


class _ImageLike(Protocol):
    name: str
    has_pose: bool

    def cam_from_world(self) -> Any: ...


class _ReconstructionLike(Protocol):
    images: Any  # mapping image_id -> _ImageLike


def registered_poses(
    reconstruction: _ReconstructionLike, image_names: Sequence[str]
) -> tuple[np.ndarray, np.ndarray]:
    """Frame indices [K] (int, ascending) and world_from_cam [K, 4, 4] of the posed images.

    `image_names` gives frame order (index = position); posed images not in it are skipped.
    Works on a pycolmap.Reconstruction or anything with `.images` -> objects with `name`,
    `has_pose` and `cam_from_world()` returning something with `.matrix()` [3, 4].
    """
    index_of = {name: i for i, name in enumerate(image_names)}
    found: dict[int, np.ndarray] = {}
    for image in reconstruction.images.values():
        if not image.has_pose or image.name not in index_of:
            continue
        cam_from_world = np.eye(4)
        cam_from_world[:3, :] = np.asarray(image.cam_from_world().matrix(), dtype=float)
        found[index_of[image.name]] = np.linalg.inv(cam_from_world)
    indices = np.array(sorted(found), dtype=int)
    poses = np.array([found[i] for i in indices]).reshape(-1, 4, 4)
    return indices, poses


def extract_and_match(
    frames_dir: str | Path, work_dir: str | Path, options: ColmapOptions
) -> FeatureStage:
    """SIFT features of all frames into work_dir/database.db, then the options' matcher."""
    frames_dir, work_dir = Path(frames_dir), Path(work_dir)
    image_names = tuple(list_frames(frames_dir))
    work_dir.mkdir(parents=True, exist_ok=True)
    database_path = work_dir / "database.db"
    database_path.unlink(missing_ok=True)

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = options.num_threads
    extraction.use_gpu = False
    extraction.sift.max_num_features = options.max_num_features
    start = time.perf_counter()
    pycolmap.extract_features(
        database_path,
        frames_dir,
        image_names=list(image_names),
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )
    extract_s = time.perf_counter() - start

    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    matching.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = options.random_seed  # default -1: a new seed every run
    common = dict(verification_options=verification, device=pycolmap.Device.cpu)
    pycolmap.set_random_seed(options.random_seed)
    start = time.perf_counter()
    if options.matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.sequential_overlap
        pairing.num_threads = options.num_threads
        pycolmap.match_sequential(database_path, matching, pairing_options=pairing, **common)
    else:
        pycolmap.match_exhaustive(database_path, matching, **common)
    match_s = time.perf_counter() - start
    return FeatureStage(database_path, image_names, extract_s, match_s)


def _mapper_options(mapper: str, options: ColmapOptions) -> Any:
    if mapper == "incremental":
        pipeline = pycolmap.IncrementalPipelineOptions()
        pipeline.num_threads = options.num_threads
        pipeline.random_seed = options.random_seed
        pipeline.mapper.init_min_tri_angle = options.init_min_tri_angle_deg
        pipeline.mapper.init_max_forward_motion = options.init_max_forward_motion
        pipeline.mapper.random_seed = options.random_seed
        pipeline.triangulation.random_seed = options.random_seed
        return pipeline
    pipeline = pycolmap.GlobalPipelineOptions()
    pipeline.num_threads = options.num_threads
    pipeline.random_seed = options.random_seed
    pipeline.mapper.num_threads = options.num_threads
    pipeline.mapper.random_seed = options.random_seed
    pipeline.mapper.rotation_averaging.random_seed = options.random_seed
    pipeline.mapper.global_positioning.random_seed = options.random_seed
    pipeline.mapper.retriangulation.random_seed = options.random_seed
    pipeline.mapper.global_positioning.use_gpu = False
    pipeline.mapper.bundle_adjustment.ceres.use_gpu = False
    return pipeline


def map_frames(
    features: FeatureStage,
    frames_dir: str | Path,
    output_dir: str | Path,
    mapper: str,
    options: ColmapOptions,
) -> tuple[Any, int, float]:
    """Run one mapper on a copy of the database: (largest Reconstruction or None, models, s)."""
    if mapper not in MAPPERS:
        raise ValueError(f"mapper must be one of {MAPPERS}, got {mapper!r}")
    output_dir = Path(output_dir)
    if output_dir.exists():
        shutil.rmtree(output_dir)
    output_dir.mkdir(parents=True)
    database_path = output_dir / "database.db"  # mappers may write to it: keep the shared one
    shutil.copyfile(features.database_path, database_path)
    run = pycolmap.incremental_mapping if mapper == "incremental" else pycolmap.global_mapping
    pycolmap.set_random_seed(options.random_seed)
    start = time.perf_counter()
    models = run(database_path, Path(frames_dir), output_dir, _mapper_options(mapper, options))
    seconds = time.perf_counter() - start
    if not models:
        return None, 0, seconds
    largest = max(models.values(), key=lambda r: r.num_reg_images())
    return largest, len(models), seconds


def _score(
    result_base: dict[str, Any],
    reconstruction: Any,
    features: FeatureStage,
    est_tum_path: Path,
    fps: float,
    gt_tum: Path | None,
    error: str | None = None,
) -> ColmapResult:
    if reconstruction is not None:
        indices, poses = registered_poses(reconstruction, features.image_names)
        num_points3d = reconstruction.num_points3D()
    else:
        indices, poses, num_points3d = np.zeros(0, dtype=int), np.zeros((0, 4, 4)), 0
    write_tum(est_tum_path, indices / fps, poses)
    scores, extent = None, None
    if gt_tum is not None:
        gt_t, gt_poses = read_tum(gt_tum)
        scores = pose_metrics(gt_t, gt_poses, indices / fps, poses)
        extent = trajectory_extent(gt_poses)
    return ColmapResult(
        **result_base,
        num_registered=len(indices),
        num_points3d=num_points3d,
        metrics=scores,
        gt_extent=extent,
        est_tum_path=str(est_tum_path),
        error=error,
    )


def run_colmap(
    frames_dir: str | Path,
    work_dir: str | Path,
    mapper: str = "incremental",
    *,
    fps: float,
    gt_tum: str | Path | None = None,
    options: ColmapOptions | None = None,
    features: FeatureStage | None = None,
    clip: str | None = None,
) -> ColmapResult:
    """COLMAP on frames_dir (one mapper of MAPPERS), scored against gt_tum when given.

    Estimated timestamps are frame index / fps, to match the GT's.

    Pass `features` (from `extract_and_match`) to reuse one database across mappers;
    their extraction and matching times are then reported again in each result. A run
    that registers nothing or raises inside COLMAP is a failed result, not an exception.
    """
    if mapper not in MAPPERS:
        raise ValueError(f"mapper must be one of {MAPPERS}, got {mapper!r}")
    options = options or ColmapOptions()
    work_dir = Path(work_dir)
    if features is None:
        features = extract_and_match(frames_dir, work_dir, options)
    base: dict[str, Any] = dict(
        clip=clip or Path(frames_dir).name,
        mapper=mapper,
        num_frames=len(features.image_names),
        num_models=0,
        extract_s=features.extract_s,
        match_s=features.match_s,
        mapping_s=0.0,
        options=asdict(options),
    )
    est_tum_path = work_dir / f"{mapper}_poses_tum.txt"
    gt_path = Path(gt_tum) if gt_tum is not None else None
    start = time.perf_counter()
    try:
        reconstruction, base["num_models"], base["mapping_s"] = map_frames(
            features, frames_dir, work_dir / mapper, mapper, options
        )
    except Exception as error:  # COLMAP failures become a failed row
        logger.warning("%s mapping of %s failed: %s", mapper, frames_dir, error)
        base["mapping_s"] = time.perf_counter() - start
        return _score(base, None, features, est_tum_path, fps, gt_path, error=repr(error))
    return _score(base, reconstruction, features, est_tum_path, fps, gt_path)


def run_clip(
    clip_dir: str | Path,
    work_dir: str | Path,
    mappers: Sequence[str] = MAPPERS,
    *,
    frames_subdir: str | None = None,
    fps: float | None = None,
    options: ColmapOptions | None = None,
) -> list[ColmapResult]:
    """Features and matching once, then each mapper, on a clip folder (see module doc)."""
    for mapper in mappers:
        if mapper not in MAPPERS:
            raise ValueError(f"mapper must be one of {MAPPERS}, got {mapper!r}")
    clip_dir = Path(clip_dir)
    frames_dir = find_frames_dir(clip_dir, frames_subdir)
    list_frames(frames_dir)  # fail early on an empty folder
    clip_rate = clip_fps(clip_dir, fps)
    gt_tum = clip_dir / GT_TUM_NAME
    options = options or ColmapOptions()
    features = extract_and_match(frames_dir, work_dir, options)
    return [
        run_colmap(
            frames_dir,
            work_dir,
            mapper,
            gt_tum=gt_tum if gt_tum.is_file() else None,
            fps=clip_rate,
            options=options,
            features=features,
            clip=clip_dir.name,
        )
        for mapper in mappers
    ]


TABLE_COLUMNS: tuple[Column, ...] = (
    ("clip", "clip", ""),
    ("mapper", "mapper", ""),
    ("registered", "registered", ""),
    ("ate", "ATE", ".4f"),
    ("ate_rel_pct", "ATE / extent (%)", ".2f"),
    ("rpe_trans", "RPE trans", ".4f"),
    ("rpe_rot_deg", "RPE rot (deg)", ".3f"),
    ("failed", "failed", ""),
    ("features_s", "features+matching (s)", ".1f"),
    ("mapping_s", "mapping (s)", ".1f"),
    ("total_s", "total (s)", ".1f"),
)


def table_row(result: ColmapResult) -> dict[str, Any]:
    """The printed columns of one result."""
    row = result.to_dict()
    frames = result.metrics.num_frames if result.metrics is not None else result.num_frames
    row["registered"] = f"{result.num_registered}/{frames}"
    row["features_s"] = result.extract_s + result.match_s
    if result.metrics is not None and result.gt_extent:
        row["ate_rel_pct"] = 100.0 * result.metrics.ate / result.gt_extent
    return row


def _parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("clips", nargs="+", type=Path, help="clip folders")
    parser.add_argument("--json", type=Path, help="write all results to this JSON file")
    parser.add_argument(
        "--work-dir",
        type=Path,
        default=Path("out/colmap_peer"),
        help="databases and models go to WORK_DIR/<clip> (default %(default)s)",
    )
    parser.add_argument("--mappers", nargs="+", choices=MAPPERS, default=list(MAPPERS))
    parser.add_argument("--matcher", choices=MATCHERS, default="sequential")
    parser.add_argument(
        "--frames-subdir",
        help="frames folder inside each clip (default: the first of frames/, image_l/ that exists)",
    )
    parser.add_argument(
        "--fps", type=float, help="frame rate where a clip has no intrinsics.json fps (KITTI: 10)"
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=ColmapOptions.num_threads,
        help="COLMAP threads (default %(default)s; more are faster but not repeatable)",
    )
    parser.add_argument("--seed", type=int, default=ColmapOptions.random_seed)
    parser.add_argument(
        "--init-min-tri-angle-deg",
        type=float,
        default=ColmapOptions.init_min_tri_angle_deg,
        help="incremental mapper: initial pair triangulation angle (default %(default)s)",
    )
    parser.add_argument(
        "--init-max-forward-motion",
        type=float,
        default=ColmapOptions.init_max_forward_motion,
        help="incremental mapper: initial pair forward-motion limit (default %(default)s)",
    )
    parser.add_argument(
        "--overlap",
        type=int,
        default=ColmapOptions.sequential_overlap,
        help="sequential matcher: neighbours per frame (default %(default)s)",
    )
    parser.add_argument("--verbose", action="store_true", help="keep COLMAP's own log")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Script entry: run every clip, print the table, write JSON; returns the exit code."""
    args = _parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if not args.verbose:
        pycolmap.logging.minloglevel = 2  # warnings and errors only
    options = ColmapOptions(
        matcher=args.matcher,
        sequential_overlap=args.overlap,
        num_threads=args.threads,
        random_seed=args.seed,
        init_min_tri_angle_deg=args.init_min_tri_angle_deg,
        init_max_forward_motion=args.init_max_forward_motion,
    )
    results: list[ColmapResult] = []
    try:
        for clip in args.clips:  # check every clip before the long runs
            find_frames_dir(clip, args.frames_subdir)
            list_frames(find_frames_dir(clip, args.frames_subdir))
            clip_fps(clip, args.fps)
        for clip in args.clips:
            logger.info("COLMAP on %s ...", clip)
            results += run_clip(
                clip,
                args.work_dir / clip.name,
                args.mappers,
                frames_subdir=args.frames_subdir,
                fps=args.fps,
                options=options,
            )
    except BenchmarkError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(format_table([table_row(r) for r in results], TABLE_COLUMNS))
    if args.json:
        payload = {
            "benchmark": "colmap_peer",
            "run": run_info({"pycolmap": pycolmap.__version__}),
            "options": asdict(options),
            "results": [r.to_dict() for r in results],
        }
        write_json(args.json, payload)
        logger.info("wrote %s", args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
