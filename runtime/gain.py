"""Frame-wide gain compensation of grey frames before Lucas-Kanade.

LK assumes brightness constancy. A frame-wide exposure change or flicker of a few percent
breaks it: on generated clips with 3-12 % flicker, chained LK's error one frame after the
query rose from about 0.1 px to 0.6-4.5 px, and most tracks failed the forward-backward
check. Each frame is rescaled so that its robust intensity ratio to the previous frame is
one; a small leak pulls the running factor back to one so slow drifts of the estimate
cannot push a long clip into saturation. Only the frames LK sees are changed (not the
colours written out, nor the depth network's or the tracker network's input).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["GainCompensation", "apply_gain", "compensate_frames", "gain_ratio"]

#: pixels darker or brighter than this (0..255) do not vote: noise dominates the ratio of
#: dark pixels, and clipped ones hide the gain
_MIN_LEVEL, _MAX_LEVEL = 16.0, 240.0
#: factors closer to one than this leave the frame untouched (about one grey level at 200)
_DEADBAND = 0.005


def gain_ratio(prev_gray: np.ndarray, gray: np.ndarray, downsample: int = 4) -> float:
    """Frame-wide gain of gray relative to prev_gray ([H, W] uint8 frames of one size): the
    median ratio of their area-downsampled intensities over the mid-range pixels; 1.0 when
    fewer than 64 pixels vote. Downsampling first keeps small motions out of the ratio."""
    if prev_gray.shape != gray.shape:
        raise ValueError(f"frames differ in size: {prev_gray.shape} vs {gray.shape}")
    h, w = gray.shape
    size = (max(w // downsample, 1), max(h // downsample, 1))
    a = cv2.resize(prev_gray, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    b = cv2.resize(gray, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    vote = (a > _MIN_LEVEL) & (a < _MAX_LEVEL) & (b > _MIN_LEVEL) & (b < _MAX_LEVEL)
    if vote.sum() < 64:
        return 1.0
    return float(np.median(b[vote] / a[vote]))


def apply_gain(gray: np.ndarray, factor: float) -> np.ndarray:
    """[H, W] uint8 gray scaled by factor (rounded, clipped); gray itself when the factor is
    within the dead band of one."""
    if abs(factor - 1.0) < _DEADBAND:
        return gray
    return np.clip(gray.astype(np.float32) * factor + 0.5, 0, 255).astype(np.uint8)


class GainCompensation:
    """Running gain factors for a stream of grey frames: `update(gray)` returns the factor
    that brings the frame to its predecessor's (compensated) brightness.

    leak: per frame, the log of the running factor shrinks by this fraction (0: none).
    """

    def __init__(self, leak: float = 0.02) -> None:
        if not 0.0 <= leak < 1.0:
            raise ValueError(f"leak must be in [0, 1), got {leak}")
        self.leak = float(leak)
        self._prev: np.ndarray | None = None
        self._log_factor = 0.0

    def update(self, gray: np.ndarray) -> float:
        """The factor for the next frame gray [H, W] uint8 (1.0 for the first frame)."""
        if self._prev is not None:
            ratio = gain_ratio(self._prev, gray)
            self._log_factor = (1.0 - self.leak) * (self._log_factor - np.log(max(ratio, 1e-3)))
        self._prev = gray
        factor = float(np.exp(self._log_factor))
        return 1.0 if abs(factor - 1.0) < _DEADBAND else factor


def compensate_frames(grays: list[np.ndarray], leak: float = 0.02) -> list[np.ndarray]:
    """A clip's [H, W] uint8 grey frames, each rescaled by `GainCompensation` in order."""
    gain = GainCompensation(leak)
    return [apply_gain(g, gain.update(g)) for g in grays]
