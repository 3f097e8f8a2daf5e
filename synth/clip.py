"""The in-memory clip with its exact ground truth, and its on-disk layout.

Conventions
- Pixel coordinates: x right, y down, the centre of pixel (i, j) (row i, column j)
  is at (x, y) = (j, i). This is OpenCV's convention (``cv2.remap``, ``cv2.projectPoints``).
- Camera axes: OpenCV (x right, y down, z forward). ``world_from_cam`` maps camera
  coordinates to world coordinates (camera-to-world); the TUM file holds the same.
- Depth: z-depth (distance along the camera's optical axis), in metres.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from sfm.tum import read_tum, write_tum

__all__ = ["Clip", "write_clip", "read_clip"]


@dataclass
class Clip:
    """One generated video with its ground truth.

    Shapes (T frames, H x W pixels, N tracks):
    - frames: [T, H, W, 3] uint8 RGB (None when generated with render=False)
    - depth: [T, H, W] float32 z-depth in metres (None when not rendered)
    - masks: [T, H, W] bool, True where a moving object is seen (None when not rendered)
    - world_from_cam: [T, 4, 4] float64 camera-to-world poses (OpenCV axes)
    - K: [3, 3] float64 intrinsics
    - tracks: [N, T, 2] float32 pixels, x then y
    - visible: [N, T] bool (False when occluded or out of frame)
    - dynamic: [N] bool, True for points on moving objects
    - query_frame: [N] int64, the frame each track was sampled at
    - points_world: [N, T, 3] float32, the track's 3D point in world coordinates per frame
    - object_id: [N] int32, index of the object the track lies on
    """

    width: int
    height: int
    frames: np.ndarray | None
    depth: np.ndarray | None
    masks: np.ndarray | None
    world_from_cam: np.ndarray
    K: np.ndarray
    tracks: np.ndarray
    visible: np.ndarray
    dynamic: np.ndarray
    query_frame: np.ndarray
    points_world: np.ndarray
    object_id: np.ndarray
    fps: float = 24.0
    meta: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        """Number of frames T."""
        return int(self.world_from_cam.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.width, self.height

    @property
    def timestamps(self) -> np.ndarray:
        """[T] seconds, frame index / fps."""
        return np.arange(self.num_frames) / self.fps


def write_clip(clip: Clip, out_dir: str | Path, *, video: bool = True) -> Path:
    """Write a clip as `frames/`, `masks/`, `video.mp4`, `gt_poses_tum.txt`,
    `intrinsics.json`, `depth.npz`, `tracks.npz` and `scene.json` under out_dir."""
    if clip.frames is None or clip.masks is None or clip.depth is None:
        raise ValueError("write_clip needs a rendered clip (generate it with render=True)")
    out = Path(out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(parents=True, exist_ok=True)
    for t in range(clip.num_frames):
        cv2.imwrite(str(out / "frames" / f"{t:06d}.png"), clip.frames[t][:, :, ::-1])
        cv2.imwrite(str(out / "masks" / f"{t:06d}.png"), clip.masks[t].astype(np.uint8) * 255)
    if video:
        width, height = clip.image_size
        writer = cv2.VideoWriter(
            str(out / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), clip.fps, (width, height)
        )
        for frame in clip.frames:
            writer.write(np.ascontiguousarray(frame[:, :, ::-1]))
        writer.release()
    write_tum(out / "gt_poses_tum.txt", clip.timestamps, clip.world_from_cam)
    width, height = clip.image_size
    K = clip.K
    intr = {
        "width": width, "height": height, "fx": float(K[0, 0]), "fy": float(K[1, 1]),
        "cx": float(K[0, 2]), "cy": float(K[1, 2]), "fps": clip.fps,
    }
    (out / "intrinsics.json").write_text(json.dumps(intr, indent=2))
    np.savez_compressed(out / "depth.npz", depth=clip.depth.astype(np.float32))
    np.savez_compressed(
        out / "tracks.npz", tracks=clip.tracks.astype(np.float32), visible=clip.visible,
        dynamic=clip.dynamic, query_frame=clip.query_frame,
        points_world=clip.points_world.astype(np.float32), object_id=clip.object_id,
    )
    (out / "scene.json").write_text(json.dumps(clip.meta, indent=2, default=str))
    return out


def read_clip(clip_dir: str | Path) -> Clip:
    """Read a clip written by `write_clip`."""
    src = Path(clip_dir)
    frame_paths = sorted((src / "frames").glob("*.png"))
    mask_paths = sorted((src / "masks").glob("*.png"))
    frames = np.stack([cv2.imread(str(p), cv2.IMREAD_COLOR)[:, :, ::-1] for p in frame_paths])
    masks = np.stack([cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) > 127 for p in mask_paths])
    intr = json.loads((src / "intrinsics.json").read_text())
    K = np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1.0]])
    _, world_from_cam = read_tum(src / "gt_poses_tum.txt")
    tr = np.load(src / "tracks.npz")
    depth = np.load(src / "depth.npz")["depth"]
    meta = json.loads((src / "scene.json").read_text()) if (src / "scene.json").exists() else {}
    return Clip(
        width=int(intr["width"]), height=int(intr["height"]), frames=frames, depth=depth,
        masks=masks, world_from_cam=world_from_cam, K=K,
        tracks=tr["tracks"], visible=tr["visible"], dynamic=tr["dynamic"],
        query_frame=tr["query_frame"], points_world=tr["points_world"],
        object_id=tr["object_id"], fps=float(intr.get("fps", 24.0)), meta=meta,
    )
