"""Small geometry kernels shared by the solvers: SO(3) maps, projection, poses.

Conventions
- Rotations are 3x3 matrices; rotation vectors (axis times angle) are in radians.
- `cam_from_world` maps world points into camera coordinates: x_cam = R @ X + t.
- Camera axes are OpenCV's (x right, y down, z forward); a point is in front of a
  camera when its camera z is positive.
- Pixels: x right, y down, the centre of pixel (row i, column j) is at (x, y) = (j, i).
- Normalised image coordinates: m = K^-1 [u, v, 1], so m = (x/z, y/z) for x_cam = (x, y, z).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "posed_frames",
    "segment_sum",
    "skew",
    "so3_exp",
    "so3_log",
    "so3_left_jacobian",
    "rotation_angle_deg",
    "pixels_to_normalized",
    "normalized_to_pixels",
    "bearings_from_pixels",
    "project_points",
    "camera_centers",
    "poses_from_rt",
    "rt_from_poses",
    "invert_poses",
]


def _check_last(name: str, array: np.ndarray, last: tuple[int, ...]) -> None:
    if array.shape[array.ndim - len(last):] != last:
        raise ValueError(f"{name}: expected shape [..., {', '.join(map(str, last))}], "
                         f"got {list(array.shape)}")


def skew(w: np.ndarray) -> np.ndarray:
    """Cross-product matrices: skew(w) @ v == cross(w, v).

    Args:
        w: [..., 3] vectors.
    Returns:
        [..., 3, 3] skew-symmetric matrices.
    """
    w = np.asarray(w, dtype=np.float64)
    _check_last("w", w, (3,))
    out = np.zeros(w.shape + (3,))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrices from rotation vectors (Rodrigues).

    Args:
        w: [..., 3] rotation vectors in radians.
    Returns:
        [..., 3, 3] float64 rotation matrices.
    """
    w = np.asarray(w, dtype=np.float64)
    _check_last("w", w, (3,))
    flat = w.reshape(-1, 3)
    return Rotation.from_rotvec(flat).as_matrix().reshape(w.shape + (3,))


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (radians, angle in [0, pi]) from rotation matrices; inverse of so3_exp.

    Args:
        R: [..., 3, 3] rotation matrices.
    Returns:
        [..., 3] float64 rotation vectors.
    """
    R = np.asarray(R, dtype=np.float64)
    _check_last("R", R, (3, 3))
    flat = R.reshape(-1, 3, 3)
    return Rotation.from_matrix(flat).as_rotvec().reshape(R.shape[:-2] + (3,))


def so3_left_jacobian(w: np.ndarray) -> np.ndarray:
    """Left Jacobian of SO(3): exp(w + e) ~= exp(J_l(w) @ e) @ exp(w) for small e.

    Args:
        w: [..., 3] rotation vectors in radians.
    Returns:
        [..., 3, 3] float64 matrices; J_l(0) = I.
    """
    w = np.asarray(w, dtype=np.float64)
    _check_last("w", w, (3,))
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    W = skew(w)
    small = theta < 1e-4
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (th - np.sin(th)) / th**3)
    return np.eye(3) + a * W + b * (W @ W)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle of each matrix, in degrees, in [0, 180].

    Args:
        R: [..., 3, 3] rotation matrices.
    Returns:
        [...] float64 angles in degrees.
    """
    R = np.asarray(R, dtype=np.float64)
    _check_last("R", R, (3, 3))
    # via the rotation vector, not arccos of the trace (which loses precision near 0)
    return np.degrees(np.linalg.norm(so3_log(R), axis=-1))


def pixels_to_normalized(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Normalised image coordinates m = K^-1 [u, v, 1] (x/z, y/z) of pixels.

    Args:
        xy: [..., 2] pixels, x then y.
        K: [3, 3] intrinsics (no skew).
    Returns:
        [..., 2] float64 normalised coordinates (unitless).
    """
    xy = np.asarray(xy, dtype=np.float64)
    _check_last("xy", xy, (2,))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    return np.stack([(xy[..., 0] - cx) / fx, (xy[..., 1] - cy) / fy], axis=-1)


def normalized_to_pixels(m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels [..., 2] from normalised coordinates [..., 2]; inverse of pixels_to_normalized."""
    m = np.asarray(m, dtype=np.float64)
    _check_last("m", m, (2,))
    return np.stack([K[0, 0] * m[..., 0] + K[0, 2], K[1, 1] * m[..., 1] + K[1, 2]], axis=-1)


def bearings_from_pixels(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Unit viewing rays in camera coordinates through the given pixels.

    Args:
        xy: [..., 2] pixels, x then y.
        K: [3, 3] intrinsics.
    Returns:
        [..., 3] float64 unit vectors with positive z.
    """
    m = pixels_to_normalized(xy, K)
    rays = np.concatenate([m, np.ones(m.shape[:-1] + (1,))], axis=-1)
    return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


def project_points(
    X: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, k1: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Project world points with cam_from_world poses and a shared camera.

    The radial model is COLMAP's SIMPLE_RADIAL: with m = (x/z, y/z) and r2 = |m|^2,
    u = fx * (1 + k1 r2) * m_x + cx, v = fy * (1 + k1 r2) * m_y + cy.

    Args:
        X: [..., 3] world points (any unit, usually metres up to scale).
        R: [..., 3, 3] cam_from_world rotations (broadcast against X).
        t: [..., 3] cam_from_world translations.
        K: [3, 3] intrinsics.
        k1: radial distortion coefficient (unitless).
    Returns:
        pixels [..., 2] float64 and depths z [...] (camera z, same unit as X).
    """
    X = np.asarray(X, dtype=np.float64)
    _check_last("X", X, (3,))
    _check_last("R", np.asarray(R), (3, 3))
    _check_last("t", np.asarray(t), (3,))
    xc = np.einsum("...ij,...j->...i", R, X) + t
    z = xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        m = xc[..., :2] / z[..., None]
    if k1:
        m = m * (1.0 + k1 * np.sum(m * m, axis=-1, keepdims=True))
    return normalized_to_pixels(m, K), z


def segment_sum(values: np.ndarray, index: np.ndarray, n: int) -> np.ndarray:
    """Sum rows of values [M, ...] by index [M] (in [0, n)) into [n, ...] float64."""
    shape = values.shape[1:]
    width = int(np.prod(shape))
    flat = values.reshape(values.shape[0], width)  # M may be 0
    # one bincount over (row, entry) keys, not one per entry: each sum still adds its rows
    # in index order
    keys = (np.asarray(index)[:, None] * width + np.arange(width)).ravel()
    return np.bincount(keys, weights=flat.ravel(), minlength=n * width).reshape((n,) + shape)


def camera_centers(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centres c = -R^T t [..., 3] in world coordinates from cam_from_world R, t."""
    return -np.einsum("...ji,...j->...i", R, t)


def posed_frames(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[T] bool: frames with a pose (no NaN in their rotation [T, 3, 3] or translation [T, 3])."""
    return np.isfinite(R).all(axis=(1, 2)) & np.isfinite(t).all(axis=1)


def poses_from_rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 homogeneous poses [..., 4, 4] from rotations [..., 3, 3] and translations [..., 3]."""
    R = np.asarray(R, dtype=np.float64)
    _check_last("R", R, (3, 3))
    out = np.zeros(R.shape[:-2] + (4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def rt_from_poses(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations [..., 3, 3] and translations [..., 3] of 4x4 poses [..., 4, 4]."""
    poses = np.asarray(poses, dtype=np.float64)
    _check_last("poses", poses, (4, 4))
    return poses[..., :3, :3].copy(), poses[..., :3, 3].copy()


def invert_poses(poses: np.ndarray) -> np.ndarray:
    """Inverse rigid transforms: world_from_cam from cam_from_world and back, [..., 4, 4]."""
    R, t = rt_from_poses(poses)
    Rt = np.swapaxes(R, -1, -2)
    return poses_from_rt(Rt, -np.einsum("...ij,...j->...i", Rt, t))
