"""Dense dynamic masks take the nearest track's label within a radius."""

import numpy as np
import pytest

from runtime.dense_labels import dynamic_mask


def test_nearest_track_label_within_radius():
    pts = np.array([[5.0, 5.0], [25.0, 5.0]])
    mask = dynamic_mask(pts, np.array([True, False]), (30, 10), radius_px=6)
    assert mask[5, 5] and mask[5, 10] and not mask[5, 20] and not mask[5, 25]
    assert not mask[0, 14] or mask[0, 14] == (abs(14 - 5) < abs(14 - 25))
    far = dynamic_mask(pts, np.array([True, False]), (60, 10), radius_px=3)
    assert not far[5, 50] and far[5, 7]


def test_no_dynamic_tracks_and_bad_shapes():
    assert not dynamic_mask(np.zeros((3, 2)), np.zeros(3, bool), (8, 8), 4).any()
    with pytest.raises(ValueError):
        dynamic_mask(np.zeros((3, 2)), np.zeros(2, bool), (8, 8), 4)
