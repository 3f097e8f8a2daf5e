"""Where to start tracks: one query per grid cell, at the cell's best corner.

The image is cut into square cells sized so that the grid holds about `num_tracks`
cells; a cell gets a query when no live track is in it and its strongest corner
(OpenCV's minimum-eigenvalue response) is textured enough. The same rule fills the
first frame and, later, regions the tracks lost (new parts of the scene, tracks that
died), so long clips stay covered.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["QueryGrid", "corner_response", "sample_queries"]

# Minimum-eigenvalue response (of the 5x5 gradient covariance, 3x3 Sobel on 0..1
# intensities) below which a cell counts as untextured: a 5 % grey-level step scores ~1e-3.
MIN_RESPONSE = 1e-4


@dataclass(frozen=True)
class QueryGrid:
    """A grid of square cells over an image of `image_size` (W, H) pixels."""

    image_size: tuple[int, int]
    cell_px: int

    @classmethod
    def for_tracks(cls, image_size: tuple[int, int], num_tracks: int) -> QueryGrid:
        """The grid with about num_tracks cells over image_size (W, H)."""
        if num_tracks < 1:
            raise ValueError(f"num_tracks must be positive, got {num_tracks}")
        w, h = image_size
        return cls((int(w), int(h)), max(int(np.sqrt(w * h / num_tracks)), 2))

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the grid."""
        w, h = self.image_size
        return -(-h // self.cell_px), -(-w // self.cell_px)

    def occupied(self, xy: np.ndarray) -> np.ndarray:
        """[rows, cols] bool: cells holding at least one of the points xy [M, 2] (pixels)."""
        rows, cols = self.shape
        taken = np.zeros((rows, cols), bool)
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        inside = np.all(np.isfinite(xy), axis=1)
        inside &= (xy[:, 0] >= -0.5) & (xy[:, 0] < self.image_size[0] - 0.5)
        inside &= (xy[:, 1] >= -0.5) & (xy[:, 1] < self.image_size[1] - 0.5)
        cell = np.floor((xy[inside] + 0.5) / self.cell_px).astype(np.int64)
        taken[np.clip(cell[:, 1], 0, rows - 1), np.clip(cell[:, 0], 0, cols - 1)] = True
        return taken


def corner_response(gray: np.ndarray) -> np.ndarray:
    """[H, W] float32 minimum-eigenvalue corner response of a [H, W] uint8 grey image."""
    if gray.ndim != 2:
        raise ValueError(f"gray: expected [H, W], got {gray.shape}")
    return cv2.cornerMinEigenVal(gray.astype(np.float32) / 255.0, blockSize=5, ksize=3)


def sample_queries(gray: np.ndarray, grid: QueryGrid, live_xy: np.ndarray | None = None, *,
                   border_px: int = 2, min_response: float = MIN_RESPONSE) -> np.ndarray:
    """Query positions for the empty, textured cells of `grid` on one frame.

    gray: [H, W] uint8 at grid.image_size; live_xy: [M, 2] pixels of tracks alive on this
    frame (their cells are skipped). Returns [K, 2] float32 pixels (x, y), at most one per
    cell, at the cell's strongest corner, at least border_px from the image edge.
    """
    w, h = grid.image_size
    if gray.shape != (h, w):
        raise ValueError(f"gray: expected {(h, w)} for the grid, got {gray.shape}")
    response = corner_response(gray)
    if border_px > 0:
        response[:border_px], response[-border_px:] = 0, 0
        response[:, :border_px], response[:, -border_px:] = 0, 0
    rows, cols = grid.shape
    c = grid.cell_px
    padded = np.zeros((rows * c, cols * c), np.float32)
    padded[:h, :w] = response
    cells = padded.reshape(rows, c, cols, c).transpose(0, 2, 1, 3).reshape(rows, cols, c * c)
    best = cells.argmax(-1)  # [rows, cols] flat index inside each cell
    score = np.take_along_axis(cells, best[..., None], -1)[..., 0]
    wanted = score >= min_response
    if live_xy is not None and len(live_xy):
        wanted &= ~grid.occupied(live_xy)
    r, k = np.nonzero(wanted)
    dy, dx = np.divmod(best[r, k], c)
    return np.stack([k * c + dx, r * c + dy], axis=1).astype(np.float32)
