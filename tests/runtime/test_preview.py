import numpy as np

from runtime.preview import DYNAMIC_RGB, STATIC_RGB, draw_trajectory_top_view, preview_image


def _poses(count: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, 0, 3] = np.linspace(0, 2, count)  # move along x
    return poses


def test_preview_colours_tracks_and_draws_the_path():
    frame = np.zeros((120, 160, 3), np.uint8)
    points = np.array([[20.0, 20.0], [100.0, 60.0], [np.nan, 5.0]])
    image = preview_image(frame, points, np.array([0.0, 1.0, 0.5]), _poses(10))
    assert image.shape == (120, 160 + 120, 3)
    assert tuple(image[20, 20]) == STATIC_RGB
    assert tuple(image[60, 100]) == DYNAMIC_RGB
    top = image[:, 160:]
    blue = (top[..., 2] > 150) & (top[..., 0] < 100)
    ys, xs = np.nonzero(blue)
    assert len(xs) > 20 and np.ptp(xs) > 60  # a horizontal path across the view
    assert np.ptp(ys) < 10


def test_top_view_with_nothing_registered_says_so():
    poses = np.full((5, 4, 4), np.nan)
    view = draw_trajectory_top_view(poses, 100)
    assert view.shape == (100, 100, 3)
    assert (view < 200).any()  # the message is drawn
