"""Plain data types of the SfM pipeline: camera, tracks, observations, view graph, result.

Dimensions: N tracks, T frames, M observations (visible track points), P image pairs.

Conventions
- Pixels: x right, y down; the centre of pixel (row i, column j) is at (x, y) = (j, i)
  (OpenCV's convention).
- Poses are named by their frames: `cam_from_world` maps world points into the camera
  (x_cam = R @ X + t), `world_from_cam` is its inverse (camera-to-world, as in TUM files),
  `cam2_from_cam1` maps frame1's camera coordinates into frame2's.
- Camera axes are OpenCV's (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sfm.geometry import invert_poses

__all__ = [
    "STATUSES",
    "Camera",
    "TrackSet",
    "Observations",
    "ImagePair",
    "ViewGraph",
    "Reconstruction",
]

#: Values of `Reconstruction.status`.
STATUSES = {
    "ok": "camera poses, intrinsics and static points were reconstructed",
    "pure_rotation": "the camera hardly translates: rotations (and the focal length) only, "
                     "camera centres left at the origin, no 3D points",
    "static_camera": "the camera does not move: identity poses, no 3D points, focal length "
                     "not observable",
}


@dataclass
class Camera:
    """Pinhole camera shared by all frames, with an optional SIMPLE_RADIAL k1.

    fx, fy, cx, cy are in pixels (pixel-centre convention above); k1 is unitless.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0

    @classmethod
    def centred(cls, width: int, height: int, focal_px: float) -> Camera:
        """A camera with square pixels and the principal point at the image centre.

        With the pixel-centre convention the centre of a W x H image is ((W - 1) / 2, (H - 1) / 2).
        """
        return cls(width, height, focal_px, focal_px, (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def K(self) -> np.ndarray:
        """[3, 3] float64 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fov_x_deg(self) -> float:
        """Horizontal field of view in degrees (nan for a non-finite focal)."""
        return float(np.degrees(2.0 * np.arctan2(0.5 * self.width, self.fx)))

    def with_focal(self, focal_px: float) -> Camera:
        """The same camera with fx = focal_px and fy scaled to keep the aspect ratio fy / fx."""
        aspect = self.fy / self.fx
        return Camera(self.width, self.height, focal_px, focal_px * aspect, self.cx, self.cy,
                      self.k1)

    def to_dict(self) -> dict:
        """JSON-ready dict: width, height, fx, fy, cx, cy, k1."""
        return {"width": int(self.width), "height": int(self.height), "fx": float(self.fx),
                "fy": float(self.fy), "cx": float(self.cx), "cy": float(self.cy),
                "k1": float(self.k1)}


@dataclass
class TrackSet:
    """Point tracks over a clip: the pipeline's input after validation.

    - xy: [N, T, 2] float64 pixels, x then y (anything where not visible).
    - visible: [N, T] bool.
    - static_weight: [N, T] float64 in [0, 1], the probability that the point is static.
    - width, height: image size in pixels.
    """

    xy: np.ndarray
    visible: np.ndarray
    static_weight: np.ndarray
    width: int
    height: int

    @property
    def num_tracks(self) -> int:
        return int(self.xy.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.xy.shape[1])

    def observations(self, mask: np.ndarray | None = None) -> Observations:
        """Flat observations of the visible points, optionally restricted by a [N, T] bool mask."""
        keep = self.visible if mask is None else (self.visible & mask)
        track, frame = np.nonzero(keep)
        return Observations(track=track, frame=frame, xy=self.xy[track, frame].copy(),
                            weight=self.static_weight[track, frame].copy())


@dataclass
class Observations:
    """Flat list of M track observations (one visible point of one track in one frame).

    - track: [M] int64 track index, frame: [M] int64 frame index.
    - xy: [M, 2] float64 pixels.
    - weight: [M] float64 residual weight (static probability), >= 0.
    """

    track: np.ndarray
    frame: np.ndarray
    xy: np.ndarray
    weight: np.ndarray

    def __len__(self) -> int:
        return int(self.track.shape[0])

    def subset(self, keep: np.ndarray) -> Observations:
        """The observations selected by a [M] bool mask or an index array."""
        return Observations(self.track[keep], self.frame[keep], self.xy[keep], self.weight[keep])


@dataclass
class ImagePair:
    """Two-view geometry of frames (frame1 < frame2).

    - R: [3, 3] rotation of cam2_from_cam1; t: [3] unit translation direction of
      cam2_from_cam1 (zero when the pair has too little parallax to tell).
    - tested_tracks: [L] int64 indices of the tracks given to the two-view estimator.
    - inlier_tracks: [K] int64 indices of the tracks consistent with the pair's geometry.
    - parallax_px: median distance, in pixels, between each inlier in frame2 and its frame1
      point moved by the rotation alone (what translation adds to a rotation).
    - rotation_only: True when a pure rotation explains the pair (parallax below threshold);
      R then comes from a rotation-only fit and t is zero.
    - R_rotation: [3, 3] the rotation-only fit (None when no model was found).
    - flow_px: median image displacement of the tested tracks between the two frames.
    - valid: False once a filter has rejected the pair; `reason` says why.
    - rotation_error_deg: angle between R and the averaged rotations (NaN until averaged).
    """

    frame1: int
    frame2: int
    R: np.ndarray
    t: np.ndarray
    num_covisible: int
    tested_tracks: np.ndarray
    inlier_tracks: np.ndarray
    parallax_px: float
    rotation_only: bool
    flow_px: float = float("nan")
    R_rotation: np.ndarray | None = None
    valid: bool = True
    reason: str = ""
    rotation_error_deg: float = float("nan")

    @property
    def num_inliers(self) -> int:
        return int(self.inlier_tracks.shape[0])

    @property
    def inlier_ratio(self) -> float:
        """Inliers over tested tracks (0 when none was tested)."""
        return self.num_inliers / max(int(self.tested_tracks.shape[0]), 1)


@dataclass
class ViewGraph:
    """Frames as nodes and verified image pairs as edges."""

    num_frames: int
    pairs: list[ImagePair] = field(default_factory=list)

    def valid_pairs(self) -> list[ImagePair]:
        return [p for p in self.pairs if p.valid]

    def edges(self) -> np.ndarray:
        """[P, 2] int64 (frame1, frame2) of the valid pairs."""
        pairs = self.valid_pairs()
        return np.array([[p.frame1, p.frame2] for p in pairs], dtype=np.int64).reshape(-1, 2)


@dataclass
class Reconstruction:
    """Result of `sfm.reconstruct`.

    - cam_from_world: [T, 4, 4] float64 (NaN for frames that are not registered).
    - camera: the shared camera (focal length estimated unless given).
    - points: [N, 3] float64 world points of the static tracks (NaN where none).
    - point_inlier: [N] bool, True for points that passed the triangulation and
      reprojection checks.
    - point_error_px: [N] float64 mean reprojection error over the point's inlier
      observations (NaN where no point).
    - observation_inlier: [N, T] bool, the observations kept by the final filters.
    - registered: [T] bool, frames with a reconstructed pose.
    - status: one of `STATUSES`; message: one line for people.
    - focal_source: 'given', 'self_calibrated' or 'default' (not observable).
    - timings_s: seconds per pipeline stage, in run order.
    - stats: counts and diagnostics (JSON-ready).
    """

    cam_from_world: np.ndarray
    camera: Camera
    points: np.ndarray
    point_inlier: np.ndarray
    point_error_px: np.ndarray
    observation_inlier: np.ndarray
    registered: np.ndarray
    status: str
    message: str
    focal_source: str
    timings_s: dict[str, float] = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    view_graph: ViewGraph | None = None

    @property
    def world_from_cam(self) -> np.ndarray:
        """[T, 4, 4] camera-to-world poses (NaN for unregistered frames)."""
        return invert_poses(self.cam_from_world)

    @property
    def num_frames(self) -> int:
        return int(self.cam_from_world.shape[0])
