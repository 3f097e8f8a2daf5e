"""Local plane sweep: a textured plane seen by sideways-moving cameras gets its depth back
from a prior 15 % off; masked, unaligned and textureless pixels are left alone."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from runtime.photometric_depth import (
    PhotometricOptions,
    measured_prior_sigma,
    neighbour_frames,
    propagated_correction,
    refine_depth_photometric,
)

H, W, F, Z = 60, 80, 70.0, 5.0


def _scene(num_frames: int = 5, baseline: float = 0.6, textured: bool = True,
           flat_right: bool = False):
    """Frames [T, H, W, 3] of a fronto-parallel plane at z = Z, cameras stepping along x
    (flat_right: the plane untextured from world x = 0.4 on); K [3, 3]; world_from_cam
    [T, 4, 4]."""
    rng = np.random.default_rng(0)
    # blurred to about 1.4 image pixels: a sharper texture aliases at this sampling
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (400, 400)).astype(np.float32), (0, 0), 4.0)
    if not textured:
        texture[:] = 128.0
    if flat_right:
        texture[:, 216:] = 128.0
    K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
    frames, poses = [], []
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    for t in range(num_frames):
        cx = baseline * (t - num_frames // 2)
        pose = np.eye(4)
        pose[0, 3] = cx
        world_x = (xs - K[0, 2]) * Z / F + cx  # the plane point each pixel sees
        world_y = (ys - K[1, 2]) * Z / F
        # 40 texture pixels per world unit, texture centred on the origin
        img = cv2.remap(texture, (world_x * 40 + 200).astype(np.float32),
                        (world_y * 40 + 200).astype(np.float32), cv2.INTER_LINEAR)
        frames.append(np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2))
        poses.append(pose)
    return np.stack(frames), K, np.stack(poses)


OPTIONS = PhotometricOptions(offsets=(-2, -1, 1, 2), search_rel=0.3, window_px=7)


@pytest.mark.parametrize("coarse_scale", [0.5, 1.0])
def test_a_wrong_prior_depth_is_pulled_onto_the_plane(coarse_scale):
    frames, K, poses = _scene()
    prior = np.full((5, H, W), Z * 1.15, np.float32)
    masks = np.zeros((5, H, W), bool)
    options = replace(OPTIONS, coarse_scale=coarse_scale)
    out, weight = refine_depth_photometric(frames, prior, K, poses, masks, options)
    mid = out[2, 8:-8, 8:-8]
    assert weight[2] == 1.0  # no SfM points given: matched pixels are replaced
    assert np.median(np.abs(mid / Z - 1)) < 0.01
    assert np.mean(np.abs(mid / Z - 1) < 0.03) > 0.8
    # in place: the same result, written into the input
    same = prior.copy()
    inplace, weight_inplace = refine_depth_photometric(frames, same, K, poses, masks, options,
                                                       in_place=True)
    assert inplace is same
    np.testing.assert_array_equal(inplace, out)
    np.testing.assert_array_equal(weight_inplace, weight)
    # frames swept in two forked workers: the same result
    forked, weight_forked = refine_depth_photometric(frames, prior, K, poses, masks, options,
                                                     workers=2)
    np.testing.assert_array_equal(forked, out)
    np.testing.assert_array_equal(weight_forked, weight)
    with pytest.raises(ValueError, match="float32"):
        refine_depth_photometric(frames, prior.astype(np.float64), K, poses, masks, OPTIONS,
                                 in_place=True)


def test_only_the_chosen_frames_are_refined_and_the_others_still_serve_as_neighbours():
    frames, K, poses = _scene()
    prior = np.full((5, H, W), Z * 1.15, np.float32)
    masks = np.zeros((5, H, W), bool)
    every, weight_every = refine_depth_photometric(frames, prior, K, poses, masks, OPTIONS)
    only = np.array([False, False, True, False, True])
    reported = []
    some, weight_some = refine_depth_photometric(frames, prior, K, poses, masks, OPTIONS,
                                                 only=only, progress=reported.append)
    np.testing.assert_array_equal(some[only], every[only])  # frames 1 and 3 as neighbours
    np.testing.assert_array_equal(weight_some[only], weight_every[only])
    np.testing.assert_array_equal(some[~only], prior[~only])
    assert weight_some[~only].max() == 0 and sum(reported) == 5


def test_masked_unaligned_and_textureless_pixels_keep_their_depth():
    frames, K, poses = _scene()
    prior = np.full((5, H, W), Z * 1.15, np.float32)
    prior[4] = np.nan  # an unaligned frame: not refined, not a neighbour
    masks = np.zeros((5, H, W), bool)
    masks[2, :, :20] = True
    out, weight = refine_depth_photometric(frames, prior, K, poses, masks, OPTIONS)
    np.testing.assert_array_equal(out[2, :, :20], prior[2, :, :20])
    assert np.isnan(out[4]).all() and weight[4] == 0
    flat, K, poses = _scene(textured=False)
    out, weight = refine_depth_photometric(flat, prior, K, poses, np.zeros_like(masks),
                                           OPTIONS)
    assert weight.max() == 0
    np.testing.assert_array_equal(out, prior)
    # too little parallax to measure depth (cameras 0.05 apart: 0.7 px per unit log depth)
    close, K, poses = _scene(baseline=0.05)
    out, weight = refine_depth_photometric(close, prior, K, poses, np.zeros_like(masks),
                                           OPTIONS)
    np.testing.assert_array_equal(out[:4], prior[:4])


def test_the_prior_is_kept_where_it_beats_the_match_at_the_sfm_points():
    frames, K, poses = _scene()
    truth = np.full((5, H, W), Z, np.float32)
    ys, xs = np.mgrid[10:H - 10:6, 10:W - 10:6]
    xy = np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64)
    points = [(xy, np.full(len(xy), Z))] * 5
    masks = np.zeros((5, H, W), bool)
    # an exact prior that knows it is exact: the matches (~0.2 % off) barely move it
    out, weight = refine_depth_photometric(frames, truth, K, poses, masks, OPTIONS,
                                           points=points,
                                           prior_sigma=lambda t: np.full((H, W), 1e-4))
    assert weight[2] < 0.05
    assert np.median(np.abs(out[2] / Z - 1)) < 1e-3
    # a prior 15 % off that knows it: the matches take over
    bad = truth * 1.15
    out, weight = refine_depth_photometric(frames, bad, K, poses, masks, OPTIONS,
                                           points=points,
                                           prior_sigma=lambda t: np.full((H, W), 0.14))
    assert weight[2] > 0.95
    assert np.median(np.abs(out[2, 8:-8, 8:-8] / Z - 1)) < 0.01


def test_a_prior_that_claims_too_much_is_caught_by_the_matches():
    frames, K, poses = _scene()
    ys, xs = np.mgrid[10:H - 10:6, 10:W - 10:6]
    xy = np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64)
    points = [(xy, np.full(len(xy), Z))] * 5
    masks = np.zeros((5, H, W), bool)
    # 15 % off between the SfM points while its sigma (from the points) says 0.1 %: the
    # high-parallax matches measure the real error and take over
    bad = np.full((5, H, W), Z * 1.15, np.float32)
    bad[:, :, W // 2:] = Z / 1.15
    claimed = dict(points=points, prior_sigma=lambda t: np.full((H, W), 0.001))
    checked = replace(OPTIONS, prior_check_parallax=1.0)
    out, weight = refine_depth_photometric(frames, bad, K, poses, masks, checked, **claimed)
    assert weight[2] > 0.9
    assert np.median(np.abs(out[2, 8:-8, 8:-8] / Z - 1)) < 0.02
    # without the check the prior's own word is taken
    unchecked = replace(OPTIONS, prior_check_parallax=0.0)
    out, weight = refine_depth_photometric(frames, bad, K, poses, masks, unchecked, **claimed)
    assert weight[2] < 0.5
    assert np.median(np.abs(out[2, 8:-8, 8:-8] / Z - 1)) > 0.05


def test_matches_correct_the_untextured_part_of_their_surface_when_propagated():
    frames, K, poses = _scene(flat_right=True)
    prior = np.full((5, H, W), Z * 1.15, np.float32)
    masks = np.zeros((5, H, W), bool)
    masks[2, :, -6:] = True  # a mover's pixels: left alone either way
    flat = np.s_[2, 8:-8, W // 2 + 12:-6]  # frame 2's untextured pixels, nearer the matches
    kept, _ = refine_depth_photometric(frames, prior, K, poses, masks,
                                       replace(OPTIONS, propagate_sigma=0.0))
    np.testing.assert_array_equal(kept[flat], prior[flat])  # nothing matched there
    spread = replace(OPTIONS, prior_check_parallax=4.0, propagate_sigma=0.2)
    out, _ = refine_depth_photometric(frames, prior, K, poses, masks, spread)
    assert np.median(np.abs(out[flat] / Z - 1)) < 0.03
    np.testing.assert_array_equal(out[2, :, -6:], prior[2, :, -6:])
    matched = np.isfinite(kept) & (kept != prior)
    np.testing.assert_array_equal(out[matched], kept[matched])  # blended as without
    # a prior that knows it is exact is not moved by the matches, nor beyond them
    exact = np.full((5, H, W), Z, np.float32)
    held, _ = refine_depth_photometric(frames, exact, K, poses, masks, spread,
                                       prior_sigma=lambda t: np.full((H, W), 1e-4))
    assert np.abs(held[flat] / Z - 1).max() < 1e-3


def test_propagated_correction_stays_on_its_side_of_a_depth_edge_and_fades():
    depth = np.full((H, W), 2.0)
    depth[:, W // 2:] = 8.0  # a foreground on the left, the background on the right
    correction = np.full((H, W), np.log(1.2))
    reliable = np.zeros((H, W), bool)
    reliable[:, 10:W // 2 - 4] = True  # only the foreground matched, 20 % nearer truth
    options = PhotometricOptions(propagate_sigma=0.1)
    field = propagated_correction(depth, correction, reliable, options)
    # (shrunk a little towards no correction by the prior weight)
    assert np.abs(field[:, 12:W // 2 - 6] / np.log(1.2) - 1).max() < 0.15
    assert np.abs(field[:, W // 2 + 2:]).max() < 0.01  # the background is not moved
    assert np.abs(field[:, 0]).max() < np.log(1.2)  # fading beyond the matches
    none = propagated_correction(depth, correction, np.zeros((H, W), bool), options)
    np.testing.assert_array_equal(none, 0.0)


def test_measured_prior_sigma_takes_the_match_error_out():
    rng = np.random.default_rng(0)
    n = 200_000
    truth = rng.uniform(0, 2, n)
    prior = truth + rng.normal(0, 0.05, n)
    match = truth + rng.normal(0, 0.02, n)
    own = np.full(n, 0.6745 * 0.02)  # medians of absolute errors, like the other sigmas
    assert measured_prior_sigma(prior, match, own) == pytest.approx(0.6745 * 0.05, rel=0.03)
    # a prior no worse than the match: nothing to tell, NaN (the given sigma stays)
    assert np.isnan(measured_prior_sigma(truth + rng.normal(0, 0.01, n), match, own))
    assert np.isnan(measured_prior_sigma(prior[:10], match[:10], own[:10]))


def test_neighbours_and_bad_input():
    usable = np.array([True, True, False, True, True])
    assert neighbour_frames(1, usable, (-2, -1, 1, 2)) == [0, 3]
    frames, K, poses = _scene()
    with pytest.raises(ValueError, match="must agree"):
        refine_depth_photometric(frames, np.ones((4, H, W)), K, poses,
                                 np.zeros((5, H, W), bool))
    with pytest.raises(ValueError, match="offsets"):
        PhotometricOptions(offsets=(0, 1))
    with pytest.raises(ValueError, match="odd"):
        PhotometricOptions(window_px=4)
    with pytest.raises(ValueError, match="coarse_scale"):
        PhotometricOptions(coarse_scale=0.0)
    with pytest.raises(ValueError, match="prior_check_parallax"):
        PhotometricOptions(prior_check_parallax=-1.0)
    with pytest.raises(ValueError, match="propagate"):
        PhotometricOptions(propagate_sigma=-0.1)
    with pytest.raises(ValueError, match="cannot exceed"):
        PhotometricOptions(offsets=(-1, 1), best_of=3)
