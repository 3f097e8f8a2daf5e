"""What `runtime.Pipeline` returns, and how it is written to an output folder.

Files (all written into a staging folder and renamed, so nothing is half-written):
- poses_tum.txt: camera-to-world poses, OpenCV axes, timestamp = frame index / fps, one
  line per registered frame (TUM: t x y z qx qy qz qw);
- cameras.json: image size, fx, fy, cx, cy (input pixels), registered flags, status;
- tracks.npz: tracks [N, T, 2] input pixels, visible [N, T], dynamic [N] probability,
  is_dynamic [N] (the decision), query_frame [N], moving_after_sfm [N] (the tracks the
  SfM's cameras found moving, labelled dynamic after it);
- points.ply (static + dynamic), static.ply, dynamic.ply (with a per-point frame_index);
- summary.json (counts, focal, time per stage), preview.png, and tracks.mp4 on request.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sfm.tum import write_tum

from .fusion import write_ply
from .outputs import atomic_output_dir
from .preview import draw_tracks, preview_image
from .scene_fusion import SUSPECT_DEPTH_AGREEMENT

__all__ = ["Result", "write_tracks_video"]


@dataclass
class Result:
    """A reconstructed clip (T frames, N tracks), everything in input-image pixels.

    world_from_cam [T, 4, 4] camera-to-world (NaN rows: not registered); registered [T];
    intrinsics (fx, fy, cx, cy); tracks [N, T, 2], visible [N, T], dynamic [N] probability,
    is_dynamic [N] bool (the decision), query_frame [N]; cloud: points [M, 3], colors [M, 3]
    in [0, 1], frame_index [M] (-1 static, else the frame a dynamic point was seen in).
    """

    image_size: tuple[int, int]
    fps: float
    world_from_cam: np.ndarray
    registered: np.ndarray
    intrinsics: tuple[float, float, float, float]
    status: str
    message: str
    tracks: np.ndarray
    visible: np.ndarray
    dynamic: np.ndarray
    is_dynamic: np.ndarray
    query_frame: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    frame_index: np.ndarray
    sfm_points: np.ndarray  # [N, 3] triangulated static tracks (NaN where none)
    timings_s: dict[str, float] = field(default_factory=dict)
    sfm_point_inlier: np.ndarray | None = None  # [N] bool, the points SfM trusts
    info: dict = field(default_factory=dict)
    preview_frame: np.ndarray | None = None  # [H, W, 3] uint8 RGB, the middle frame
    work_frames: np.ndarray | None = None  # [T, h, w, 3] the frames at work resolution
    work_K: np.ndarray | None = None  # [3, 3] the camera at work resolution
    depth_maps: np.ndarray | None = None  # [T, h, w] relative depth at work resolution
    aligned_depth: np.ndarray | None = None  # [T, h, w] depth in SfM units (NaN = none)
    # [N] bool: labelled static by the segmentation, found moving after the SfM (dynamic
    # probability then 1; see PipelineOptions.relabel)
    moving_after_sfm: np.ndarray | None = None
    # [N] float64: the segmentation's dynamic probability, before that relabel (what the
    # SfM weighed, with is_dynamic & ~moving_after_sfm as its decisions)
    segmentation_dynamic: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.registered.shape[0])

    def summary(self) -> dict:
        """JSON-ready counts, camera and timings."""
        fx, fy, cx, cy = self.intrinsics
        static = int((~self.is_dynamic).sum())
        return dict(frames=self.num_frames, registered=int(self.registered.sum()),
                    status=self.status, message=self.message,
                    image_size=list(self.image_size), fps=self.fps,
                    focal_px=fx, intrinsics=dict(fx=fx, fy=fy, cx=cx, cy=cy),
                    tracks=int(self.tracks.shape[0]), tracks_static=static,
                    tracks_dynamic=int(self.is_dynamic.sum()),
                    points=int(len(self.points)),
                    points_dynamic=int((self.frame_index >= 0).sum()),
                    time_s={k: round(v, 3) for k, v in self.timings_s.items()},
                    **self.info)

    def save(self, out_dir: str | Path, *, video: bool = False,
             save_depth: bool = False) -> Path:
        """Write every output file into out_dir atomically; returns out_dir. save_depth:
        also the per-frame aligned depth maps and what `python -m runtime.fuse` needs to
        fuse again with other settings."""
        out_dir = Path(out_dir)
        with atomic_output_dir(out_dir) as staging:
            frames = np.flatnonzero(self.registered)
            write_tum(staging / "poses_tum.txt", frames / self.fps, self.world_from_cam[frames])
            fx, fy, cx, cy = self.intrinsics
            cams = dict(width=self.image_size[0], height=self.image_size[1], fx=fx, fy=fy,
                        cx=cx, cy=cy, fps=self.fps, num_frames=self.num_frames,
                        registered=self.registered.tolist(), status=self.status,
                        message=self.message)
            (staging / "cameras.json").write_text(json.dumps(cams, indent=2))
            np.savez_compressed(staging / "tracks.npz", tracks=self.tracks.astype(np.float32),
                                visible=self.visible, dynamic=self.dynamic.astype(np.float32),
                                is_dynamic=self.is_dynamic, query_frame=self.query_frame,
                                moving_after_sfm=(np.zeros(len(self.is_dynamic), bool)
                                                  if self.moving_after_sfm is None
                                                  else self.moving_after_sfm))
            static = self.frame_index < 0
            write_ply(staging / "points.ply", self.points, self.colors, self.frame_index)
            write_ply(staging / "static.ply", self.points[static], self.colors[static])
            write_ply(staging / "dynamic.ply", self.points[~static], self.colors[~static],
                      self.frame_index[~static])
            (staging / "summary.json").write_text(json.dumps(self.summary(), indent=2))
            if self.preview_frame is not None:
                cv2.imwrite(str(staging / "preview.png"), self.preview()[:, :, ::-1])
            if save_depth:
                from .scene_fusion import save_fusion_inputs

                save_fusion_inputs(self, staging)
            if video and self.work_frames is not None:
                write_tracks_video(staging / "tracks.mp4", self.work_frames, self.tracks,
                                   self.visible, self.dynamic, self.image_size, self.fps)
        return out_dir

    @property
    def depth_suspect(self) -> bool:
        """Whether the reconstruction's depth order runs against the depth network's
        (`runtime.scene_fusion.depth_agreement` at or below SUSPECT_DEPTH_AGREEMENT)."""
        agreement = self.info.get("depth_agreement")
        return agreement is not None and agreement <= SUSPECT_DEPTH_AGREEMENT

    def preview(self) -> np.ndarray:
        """[H, W + H, 3] uint8 RGB: the middle frame with its tracks coloured static (green)
        to dynamic (red), beside the camera path and static points seen from above."""
        if self.preview_frame is None:
            raise ValueError("this result holds no preview frame")
        mid = self.num_frames // 2
        shown = self.visible[:, mid]
        static_cloud = self.points[self.frame_index < 0]
        if len(static_cloud) > 20000:  # the top view needs a sketch, not every point
            static_cloud = static_cloud[:: len(static_cloud) // 20000 + 1]
        warning = "depth order disagrees: check this path" if self.depth_suspect else None
        return preview_image(self.preview_frame, self.tracks[shown, mid],
                             self.dynamic[shown], self.world_from_cam, static_cloud, warning)


def write_tracks_video(path: Path, frames: np.ndarray, tracks: np.ndarray,
                       visible: np.ndarray, dynamic: np.ndarray,
                       image_size: tuple[int, int], fps: float) -> None:
    """An mp4 of frames [T, h, w, 3] with the visible tracks ([N, T, 2] in input pixels of
    image_size (W, H)) drawn on, green static to red dynamic."""
    h, w = frames.shape[1:3]
    scale = np.array([w / image_size[0], h / image_size[1]])
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (w, h))
    if not writer.isOpened():
        raise OSError(f"could not open a video writer for {path}")
    try:
        for t, frame in enumerate(frames):
            shown = visible[:, t]
            xy = (tracks[shown, t] + 0.5) * scale - 0.5
            writer.write(draw_tracks(frame, xy, dynamic[shown], radius_px=1)[:, :, ::-1])
    finally:
        writer.release()
