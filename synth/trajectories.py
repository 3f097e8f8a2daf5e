"""Smooth camera trajectories of several kinds, as functions of the frame index.

A path gives ``world_from_cam(time) -> [4, 4]`` (camera-to-world, OpenCV camera axes:
x right, y down, z forward). World y points down, so "up" is -y.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from .scene import pose_matrix

__all__ = ["TRAJECTORY_KINDS", "CameraPath", "look_at", "sample_camera_path"]

TRAJECTORY_KINDS = ("sideways", "forward", "orbit", "rotation_heavy", "handheld", "nearly_static")


def look_at(position: np.ndarray, target: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """Camera-to-world rotation [3, 3] looking from position [3] at target [3], y down."""
    forward = target - position
    forward = forward / np.linalg.norm(forward)
    right = np.cross(np.array([0.0, 1.0, 0.0]), forward)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward], axis=1)
    if roll_rad:
        rotation = rotation @ Rotation.from_rotvec([0.0, 0.0, roll_rad]).as_matrix()
    return rotation


@dataclass
class CameraPath:
    """Position and look-at target as smooth functions of s = t / (T - 1), plus shake.

    position(s) = p0 + p1 s + p2 s^2 + sum_k a_k sin(f_k s + phi_k)  (and alike for the
    target); orbits use an angle about a pivot instead of p1, p2. Shake adds small
    rotations (sums of sines at higher frequency).
    """

    kind: str
    num_frames: int
    position_coeffs: np.ndarray  # [3, 3]: p0, p1, p2
    target_coeffs: np.ndarray  # [3, 3]
    # Sine terms [k, 3, 3]: per term (amplitude, frequency, phase) x (x, y, z).
    sines: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    target_sines: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    shake: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))  # rotation, radians
    orbit_pivot: np.ndarray | None = None
    orbit_radius: float = 0.0
    orbit_angles: tuple[float, float] = (0.0, 0.0)
    roll_rad: float = 0.0

    @staticmethod
    def _sines(s: float, sines: np.ndarray) -> np.ndarray:
        if len(sines) == 0:
            return np.zeros(3)
        return (sines[:, 0] * np.sin(sines[:, 1] * s + sines[:, 2])).sum(0)

    def position(self, time: float) -> np.ndarray:
        """Camera centre [3] in world coordinates at a frame index."""
        s = time / max(self.num_frames - 1, 1)
        if self.orbit_pivot is not None:
            a0, a1 = self.orbit_angles
            angle = a0 + (a1 - a0) * s
            base = self.orbit_pivot + self.orbit_radius * np.array(
                [np.sin(angle), 0.0, -np.cos(angle)])
            base = base + self.position_coeffs[0]
        else:
            base = self.position_coeffs.T @ np.array([1.0, s, s * s])
        return base + self._sines(s, self.sines)

    def world_from_cam(self, time: float) -> np.ndarray:
        """Camera-to-world pose [4, 4] at a (fractional) frame index."""
        s = time / max(self.num_frames - 1, 1)
        position = self.position(time)
        if self.orbit_pivot is not None:
            target = self.orbit_pivot + self.target_coeffs[0]
        else:
            target = self.target_coeffs.T @ np.array([1.0, s, s * s])
        target = target + self._sines(s, self.target_sines)
        rotation = look_at(position, target, self.roll_rad)
        if len(self.shake):
            rotation = rotation @ Rotation.from_rotvec(self._sines(s, self.shake)).as_matrix()
        return pose_matrix(rotation, position)

    def centres(self, times: np.ndarray) -> np.ndarray:
        """Camera centres [T, 3] at the given frame indices [T]."""
        return np.stack([self.position(float(t)) for t in times])


def _sine_terms(rng: np.random.Generator, count: int, amplitude: float,
                freq_range: tuple[float, float]) -> np.ndarray:
    amp = rng.normal(0.0, amplitude, (count, 3))
    freq = rng.uniform(*freq_range, (count, 3))
    phase = rng.uniform(0, 2 * np.pi, (count, 3))
    return np.stack([amp, freq, phase], axis=1)


def sample_camera_path(rng: np.random.Generator, kind: str, num_frames: int,
                       scene_depth_m: float) -> CameraPath:
    """A random smooth path of the given kind; scene_depth_m sets the scale of motion."""
    if kind not in TRAJECTORY_KINDS:
        raise ValueError(f"unknown trajectory {kind!r}; valid: {', '.join(TRAJECTORY_KINDS)}")
    zero = np.zeros(3)
    look = np.array([rng.normal(0, 0.3), rng.normal(0.25, 0.15), scene_depth_m])
    pos = np.stack([zero, zero, zero])
    tgt = np.stack([look, zero, zero])
    sines = np.zeros((0, 3, 3))
    tsines = _sine_terms(rng, 1, 0.05 * scene_depth_m, (0.5, 3.0))
    shake = np.zeros((0, 3, 3))
    path = dict(kind=kind, num_frames=num_frames)
    extent = scene_depth_m * rng.uniform(0.12, 0.35)
    if kind == "sideways":
        direction = np.array([rng.choice([-1, 1]), rng.normal(0, 0.1), rng.normal(0, 0.15)])
        pos = np.stack([-0.5 * extent * direction, extent * direction, zero])
        tgt = np.stack([look - 0.3 * extent * direction, 0.6 * extent * direction, zero])
    elif kind == "forward":
        direction = np.array([rng.normal(0, 0.15), rng.normal(0, 0.05), 1.0])
        pos = np.stack([zero, extent * direction, rng.normal(0, 0.1, 3) * extent])
        tgt = np.stack([look, extent * direction, zero])
    elif kind == "orbit":
        span = np.deg2rad(rng.uniform(20, 60)) * rng.choice([-1, 1])
        start = rng.uniform(-0.3, 0.3)
        pivot = np.array([0.0, look[1] * 0.5, 0.6 * scene_depth_m])
        return CameraPath(**path, position_coeffs=np.zeros((3, 3)),
                          target_coeffs=np.zeros((3, 3)), orbit_pivot=pivot,
                          orbit_radius=0.6 * scene_depth_m, orbit_angles=(start, start + span),
                          sines=_sine_terms(rng, 1, 0.02 * scene_depth_m, (0.5, 2.0)),
                          roll_rad=float(rng.normal(0, 0.03)))
    elif kind == "rotation_heavy":
        small = 0.15 * extent
        pos = np.stack([zero, rng.normal(0, small, 3), zero])
        yaw = np.deg2rad(rng.uniform(25, 60)) * rng.choice([-1, 1])
        # Swing the target sideways on a circle: a pan of `yaw` radians over the clip.
        tgt = np.stack([look, np.array([np.sin(yaw) * scene_depth_m, 0, 0]),
                        np.array([0, 0, (np.cos(yaw) - 1) * scene_depth_m])])
        tsines = _sine_terms(rng, 1, 0.08 * scene_depth_m, (1.0, 3.0))
    elif kind == "handheld":
        sines = _sine_terms(rng, 3, 0.25 * extent, (1.0, 6.0))
        shake = _sine_terms(rng, 2, np.deg2rad(1.0), (8.0, 25.0))
        pos = np.stack([zero, rng.normal(0, 0.3 * extent, 3), zero])
    elif kind == "nearly_static":
        sines = _sine_terms(rng, 2, 0.003, (1.0, 5.0))
        shake = _sine_terms(rng, 1, np.deg2rad(0.1), (2.0, 10.0))
        tsines = np.zeros((0, 3, 3))
    if kind in ("sideways", "forward") and rng.random() < 0.4:
        shake = _sine_terms(rng, 2, np.deg2rad(0.5), (5.0, 20.0))
    return CameraPath(**path, position_coeffs=pos, target_coeffs=tgt, sines=sines,
                      target_sines=tsines, shake=shake, roll_rad=float(rng.normal(0, 0.03)))
