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


@pytest.mark.parametrize("with_depth", [False, True])
def test_every_pixel_takes_its_nearest_tracks_label_as_a_brute_force_search(with_depth):
    # tracks off the image and right on its border too; depth with holes
    rng = np.random.default_rng(3)
    w, h, radius, depth_rel = 50, 40, 6.0, 0.5
    # few tracks, most of them dynamic: many discs reach their boxes' edges
    pts = rng.uniform([-6, -6], [w + 6, h + 6], size=(14, 2))
    pts[:3] = [[0.0, 0.0], [w - 1.0, h - 1.0], [w - 1.0, 0.0]]
    labels = rng.uniform(size=14) < 0.8
    labels[:3] = True
    depth = rng.uniform(1.0, 4.0, size=(h, w)) if with_depth else None
    if with_depth:
        depth[rng.uniform(size=(h, w)) < 0.1] = np.nan
    mask = dynamic_mask(pts, labels, (w, h), radius, depth, depth_rel)
    ys, xs = np.mgrid[0:h, 0:w]
    d2 = (xs[..., None] - pts[:, 0]) ** 2 + (ys[..., None] - pts[:, 1]) ** 2  # [h, w, M]
    if with_depth:
        log_d = np.log(depth)
        fill = np.nanmedian(log_d)
        xi = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
        track = np.nan_to_num(log_d[yi, xi], nan=fill)
        pixel = np.nan_to_num(log_d, nan=fill)
        d2 = d2 + (radius / depth_rel * (pixel[..., None] - track)) ** 2
    nearest = np.argmin(d2, axis=2)
    expected = labels[nearest] & (np.min(d2, axis=2) < radius ** 2)
    np.testing.assert_array_equal(mask, expected)
    assert 200 < mask.sum() < h * w * 0.7
