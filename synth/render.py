"""Ray-cast renderer and exact track ground truth for a Scene.

Rendering casts one ray through every pixel centre (pixel (row i, col j) is at
x = j, y = i) against every part, keeps the nearest hit (its ray parameter is the
z-depth because camera directions have z = 1), then textures it with trilinear mip
mapping and Lambert shading under one directional light. Tracks are points fixed on
a part's surface: their ground truth is exact projection plus a visibility ray cast.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .primitives import bounding_radius, intersect, surface_attributes
from .scene import Part, Scene
from .textures import Texture

__all__ = ["RenderedFrame", "camera_directions", "pixel_directions", "render_frame", "cast_rays",
           "sample_queries", "track_ground_truth"]

_NEAR_M = 0.01
_REMAP_COLS = 1024  # cv2.remap wants both map sides below SHRT_MAX


@dataclass
class RenderedFrame:
    """rgb [H, W, 3] float32 in [0, 1], depth [H, W] float32 metres, part [H, W] int16."""

    rgb: np.ndarray
    depth: np.ndarray
    part: np.ndarray


def pixel_directions(K: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Camera-frame ray directions [..., 3] (z = 1) through pixels [..., 2] (x, y)."""
    x = (pixels[..., 0] - K[0, 2]) / K[0, 0]
    y = (pixels[..., 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def camera_directions(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Ray directions [H, W, 3] in camera coordinates through pixel centres, z = 1."""
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    dirs = pixel_directions(K, np.stack([xs, ys], axis=-1))
    # float32 halves the renderer's memory traffic; track ground truth stays float64.
    return dirs.astype(np.float32)


def _screen_rect(part: Part, world_from_part: np.ndarray, world_from_cam: np.ndarray,
                 K: np.ndarray, width: int, height: int) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (y0, y1, x0, x1), ends exclusive, holding the part's image, or None."""
    radius = bounding_radius(part.shape, part.size)
    if not np.isfinite(radius):
        return 0, height, 0, width
    centre = world_from_cam[:3, :3].T @ (world_from_part[:3, 3] - world_from_cam[:3, 3])
    if centre[2] - radius <= _NEAR_M:
        return (0, height, 0, width) if centre[2] + radius > _NEAR_M else None
    # The bounding cube lies in front of the camera, so its corners bound its image.
    corners = centre + radius * np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    px = K[0, 0] * corners[:, 0] / corners[:, 2] + K[0, 2]
    py = K[1, 1] * corners[:, 1] / corners[:, 2] + K[1, 2]
    x0, x1 = max(int(np.floor(px.min())), 0), min(int(np.ceil(px.max())) + 1, width)
    y0, y1 = max(int(np.floor(py.min())), 0), min(int(np.ceil(py.max())) + 1, height)
    if x0 >= x1 or y0 >= y1:
        return None
    return y0, y1, x0, x1


def _remap_wrap(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples [K, C] of a tiling image at texel coordinates x, y [K]."""
    h, w = image.shape[:2]
    k = len(x)
    rows = -(-k // _REMAP_COLS)
    mx = np.zeros(rows * _REMAP_COLS, np.float32)
    my = np.zeros(rows * _REMAP_COLS, np.float32)
    # Wrap first: remap's fixed-point maps overflow for coordinates beyond 32767.
    np.mod(x, w, out=mx[:k], casting="unsafe")
    np.mod(y, h, out=my[:k], casting="unsafe")
    out = cv2.remap(image, mx.reshape(rows, _REMAP_COLS), my.reshape(rows, _REMAP_COLS),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(rows * _REMAP_COLS, -1)[:k]


def sample_texture(texture: Texture, u: np.ndarray, v: np.ndarray,
                   footprint: np.ndarray) -> np.ndarray:
    """Colours [K, 3] at level-0 texel coordinates u, v [K] with trilinear mip mapping;
    footprint [K] is the size of one pixel in level-0 texels."""
    top = len(texture.levels) - 1
    lod = np.clip(np.log2(np.maximum(footprint, 1.0)), 0.0, top)
    base = np.floor(lod).astype(np.int64)
    weight = (lod - base)[:, None].astype(np.float32)
    out = np.empty((len(u), 3), np.float32)
    for level in np.unique(base):
        sel = base == level
        lo = _remap_wrap(texture.levels[level], u[sel] / 2**level, v[sel] / 2**level)
        nxt = min(level + 1, top)
        hi = _remap_wrap(texture.levels[nxt], u[sel] / 2**nxt, v[sel] / 2**nxt)
        out[sel] = (1 - weight[sel]) * lo + weight[sel] * hi
    return out


def render_frame(scene: Scene, time: float, dirs_cam: np.ndarray) -> RenderedFrame:
    """Render the scene at a (fractional) frame index; dirs_cam from camera_directions."""
    parts, _ = scene.flat_parts()
    poses = scene.part_poses(time)
    world_from_cam = scene.camera_path.world_from_cam(time)
    R, C = world_from_cam[:3, :3], world_from_cam[:3, 3]
    h, w = dirs_cam.shape[:2]
    zbuf = np.full((h, w), np.inf, np.float32)
    owner = np.full((h, w), -1, np.int16)
    face = np.zeros((h, w), np.int8)
    local = []
    for p, (part, pose) in enumerate(zip(parts, poses, strict=True)):
        local_from_cam = (pose[:3, :3].T @ R).astype(np.float32)
        origin = (pose[:3, :3].T @ (C - pose[:3, 3])).astype(np.float32)
        local.append((local_from_cam, origin))
        rect = _screen_rect(part, pose, world_from_cam, scene.K, w, h)
        if rect is None:
            continue
        y0, y1, x0, x1 = rect
        # cv2.transform: numpy's matmul with an inner size of 3 is ~100x slower here.
        sub = cv2.transform(dirs_cam[y0:y1, x0:x1], local_from_cam).reshape(-1, 3)
        t, f = intersect(part.shape, part.size, origin, sub)
        t = t.reshape(y1 - y0, x1 - x0)
        closer = t < zbuf[y0:y1, x0:x1]
        zbuf[y0:y1, x0:x1][closer] = t[closer]
        owner[y0:y1, x0:x1][closer] = p
        face[y0:y1, x0:x1][closer] = f.reshape(t.shape)[closer]
    rgb = np.zeros((h * w, 3), np.float32)
    flat_owner, flat_depth = owner.ravel(), zbuf.ravel()
    flat_dirs, flat_face = dirs_cam.reshape(-1, 3), face.ravel()
    focal = 0.5 * (scene.K[0, 0] + scene.K[1, 1])
    # Group pixels by part with one sort instead of one full-frame comparison per part.
    order = np.argsort(flat_owner, kind="stable")
    present, starts = np.unique(flat_owner[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    for p, start, end in zip(present, starts, ends, strict=True):
        if p < 0:
            continue
        idx = order[start:end]
        part, pose = parts[p], poses[p]
        local_from_cam, origin = local[p]
        d_local = cv2.transform(flat_dirs[idx][:, None], local_from_cam)[:, 0]
        depth = flat_depth[idx]
        points = origin + depth[:, None] * d_local
        normals, uv = surface_attributes(part.shape, part.size, points, flat_face[idx])
        cos_view = np.abs(np.einsum("ij,ij->i", normals, d_local)) / np.linalg.norm(d_local, axis=1)
        footprint = depth * part.texels_per_m / (focal * np.maximum(cos_view, 0.15))
        colour = sample_texture(part.texture, uv[:, 0] * part.texels_per_m,
                                uv[:, 1] * part.texels_per_m, footprint)
        lambert = np.maximum(-(normals @ pose[:3, :3].T) @ scene.light_dir, 0.0)
        shade = scene.ambient + (1.0 - scene.ambient) * lambert
        rgb[idx] = colour * shade[:, None].astype(np.float32)
    return RenderedFrame(rgb.reshape(h, w, 3), zbuf.astype(np.float32), owner)


def cast_rays(scene: Scene, time: float, dirs_cam: np.ndarray):
    """Nearest hit for camera rays dirs_cam [M, 3] (z = 1) at a frame index.

    Returns depth [M] (z-depth, inf on a miss), part index [M] (-1 on a miss) and the
    hit point in the part's local frame [M, 3].
    """
    parts, _ = scene.flat_parts()
    poses = scene.part_poses(time)
    world_from_cam = scene.camera_path.world_from_cam(time)
    R, C = world_from_cam[:3, :3], world_from_cam[:3, 3]
    best = np.full(len(dirs_cam), np.inf)
    owner = np.full(len(dirs_cam), -1, np.int64)
    local_points = np.zeros((len(dirs_cam), 3))
    for p, (part, pose) in enumerate(zip(parts, poses, strict=True)):
        local_from_cam = pose[:3, :3].T @ R
        origin = pose[:3, :3].T @ (C - pose[:3, 3])
        d_local = dirs_cam @ local_from_cam.T
        t, _ = intersect(part.shape, part.size, origin, d_local)
        closer = t < best
        best[closer], owner[closer] = t[closer], p
        local_points[closer] = origin + t[closer, None] * d_local[closer]
    return best, owner, local_points


def sample_queries(scene: Scene, rng: np.random.Generator, num_tracks: int,
                   dynamic_fraction: float | None = None):
    """Random query points: frame [N], part [N], local point [N, 3], pixel [N, 2].

    Frames are uniform over the clip and pixels uniform over the image; with
    dynamic_fraction set, that share of the queries is drawn from moving objects when
    the frame shows any (by rejection among extra candidates).
    """
    _, owner_object = scene.flat_parts()
    part_dynamic = scene.dynamic_objects[owner_object]
    frames = np.sort(rng.integers(0, scene.num_frames, num_tracks))
    out_part = np.empty(num_tracks, np.int64)
    out_local = np.empty((num_tracks, 3))
    out_pixel = np.empty((num_tracks, 2))
    for t in np.unique(frames):
        slots = np.flatnonzero(frames == t)
        n = len(slots)
        extra = 0 if dynamic_fraction is None else 6 * n
        pixels = rng.random((n + extra, 2)) * [scene.width - 1, scene.height - 1]
        dirs = pixel_directions(scene.K, pixels)
        _, part, local = cast_rays(scene, float(t), dirs)
        keep = np.arange(n)
        if dynamic_fraction is not None:
            dyn = np.flatnonzero(part_dynamic[part])
            stat = np.flatnonzero(~part_dynamic[part])
            n_dyn = min(int(round(dynamic_fraction * n)), len(dyn))
            keep = np.concatenate([dyn[:n_dyn], stat[: n - n_dyn]])
            if len(keep) < n:  # too few static hits: fill with whatever was hit
                rest = np.setdiff1d(np.arange(len(part)), keep)[: n - len(keep)]
                keep = np.concatenate([keep, rest])
        out_part[slots], out_local[slots], out_pixel[slots] = part[keep], local[keep], pixels[keep]
    return frames, out_part, out_local, out_pixel


def track_ground_truth(scene: Scene, part: np.ndarray, local: np.ndarray,
                       depth_rel_tol: float = 1e-3):
    """Exact tracks for surface points (part [N], local point [N, 3]) over all frames.

    Returns tracks [N, T, 2] (pixels; NaN where the point is behind the camera),
    visible [N, T] (in the image, in front of the camera and the nearest surface on
    its ray) and points_world [N, T, 3]. The nearest surface may belong to another part
    of the same object at the same depth (links of a chain overlap at their joints).
    """
    _, owner_object = scene.flat_parts()
    n, num_frames = len(part), scene.num_frames
    tracks = np.full((n, num_frames, 2), np.nan)
    visible = np.zeros((n, num_frames), bool)
    points_world = np.empty((n, num_frames, 3))
    local_h = np.column_stack([local, np.ones(n)])
    for t in range(num_frames):
        poses = np.stack(scene.part_poses(float(t)))  # [P, 4, 4]
        world = np.einsum("nij,nj->ni", poses[part], local_h)[:, :3]
        points_world[:, t] = world
        world_from_cam = scene.camera_path.world_from_cam(float(t))
        cam = (world - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
        z = cam[:, 2]
        front = z > _NEAR_M
        x = scene.K[0, 0] * cam[front, 0] / z[front] + scene.K[0, 2]
        y = scene.K[1, 1] * cam[front, 1] / z[front] + scene.K[1, 2]
        tracks[front, t] = np.column_stack([x, y])
        inside = np.zeros(n, bool)
        inside[front] = (x >= 0) & (x <= scene.width - 1) & (y >= 0) & (y <= scene.height - 1)
        idx = np.flatnonzero(inside)
        if len(idx):
            depth, hit_part, _ = cast_rays(scene, float(t), cam[idx] / z[idx, None])
            same_object = owner_object[np.maximum(hit_part, 0)] == owner_object[part[idx]]
            same = ((hit_part >= 0) & same_object
                    & (np.abs(depth - z[idx]) <= depth_rel_tol * z[idx]))
            visible[idx[same], t] = True
    return tracks, visible, points_world
