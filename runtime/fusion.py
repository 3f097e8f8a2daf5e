"""Depth fusion: per-frame depth aligned to the SfM scale, static depth fused into one
cloud with Open3D's TSDF, dynamic depth kept per frame with its frame index.

Conventions as everywhere: pixels x right / y down with pixel centres on integers,
OpenCV camera axes, `world_from_cam` [T, 4, 4] camera-to-world, depth = z-depth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d

__all__ = ["FusionOptions", "align_depth_scale_shift", "backproject", "fuse_static",
           "clean_cloud", "dynamic_points", "write_ply", "read_ply"]


@dataclass(frozen=True)
class FusionOptions:
    """Fusion settings; lengths are fractions of the median scene depth so that they
    work in whatever units the SfM reconstruction has."""

    voxel_frac: float = 0.005  # TSDF voxel size / median depth
    trunc_voxels: float = 4.0  # TSDF truncation, in voxels
    max_depth_frac: float = 4.0  # ignore depth beyond this x median depth
    outlier_neighbours: int = 16
    outlier_std_ratio: float = 2.5
    dynamic_stride_px: int = 2  # sample every n-th pixel of dynamic regions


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


def fuse_static(frames: np.ndarray, depths: np.ndarray, static_masks: np.ndarray,
                K: np.ndarray, world_from_cam: np.ndarray,
                options: FusionOptions = FusionOptions()) -> tuple[np.ndarray, np.ndarray]:
    """TSDF fusion of the static depth: points [M, 3] and colours [M, 3] in [0, 1].

    frames [T, H, W, 3] uint8 RGB, depths [T, H, W] aligned z-depth (NaN or 0 = none),
    static_masks [T, H, W] bool, world_from_cam [T, 4, 4] (NaN rows are skipped).
    """
    t, h, w = depths.shape
    valid_depth = depths[np.isfinite(depths) & (depths > 0)]
    if valid_depth.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    median = float(np.median(valid_depth))
    voxel = options.voxel_frac * median
    volume = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel, sdf_trunc=options.trunc_voxels * voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    intrinsic = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    for i in range(t):
        if not np.all(np.isfinite(world_from_cam[i])):
            continue
        depth = np.where(static_masks[i] & np.isfinite(depths[i]), depths[i], 0.0)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(frames[i])),
            o3d.geometry.Image(depth.astype(np.float32)), depth_scale=1.0,
            depth_trunc=options.max_depth_frac * median, convert_rgb_to_intensity=False)
        volume.integrate(rgbd, intrinsic, np.linalg.inv(world_from_cam[i]))
    cloud = volume.extract_point_cloud()
    return np.asarray(cloud.points), np.asarray(cloud.colors)


def clean_cloud(points: np.ndarray, colors: np.ndarray, voxel: float,
                options: FusionOptions = FusionOptions()) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-downsample (voxel in scene units) and drop statistical outliers."""
    if len(points) == 0:
        return points, colors
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.colors = o3d.utility.Vector3dVector(colors)
    cloud = cloud.voxel_down_sample(voxel)
    if len(cloud.points) > options.outlier_neighbours:
        cloud, _ = cloud.remove_statistical_outlier(options.outlier_neighbours,
                                                    options.outlier_std_ratio)
    return np.asarray(cloud.points), np.asarray(cloud.colors)


def dynamic_points(frames: np.ndarray, depths: np.ndarray, dynamic_masks: np.ndarray,
                   K: np.ndarray, world_from_cam: np.ndarray,
                   options: FusionOptions = FusionOptions()
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame points of the dynamic regions: points [M, 3], colours [M, 3] in [0, 1]
    and the frame index [M] of each, so a viewer can play them back."""
    all_points, all_colors, all_frames = [], [], []
    for i in range(len(depths)):
        if not np.all(np.isfinite(world_from_cam[i])) or not dynamic_masks[i].any():
            continue
        pts, pix = backproject(depths[i], K, world_from_cam[i], dynamic_masks[i],
                               options.dynamic_stride_px)
        all_points.append(pts)
        all_colors.append(frames[i][pix[:, 1], pix[:, 0]] / 255.0)
        all_frames.append(np.full(len(pts), i, np.int32))
    if not all_points:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int32)
    return np.concatenate(all_points), np.concatenate(all_colors), np.concatenate(all_frames)


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray,
              frame_index: np.ndarray | None = None) -> None:
    """Binary PLY with positions, float RGB in [0, 1] and an optional int frame_index."""
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.asarray(points, np.float32)))
    cloud.point["colors"] = o3d.core.Tensor(np.asarray(colors, np.float32))
    if frame_index is not None:
        cloud.point["frame_index"] = o3d.core.Tensor(
            np.asarray(frame_index, np.int32).reshape(-1, 1))
    if not o3d.t.io.write_point_cloud(str(path), cloud):
        raise OSError(f"could not write {path}")


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Attributes of a PLY written by write_ply: positions, colors, and frame_index."""
    cloud = o3d.t.io.read_point_cloud(str(path))
    out = {"positions": cloud.point.positions.numpy()}
    for name in ("colors", "frame_index"):
        if name in cloud.point:
            out[name] = cloud.point[name].numpy()
    if "frame_index" in out:
        out["frame_index"] = out["frame_index"].reshape(-1)
    return out
