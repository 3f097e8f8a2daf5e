"""Is the camera still? A test on the tracks before motion segmentation.

With a still camera the background does not move in the image at all, and everything
that moves is dynamic. The epipolar test cannot see this when the movers dominate the
frame (OpenCV's box.mp4: a hand moves a box across most of the image; the fundamental
matrix then fits the box, the box is labelled static and the SfM invents a camera path for
it). Here a track is *stationary* when every visible position stays within
`max_excursion_px` of its median position over at least `min_frames` frames. The camera
is still when enough long tracks are stationary and they are spread over the image (a
car bonnet or a logo in a moving-camera video is stationary too, but confined to a band or
a corner).

Pixel thresholds are in the pixels of the tracks given: the pipeline passes its tracks at
the resolution it tracked at (the work size, long side at most 480 px). Measured there on
datap-run's LK tracks (48 frames, docs/benchmarks.md, seventh session): box.mp4 23 % of the
long tracks stationary, vtest.avi 93 %; every moving-camera clip we have (12 generated,
KITTI 06, the 4 DAVIS and 7 in-the-wild clips) at most 0.4 %.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["StaticCameraOptions", "StaticCameraTest", "track_excursion_px",
           "detect_static_camera"]


@dataclass(frozen=True)
class StaticCameraOptions:
    """Thresholds of `detect_static_camera`."""

    #: stationary: every visible position within this of the track's median position
    max_excursion_px: float = 1.0
    #: tracks need this many visible frames (and this fraction of the clip) to count
    min_frames: int = 10
    min_frame_fraction: float = 0.5
    #: still camera: at least this fraction of the counted tracks stationary, and this many
    min_fraction: float = 0.05
    min_tracks: int = 20
    #: ... spread over the image: their bounding box covers this fraction of the width and
    #: of the height
    min_extent: float = 0.5
    #: with a still camera, tracks moving more than this are dynamic (below: tracker drift;
    #: box.mp4 at 1.5 / 3 / 4.5 px: moving tracks called dynamic 0.90 / 0.90 / 0.90,
    #: background called static 0.60 / 0.81 / 0.89; vtest.avi: 0.69 / 0.63 / 0.50 and
    #: 0.97 / 0.98 / 0.99)
    dynamic_excursion_px: float = 3.0


@dataclass
class StaticCameraTest:
    """Result of `detect_static_camera`.

    - still: the camera is judged still.
    - dynamic: [N] bool, the tracks that move (meaningful when still).
    - fraction: stationary fraction of the counted tracks; extent: (x, y) bounding-box
      extent of the stationary tracks as fractions of the image; counted: tracks counted.
    """

    still: bool
    dynamic: np.ndarray
    fraction: float
    extent: tuple[float, float]
    counted: int

    def to_dict(self) -> dict:
        """JSON-ready summary (no per-track arrays)."""
        return {"still": self.still, "stationary_fraction": self.fraction,
                "stationary_extent": list(self.extent), "tracks_counted": self.counted,
                "tracks_dynamic": int(self.dynamic.sum()) if self.still else None}


def _centre_and_excursion(tracks: np.ndarray, vis: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Median visible position [N, 2] and largest distance from it [N] (NaN: never seen)."""
    masked = np.where(vis[..., None], tracks, np.nan)
    with warnings.catch_warnings():  # all-NaN rows: tracks never visible
        warnings.simplefilter("ignore", RuntimeWarning)
        centre = np.nanmedian(masked, axis=1)
        dist = np.linalg.norm(masked - centre[:, None, :], axis=-1)
        return centre, np.nanmax(dist, axis=1)


def track_excursion_px(tracks: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """Largest distance of each track's visible positions from its median position.

    Args:
        tracks: [N, T, 2] pixels. visible: [N, T] bool.
    Returns:
        [N] pixels (NaN for tracks with no visible frame).
    """
    tracks = np.asarray(tracks, np.float64)
    vis = np.asarray(visible, bool) & np.isfinite(tracks).all(axis=-1)
    return _centre_and_excursion(tracks, vis)[1]


def detect_static_camera(tracks: np.ndarray, visible: np.ndarray, image_size: tuple[int, int],
                         options: StaticCameraOptions = StaticCameraOptions()
                         ) -> StaticCameraTest:
    """Judge whether the camera is still from the tracks [N, T, 2] px, visible [N, T];
    image_size (width, height)."""
    tracks = np.asarray(tracks, np.float64)
    vis = np.asarray(visible, bool) & np.isfinite(tracks).all(axis=-1)
    T = vis.shape[1]
    centre, excursion = _centre_and_excursion(tracks, vis)
    long_enough = vis.sum(axis=1) >= max(options.min_frames, options.min_frame_fraction * T)
    stationary = long_enough & (excursion <= options.max_excursion_px)
    counted = int(long_enough.sum())
    fraction = float(stationary.sum() / counted) if counted else 0.0
    extent = (0.0, 0.0)
    if stationary.any():
        W, H = image_size
        extent = (float(np.ptp(centre[stationary, 0]) / W),
                  float(np.ptp(centre[stationary, 1]) / H))
    still = bool(counted and stationary.sum() >= options.min_tracks
                 and fraction >= options.min_fraction
                 and min(extent) >= options.min_extent)
    dynamic = np.nan_to_num(excursion, nan=0.0) > options.dynamic_excursion_px
    return StaticCameraTest(still=still, dynamic=dynamic, fraction=fraction, extent=extent,
                            counted=counted)
