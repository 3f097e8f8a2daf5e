"""Ray intersection with the generator's primitive shapes, in the shape's own frame.

Every function takes one ray origin ``origin: [3]`` (all rays start at the camera
centre) and directions ``dirs: [M, 3]`` (not normalised), both in the shape's local
frame, and returns the ray parameter ``t: [M]`` of the first hit in front of the
origin (``np.inf`` where the ray misses) and the index of the face that was hit
(``face: [M]`` int8). Hit points are ``origin + t * dirs``; with camera directions
whose z component is 1 the parameter ``t`` is the z-depth.

Shapes (local frame):
- ``box``: axis-aligned box centred at the origin, half extents ``size = (hx, hy, hz)``.
- ``sphere``: sphere of radius ``size[0]`` centred at the origin.
- ``room``: the inside of a box (the ray starts inside and hits a wall).
- ``dome``: the inside of a sphere of radius ``size[0]`` (a distant backdrop).
- ``ground``: the plane y = 0, seen from y < 0 (y points down, as in OpenCV).
"""

from __future__ import annotations

import numpy as np

__all__ = ["SHAPES", "intersect", "surface_attributes", "signed_distance", "bounding_radius"]

SHAPES = ("box", "sphere", "room", "dome", "ground")
_EPS = 1e-9


def _slabs(origin: np.ndarray, dirs: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, ...]:
    """Entry and exit parameters per axis of the slab test: t_near [3, M], t_far [3, M]."""
    # Axis-major [3, M] arrays keep every operation on contiguous memory (about 5x faster).
    d = np.ascontiguousarray(dirs.T)
    d[np.abs(d) < _EPS] = _EPS
    inv = 1.0 / d
    t1 = (-half - origin)[:, None].astype(d.dtype) * inv
    t2 = (half - origin)[:, None].astype(d.dtype) * inv
    return np.minimum(t1, t2), np.maximum(t1, t2), d


def _argmax3(a: np.ndarray) -> np.ndarray:
    """Row index of the largest of three rows [3, M] -> [M] (first on ties)."""
    return np.where(a[0] >= a[1], np.where(a[0] >= a[2], 0, 2), np.where(a[1] >= a[2], 1, 2))


def _intersect_box(origin, dirs, half):
    t_near, t_far, d = _slabs(origin, dirs, half)
    t_in = np.maximum(np.maximum(t_near[0], t_near[1]), t_near[2])
    t_out = np.minimum(np.minimum(t_far[0], t_far[1]), t_far[2])
    hit = (t_in <= t_out) & (t_in > _EPS)
    t = np.where(hit, t_in, np.inf)
    axis = _argmax3(t_near)
    # Faces 0..5: -x, +x, -y, +y, -z, +z; the ray enters through the side facing it.
    sign_pos = d[axis, np.arange(d.shape[1])] < 0
    return t, (2 * axis + sign_pos).astype(np.int8)


def _intersect_room(origin, dirs, half):
    _, t_far, d = _slabs(origin, dirs, half)
    t = np.minimum(np.minimum(t_far[0], t_far[1]), t_far[2])
    axis = _argmax3(-t_far)
    sign_pos = d[axis, np.arange(d.shape[1])] > 0
    inside = bool(np.all(np.abs(origin) < half))
    t = np.where(inside & (t > _EPS), t, np.inf)
    return t, (2 * axis + sign_pos).astype(np.int8)


def _sphere_roots(origin, dirs, radius):
    a = np.einsum("ij,ij->i", dirs, dirs)
    b = 2.0 * dirs @ origin
    c = float(origin @ origin) - radius * radius
    disc = b * b - 4 * a * c
    root = np.sqrt(np.maximum(disc, 0.0))
    valid = disc >= 0
    return (-b - root) / (2 * a), (-b + root) / (2 * a), valid


def _intersect_sphere(origin, dirs, radius):
    t0, _, valid = _sphere_roots(origin, dirs, radius)
    t = np.where(valid & (t0 > _EPS), t0, np.inf)
    return t, np.zeros(len(dirs), np.int8)


def _intersect_dome(origin, dirs, radius):
    _, t1, valid = _sphere_roots(origin, dirs, radius)
    t = np.where(valid & (t1 > _EPS), t1, np.inf)
    return t, np.zeros(len(dirs), np.int8)


def _intersect_ground(origin, dirs):
    if origin[1] >= 0:
        return np.full(len(dirs), np.inf), np.zeros(len(dirs), np.int8)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -origin[1] / dirs[:, 1]
    t = np.where((dirs[:, 1] > _EPS) & (t > _EPS), t, np.inf)
    return t, np.zeros(len(dirs), np.int8)


def intersect(shape: str, size: np.ndarray, origin: np.ndarray, dirs: np.ndarray):
    """First hit of rays with a shape: returns t [M] (inf on a miss) and face [M] int8."""
    if shape == "box":
        return _intersect_box(origin, dirs, size)
    if shape == "room":
        return _intersect_room(origin, dirs, size)
    if shape == "sphere":
        return _intersect_sphere(origin, dirs, size[0])
    if shape == "dome":
        return _intersect_dome(origin, dirs, size[0])
    if shape == "ground":
        return _intersect_ground(origin, dirs)
    raise ValueError(f"unknown shape {shape!r}; valid: {', '.join(SHAPES)}")


def surface_attributes(
    shape: str, size: np.ndarray, points: np.ndarray, face: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Normals [K, 3] (unit, towards the viewer's side) and surface coordinates uv [K, 2]
    in metres at local hit points [K, 3] on the given faces [K]."""
    if shape in ("box", "room"):
        axis = face // 2
        positive = (face % 2).astype(np.float64) * 2 - 1  # +1 for the + faces
        normals = np.zeros_like(points)
        outward = positive if shape == "box" else -positive
        normals[np.arange(len(points)), axis] = outward
        # The two coordinates in the face's plane, offset per face so faces differ.
        u_axis = np.where(axis == 0, 2, 0)
        v_axis = np.where(axis == 1, 2, 1)
        rows = np.arange(len(points))
        uv = np.stack([points[rows, u_axis], points[rows, v_axis]], axis=1)
        uv += face[:, None].astype(np.float64) * np.array([3.7, 5.3])
        return normals, uv
    if shape in ("sphere", "dome"):
        radius = size[0]
        unit = points / radius
        normals = unit if shape == "sphere" else -unit
        u = np.arctan2(unit[:, 2], unit[:, 0]) * radius
        v = np.arccos(np.clip(unit[:, 1], -1.0, 1.0)) * radius
        return normals, np.stack([u, v], axis=1)
    if shape == "ground":
        normals = np.tile(np.array([0.0, -1.0, 0.0]), (len(points), 1))
        return normals, points[:, [0, 2]].copy()
    raise ValueError(f"unknown shape {shape!r}; valid: {', '.join(SHAPES)}")


def signed_distance(shape: str, size: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Signed distance [K] of local points [K, 3] to the solid (negative inside);
    for the room, dome and ground: distance to the boundary, negative outside the free space."""
    if shape in ("box", "room"):
        q = np.abs(points) - size
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
        return outside if shape == "box" else -outside
    if shape == "sphere":
        return np.linalg.norm(points, axis=1) - size[0]
    if shape == "dome":
        return size[0] - np.linalg.norm(points, axis=1)
    if shape == "ground":
        return -points[:, 1]
    raise ValueError(f"unknown shape {shape!r}; valid: {', '.join(SHAPES)}")


def bounding_radius(shape: str, size: np.ndarray) -> float:
    """Radius of a sphere about the local origin holding the solid (inf if unbounded)."""
    if shape == "box":
        return float(np.linalg.norm(size))
    if shape == "sphere":
        return float(size[0])
    return float("inf")
