"""Scene description: parts (one primitive each), objects made of parts, and their motion.

Poses are 4x4 matrices named by their frames: ``world_from_part`` maps a part's local
coordinates to world coordinates. World axes follow the first camera: x right, y down,
z forward (OpenCV), so the floor is at positive y. Time is the frame index (float).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from .textures import Texture

if TYPE_CHECKING:
    from .trajectories import CameraPath

__all__ = ["Part", "RigidMotion", "Chain", "SceneObject", "Scene", "pose_matrix"]


def pose_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 rigid transform from rotation [3, 3] and translation [3]."""
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


@dataclass
class Part:
    """One primitive: `shape` in primitives.SHAPES, `size` [3] in metres, its texture,
    the texture density in texels per metre, and its placement inside its object."""

    shape: str
    size: np.ndarray
    texture: Texture
    texels_per_m: float
    object_from_part: np.ndarray = field(default_factory=lambda: np.eye(4))


@dataclass
class RigidMotion:
    """world_from_object(t) = T(p0 + v s + a sin(w s + phase)) R(omega s) R0, s = t / (T - 1)."""

    rotation0: np.ndarray
    position0: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wobble_amplitude: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wobble_frequency: float = 0.0
    wobble_phase: float = 0.0
    angular_velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    num_frames: int = 2

    def world_from_object(self, time: float) -> np.ndarray:
        """Object pose [4, 4] at a (fractional) frame index."""
        s = time / max(self.num_frames - 1, 1)
        position = (self.position0 + self.velocity * s
                    + self.wobble_amplitude * np.sin(self.wobble_frequency * s + self.wobble_phase))
        rotation = Rotation.from_rotvec(self.angular_velocity * s).as_matrix() @ self.rotation0
        return pose_matrix(rotation, position)

    @property
    def is_moving(self) -> bool:
        """True if the object moves at all during the clip."""
        return bool(np.any(self.velocity) or np.any(self.wobble_amplitude)
                    or np.any(self.angular_velocity))


@dataclass
class Chain:
    """Articulated chain of box links: a non-rigid mover. Link i hangs off link i-1's end,
    bending about its local x and y axes by `amplitude * sin(frequency * s + phase)`."""

    lengths: np.ndarray  # [L] metres
    amplitudes: np.ndarray  # [L, 2] radians
    frequencies: np.ndarray  # [L]
    phases: np.ndarray  # [L, 2]

    def link_poses(self, object_pose: np.ndarray, s: float) -> list[np.ndarray]:
        """world_from_link [4, 4] for each link's joint frame (the link extends along +z)."""
        poses, current = [], object_pose
        for i, length in enumerate(self.lengths):
            angles = self.amplitudes[i] * np.sin(self.frequencies[i] * s + self.phases[i])
            bend = Rotation.from_euler("xy", angles).as_matrix()
            current = current @ pose_matrix(bend, np.zeros(3))
            poses.append(current)
            current = current @ pose_matrix(np.eye(3), np.array([0.0, 0.0, length]))
        return poses


@dataclass
class SceneObject:
    """A static or moving object: its parts, rigid motion, and an optional articulation."""

    name: str
    parts: list[Part]
    motion: RigidMotion
    chain: Chain | None = None

    @property
    def is_dynamic(self) -> bool:
        """True for objects that move (rigidly or by articulation) during the clip."""
        return self.motion.is_moving or self.chain is not None

    def part_poses(self, time: float) -> list[np.ndarray]:
        """world_from_part [4, 4] for each part at a (fractional) frame index."""
        base = self.motion.world_from_object(time)
        if self.chain is None:
            return [base @ p.object_from_part for p in self.parts]
        s = time / max(self.motion.num_frames - 1, 1)
        links = self.chain.link_poses(base, s)
        return [link @ p.object_from_part for link, p in zip(links, self.parts, strict=True)]


@dataclass
class Scene:
    """Everything needed to render a clip: objects, camera path, intrinsics and light."""

    objects: list[SceneObject]
    camera_path: CameraPath
    K: np.ndarray
    width: int
    height: int
    num_frames: int
    light_dir: np.ndarray  # [3] unit vector the light travels along, world frame
    ambient: float = 0.35
    meta: dict = field(default_factory=dict)

    def flat_parts(self) -> tuple[list[Part], np.ndarray]:
        """All parts in render order and the index of the object each belongs to [P]."""
        parts, owner = [], []
        for i, obj in enumerate(self.objects):
            parts.extend(obj.parts)
            owner.extend([i] * len(obj.parts))
        return parts, np.array(owner, dtype=np.int32)

    def part_poses(self, time: float) -> list[np.ndarray]:
        """world_from_part for every part (flat_parts order) at a frame index."""
        return [pose for obj in self.objects for pose in obj.part_poses(time)]

    @property
    def dynamic_objects(self) -> np.ndarray:
        """[O] bool: which objects move."""
        return np.array([o.is_dynamic for o in self.objects], dtype=bool)
