"""Checks and normalisation of the pipeline's inputs (a filter: it estimates nothing).

Turns user arrays into a `TrackSet` and a `Camera` guess, or raises `SfmInputError`
with one line that says what is wrong.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sfm.errors import SfmInputError
from sfm.scene import Camera, TrackSet

__all__ = ["InputOptions", "prepare_tracks", "parse_intrinsics", "static_mask"]

logger = logging.getLogger(__name__)


@dataclass
class InputOptions:
    """Limits on the input tracks."""

    min_frames: int = 3
    min_static_tracks: int = 20
    #: observations with static weight below this are treated as dynamic
    min_static_weight: float = 0.5
    #: a visible point farther than this outside the image is out of bounds
    outside_margin_px: float = 2.0
    #: above this fraction of out-of-bounds visible points the input is refused (wrong size?)
    max_outside_fraction: float = 0.02


def static_mask(tracks: TrackSet, min_static_weight: float) -> np.ndarray:
    """[N, T] bool: visible observations whose static weight is at least min_static_weight."""
    return tracks.visible & (tracks.static_weight >= min_static_weight)


def prepare_tracks(
    tracks: np.ndarray,
    visible: np.ndarray,
    image_size: tuple[int, int],
    static_weight: np.ndarray | None = None,
    options: InputOptions | None = None,
) -> TrackSet:
    """Validate the input arrays and build a `TrackSet`.

    Args:
        tracks: [N, T, 2] pixels, x then y (OpenCV pixel-centre convention).
        visible: [N, T] bool (or 0/1).
        image_size: (width, height) in pixels.
        static_weight: [N] or [N, T] probability in [0, 1] that a track is static;
            None means all static.
        options: limits; defaults to `InputOptions()`.
    Returns:
        A TrackSet with float64 xy, the static weight broadcast to [N, T], and visible
        cleared on the few points outside the image.
    Raises:
        SfmInputError: wrong shapes, NaN or infinite visible points, too many points
            outside the image, too few frames, too few static tracks.
    """
    opts = options or InputOptions()
    tracks = np.asarray(tracks)
    visible = np.asarray(visible)
    if tracks.ndim != 3 or tracks.shape[2] != 2:
        raise SfmInputError(f"tracks: expected shape [N, T, 2], got {list(tracks.shape)}")
    n, t = tracks.shape[:2]
    if visible.shape != (n, t):
        raise SfmInputError(f"visible: expected shape [{n}, {t}] like tracks, "
                            f"got {list(visible.shape)}")
    if len(image_size) != 2 or min(image_size) <= 0:
        raise SfmInputError(f"image size: expected (width, height) > 0, got {tuple(image_size)}")
    width, height = int(image_size[0]), int(image_size[1])
    if t < opts.min_frames:
        raise SfmInputError(f"too few frames: {t} (need at least {opts.min_frames})")
    if n == 0:
        raise SfmInputError("no tracks")
    visible = visible.astype(bool)
    xy = tracks.astype(np.float64)

    bad = visible & ~np.isfinite(xy).all(axis=-1)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise SfmInputError(f"tracks: {int(bad.sum())} visible points are NaN or infinite "
                            f"(first: track {i}, frame {j})")

    if static_weight is None:
        weight = np.ones((n, t))
    else:
        weight = np.asarray(static_weight, dtype=np.float64)
        if weight.shape == (n,):
            weight = np.repeat(weight[:, None], t, axis=1)
        elif weight.shape != (n, t):
            raise SfmInputError(f"static weight: expected shape [{n}] or [{n}, {t}], "
                                f"got {list(weight.shape)}")
        if not np.isfinite(weight[visible]).all():
            raise SfmInputError("static weight: NaN or infinite values")
        if weight[visible].min(initial=0.0) < 0 or weight[visible].max(initial=0.0) > 1:
            raise SfmInputError("static weight: values outside [0, 1]")
        weight = np.where(np.isfinite(weight), weight, 0.0)

    m = opts.outside_margin_px
    x, y = xy[..., 0], xy[..., 1]
    with np.errstate(invalid="ignore"):
        outside = visible & ((x < -0.5 - m) | (x > width - 0.5 + m)
                             | (y < -0.5 - m) | (y > height - 0.5 + m))
    num_visible = int(visible.sum())
    if num_visible == 0:
        raise SfmInputError("no visible track points")
    frac = outside.sum() / num_visible
    if frac > opts.max_outside_fraction:
        raise SfmInputError(f"{100 * frac:.1f}% of the visible track points lie outside the "
                            f"{width}x{height} image: wrong image size, or not pixels?")
    if outside.any():
        logger.info("ignoring %d visible points outside the image", int(outside.sum()))
        visible = visible & ~outside

    result = TrackSet(xy=np.where(visible[..., None], xy, 0.0), visible=visible,
                      static_weight=weight, width=width, height=height)
    static = static_mask(result, opts.min_static_weight)
    if not static.any():
        raise SfmInputError("all tracks are dynamic: no static point to reconstruct from")
    num_static = int((static.sum(axis=1) >= 2).sum())
    if num_static < opts.min_static_tracks:
        raise SfmInputError(f"too few static tracks: {num_static} seen in 2 or more frames "
                            f"(need at least {opts.min_static_tracks})")
    return result


def parse_intrinsics(
    intrinsics: Camera | Sequence[float] | np.ndarray | None, width: int, height: int
) -> Camera | None:
    """A Camera from known intrinsics: a Camera, (fx, fy, cx, cy), or a [3, 3] K; None stays None.

    Raises:
        SfmInputError: wrong length or non-positive / non-finite focal lengths.
    """
    if intrinsics is None:
        return None
    if isinstance(intrinsics, Camera):
        cam = Camera(width, height, intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy,
                     intrinsics.k1)
    else:
        arr = np.asarray(intrinsics, dtype=np.float64)
        if arr.shape == (3, 3):
            arr = np.array([arr[0, 0], arr[1, 1], arr[0, 2], arr[1, 2]])
        if arr.shape != (4,):
            raise SfmInputError(f"intrinsics: expected fx, fy, cx, cy or a 3x3 K, "
                                f"got shape {list(arr.shape)}")
        cam = Camera(width, height, *map(float, arr))
    values = np.array([cam.fx, cam.fy, cam.cx, cam.cy])
    if not np.isfinite(values).all() or cam.fx <= 0 or cam.fy <= 0:
        raise SfmInputError(f"intrinsics: need finite fx, fy > 0, got {values.tolist()}")
    return cam
