import numpy as np
import pytest

from sfm.focal_hypotheses import alternative_focal, fit_errors_sq, hypothesis_scores
from sfm.scene import Camera, TrackSet
from sfm.synthetic import make_synthetic_clip
from sfm.triangulation import TriangulationOptions


@pytest.mark.parametrize("candidates, scores, ratio, expected", [
    # two basins, the second within the ratio: its focal
    ([100, 150, 200, 300, 450], [0.44, 0.50, 2.0, 0.60, 0.90], 1.5, 300.0),
    # the same candidates in any order
    ([300, 100, 450, 200, 150], [0.60, 0.44, 0.90, 2.0, 0.50], 1.5, 300.0),
    # the second basin scores too much worse
    ([100, 150, 200, 300, 450], [0.44, 0.50, 2.0, 0.70, 0.90], 1.5, np.nan),
    # one basin only
    ([100, 150, 200, 300, 450], [0.90, 0.50, 0.44, 0.60, 0.70], 1.5, np.nan),
    # a failed candidate separates basins
    ([100, 150, 200, 300], [0.44, np.nan, 0.50, 0.80], 1.5, 200.0),
    # of two other basins the better one
    ([50, 100, 150, 200, 300, 450, 600], [0.9, 0.60, 2.0, 0.44, 1.0, 0.55, 0.7], 1.5, 450.0),
    # a minimum at either end of the searched range is no other basin (the scores may
    # go on falling beyond it)
    ([100, 150, 200, 300, 450], [0.60, 2.0, 0.44, 1.0, 0.55], 1.5, np.nan),
    # equal neighbours are one flat basin, not two
    ([100, 150, 200], [0.44, 0.44, 0.90], 1.5, np.nan),
    # nothing scored
    ([100, 150], [np.nan, np.nan], 1.5, np.nan),
])
def test_alternative_focal_is_the_best_other_basin(candidates, scores, ratio, expected):
    got = alternative_focal(np.array(candidates, float), np.array(scores, float), ratio)
    if np.isnan(expected):
        assert np.isnan(got)
    else:
        assert got == expected


def test_alternative_focal_rejects_mismatched_arrays():
    with pytest.raises(ValueError, match="shapes"):
        alternative_focal(np.ones(3), np.ones(2), 1.5)


def test_hypothesis_scores_in_closed_form():
    # c = 2 px: errors count at most 4 px^2; an observation neither explains is left out,
    # one only the other explains costs the full 4
    e = np.array([[1.0, 9.0, np.nan, np.nan],
                  [0.25, 1.0, 1.0, np.nan]])
    assert np.allclose(hypothesis_scores(e, 2.0), [(1 + 4 + 4) / 3, (0.25 + 1 + 1) / 3])
    assert np.all(np.isnan(hypothesis_scores(np.full((2, 3), np.nan), 2.0)))


def _clip_observations(seed: int = 0):
    """A noiseless static clip: (clip, its observations, cam_from_world [T, 4, 4])."""
    clip = make_synthetic_clip(seed, num_frames=12, num_tracks=150, motion="sideways",
                               dynamic_fraction=0.0)
    W, H = clip.image_size
    ts = TrackSet(xy=clip.tracks, visible=clip.visible,
                  static_weight=np.ones(clip.visible.shape), width=W, height=H)
    return clip, ts.observations(), np.linalg.inv(clip.world_from_cam)


def test_fit_errors_are_zero_at_the_true_poses_and_grow_with_a_wrong_focal():
    clip, obs, cam_from_world = _clip_observations()
    N = clip.tracks.shape[0]
    opts = TriangulationOptions(min_tri_angle_deg=0.0)
    K = clip.K
    cam = Camera(*clip.image_size, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    e_true = fit_errors_sq(cam_from_world, cam, obs, N, opts)
    assert e_true.shape == (obs.track.size,)
    assert np.isfinite(e_true).mean() > 0.95 and np.nanmax(e_true) < 1e-6  # (1e-3 px)^2
    wrong = Camera(cam.width, cam.height, 0.8 * cam.fx, 0.8 * cam.fy, cam.cx, cam.cy)
    e_wrong = fit_errors_sq(cam_from_world, wrong, obs, N, opts)
    scores = hypothesis_scores(np.stack([e_true, e_wrong]), 2.0)
    assert scores[0] < 1e-6 and scores[1] > 0.01
    # an unregistered frame explains none of its observations
    cfw = cam_from_world.copy()
    cfw[3] = np.nan
    e = fit_errors_sq(cfw, cam, obs, N, opts)
    assert np.isnan(e[obs.frame == 3]).all() and np.isfinite(e[obs.frame != 3]).mean() > 0.95
