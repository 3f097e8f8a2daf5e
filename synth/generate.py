"""Random dynamic scenes and their clips, deterministic from a seed.

Evaluation seeds (``eval_seeds``) are >= EVAL_SEED_BASE and training seeds below it,
so the two never overlap; evaluation clips use procedural textures only (the
photographs are for training).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields, replace

import numpy as np
from scipy.spatial.transform import Rotation

from .clip import Clip
from .primitives import signed_distance
from .render import (
    camera_directions,
    cast_rays,
    pixel_directions,
    render_frame,
    sample_queries,
    track_ground_truth,
)
from .scene import Chain, Part, RigidMotion, Scene, SceneObject, pose_matrix
from .textures import Texture, make_texture, photo_paths
from .trajectories import TRAJECTORY_KINDS, sample_camera_path

__all__ = ["DIFFICULTIES", "EVAL_SEED_BASE", "IMAGE_SIZES", "ClipOptions", "eval_seeds",
           "train_seed", "is_eval_seed", "sample_scene", "generate_clip"]

log = logging.getLogger(__name__)

DIFFICULTIES = ("static", "few_movers", "many_movers", "mover_dominated")
EVAL_SEED_BASE = 1_000_000_000
IMAGE_SIZES = ((256, 192), (320, 240), (384, 288), (448, 336), (512, 384), (640, 480),
               (320, 192), (384, 224), (512, 288), (640, 360))
# Evaluation seeds cycle through these camera paths (5 is coprime with the 4
# difficulties, so any 20 consecutive evaluation seeds hold every pairing once). A
# nearly static camera is asked for explicitly: it is a degenerate case, not a mix.
EVAL_TRAJECTORIES = ("sideways", "forward", "orbit", "rotation_heavy", "handheld")
_MOVER_COUNTS = {"static": (0, 0), "few_movers": (1, 3), "many_movers": (4, 8),
                 "mover_dominated": (0, 3)}


def eval_seeds(n: int) -> list[int]:
    """The first n evaluation seeds; their difficulties cycle through DIFFICULTIES and
    their camera paths through EVAL_TRAJECTORIES."""
    return [EVAL_SEED_BASE + i for i in range(n)]


def train_seed(i: int) -> int:
    """The i-th training seed (never an evaluation seed)."""
    if not 0 <= i < EVAL_SEED_BASE:
        raise ValueError(f"training seed index must be in [0, {EVAL_SEED_BASE}), got {i}")
    return i


def is_eval_seed(seed: int) -> bool:
    """True for evaluation seeds."""
    return seed >= EVAL_SEED_BASE


@dataclass(frozen=True)
class ClipOptions:
    """What to generate; None means drawn at random from the seed."""

    num_frames: int | None = None  # 24..120 when random
    image_size: tuple[int, int] | None = None  # (width, height)
    num_tracks: int = 1024
    difficulty: str | None = None  # one of DIFFICULTIES
    trajectory: str | None = None  # one of TRAJECTORY_KINDS
    render: bool = True  # False: poses and tracks only (fast), no frames, depth or masks
    dynamic_query_fraction: float | None = None  # share of queries drawn on movers
    photometric: bool = True  # allow exposure flicker, noise and motion blur
    fps: float = 24.0

    def check(self) -> None:
        """Raise ValueError for invalid choices, listing the valid ones."""
        if self.difficulty is not None and self.difficulty not in DIFFICULTIES:
            raise ValueError(f"unknown difficulty {self.difficulty!r}; "
                             f"valid: {', '.join(DIFFICULTIES)}")
        if self.trajectory is not None and self.trajectory not in TRAJECTORY_KINDS:
            raise ValueError(f"unknown trajectory {self.trajectory!r}; "
                             f"valid: {', '.join(TRAJECTORY_KINDS)}")
        if self.num_frames is not None and self.num_frames < 2:
            raise ValueError(f"num_frames must be at least 2, got {self.num_frames}")
        if self.image_size is not None and min(self.image_size) < 16:
            raise ValueError(f"image_size must be at least 16x16, got {self.image_size}")
        if self.num_tracks < 0:
            raise ValueError(f"num_tracks must be >= 0, got {self.num_tracks}")


def _texels_per_m(rng: np.random.Generator, focal_px: float, distance_m: float) -> float:
    # About one texel per pixel at the surface's typical distance, give or take 2x.
    return float(focal_px / max(distance_m, 0.5) * rng.uniform(0.5, 2.0))


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=3)
    return axis / np.linalg.norm(axis)


def _min_clearance(obj: SceneObject, centres: np.ndarray, times: np.ndarray) -> float:
    """Smallest distance from any camera centre [T, 3] to the object's parts at times [T]."""
    best = np.inf
    for centre, time in zip(centres, times, strict=True):
        for part, pose in zip(obj.parts, obj.part_poses(float(time)), strict=True):
            local = pose[:3, :3].T @ (centre - pose[:3, 3])
            best = min(best, float(signed_distance(part.shape, part.size, local[None])[0]))
    return best


_MAX_MOVER_COVERAGE = 0.9  # leave some static background in every frame


def _max_mover_coverage(scene: Scene, grid: tuple[int, int] = (24, 18)) -> float:
    """Largest fraction of a frame covered by movers, from a coarse grid of rays."""
    xs = np.linspace(0, scene.width - 1, grid[0])
    ys = np.linspace(0, scene.height - 1, grid[1])
    gx, gy = np.meshgrid(xs, ys)
    dirs = pixel_directions(scene.K, np.stack([gx.ravel(), gy.ravel()], axis=1))
    _, owner_object = scene.flat_parts()
    part_dynamic = scene.dynamic_objects[owner_object]
    worst = 0.0
    for t in range(0, scene.num_frames, max(scene.num_frames // 12, 1)):
        _, part, _ = cast_rays(scene, float(t), dirs)
        worst = max(worst, float(part_dynamic[part].mean()))
    return worst


def _mover_parts(rng, kind, tex, focal, depth) -> tuple[list[Part], Chain | None]:
    def part(shape, size, object_from_part=None):
        return Part(shape, np.asarray(size, float), tex(), _texels_per_m(rng, focal, depth),
                    np.eye(4) if object_from_part is None else object_from_part)

    if kind == "box":
        return [part("box", rng.uniform(0.12, 0.7, 3))], None
    if kind == "sphere":
        r = rng.uniform(0.15, 0.6)
        return [part("sphere", [r, r, r])], None
    if kind == "slab":
        return [part("box", [rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.9), 0.03])], None
    # Articulated chain: each link a box along +z from its joint.
    n_links = int(rng.integers(3, 6))
    lengths = rng.uniform(0.2, 0.5, n_links)
    thick = rng.uniform(0.04, 0.1)
    parts = [part("box", [thick, thick, length / 2],
                  pose_matrix(np.eye(3), np.array([0.0, 0.0, length / 2]))) for length in lengths]
    chain = Chain(lengths=lengths, amplitudes=rng.uniform(0.2, 0.9, (n_links, 2)),
                  frequencies=rng.uniform(2.0, 9.0, n_links),
                  phases=rng.uniform(0, 2 * np.pi, (n_links, 2)))
    return parts, chain


def sample_scene(seed: int, options: ClipOptions | None = None) -> Scene:
    """A random scene (environment, static objects, movers, camera) from a seed."""
    options = options or ClipOptions()
    options.check()
    rng = np.random.default_rng(seed)
    width, height = options.image_size or IMAGE_SIZES[int(rng.integers(len(IMAGE_SIZES)))]
    num_frames = options.num_frames or int(rng.integers(24, 121))
    if options.difficulty:
        difficulty = options.difficulty
    elif is_eval_seed(seed):
        difficulty = DIFFICULTIES[(seed - EVAL_SEED_BASE) % len(DIFFICULTIES)]
    else:
        difficulty = DIFFICULTIES[int(rng.choice(4, p=[0.15, 0.4, 0.25, 0.2]))]
    if options.trajectory:
        trajectory = options.trajectory
    elif is_eval_seed(seed):
        trajectory = EVAL_TRAJECTORIES[(seed - EVAL_SEED_BASE) % len(EVAL_TRAJECTORIES)]
    else:
        trajectory = TRAJECTORY_KINDS[
            int(rng.choice(len(TRAJECTORY_KINDS), p=[0.22, 0.2, 0.2, 0.13, 0.17, 0.08]))]

    fov_x = np.deg2rad(rng.uniform(40, 90))
    fx = (width / 2) / np.tan(fov_x / 2)
    cx = (width - 1) / 2 + rng.uniform(-0.04, 0.04) * width
    cy = (height - 1) / 2 + rng.uniform(-0.04, 0.04) * height
    K = np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1.0]])

    photos = [] if is_eval_seed(seed) else photo_paths()
    weak = bool(rng.random() < 0.2)
    contrast_bg = rng.uniform(0.05, 0.2) if weak else 1.0

    # Textures draw from their own stream, so skipping them (render=False) leaves the
    # geometry, camera and tracks exactly as in the rendered clip.
    texture_rng = np.random.default_rng([seed, 3])
    blank = Texture([np.full((1, 1, 3), 0.5, np.float32)])

    def texture(contrast: float = 1.0) -> Texture:
        if not options.render:
            return blank
        return make_texture(texture_rng, photos, contrast=contrast)

    room_depth = rng.uniform(6.0, 16.0)
    path = sample_camera_path(rng, trajectory, num_frames, scene_depth_m=0.6 * room_depth)
    times = np.arange(num_frames, dtype=float)
    centres = path.centres(np.concatenate([times, times[:-1] + 0.5]))
    lo, hi = centres.min(0), centres.max(0)
    floor_y = hi[1] + rng.uniform(1.2, 2.0)
    objects: list[SceneObject] = []

    def static(name, parts):
        objects.append(SceneObject(name, parts, RigidMotion(np.eye(3), np.zeros(3),
                                                            num_frames=num_frames)))

    environment = "room" if rng.random() < 0.65 else "outdoor"
    if environment == "room":
        x_half = max(abs(lo[0]), abs(hi[0])) + rng.uniform(2.0, 6.0)
        ceiling_y = lo[1] - rng.uniform(1.0, 3.0)
        z0, z1 = lo[2] - rng.uniform(1.5, 4.0), hi[2] + room_depth
        half = np.array([x_half, (floor_y - ceiling_y) / 2, (z1 - z0) / 2])
        centre = np.array([0.0, (floor_y + ceiling_y) / 2, (z0 + z1) / 2])
        static("room", [Part("room", half, texture(contrast_bg),
                             _texels_per_m(rng, fx, room_depth / 2),
                             pose_matrix(np.eye(3), centre))])
        bounds = (centre - half + 0.3, centre + half - 0.3)
    else:
        radius = rng.uniform(60.0, 150.0)
        static("backdrop", [Part("dome", np.array([radius, radius, radius]),
                                 texture(contrast_bg), _texels_per_m(rng, fx, radius) * 8,
                                 pose_matrix(np.eye(3), centres.mean(0)))])
        x_half = room_depth
        bounds = (np.array([-x_half, floor_y - 8, lo[2] - 3]),
                  np.array([x_half, floor_y, hi[2] + 2 * room_depth]))
    static("floor", [Part("ground", np.zeros(3), texture(contrast_bg),
                          _texels_per_m(rng, fx, 3.0),
                          pose_matrix(np.eye(3), np.array([0.0, floor_y - 1e-3, 0.0])))])

    for k in range(int(rng.integers(2, 9))):
        for _ in range(20):
            shape = "box" if rng.random() < 0.7 else "sphere"
            size = rng.uniform(0.2, 1.2, 3) if shape == "box" else np.full(3, rng.uniform(0.2, 0.9))
            x = rng.uniform(bounds[0][0] + size[0], bounds[1][0] - size[0])
            z = rng.uniform(lo[2] + 1.5, bounds[1][2] - size[2])
            y = floor_y - size[1] if rng.random() < 0.8 else rng.uniform(lo[1] - 1, floor_y - 1)
            rot = Rotation.from_euler("y", rng.uniform(0, np.pi)).as_matrix()
            part = Part(shape, size, texture(), _texels_per_m(rng, fx, z - lo[2]),
                        pose_matrix(rot, np.array([x, y, z])))
            obj = SceneObject(f"static_{k}", [part],
                              RigidMotion(np.eye(3), np.zeros(3), num_frames=num_frames))
            if _min_clearance(obj, centres[::4], np.zeros(len(centres[::4]))) > 0.6:
                objects.append(obj)
                break

    n_lo, n_hi = _MOVER_COUNTS[difficulty]
    n_movers = int(rng.integers(n_lo, n_hi + 1))
    mover_specs = (["dominant"] if difficulty == "mover_dominated" else []) + [
        str(rng.choice(["box", "sphere", "slab", "chain"], p=[0.35, 0.25, 0.15, 0.25]))
        for _ in range(n_movers)]
    tan_x, tan_y = (width / 2) / fx, (height / 2) / fx
    all_times = np.concatenate([times, times[:-1] + 0.5])
    for k, kind in enumerate(mover_specs):
        for _ in range(30):
            t_ref = rng.uniform(0.2, 0.8) * (num_frames - 1)
            if kind == "dominant":
                # Covers 60-90% of the width and most of the height mid-clip, so more
                # than half of the image, while leaving static background to one side.
                t_ref = 0.5 * (num_frames - 1)
                depth = rng.uniform(1.0, 2.2)
                width_frac, height_frac = rng.uniform(0.6, 0.9), rng.uniform(0.8, 1.3)
                side = rng.choice([-1, 1]) * (1 - width_frac)
                ray = np.array([side * tan_x, rng.uniform(-0.1, 0.1) * tan_y, 1.0])
                half = np.array([depth * tan_x * width_frac, depth * tan_y * height_frac,
                                 rng.uniform(0.1, 0.4)])
                parts = [Part("box", half, texture(), _texels_per_m(rng, fx, depth))]
                chain = None
                travel = 0.2 * half[0]
                spin = np.deg2rad(rng.uniform(0, 15))
            else:
                depth = rng.uniform(1.5, 0.8 * room_depth)
                ray = np.array([rng.uniform(-1, 1) * tan_x, rng.uniform(-1, 1) * tan_y, 1.0])
                parts, chain = _mover_parts(rng, kind, texture, fx, depth)
                # Fast movers (travel beyond the half-width of the view) leave the frame.
                travel = depth * tan_x * rng.uniform(0.2, 1.6)
                spin = np.deg2rad(rng.uniform(0, 200))
            cam = path.world_from_cam(t_ref)
            centre = cam[:3, 3] + depth * (cam[:3, :3] @ ray)
            direction = cam[:3, :3] @ (rng.normal(size=3) * [1.0, 0.3, 0.5])
            velocity = travel * direction / np.linalg.norm(direction)
            s_ref = t_ref / max(num_frames - 1, 1)
            rot0 = (cam[:3, :3] if kind == "dominant"
                    else Rotation.from_rotvec(np.pi * rng.random() * _random_axis(rng)).as_matrix())
            motion = RigidMotion(
                rotation0=rot0, position0=centre - velocity * s_ref, velocity=velocity,
                wobble_amplitude=rng.normal(0, 0.05, 3) * (kind != "dominant"),
                wobble_frequency=rng.uniform(2, 8), wobble_phase=rng.uniform(0, 2 * np.pi),
                angular_velocity=spin * _random_axis(rng), num_frames=num_frames)
            obj = SceneObject(f"mover_{k}_{kind}", parts, motion, chain)
            clearance = 0.4 if kind == "dominant" else 0.3
            if _min_clearance(obj, centres, all_times) <= clearance:
                continue
            trial = Scene(objects + [obj], path, K, width, height, num_frames, np.zeros(3))
            if _max_mover_coverage(trial) <= _MAX_MOVER_COVERAGE:
                objects.append(obj)
                break

    light = np.array([rng.uniform(-0.6, 0.6), 1.0, rng.uniform(-0.6, 0.6)])
    meta = dict(seed=int(seed), split="eval" if is_eval_seed(seed) else "train",
                difficulty=difficulty, trajectory=trajectory, environment=environment,
                weak_texture=weak, fov_x_deg=float(np.rad2deg(fov_x)),
                movers=[o.name for o in objects if o.is_dynamic],
                photographs=bool(photos))
    return Scene(objects=objects, camera_path=path, K=K, width=width, height=height,
                 num_frames=num_frames, light_dir=light / np.linalg.norm(light),
                 ambient=float(rng.uniform(0.25, 0.5)), meta=meta)


def _photometric(rng: np.random.Generator, enabled: bool) -> dict:
    if not enabled:
        return dict(flicker=0.0, noise_sigma=0.0, blur_shutter=0.0)
    return dict(flicker=float(rng.uniform(0.03, 0.12)) if rng.random() < 0.3 else 0.0,
                noise_sigma=float(rng.uniform(0.5, 3.0) / 255) if rng.random() < 0.5 else 0.0,
                blur_shutter=float(rng.uniform(0.3, 1.0)) if rng.random() < 0.25 else 0.0)


def generate_clip(seed: int, options: ClipOptions | None = None, **overrides) -> Clip:
    """Generate one clip with exact ground truth; keyword overrides set ClipOptions fields."""
    unknown = set(overrides) - {f.name for f in fields(ClipOptions)}
    if unknown:
        raise TypeError(f"unknown clip options: {', '.join(sorted(unknown))}")
    options = replace(options or ClipOptions(), **overrides)
    scene = sample_scene(seed, options)
    # Separate streams keep the scene and the tracks independent of rendering choices.
    rng = np.random.default_rng([seed, 1])
    photo = _photometric(rng, options.photometric)
    T, W, H = scene.num_frames, scene.width, scene.height
    _, owner_object = scene.flat_parts()
    part_dynamic = scene.dynamic_objects[owner_object]
    frames = depth = masks = None
    if options.render:
        dirs = camera_directions(scene.K, W, H)
        frames = np.empty((T, H, W, 3), np.uint8)
        depth = np.empty((T, H, W), np.float32)
        masks = np.empty((T, H, W), bool)
        gains = 1.0 + photo["flicker"] * np.sin(np.cumsum(rng.uniform(0.5, 2.5, T)))
        for t in range(T):
            rendered = render_frame(scene, float(t), dirs)
            rgb = rendered.rgb
            if photo["blur_shutter"] > 0:
                offsets = photo["blur_shutter"] * np.array([-0.5, 0.5])
                extra = [render_frame(scene, float(np.clip(t + o, 0, T - 1)), dirs).rgb
                         for o in offsets]
                rgb = (rgb + sum(extra)) / 3.0
            rgb = rgb * gains[t]
            if photo["noise_sigma"] > 0:
                rgb = rgb + rng.normal(0, photo["noise_sigma"], rgb.shape).astype(np.float32)
            frames[t] = np.clip(rgb * 255 + 0.5, 0, 255).astype(np.uint8)
            depth[t] = rendered.depth
            masks[t] = (rendered.part >= 0) & part_dynamic[np.maximum(rendered.part, 0)]
    query_rng = np.random.default_rng([seed, 2])  # same tracks with or without rendering
    query_frame, part, local, _ = sample_queries(scene, query_rng, options.num_tracks,
                                                 options.dynamic_query_fraction)
    tracks, visible, points_world = track_ground_truth(scene, part, local)
    world_from_cam = np.stack([scene.camera_path.world_from_cam(float(t)) for t in range(T)])
    meta = dict(scene.meta, num_frames=T, width=W, height=H, num_tracks=options.num_tracks,
                **photo)
    if masks is not None:
        meta["mover_coverage_mean"] = float(masks.mean())
        meta["mover_coverage_max"] = float(masks.mean(axis=(1, 2)).max())
    return Clip(width=W, height=H, frames=frames, depth=depth, masks=masks,
                world_from_cam=world_from_cam, K=scene.K, tracks=tracks.astype(np.float32),
                visible=visible, dynamic=part_dynamic[part], query_frame=query_frame,
                points_world=points_world.astype(np.float32),
                object_id=owner_object[part].astype(np.int32), fps=options.fps, meta=meta)
