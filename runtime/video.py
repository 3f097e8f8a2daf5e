"""Frames from a video file or an image folder, streamed, as RGB uint8.

Everything the user can get wrong here (a missing path, a file OpenCV cannot decode,
a folder of images of different sizes, too few frames) raises `InputError` with one
line that says what to fix; the CLI prints it without a traceback.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = ["IMAGE_SUFFIXES", "InputError", "VideoInfo", "FrameSource", "open_frames"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
# FFmpeg's own log lines (e.g. "moov atom not found" for a corrupt file) would reach users
# beside our one-line error; OpenCV reads this when it first opens a video.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

MIN_FRAMES = 3


class InputError(Exception):
    """A problem with the user's input, described in one line."""


@dataclass(frozen=True)
class VideoInfo:
    """What the source holds after stride and max_frames: frame count, input size
    (width, height) in pixels, the size frames are delivered at, and frames per second."""

    num_frames: int
    input_size: tuple[int, int]
    output_size: tuple[int, int]
    fps: float
    source: str


def _to_rgb(image: np.ndarray) -> np.ndarray:
    """[H, W] grey, [H, W, 3] BGR or [H, W, 4] BGRA -> [H, W, 3] RGB uint8."""
    if np.issubdtype(image.dtype, np.integer) and image.dtype != np.uint8:
        # 16-bit PNGs and the like: scale to 8 bits by the type's range.
        image = (image.astype(np.float64) * 255.0 / np.iinfo(image.dtype).max).astype(np.uint8)
    elif np.issubdtype(image.dtype, np.floating):
        image = (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def fit_long_side(input_size: tuple[int, int], resize_long_side: int | None) -> tuple[int, int]:
    width, height = input_size
    if resize_long_side is None or max(width, height) <= resize_long_side:
        return width, height
    scale = resize_long_side / max(width, height)
    return max(int(round(width * scale)), 1), max(int(round(height * scale)), 1)


class FrameSource:
    """Iterable over the selected frames ([H, W, 3] uint8 RGB at `info.output_size`);
    each pass re-reads the source, so memory stays bounded on long clips."""

    def __init__(self, path: Path, images: list[Path] | None, indices: list[int],
                 info: VideoInfo) -> None:
        self._path, self._images, self._indices, self.info = path, images, indices, info

    def __len__(self) -> int:
        return len(self._indices)

    def _resize(self, rgb: np.ndarray) -> np.ndarray:
        if (rgb.shape[1], rgb.shape[0]) == self.info.output_size:
            return rgb
        return cv2.resize(rgb, self.info.output_size, interpolation=cv2.INTER_AREA)

    def __iter__(self) -> Iterator[np.ndarray]:
        if self._images is not None:
            for i in self._indices:
                image = cv2.imread(str(self._images[i]), cv2.IMREAD_UNCHANGED)
                if image is None:
                    raise InputError(f"{self._images[i]}: cannot read this image")
                yield self._resize(_to_rgb(image))
            return
        capture = cv2.VideoCapture(str(self._path))
        wanted = iter(self._indices)
        target = next(wanted, None)
        index = 0
        try:
            while target is not None:
                ok, frame = capture.read()
                if not ok:
                    raise InputError(f"{self._path}: the video ends early or is corrupt "
                                     f"(could not decode frame {index})")
                if index == target:
                    yield self._resize(_to_rgb(frame))
                    target = next(wanted, None)
                index += 1
        finally:
            capture.release()

    def read_all(self) -> np.ndarray:
        """All selected frames at once: [T, H, W, 3] uint8 RGB."""
        return np.stack(list(self))


def _select(count: int, stride: int, max_frames: int | None) -> list[int]:
    indices = list(range(0, count, stride))
    return indices[:max_frames] if max_frames is not None else indices


def _count_video_frames(capture: cv2.VideoCapture, path: Path) -> int:
    """Frames that actually decode (container counts are unreliable for some codecs)."""
    count = 0
    while capture.grab():
        count += 1
    if count == 0:
        raise InputError(f"{path}: OpenCV cannot decode any frame of this video")
    return count


def open_frames(source: str | Path, *, fps: float | None = None, stride: int = 1,
                max_frames: int | None = None, resize_long_side: int | None = None,
                min_frames: int = MIN_FRAMES) -> FrameSource:
    """Open a video file or an image folder (sorted by name) for streaming.

    fps: frames per second for image folders (default 30), or to override a video's;
    stride: keep every stride-th frame; max_frames: keep at most this many (after
    stride); resize_long_side: shrink frames so the longer side is at most this.
    """
    path = Path(source)
    if stride < 1:
        raise InputError(f"--stride must be at least 1, got {stride}")
    if max_frames is not None and max_frames < 1:
        raise InputError(f"--max-frames must be at least 1, got {max_frames}")
    if fps is not None and not fps > 0:
        raise InputError(f"--fps must be positive, got {fps}")
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.is_dir():
        images = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise InputError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
        indices = _select(len(images), stride, max_frames)
        sizes = {}
        for i in indices:
            # Reading the header would do, but OpenCV has no header-only reader.
            image = cv2.imread(str(images[i]), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise InputError(f"{images[i]}: cannot read this image")
            sizes.setdefault((image.shape[1], image.shape[0]), images[i].name)
        if len(sizes) > 1:
            shown = ", ".join(f"{w}x{h} ({name})" for (w, h), name in list(sizes.items())[:3])
            raise InputError(f"{path}: images have different sizes: {shown}; "
                             "use one size for the whole sequence")
        input_size = next(iter(sizes))
        rate = fps or 30.0
    else:
        images = None
        capture = cv2.VideoCapture(str(path))
        if not capture.isOpened():
            raise InputError(f"{path}: not a video OpenCV can read (or a corrupt file)")
        try:
            input_size = (int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
                          int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
            native = capture.get(cv2.CAP_PROP_FPS)
            total = _count_video_frames(capture, path)
        finally:
            capture.release()
        rate = fps or (native if native and native > 0 else 30.0)
        indices = _select(total, stride, max_frames)
    if len(indices) < min_frames:
        raise InputError(f"{path}: {len(indices)} frame(s) after --stride/--max-frames; "
                         f"at least {min_frames} are needed")
    info = VideoInfo(num_frames=len(indices), input_size=input_size,
                     output_size=fit_long_side(input_size, resize_long_side),
                     fps=float(rate) / stride, source=str(path))
    return FrameSource(path, images, indices, info)
