"""Textures for the generator: procedural patterns and (training clips only) photographs.

A texture is ``[S, S, 3] float32`` RGB in [0, 1] that tiles (it is sampled with
wrap-around), kept as a mip pyramid so distant surfaces do not alias.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "PATTERNS", "Texture", "procedural_texture", "photo_texture", "photo_paths", "make_texture",
]

PATTERNS = ("noise", "checker", "stripes", "cells", "bricks", "blobs", "grid")
_DEFAULT_PHOTO_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "textures"


@dataclass
class Texture:
    """A tiling texture with its mip pyramid (level 0 full resolution, each next half)."""

    levels: list[np.ndarray]

    @property
    def size(self) -> int:
        """Side of level 0 in texels."""
        return int(self.levels[0].shape[1])


def _tileable_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth periodic noise [size, size] in about [0, 1] with `cells` features per side."""
    grid = rng.random((cells, cells)).astype(np.float32)
    tiled = np.tile(grid, (3, 3))
    up = cv2.resize(tiled, (3 * size, 3 * size), interpolation=cv2.INTER_CUBIC)
    return up[size : 2 * size, size : 2 * size]


def _fractal(rng: np.random.Generator, size: int, octaves: int = 5) -> np.ndarray:
    out = np.zeros((size, size), np.float32)
    amplitude, total = 1.0, 0.0
    for k in range(octaves):
        out += amplitude * _tileable_noise(rng, size, 4 * 2**k)
        total += amplitude
        amplitude *= 0.55
    out /= total
    return (out - out.min()) / max(float(out.max() - out.min()), 1e-6)


def _pattern(rng: np.random.Generator, kind: str, size: int) -> np.ndarray:
    """A grey pattern [size, size] in [0, 1]."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    if kind == "noise":
        return _fractal(rng, size)
    if kind == "checker":
        n = int(rng.integers(2, 9))
        return (((xx * n).astype(int) + (yy * n).astype(int)) % 2).astype(np.float32)
    if kind == "stripes":
        n = int(rng.integers(3, 12))
        angle = rng.integers(0, 4) * np.pi / 4
        # Periodic in both axes only for angles that are multiples of 45 degrees.
        phase = (np.cos(angle) * xx + np.sin(angle) * yy) * n
        return (0.5 + 0.5 * np.sin(2 * np.pi * phase)).astype(np.float32)
    if kind == "cells":
        # Periodic Voronoi cells, computed on a coarse grid then enlarged (speed).
        n, coarse = int(rng.integers(8, 40)), size // 4
        seeds = rng.random((n, 2)) * coarse
        offsets = np.array([[dx, dy] for dx in (-coarse, 0, coarse) for dy in (-coarse, 0, coarse)])
        pts = (seeds[None] + offsets[:, None]).reshape(-1, 2)
        values = np.tile(rng.random(n), 9).astype(np.float32)
        gy, gx = np.mgrid[0:coarse, 0:coarse]
        grid = np.stack([gx.ravel(), gy.ravel()], 1) + 0.5
        nearest = ((grid[:, None] - pts[None]) ** 2).sum(-1).argmin(1)
        cells = values[nearest].reshape(coarse, coarse)
        return cv2.resize(cells, (size, size), interpolation=cv2.INTER_NEAREST)
    if kind == "bricks":
        rows = int(rng.integers(4, 12))
        cols = rows // 2 + 1
        r = (yy * rows).astype(int)
        shifted = xx * cols + 0.5 * (r % 2)
        mortar = (np.abs(yy * rows - np.round(yy * rows)) < 0.06) | (
            np.abs(shifted - np.round(shifted)) < 0.04
        )
        brick_val = rng.random((rows, 2 * cols + 2))[r, (shifted).astype(int) % (2 * cols + 2)]
        return np.where(mortar, 0.1, 0.5 + 0.5 * brick_val).astype(np.float32)
    if kind == "blobs":
        img = np.zeros((3 * size, 3 * size), np.float32)
        for _ in range(int(rng.integers(10, 60))):
            c = rng.random(2) * size
            radius = int(rng.integers(size // 40 + 2, size // 6))
            value = float(rng.random())
            for dx in (0, size, 2 * size):
                for dy in (0, size, 2 * size):
                    center = (int(c[0] + dx), int(c[1] + dy))
                    cv2.circle(img, center, radius, value, -1, cv2.LINE_AA)
        return img[size : 2 * size, size : 2 * size].copy()
    if kind == "grid":
        n = int(rng.integers(3, 10))
        lines = (np.abs((xx * n) % 1 - 0.5) > 0.45) | (np.abs((yy * n) % 1 - 0.5) > 0.45)
        return np.where(lines, 1.0, 0.2).astype(np.float32)
    raise ValueError(f"unknown pattern {kind!r}; valid: {', '.join(PATTERNS)}")


def _colourise(rng: np.random.Generator, grey: np.ndarray, detail: np.ndarray) -> np.ndarray:
    c0, c1 = rng.random(3), rng.random(3)
    rgb = c0 + grey[..., None] * (c1 - c0)
    rgb *= 0.75 + 0.5 * detail[..., None]
    return rgb.astype(np.float32)


def _with_contrast(rgb: np.ndarray, contrast: float) -> np.ndarray:
    mean = rgb.reshape(-1, 3).mean(0)
    return np.clip(mean + contrast * (rgb - mean), 0.0, 1.0).astype(np.float32)


def _blur_wrap(rgb: np.ndarray, sigma: float) -> np.ndarray:
    # OpenCV's Gaussian filter has no wrap-around border: pad periodically instead.
    pad = int(np.ceil(3 * sigma))
    padded = np.pad(rgb, ((pad, pad), (pad, pad), (0, 0)), mode="wrap")
    return cv2.GaussianBlur(padded, (0, 0), sigma)[pad:-pad, pad:-pad].copy()


def _pyramid(rgb: np.ndarray) -> Texture:
    # Blurring by about one texel first keeps level 0 from aliasing at close range.
    levels = [_blur_wrap(rgb, 0.6)]
    while min(levels[-1].shape[:2]) > 8:
        levels.append(_blur_wrap(levels[-1], 1.0)[::2, ::2].copy())
    return Texture(levels)


def procedural_texture(rng: np.random.Generator, size: int = 256, contrast: float = 1.0,
                       kind: str | None = None) -> Texture:
    """A random procedural texture; contrast < 1 makes a weakly textured surface."""
    kind = kind or PATTERNS[int(rng.integers(len(PATTERNS)))]
    grey = _pattern(rng, kind, size)
    detail = _fractal(rng, size, octaves=4)
    return _pyramid(_with_contrast(_colourise(rng, grey, detail), contrast))


def photo_paths(directory: str | Path | None = None) -> list[Path]:
    """Photographs usable as training textures (`DATAP_TEXTURES` overrides the folder)."""
    folder = Path(directory or os.environ.get("DATAP_TEXTURES", _DEFAULT_PHOTO_DIR))
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))


@lru_cache(maxsize=64)
def _load_photo(path: str) -> np.ndarray:
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read texture photograph {path}")
    return img[:, :, ::-1].astype(np.float32) / 255.0


def photo_texture(rng: np.random.Generator, path: Path, size: int = 256,
                  contrast: float = 1.0) -> Texture:
    """A random square crop of a photograph, mirrored into a seamless tile."""
    img = _load_photo(str(path))
    h, w = img.shape[:2]
    side = int(min(h, w) * rng.uniform(0.4, 1.0))
    y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = cv2.resize(img[y0 : y0 + side, x0 : x0 + side], (size // 2, size // 2),
                      interpolation=cv2.INTER_AREA)
    # Mirroring makes the tile periodic, so wrap-around sampling has no seams.
    tile = np.concatenate([crop, crop[:, ::-1]], axis=1)
    tile = np.concatenate([tile, tile[::-1]], axis=0)
    if rng.random() < 0.5:
        tile = tile[:, :, rng.permutation(3)]
    return _pyramid(_with_contrast(np.ascontiguousarray(tile), contrast))


def make_texture(rng: np.random.Generator, photos: list[Path], contrast: float = 1.0,
                 photo_probability: float = 0.5, size: int = 256) -> Texture:
    """A photograph texture with the given probability (if any photos), else a procedural one."""
    if photos and rng.random() < photo_probability:
        return photo_texture(rng, photos[int(rng.integers(len(photos)))], size, contrast)
    return procedural_texture(rng, size, contrast)
