"""Grid queries: one per empty textured cell, none on flat images, none in occupied cells."""

import cv2
import numpy as np
import pytest

from runtime.queries import QueryGrid, sample_queries


def _checkerboard(w: int = 96, h: int = 64, square: int = 8) -> np.ndarray:
    ys, xs = np.mgrid[0:h, 0:w]
    board = (((xs // square + ys // square) % 2) * 200 + 20).astype(np.uint8)
    return cv2.GaussianBlur(board, (0, 0), 1.5)  # like a camera image: corners are peaks


def test_grid_for_tracks_has_about_that_many_cells():
    grid = QueryGrid.for_tracks((256, 192), 768)
    rows, cols = grid.shape
    assert 0.7 * 768 <= rows * cols <= 1.3 * 768
    with pytest.raises(ValueError):
        QueryGrid.for_tracks((256, 192), 0)


def test_one_query_per_textured_cell_at_a_corner():
    gray = _checkerboard()
    grid = QueryGrid((96, 64), 16)
    xy = sample_queries(gray, grid)
    assert len(xy) == grid.shape[0] * grid.shape[1]
    cells = np.floor((xy + 0.5) / 16).astype(int)
    assert len({tuple(c) for c in cells}) == len(xy)  # at most one per cell
    # away from the image edge, checkerboard the best points are near the corners (multiples of 8)
    inner = np.all((xy >= 6) & (xy <= np.array([96, 64]) - 7), axis=1)
    off = np.minimum(xy[inner] % 8, 8 - xy[inner] % 8)
    assert inner.sum() >= 10 and np.all(off <= 2.0)  # within 2 px of a corner, not on edges


def test_flat_image_gives_no_queries_and_occupied_cells_are_skipped():
    grid = QueryGrid((96, 64), 16)
    flat = np.full((64, 96), 128, np.uint8)
    assert len(sample_queries(flat, grid)) == 0
    gray = _checkerboard()
    all_xy = sample_queries(gray, grid)
    some = sample_queries(gray, grid, live_xy=np.array([[5.0, 5.0], [40.0, 20.0]]))
    assert len(some) == len(all_xy) - 2
    with pytest.raises(ValueError):
        sample_queries(gray[:10], grid)


def test_occupied_ignores_points_outside_and_nan():
    grid = QueryGrid((32, 32), 16)
    taken = grid.occupied(np.array([[-5.0, 3.0], [np.nan, 1.0], [20.0, 20.0]]))
    assert taken.tolist() == [[False, False], [False, True]]
