"""Sparse-to-dense depth correction: a shape error between the points is removed, edges
and pixels without evidence are left alone, bad samples are ignored."""

import cv2
import numpy as np
import pytest

from runtime.depth_correction import (
    CorrectionOptions,
    correct_depth,
    correct_depth_with_confidence,
    correction_field,
    slice_grids,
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


def _whole_image_slice(num: np.ndarray, den: np.ndarray, bin_pos: np.ndarray,
                       pixels: np.ndarray, cell: int) -> tuple[np.ndarray, np.ndarray]:
    """The reference slicing: every bin remapped over the whole image, weighted and summed
    (bin_pos [h, w]); the sums at pixels [h, w], row-major."""
    h, w = bin_pos.shape
    pix = np.clip(bin_pos, 0, len(num) - 1)
    p0 = np.minimum(np.floor(pix).astype(np.int64), len(num) - 2)
    pf = (pix - p0).astype(np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    num_s = np.zeros((h, w), np.float32)
    den_s = np.zeros((h, w), np.float32)
    for b in np.unique(np.concatenate([p0[pixels], p0[pixels] + 1])):
        weight = np.where(p0 == b, 1 - pf, 0) + np.where(p0 + 1 == b, pf, 0)
        num_s += weight * cv2.remap(num[b], xs / cell, ys / cell, cv2.INTER_LINEAR)
        den_s += weight * cv2.remap(den[b], xs / cell, ys / cell, cv2.INTER_LINEAR)
    return num_s[pixels], den_s[pixels]


@pytest.mark.parametrize("h, w, cell, bins", [(60, 80, 3, 7), (190, 200, 7, 12)])
def test_slicing_each_pixel_at_its_own_bins_matches_slicing_whole_images(h, w, cell, bins):
    # (190, 200): 38,000 pixels, more than one row of remap's map (under 32,767 columns)
    rng = np.random.default_rng(h)
    hc, wc = h // cell + 2, w // cell + 2
    num = rng.normal(size=(bins, hc, wc)).astype(np.float32)
    den = rng.uniform(0, 3, size=(bins, hc, wc)).astype(np.float32)
    bin_pos = rng.uniform(-0.5, bins - 0.5, size=(h, w))  # below 0 and above B - 1: clipped
    bin_pos[5, :7] = 3.0  # exactly on a bin
    pixels = rng.uniform(size=(h, w)) > 0.1
    num_s, den_s = slice_grids(num, den, bin_pos[pixels], pixels, cell)
    ref_num, ref_den = _whole_image_slice(num, den, bin_pos, pixels, cell)
    assert num_s.dtype == den_s.dtype == np.float32
    np.testing.assert_array_equal(num_s, ref_num)
    np.testing.assert_array_equal(den_s, ref_den)
