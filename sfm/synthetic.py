"""Small synthetic scenes for tests and benchmarks: points in front of a moving camera.

No renderer: points are projected with numpy. The result has the same attributes as
`synth.Clip` that the SfM stage reads (width, height, world_from_cam, K, tracks, visible,
dynamic, query_frame, points_world, fps), so tests and the benchmark can swap one for the
other.

Conventions: OpenCV camera axes, `world_from_cam` camera-to-world, pixels with the
pixel-centre convention, the world's y axis points down (the first camera looks along +z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfm.geometry import invert_poses, poses_from_rt, project_points, so3_exp

__all__ = ["MOTIONS", "SyntheticClip", "make_synthetic_clip", "look_at", "corrupt_tracks"]

MOTIONS = ("orbit", "sideways", "forward", "handheld", "pure_rotation", "static")


@dataclass
class SyntheticClip:
    """A synthetic clip; attribute names and shapes follow `synth.Clip`.

    - world_from_cam: [T, 4, 4] float64; K: [3, 3] float64.
    - tracks: [N, T, 2] float32 pixels (projections, also where not visible).
    - visible: [N, T] bool; dynamic: [N] bool; query_frame: [N] int64.
    - points_world: [N, T, 3] float32 world point of each track at each frame.
    """

    width: int
    height: int
    world_from_cam: np.ndarray
    K: np.ndarray
    tracks: np.ndarray
    visible: np.ndarray
    dynamic: np.ndarray
    query_frame: np.ndarray
    points_world: np.ndarray
    fps: float = 24.0

    @property
    def num_frames(self) -> int:
        return int(self.world_from_cam.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        return self.width, self.height


def look_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """world_from_cam rotations [T, 3, 3] of cameras at center [T, 3] looking at target [T, 3].

    The camera's y axis (down in the image) stays as close as possible to world +y.
    """
    z = target - center
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    down = np.broadcast_to(np.array([0.0, 1.0, 0.0]), z.shape)
    x = np.cross(down, z)
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


def _smooth_noise(rng: np.random.Generator, s: np.ndarray, amplitude: float) -> np.ndarray:
    """[T, 3] sum of three low-frequency sinusoids per axis with random phases."""
    out = np.zeros((s.size, 3))
    for k in (1.0, 2.3, 4.1):
        phase = rng.uniform(0, 2 * np.pi, 3)
        out += np.sin(2 * np.pi * k * s[:, None] + phase) * amplitude / k
    return out


def _trajectory(motion: str, num_frames: int, rng: np.random.Generator) -> np.ndarray:
    """world_from_cam [T, 4, 4] for the named motion around a scene at the origin."""
    s = np.linspace(0.0, 1.0, num_frames)
    target = np.zeros((num_frames, 3))
    jitter_deg = 0.5
    if motion == "orbit":
        ang = np.radians(-25 + 50 * s)
        center = np.stack([8 * np.sin(ang), -1.0 + 0.3 * np.sin(2 * np.pi * s), -8 * np.cos(ang)],
                          axis=-1)
    elif motion == "sideways":
        center = np.stack([-2.0 + 4.0 * s, -0.5 + 0.3 * np.sin(2 * np.pi * s),
                           -8.0 + 0.5 * np.sin(np.pi * s)], axis=-1)
        target = np.stack([-0.5 + 1.0 * s, np.zeros_like(s), np.zeros_like(s)], axis=-1)
    elif motion == "forward":
        center = np.stack([0.4 * np.sin(2 * np.pi * s), -0.3 * np.ones_like(s), -9.0 + 3.0 * s],
                          axis=-1)
        target = np.stack([1.5 * np.sin(np.pi * s), np.zeros_like(s), np.zeros_like(s) + 4.0],
                          axis=-1)
    elif motion == "handheld":
        center = np.array([0.0, -0.5, -8.0]) + _smooth_noise(rng, s, 0.6)
        target = _smooth_noise(rng, s, 1.0)
        jitter_deg = 1.0
    elif motion in ("pure_rotation", "static"):
        center = np.tile(np.array([0.0, -0.5, -8.0]), (num_frames, 1))
        if motion == "pure_rotation":
            target = np.stack([4.0 * np.sin(np.pi * s), 1.0 * np.sin(2 * np.pi * s),
                               np.zeros_like(s)], axis=-1)
    else:
        raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
    R_wc = look_at(center, target)
    if motion != "static":
        R_wc = R_wc @ so3_exp(np.radians(_smooth_noise(rng, s, jitter_deg)))
    return poses_from_rt(R_wc, center)


def make_synthetic_clip(
    seed: int = 0,
    *,
    num_frames: int = 48,
    num_tracks: int = 400,
    image_size: tuple[int, int] = (640, 480),
    focal_px: float | None = None,
    motion: str = "orbit",
    dynamic_fraction: float = 0.15,
    num_objects: int = 3,
    min_depth: float = 4.0,
    max_depth: float = 16.0,
    mean_track_fraction: float = 0.6,
    fps: float = 24.0,
) -> SyntheticClip:
    """Random static points and a few rigidly moving objects, seen by a smoothly moving camera.

    Each track is born at a random query frame from a random pixel and depth, lives for a
    random window of frames around it, and is visible there while in front of the camera
    and inside the image. Dynamic tracks lie on `num_objects` objects that translate.

    Args:
        seed: random seed (the scene is a pure function of the arguments).
        num_frames: T. num_tracks: N.
        image_size: (width, height) in pixels.
        focal_px: focal length; default 0.8 * width (about 64 degrees horizontal FOV).
        motion: one of MOTIONS.
        dynamic_fraction: fraction of the tracks on moving objects.
        min_depth, max_depth: depth range of the points at their query frame (metres).
        mean_track_fraction: mean track lifetime as a fraction of the clip.
    Returns:
        A SyntheticClip.
    """
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
    rng = np.random.default_rng(seed)
    width, height = image_size
    f = 0.8 * width if focal_px is None else float(focal_px)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    world_from_cam = _trajectory(motion, num_frames, rng)
    cam_from_world = invert_poses(world_from_cam)
    R, t = cam_from_world[:, :3, :3], cam_from_world[:, :3, 3]

    n, T = num_tracks, num_frames
    dynamic = rng.random(n) < dynamic_fraction
    query = rng.integers(0, T, n)
    # birth: a random pixel and depth at the query frame, back-projected to the world
    uv = rng.uniform([0, 0], [width - 1, height - 1], (n, 2))
    depth = min_depth * (max_depth / min_depth) ** rng.random(n)
    m = np.stack([(uv[:, 0] - K[0, 2]) / f, (uv[:, 1] - K[1, 2]) / f, np.ones(n)], axis=-1)
    x_cam = m * depth[:, None]
    X0 = np.einsum("nji,nj->ni", R[query], x_cam - t[query])

    # objects: rigid translations, zero at each track's query frame
    s = np.arange(T) / max(T - 1, 1)
    obj = rng.integers(0, max(num_objects, 1), n)
    velocity = rng.normal(0, 1.0, (max(num_objects, 1), 3)) * 1.5
    velocity[:, 1] *= 0.2
    wobble = rng.normal(0, 0.3, (max(num_objects, 1), 3))
    offset = velocity[:, None, :] * s[None, :, None] + wobble[:, None, :] * np.sin(
        2 * np.pi * s)[None, :, None]  # [O, T, 3]
    motion_nt = offset[obj] - offset[obj, query][:, None, :]  # [N, T, 3]
    points = np.repeat(X0[:, None, :], T, axis=1)
    points[dynamic] += motion_nt[dynamic]

    xy, z = project_points(points, R[None], t[None], K)
    mean_len = max(mean_track_fraction * T, 4.0)
    before = rng.exponential(mean_len / 2, n)
    after = rng.exponential(mean_len / 2, n)
    frames = np.arange(T)[None, :]
    alive = ((frames >= query[:, None] - before[:, None])
             & (frames <= query[:, None] + after[:, None]))
    inside = (xy[..., 0] > -0.5) & (xy[..., 0] < width - 0.5) & (xy[..., 1] > -0.5) & (
        xy[..., 1] < height - 0.5)
    visible = alive & (z > 0.1) & inside
    visible[np.arange(n), query] = True
    xy = np.where(np.isfinite(xy), xy, 0.0)
    return SyntheticClip(width=width, height=height, world_from_cam=world_from_cam, K=K,
                         tracks=xy.astype(np.float32), visible=visible, dynamic=dynamic,
                         query_frame=query.astype(np.int64),
                         points_world=points.astype(np.float32), fps=fps)


def corrupt_tracks(
    tracks: np.ndarray,
    visible: np.ndarray,
    dynamic: np.ndarray,
    image_size: tuple[int, int],
    *,
    seed: int = 0,
    noise_px: float = 0.5,
    outlier_fraction: float = 0.05,
    mislabel_fraction: float = 0.10,
    outlier_step_px: float = 3.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The benchmark's corruption of ground-truth tracks.

    Gaussian noise on every point; a fraction of the tracks replaced by random walks that
    start where the track first appears (steps of `outlier_step_px` per frame and axis,
    reflected into the image); a fraction of the dynamic tracks labelled static.

    Args:
        tracks: [N, T, 2] pixels. visible: [N, T] bool. dynamic: [N] bool (true labels).
        image_size: (width, height).
    Returns:
        noisy tracks [N, T, 2] float64, dynamic labels [N] bool as given to the solver,
        outlier [N] bool (the random-walk tracks).
    """
    rng = np.random.default_rng(seed)
    width, height = image_size
    n, T = visible.shape
    xy = np.asarray(tracks, dtype=np.float64) + rng.normal(0, noise_px, tracks.shape)
    outlier = np.zeros(n, bool)
    outlier[rng.choice(n, int(round(outlier_fraction * n)), replace=False)] = True
    for i in np.flatnonzero(outlier):
        frames = np.flatnonzero(visible[i])
        if frames.size == 0:
            continue
        steps = rng.normal(0, outlier_step_px, (T, 2))
        steps[: frames[0] + 1] = 0.0
        walk = xy[i, frames[0]] + np.cumsum(steps, axis=0)
        for axis, size in ((0, width), (1, height)):
            lo, hi = 0.0, size - 1.0
            span = 2 * (hi - lo)
            v = np.mod(walk[:, axis] - lo, span)
            walk[:, axis] = lo + np.where(v > hi - lo, span - v, v)
        xy[i] = walk
    labels = dynamic.astype(bool).copy()
    dyn_idx = np.flatnonzero(labels)
    flip = rng.choice(dyn_idx, int(round(mislabel_fraction * dyn_idx.size)), replace=False)
    labels[flip] = False
    return xy, labels, outlier
