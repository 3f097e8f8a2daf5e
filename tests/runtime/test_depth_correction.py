"""Sparse-to-dense depth correction: a shape error between the points is removed, edges
and pixels without evidence are left alone, bad samples are ignored."""

import numpy as np
import pytest

from runtime.depth_correction import (
    CorrectionOptions,
    correct_depth,
    correct_depth_with_confidence,
    correction_field,
)


def _grid_samples(h: int, w: int, step: int) -> np.ndarray:
    """Pixel centres every `step` pixels: [M, 2] x then y."""
    ys, xs = np.mgrid[step // 2:h:step, step // 2:w:step]
    return np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64)


def test_a_smooth_shape_error_is_removed_between_the_samples():
    h, w = 96, 128
    truth = np.full((h, w), 4.0) + np.linspace(0, 2, w)[None, :]
    xx = np.arange(w)[None, :] / w
    bent = truth * (1 + 0.08 * np.sin(2 * np.pi * xx)) * np.ones((h, 1))  # an 8 % bulge
    xy = _grid_samples(h, w, 8)
    z = truth[xy[:, 1].astype(int), xy[:, 0].astype(int)]
    fixed = correct_depth(bent, xy, z, CorrectionOptions(sigma_spacings=1.0,
                                                         prior_points=0.05))
    before = np.median(np.abs(bent / truth - 1))
    after = np.median(np.abs(fixed / truth - 1))
    assert before > 0.04
    assert after < 0.25 * before  # what is left: the blur of a 16-sample-period bulge


def test_a_correction_does_not_cross_a_depth_edge():
    h, w = 64, 64
    depth = np.full((h, w), 2.0)
    depth[:, 32:] = 20.0  # far background on the right
    xy = np.array([[x, y] for y in range(4, 64, 8) for x in range(4, 30, 8)], np.float64)
    z = np.full(len(xy), 2.4)  # the near surface is 20 % farther than the network says
    fixed = correct_depth(depth, xy, z)
    assert np.allclose(fixed[:, 33:], 20.0, rtol=1e-3)  # the background keeps its depth
    assert np.median(fixed[:, 8:24] / 2.4) == pytest.approx(1.0, abs=0.03)


def test_no_evidence_means_no_change_and_nan_stays_nan():
    depth = np.full((32, 160), 3.0)
    depth[0, -1] = np.nan
    same = correct_depth(depth, np.zeros((0, 2)), np.zeros(0))
    np.testing.assert_array_equal(same, depth)
    # samples on the left correct the left, not the far right (sigma 2 spacings = 18 px)
    xy = _grid_samples(32, 16, 2)
    fixed = correct_depth(depth, xy, np.full(len(xy), 3.3))
    assert np.isnan(fixed[0, -1])
    assert np.all(fixed[:, :12] > 3.2)
    np.testing.assert_allclose(fixed[:, 130:-1], 3.0, rtol=1e-4)


def test_bad_samples_are_ignored():
    depth = np.full((32, 32), 5.0)
    xy = np.array([[10.0, 10.0], [-4.0, 3.0], [np.nan, 2.0], [20.0, 20.0]])
    z = np.array([50.0, 6.0, 6.0, -1.0])  # a 10x outlier, off the image, NaN, negative z
    np.testing.assert_array_equal(correct_depth(depth, xy, z), depth)
    with pytest.raises(ValueError, match="disagree"):
        correct_depth(depth, xy, z[:2])
    with pytest.raises(ValueError, match="sigma_spacings"):
        CorrectionOptions(sigma_spacings=0)


def test_the_field_is_the_weighted_mean_where_evidence_is_dense():
    depth = np.full((48, 48), 1.0)
    xy = _grid_samples(48, 48, 2)
    field, confidence = correction_field(depth, xy, np.full(len(xy), 0.1), sigma_px=3.0,
                                         depth_sigma=0.1, prior_points=0.0)
    assert np.allclose(field[10:38, 10:38], 0.1, atol=1e-4)
    assert np.allclose(confidence[10:38, 10:38], 1.0)
    # with a prior, confidence falls with the evidence: dense grid > one lone sample
    _, dense = correct_depth_with_confidence(depth, xy, np.full(len(xy), 1.1))
    _, lone = correct_depth_with_confidence(depth, xy[:1], np.full(1, 1.1))
    assert dense[24, 24] > 0.95 > lone[1, 1] > lone[40, 40]
