"""The SfM benchmark's oracle floors on a generated clip."""

import numpy as np
import pytest

synth = pytest.importorskip("synth")
from benchmarks.sfm_gt_tracks import extent, oracle_floor  # noqa: E402


@pytest.fixture(scope="module")
def clip():
    seed = synth.eval_seeds(2)[1]  # forward motion, principal point 15 px off the centre
    return synth.generate_clip(seed, render=False, num_tracks=300, num_frames=48)


def test_known_intrinsics_floor_stays_at_the_truth(clip):
    """Noiseless static tracks: BA from the truth with the true intrinsics does not move."""
    ate, focal_err = oracle_floor(clip, clip.tracks, np.zeros(len(clip.tracks), bool))
    assert ate / extent(clip.world_from_cam) < 1e-6 and focal_err == 0.0


def test_free_intrinsics_floor_refines_from_the_centre(clip):
    """The free run starts with the principal point at the image centre (15 px from the
    truth) and refines it: noiseless, it ends near the truth; the BA's principal-point prior
    pulls a little, and the focal follows it by about 1 %."""
    W, _ = clip.image_size
    assert abs(clip.K[0, 2] - (W - 1) / 2) > 10
    none = np.zeros(len(clip.tracks), bool)
    ate, focal_err = oracle_floor(clip, clip.tracks, none, free_intrinsics=True)
    assert ate / extent(clip.world_from_cam) < 1e-3
    assert 0.1 < abs(focal_err) < 2.0
    rng = np.random.default_rng(0)
    noisy = clip.tracks + rng.normal(0.0, 0.5, clip.tracks.shape)
    known, _ = oracle_floor(clip, noisy, none)
    free, _ = oracle_floor(clip, noisy, none, free_intrinsics=True)
    assert 0.0 < known <= free < 10 * known
