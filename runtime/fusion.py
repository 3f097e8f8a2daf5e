"""Depth fusion: per-frame depth aligned to the SfM scale, static depth fused into one
cloud with Open3D's TSDF, dynamic depth kept per frame with its frame index.

Conventions as everywhere: pixels x right / y down with pixel centres on integers,
OpenCV camera axes, `world_from_cam` [T, 4, 4] camera-to-world, depth = z-depth.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sfm.parallel import parallel_map

from .depth_correction import CorrectionOptions
from .multiview_depth import ConsistencyOptions
from .photometric_depth import PhotometricOptions

if TYPE_CHECKING:
    import open3d as o3d

__all__ = ["FusionOptions", "align_depth_scale_shift", "backproject", "depth_edges",
           "median_depth", "fuse_static", "fuse_static_points", "clean_cloud",
           "dynamic_points", "write_ply", "read_ply"]

Progress = Callable[[int], None]  # called with the number of frames just done
TSDF_BLOCK_RESOLUTION = 8  # voxels per block side (16: about as fast, a little more memory)
STATIC_METHODS = ("tsdf", "voxels")
TSDF_MIN_WEIGHT = 1.0  # surface voxels seen by at least one frame, as the legacy volume


@dataclass(frozen=True)
class FusionOptions:
    """Fusion settings; lengths are fractions of the median scene depth so that they
    work in whatever units the SfM reconstruction has."""

    voxel_frac: float = 0.007  # voxel size / median depth (benchmarks/fusion.py; the TSDF
    #   was tuned at 0.01)
    trunc_voxels: float = 8.0  # TSDF truncation, in voxels
    max_depth_frac: float = 4.0  # ignore depth beyond this x median depth
    max_align_residual: float = 0.2  # frames whose aligned depth misses their static SfM
    #   points by more than this (median relative error) are not fused: a depth map that
    #   disagrees with the reconstruction adds a misplaced surface (generated clip
    #   many_movers_1000000006, focal 0.35x the truth: every frame 22-35 % off, a 3.2 M point
    #   cloud of swept walls and 172 s of TSDF; good runs 3-17 %); 0: fuse every frame
    outlier_neighbours: int = 16
    outlier_std_ratio: float = 2.5
    dynamic_stride_px: int = 2  # sample every n-th pixel of dynamic regions
    edge_rel: float = 0.1  # drop pixels whose depth jumps by more than this x depth to a
    #                        neighbour (flying pixels at depth discontinuities); 0: keep all
    mask_radius_px: float | None = None  # dynamic-mask radius in work pixels; None: the
    #                                      saved one (3 track spacings)
    mask_depth_rel: float = 0.2  # dynamic masks follow depth edges: this relative depth
    #                              difference counts as one mask radius; 0: image only
    dynamic: bool = True  # add the per-frame points of the dynamic regions
    static_method: str = "voxels"  # "voxels" (`fuse_static_points`) or "tsdf" (Open3D's
    #   TSDF; with the built-in depth 5.7 % accuracy / 38 % completeness on 8 training-range
    #   clips against 3.0 % / 51 % for voxels, with GT-like depth 0.60 % / 98 % vs 0.69 / 88)
    min_views: int = 2  # "voxels": frames a voxel needs
    correction: CorrectionOptions | None = CorrectionOptions()  # aligned depth corrected
    #   towards the static SfM points between them (runtime/depth_correction.py); None:
    #   one scale and shift per frame only
    photometric: PhotometricOptions | None = PhotometricOptions()  # then refined by a local
    #   plane sweep against neighbour frames (runtime/photometric_depth.py); None: off
    consistency: ConsistencyOptions | None = ConsistencyOptions()  # the static part fused
    #   from depth that two neighbour frames' depth confirms to 4 % (runtime/
    #   multiview_depth.py; benchmarks/fusion.py); None: off
    max_static_frames: int = 0  # the static cloud from at most this many evenly spaced
    #   registered frames (their depth refined and checked against each other; the others
    #   give dynamic points only, from their aligned depth): a long clip's neighbouring
    #   frames see the same surfaces; 0: every frame
    chunk_frames: int = 32  # a fresh TSDF volume every this many frames, its points kept:
    #                         memory stays bounded on long clips (the grid grows with the
    #                         surface it has seen; the legacy volume of one 48-frame 320x240
    #                         clip took 1.5 GB); 0: one volume for the whole clip

    def __post_init__(self) -> None:
        for name in ("voxel_frac", "trunc_voxels", "max_depth_frac", "outlier_std_ratio"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.max_static_frames < 0:
            raise ValueError(f"max_static_frames must be >= 0 (0 = every frame), got "
                             f"{self.max_static_frames}")
        if self.chunk_frames < 0:
            raise ValueError(f"chunk_frames must be >= 0 (0 = one volume), got "
                             f"{self.chunk_frames}")
        if self.dynamic_stride_px < 1 or self.outlier_neighbours < 1:
            raise ValueError("dynamic_stride_px and outlier_neighbours must be at least 1")
        if self.edge_rel < 0 or self.mask_depth_rel < 0 or self.max_align_residual < 0:
            raise ValueError("edge_rel, mask_depth_rel and max_align_residual must be >= 0 "
                             f"(0 = off), got {self.edge_rel}, {self.mask_depth_rel} and "
                             f"{self.max_align_residual}")
        if self.static_method not in STATIC_METHODS:
            raise ValueError(f"static_method must be one of {STATIC_METHODS}, got "
                             f"{self.static_method!r}")
        if self.min_views < 1:
            raise ValueError(f"min_views must be at least 1, got {self.min_views}")
        if self.mask_radius_px is not None and not self.mask_radius_px > 0:
            raise ValueError(f"mask_radius_px must be positive, got {self.mask_radius_px}")


def align_depth_scale_shift(depth: np.ndarray, target_z: np.ndarray,
                            iterations: int = 10, huber_rel: float = 0.05
                            ) -> tuple[float, float, np.ndarray]:
    """Robust scale and shift with target_z ~ scale * depth + shift.

    depth, target_z: [M] network depth and SfM depth at the same pixels. IRLS with
    Huber weights (threshold huber_rel x median target depth), then two refits on the
    inliers (residual under 3x the threshold); returns scale, shift, inlier mask [M].
    A closed-form weighted least squares per iteration is all this needs (scipy's
    least_squares would work too, at ten times the cost per frame).
    """
    depth = np.asarray(depth, np.float64)
    target_z = np.asarray(target_z, np.float64)
    if depth.shape != target_z.shape or depth.ndim != 1:
        raise ValueError(f"depth and target_z must be [M] of one shape, got {depth.shape} "
                         f"and {target_z.shape}")
    ok = np.isfinite(depth) & np.isfinite(target_z)
    if ok.sum() < 3:
        raise ValueError(f"need at least 3 finite correspondences, got {int(ok.sum())}")
    d, z = depth[ok], target_z[ok]
    threshold = huber_rel * float(np.median(np.abs(z)))
    weights = np.ones_like(d)
    scale, shift = 1.0, 0.0
    for k in range(iterations):
        a = np.column_stack([d, np.ones_like(d)]) * np.sqrt(weights)[:, None]
        scale, shift = np.linalg.lstsq(a, z * np.sqrt(weights), rcond=None)[0]
        residual = np.abs(scale * d + shift - z)
        if k < iterations - 2:
            weights = np.where(residual <= threshold, 1.0,
                               threshold / np.maximum(residual, 1e-12))
        else:  # Huber still feels gross outliers: finish on the inliers alone
            weights = (residual < 3 * threshold).astype(np.float64)
    inlier = np.zeros(len(depth), bool)
    inlier[np.flatnonzero(ok)] = np.abs(scale * d + shift - z) < 3 * threshold
    return float(scale), float(shift), inlier


def _open3d():
    """The open3d module, imported on first use: `import open3d` takes 2-2.5 s here, which
    runs that never fuse (library use with fuse=False, bad input, static cameras) should
    not pay.

    Most of that is two subpackages that `open3d/__init__.py` imports unconditionally and
    fusion never uses: `open3d.ml` (Open3D-ML's dataset classes, which pull in
    scikit-learn) and `open3d.visualization` (its plotly/dash viewers; 0.75 s of a 1.3 s
    import). Placeholders stand in for them during the import and are removed after, so
    that an application embedding the runtime can still import either itself (it then
    loads for real)."""
    if "open3d" not in sys.modules:
        placeholders = {name: types.ModuleType(name) for name in _OPEN3D_UNUSED
                        if name not in sys.modules}
        sys.modules.update(placeholders)
        try:
            import open3d
        finally:
            parent = sys.modules.get("open3d")
            for name, placeholder in placeholders.items():
                if sys.modules.get(name) is placeholder:
                    del sys.modules[name]
                attr = name.rpartition(".")[2]
                if parent is not None and getattr(parent, attr, None) is placeholder:
                    delattr(parent, attr)
    import open3d
    import open3d.core  # noqa: F401  (o3d.core below)

    return open3d


#: open3d subpackages its __init__ imports that fusion does not need (see `_open3d`)
_OPEN3D_UNUSED = ("open3d.ml", "open3d.visualization")


def _new_grid(voxel: float) -> o3d.t.geometry.VoxelBlockGrid:
    """An empty TSDF grid with colour. Open3D's tensor VoxelBlockGrid rather than the
    legacy ScalableTSDFVolume: the same TSDF in less time and memory (docs/benchmarks.md,
    Fusion); its hash map grows past the initial block count by itself."""
    o3d = _open3d()
    o3c = o3d.core
    return o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight", "color"), (o3c.float32, o3c.float32, o3c.float32),
        ((1), (1), (3)), voxel, TSDF_BLOCK_RESOLUTION, 1000, o3c.Device("CPU:0"))


def median_depth(depths: np.ndarray, step_px: int = 4) -> float:
    """Median of the valid (finite, positive) depth of depths [T, H, W], from every
    step_px-th pixel (a full-resolution mask and copy of 1,000 frames of 480x360 would
    take 0.9 GB); NaN when there is none."""
    sample = np.asarray(depths[:, ::step_px, ::step_px], np.float32)
    valid = sample[np.isfinite(sample) & (sample > 0)]
    return float(np.median(valid)) if valid.size else float("nan")


def backproject(depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
                mask: np.ndarray | None = None, stride_px: int = 1
                ) -> tuple[np.ndarray, np.ndarray]:
    """World points [M, 3] of the pixels of depth [H, W] (where mask [H, W] and depth > 0),
    every stride_px-th pixel; also their pixel coordinates [M, 2] (x, y)."""
    h, w = depth.shape
    ys, xs = np.mgrid[0:h:stride_px, 0:w:stride_px]
    z = depth[ys, xs]
    keep = np.isfinite(z) & (z > 0)
    if mask is not None:
        keep &= mask[ys, xs]
    xs, ys, z = xs[keep], ys[keep], z[keep].astype(np.float64)
    cam = np.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], axis=1)
    world = cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    return world, np.stack([xs, ys], axis=1)


def depth_edges(depth: np.ndarray, rel_threshold: float) -> np.ndarray:
    """[H, W] bool: pixels of depth [H, W] whose depth differs from one of its 8 neighbours
    by more than rel_threshold x its own depth (either side of a discontinuity; NaN and
    non-positive neighbours count as a jump)."""
    d = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float64)
    padded = np.pad(d, 1, mode="edge")
    h, w = d.shape
    jump = np.zeros((h, w), bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            nb = padded[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
            with np.errstate(invalid="ignore"):
                jump |= ~(np.abs(nb - d) <= rel_threshold * d)
    return jump & np.isfinite(d)


def _fusable(depth: np.ndarray, static_mask: np.ndarray, world_from_cam: np.ndarray,
             depth_max: float, options: FusionOptions) -> np.ndarray | None:
    """Pixels [h, w] of one frame that go into the static cloud: static, with a depth in
    (0, depth_max) (NaN: no), off depth edges; None when the frame is not registered."""
    if not np.all(np.isfinite(world_from_cam)):
        return None
    keep = static_mask & (depth > 0) & (depth < depth_max)
    if options.edge_rel > 0:
        keep &= ~depth_edges(depth, options.edge_rel)
    return keep


def fuse_static(frames: np.ndarray, depths: np.ndarray, static_masks: np.ndarray,
                K: np.ndarray, world_from_cam: np.ndarray,
                options: FusionOptions = FusionOptions(),
                progress: Progress | None = None, median: float | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """TSDF fusion of the static depth: points [M, 3] and colours [M, 3] in [0, 1].

    frames [T, H, W, 3] uint8 RGB, depths [T, H, W] aligned z-depth (NaN or 0 = none),
    static_masks [T, H, W] bool, world_from_cam [T, 4, 4] (NaN rows are skipped).
    Pixels at depth discontinuities (`depth_edges`, options.edge_rel) are left out.
    Every options.chunk_frames frames the volume's points are extracted (voxel-downsampled)
    and a fresh volume starts, so memory does not grow with the clip's length.
    progress(1) is called after each frame. median: `median_depth(depths)` when the caller
    has it already (it sizes the voxels).
    """
    t, h, w = depths.shape
    median = median_depth(depths) if median is None else median
    if not np.isfinite(median):
        return np.zeros((0, 3)), np.zeros((0, 3))
    voxel = options.voxel_frac * median
    depth_max = options.max_depth_frac * median
    o3d = _open3d()
    o3c = o3d.core
    intrinsic = o3c.Tensor(np.asarray(K, np.float64))
    chunk = options.chunk_frames or t
    points, colors = [], []
    grid = None
    for i in range(t):
        if progress is not None:
            progress(1)
        if grid is None:
            grid = _new_grid(voxel)
        frame_depth = depths[i]  # read once: it may be computed on access (CheckedDepths)
        keep = _fusable(frame_depth, static_masks[i], world_from_cam[i], depth_max, options)
        if keep is not None and keep.any():  # the grid refuses a frame touching no block
            depth = o3d.t.geometry.Image(o3c.Tensor(np.where(keep, frame_depth, 0.0)
                                                    .astype(np.float32)))
            color = o3d.t.geometry.Image(o3c.Tensor(frames[i].astype(np.float32) / 255.0))
            extrinsic = o3c.Tensor(np.linalg.inv(world_from_cam[i]))
            blocks = grid.compute_unique_block_coordinates(
                depth, intrinsic, extrinsic, 1.0, depth_max, options.trunc_voxels)
            grid.integrate(blocks, depth, color, intrinsic, intrinsic, extrinsic, 1.0,
                           depth_max, options.trunc_voxels)
        if ((i + 1) % chunk == 0 or i == t - 1) and grid.hashmap().size() > 0:
            cloud = grid.extract_point_cloud(TSDF_MIN_WEIGHT).to_legacy()
            if chunk < t and len(cloud.points):  # overlapping chunks: kept small, merged
                cloud = cloud.voxel_down_sample(voxel)  # by the caller's clean_cloud
            points.append(np.asarray(cloud.points).reshape(-1, 3))
            colors.append(np.clip(np.asarray(cloud.colors).reshape(-1, 3), 0.0, 1.0))
        if (i + 1) % chunk == 0:
            grid = None
    if not points:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(points), np.concatenate(colors)


def fuse_static_points(frames: np.ndarray, depths: np.ndarray, static_masks: np.ndarray,
                       K: np.ndarray, world_from_cam: np.ndarray,
                       options: FusionOptions = FusionOptions(),
                       progress: Progress | None = None, median: float | None = None,
                       workers: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-grid integration of the static depth: points [M, 3], colours [M, 3] in [0, 1].

    Every kept pixel (as in `fuse_static`) is back-projected; each voxel of
    options.voxel_frac x median depth becomes the mean of its points and colours, kept when
    at least options.min_views frames put a point in it (one frame's stray depth does not
    make a surface). Unlike a TSDF, two frames that disagree by more than the truncation do
    not cancel each other's surface; their points land in different voxels and the
    multi-view count decides. Hand-written on numpy because Open3D's voxel_down_sample
    cannot count the frames behind a voxel. Memory: one frame's points at a time plus one
    row per occupied voxel and frame of the current chunk (options.chunk_frames).
    workers: frames read (depths may be computed on access: `CheckedDepths`) and summed
    per voxel in this many forked processes (`sfm.parallel`; same result).
    """
    t = depths.shape[0]
    median = median_depth(depths) if median is None else median
    if not np.isfinite(median):
        return np.zeros((0, 3)), np.zeros((0, 3))
    voxel = options.voxel_frac * median
    depth_max = options.max_depth_frac * median

    def frame_voxels(i: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Frame i's occupied voxels: packed keys [V] and rows [V, 8] (point sum [3],
        colour sum [3], points, frames = 1); None when it adds nothing."""
        frame_depth = depths[i]  # read once: it may be computed on access (CheckedDepths)
        keep = _fusable(frame_depth, static_masks[i], world_from_cam[i], depth_max, options)
        if keep is None or not keep.any():
            return None
        pts, pix = backproject(frame_depth, K, world_from_cam[i], keep)
        rgb = frames[i][pix[:, 1], pix[:, 0]].astype(np.float64) / 255.0
        ids, packable = _pack_keys(np.floor(pts / voxel).astype(np.int64))
        if not packable.all():  # a million voxels from the origin: a stray, not a surface
            pts, rgb, ids = pts[packable], rgb[packable], ids[packable]
        if not len(ids):
            return None
        k, v = _id_sums(ids, np.column_stack([pts, rgb, np.ones(len(pts))]))
        return k, np.column_stack([v, np.ones(len(k))])  # one frame per voxel

    # per occupied voxel: packed key, point sum [3], colour sum [3], points, frames; folded
    # into one row per voxel every chunk_frames frames so memory follows the scene's
    # surface, not the clip's length. The voxels are split into _VOXEL_PARTS tables by key
    # so that a fold's temporaries (sort, inverse, the new table beside the old) are those
    # of one part: on a 1,000-frame clip with 4 M surface voxels the single table's folds
    # took 2.5 GB. Within a part the rows keep their order, so every sum is the same.
    parts = _VOXEL_PARTS
    rows: list[list[np.ndarray]] = [[] for _ in range(parts)]
    keys: list[list[np.ndarray]] = [[] for _ in range(parts)]
    chunk = options.chunk_frames or t
    for i, found in enumerate(parallel_map(frame_voxels, range(t), workers, 2)):
        if progress is not None:
            progress(1)
        if found is not None:
            part_of = found[0] % parts
            for p in range(parts):
                here = part_of == p
                keys[p].append(found[0][here])
                rows[p].append(found[1][here])
        if (i + 1) % chunk == 0 or i == t - 1:
            for p in range(parts):
                if len(keys[p]) > 1:
                    k, v = _id_sums(np.concatenate(keys[p]), np.concatenate(rows[p]))
                    keys[p], rows[p] = [k], [v]
    if not any(keys):
        return np.zeros((0, 3)), np.zeros((0, 3))
    # one table in key order, as a single table's folds would leave it
    k = np.concatenate([part[0] for part in keys if part])
    v = np.concatenate([part[0] for part in rows if part])[np.argsort(k, kind="stable")]
    ok = v[:, 7] >= options.min_views
    count = v[ok, 6:7]
    return v[ok, 0:3] / count, np.clip(v[ok, 3:6] / count, 0.0, 1.0)


#: voxel tables of `fuse_static_points` (by packed key modulo this)
_VOXEL_PARTS = 4


def _id_sums(ids: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of values [M, C] summed per distinct integer id [M]: (ids [V] ascending, sums
    [V, C])."""
    unique, inverse = np.unique(ids, return_inverse=True)
    inverse = inverse.reshape(-1)
    sums = np.empty((len(unique), values.shape[1]))
    for j in range(values.shape[1]):
        sums[:, j] = np.bincount(inverse, values[:, j], minlength=len(unique))
    return unique, sums


_KEY_BITS = 21  # per axis: +-1,048,576 voxels, far beyond any clip's extent


def _pack_keys(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Integer keys [M, 3] as one non-negative int64 each [M] (sorting one int64 is ~10x
    faster than np.unique(axis=0)'s row sort), and [M] bool: within the packable range
    (the others' packed values are meaningless)."""
    half = 1 << (_KEY_BITS - 1)
    packable = np.all((keys >= -half) & (keys < half), axis=1)
    shifted = np.where(packable[:, None], keys + half, 0)
    packed = (shifted[:, 0] << (2 * _KEY_BITS)) | (shifted[:, 1] << _KEY_BITS) | shifted[:, 2]
    return packed, packable


def clean_cloud(points: np.ndarray, colors: np.ndarray, voxel: float,
                options: FusionOptions = FusionOptions()) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-downsample (voxel in scene units) and drop statistical outliers."""
    if len(points) == 0:
        return points, colors
    o3d = _open3d()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.colors = o3d.utility.Vector3dVector(colors)
    cloud = cloud.voxel_down_sample(voxel)
    if len(cloud.points) > options.outlier_neighbours:
        cloud, _ = cloud.remove_statistical_outlier(options.outlier_neighbours,
                                                    options.outlier_std_ratio)
    return np.asarray(cloud.points), np.asarray(cloud.colors)


def dynamic_points(frames: np.ndarray, depths: np.ndarray, dynamic_masks: np.ndarray,
                   K: np.ndarray, world_from_cam: np.ndarray,
                   options: FusionOptions = FusionOptions(),
                   progress: Progress | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame points of the dynamic regions: points [M, 3], colours [M, 3] in [0, 1]
    and the frame index [M] of each, so a viewer can play them back. Pixels at depth
    discontinuities (options.edge_rel) are left out; progress(1) after each frame."""
    all_points, all_colors, all_frames = [], [], []
    for i in range(len(depths)):
        if progress is not None:
            progress(1)
        if not np.all(np.isfinite(world_from_cam[i])) or not dynamic_masks[i].any():
            continue
        mask = dynamic_masks[i]
        if options.edge_rel > 0:
            mask = mask & ~depth_edges(depths[i], options.edge_rel)
        pts, pix = backproject(depths[i], K, world_from_cam[i], mask,
                               options.dynamic_stride_px)
        all_points.append(pts)
        all_colors.append(frames[i][pix[:, 1], pix[:, 0]] / 255.0)
        all_frames.append(np.full(len(pts), i, np.int32))
    if not all_points:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int32)
    return np.concatenate(all_points), np.concatenate(all_colors), np.concatenate(all_frames)


_PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4",
              "uint": "<u4", "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1",
              "int16": "<i2", "uint16": "<u2", "int32": "<i4", "uint32": "<u4",
              "float32": "<f4", "float64": "<f8"}


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray,
              frame_index: np.ndarray | None = None) -> None:
    """Binary little-endian PLY: float x y z, uchar red green blue (colors [M, 3] in
    [0, 1]) and an optional int frame_index [M]; an empty cloud gives a valid empty file."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    colors = np.asarray(colors, np.float64).reshape(-1, 3)
    if len(colors) != len(points):
        raise ValueError(f"{len(points)} points but {len(colors)} colours")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
              ("blue", "u1")]
    if frame_index is not None:
        frame_index = np.asarray(frame_index).reshape(-1)
        if len(frame_index) != len(points):
            raise ValueError(f"{len(points)} points but {len(frame_index)} frame indices")
        fields.append(("frame_index", "<i4"))
    data = np.empty(len(points), dtype=fields)
    for k, name in enumerate("xyz"):
        data[name] = points[:, k]
    rgb = np.clip(np.round(colors * 255), 0, 255).astype(np.uint8)
    for k, name in enumerate(("red", "green", "blue")):
        data[name] = rgb[:, k]
    if frame_index is not None:
        data["frame_index"] = frame_index
    names = {"<f4": "float", "u1": "uchar", "<i4": "int"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by datap",
              f"element vertex {len(points)}",
              *(f"property {names[t]} {n}" for n, t in fields), "end_header"]
    try:
        with open(path, "wb") as f:
            f.write(("\n".join(header) + "\n").encode("ascii"))
            f.write(data.tobytes())
    except OSError as err:
        raise OSError(f"could not write {path}: {err.strerror}") from err


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Attributes of a binary little-endian vertex PLY (as write_ply writes): positions
    [M, 3], colors [M, 3] in [0, 1] and frame_index [M] when present."""
    raw = Path(path).read_bytes()
    end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    lines = raw[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"{path}: only binary little-endian PLY is supported")
    count, fields, in_vertex = 0, [], False
    for line in lines:
        words = line.split()
        if words[:1] == ["element"]:
            in_vertex = words[1] == "vertex"
            if in_vertex:
                count = int(words[2])
        elif words[:1] == ["property"] and in_vertex:
            if words[1] == "list" or words[1] not in _PLY_TYPES:
                raise ValueError(f"{path}: unsupported property {line!r}")
            fields.append((words[2], _PLY_TYPES[words[1]]))
    data = np.frombuffer(raw, dtype=fields, count=count, offset=end + len("end_header\n"))
    out = {"positions": np.stack([data[n] for n in "xyz"], axis=1).astype(np.float64)}
    names = set(data.dtype.names or ())
    if {"red", "green", "blue"} <= names:
        rgb = np.stack([data[n] for n in ("red", "green", "blue")], axis=1).astype(np.float64)
        out["colors"] = rgb / 255.0 if data.dtype["red"].kind in "ui" else rgb
    if "frame_index" in names:
        out["frame_index"] = data["frame_index"].astype(np.int32)
    return out
