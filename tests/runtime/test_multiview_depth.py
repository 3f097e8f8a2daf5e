"""Multi-view depth check: a plane seen by moving cameras; a neighbour's depth under each
pixel's projection in closed form, a frame's wrong patch dropped, agreeing depths averaged."""

import numpy as np
import pytest

from runtime.multiview_depth import (
    CheckedDepths,
    ConsistencyOptions,
    consistent_depth,
    filter_depths_multiview,
    neighbour_depth_ratios,
)

H, W, F, Z = 40, 50, 45.0, 4.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])


def _cameras(num_frames: int, step: float = 0.1) -> np.ndarray:
    """world_from_cam [T, 4, 4]: cameras stepping along x, looking down +z."""
    poses = np.repeat(np.eye(4)[None], num_frames, axis=0)
    poses[:, 0, 3] = step * np.arange(num_frames)
    return poses


def test_ratios_are_one_on_the_true_plane_and_the_neighbours_scale_elsewhere():
    poses = _cameras(2, step=0.4)
    depth = np.full((H, W), Z)
    cam_from_world_1 = np.linalg.inv(poses[1])
    same = neighbour_depth_ratios(depth, K, cam_from_world_1, poses[0], depth)
    seen = np.isfinite(same)
    # the neighbour is 0.4 to the right: it sees the plane points of our columns x with
    # x - F 0.4 / Z = x - 4.5 >= 0, i.e. all but the first 4 or 5 columns
    assert seen[:, 6:].all() and not seen[:, :4].any()
    np.testing.assert_allclose(same[seen], 1.0, atol=1e-12)
    farther = neighbour_depth_ratios(depth, K, cam_from_world_1, poses[0], 1.1 * depth)
    np.testing.assert_allclose(farther[seen], 1.1, atol=1e-12)
    # a frame whose depth is 10 % long projects its points elsewhere, still onto the plane
    long = neighbour_depth_ratios(1.1 * depth, K, cam_from_world_1, poses[0], depth)
    np.testing.assert_allclose(long[np.isfinite(long)], 1 / 1.1, atol=1e-12)
    # nothing to compare with: NaN
    hole = neighbour_depth_ratios(depth, K, cam_from_world_1, poses[0], np.full((H, W), np.nan))
    assert np.isnan(hole).all()


def test_consistent_depth_keeps_agreed_pixels_at_the_median_ratio():
    depth = np.full((2, 3), 2.0, np.float32)
    ratios = [np.array([[1.01, 1.2, np.nan], [0.99, 1.00, 1.015]]),
              np.array([[1.015, 1.01, 1.0], [1.3, 0.7, 1.01]])]
    options = ConsistencyOptions(rel_tol=0.02, min_agreeing=2, average=False)
    kept = consistent_depth(depth, ratios, options)
    np.testing.assert_array_equal(np.isfinite(kept), [[True, False, False], [False, False, True]])
    averaged = consistent_depth(depth, ratios, ConsistencyOptions(rel_tol=0.02,
                                                                  min_agreeing=1))
    # mean of 1 and the agreeing ratios
    np.testing.assert_allclose(averaged, 2.0 * np.array([[(1 + 1.01 + 1.015) / 3, 1.005, 1.0],
                                                          [0.995, 1.0, (1 + 1.015 + 1.01) / 3]]),
                               rtol=1e-6)
    assert consistent_depth(depth, [], options).dtype == np.float32
    assert np.isnan(consistent_depth(depth, [], options)).all()
    np.testing.assert_array_equal(consistent_depth(depth, [], ConsistencyOptions(
        min_agreeing=0)), depth)


def test_a_tolerance_of_the_median_depth_is_looser_near_and_stricter_far():
    depth = np.array([[1.0, 4.0]], np.float32)
    ratios = [np.array([[1.06, 1.03]])] * 2
    by_depth = consistent_depth(depth, ratios, ConsistencyOptions(rel_tol=0.04,
                                                                  average=False))
    np.testing.assert_array_equal(np.isfinite(by_depth), [[False, True]])
    options = ConsistencyOptions(rel_tol=0.04, average=False, tol_of="median")
    # 4 % of the median 2.0 is 8 % of the near pixel's depth and 2 % of the far one's
    by_median = consistent_depth(depth, ratios, options, median=2.0)
    np.testing.assert_array_equal(np.isfinite(by_median), [[True, False]])
    with pytest.raises(ValueError, match="median"):
        consistent_depth(depth, ratios, options)
    with pytest.raises(ValueError, match="median"):
        CheckedDepths(depth[None], K, np.eye(4)[None], options)
    # a clip without any depth has no median; nothing to keep, nothing raised
    empty = np.full((3, H, W), np.nan, np.float32)
    assert np.isnan(filter_depths_multiview(empty, K, _cameras(3), options,
                                            median=float("nan"))).all()


def test_a_wrong_patch_in_one_frame_is_dropped_and_the_rest_kept():
    T = 9
    poses = _cameras(T)
    depths = np.full((T, H, W), Z, np.float32)
    rng = np.random.default_rng(0)
    depths *= (1 + rng.normal(0, 0.003, depths.shape)).astype(np.float32)
    depths[4, 10:20, 20:30] *= 1.3  # one frame wrong in one place
    depths[6] = np.nan  # a frame without depth
    poses[7] = np.nan  # an unregistered frame
    options = ConsistencyOptions(offsets=(-2, -1, 1, 2), rel_tol=0.02, min_agreeing=2)
    out = filter_depths_multiview(depths, K, poses, options)
    assert np.isnan(out[4, 10:20, 20:30]).all()
    inner = out[4, 5:-5, 8:-8]
    assert np.mean(np.isfinite(inner)) > 0.85
    # averaged with the neighbours: closer to the truth than the frame's own noise
    own = np.abs(depths[4, 5:-5, 8:-8] / Z - 1)
    good = np.isfinite(inner)
    assert np.median(np.abs(inner[good] / Z - 1)) < 0.7 * np.median(own[good])
    np.testing.assert_array_equal(np.isnan(out[6]), True)  # left as it was
    np.testing.assert_array_equal(out[7], depths[7])
    # read one frame at a time: the same frames
    checked = CheckedDepths(depths, K, poses, options)
    assert checked.shape == depths.shape and len(checked) == T
    np.testing.assert_array_equal(checked[4], out[4])
    assert out is not depths and out.dtype == np.float32


@pytest.mark.parametrize("kwargs", [dict(offsets=()), dict(offsets=(0, 1)),
                                    dict(rel_tol=0.0), dict(min_agreeing=9),
                                    dict(tol_of="pixels")])
def test_bad_options_are_refused(kwargs):
    with pytest.raises(ValueError):
        ConsistencyOptions(**kwargs)
