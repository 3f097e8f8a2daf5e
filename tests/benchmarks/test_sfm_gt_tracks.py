"""The SfM benchmark's oracle floors on a generated clip."""

import numpy as np
import pytest

synth = pytest.importorskip("synth")
from benchmarks.sfm_gt_tracks import extent, oracle_floor  # noqa: E402


@pytest.fixture(scope="module")
def clip():
    seed = synth.eval_seeds(2)[1]  # forward motion, principal point 15 px off the centre
    return synth.generate_clip(seed, render=False, num_tracks=300, num_frames=48)


@pytest.mark.parametrize("free", [False, True])
def test_floors_stay_at_the_truth_without_noise(clip, free):
    """Noiseless static tracks: BA from the truth does not move, intrinsics held or free."""
    none = np.zeros(len(clip.tracks), bool)
    ate, focal_err = oracle_floor(clip, clip.tracks, none, free_intrinsics=free)
    assert ate / extent(clip.world_from_cam) < 1e-6
    assert abs(focal_err) < 1e-4  # percent (the tracks are float32)


def test_free_floor_moves_the_focal_with_noise(clip):
    """With 0.5 px noise the free intrinsics move off the truth (the focal with them) and the
    path gets no better than with the true intrinsics, within a few times."""
    rng = np.random.default_rng(0)
    noisy = clip.tracks + rng.normal(0.0, 0.5, clip.tracks.shape)
    none = np.zeros(len(clip.tracks), bool)
    known, held = oracle_floor(clip, noisy, none)
    free, focal_err = oracle_floor(clip, noisy, none, free_intrinsics=True)
    assert held == 0.0 and abs(focal_err) > 1e-3
    assert 0.0 < known and 0.5 * known < free < 10 * known
