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


def test_depth_keeps_the_background_beside_a_mover_static():
    # A mover track at x=10 in front (depth 1), a background track at x=20 (depth 3);
    # the mover's silhouette ends at x=13.
    depth = np.full((10, 30), 3.0)
    depth[:, :14] = 1.0
    pts = np.array([[10.0, 5.0], [20.0, 5.0]])
    labels = np.array([True, False])
    flat = dynamic_mask(pts, labels, (30, 10), radius_px=8)
    assert flat[5, 15]  # image distance alone: the background at x=15 is taken as moving
    aware = dynamic_mask(pts, labels, (30, 10), radius_px=8, depth=depth, depth_rel=0.05)
    assert aware[5, 10] and aware[5, 13] and not aware[5, 14] and not aware[5, 15]
    scaled = dynamic_mask(pts, labels, (30, 10), radius_px=8, depth=7 * depth)
    np.testing.assert_array_equal(scaled, aware)  # only depth ratios matter
    with pytest.raises(ValueError, match="depth is"):
        dynamic_mask(pts, labels, (30, 10), 8, depth=np.ones((3, 3)))
