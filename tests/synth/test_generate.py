import numpy as np
import pytest

import synth
from synth.generate import IMAGE_SIZES, ClipOptions, sample_scene


def test_same_seed_same_clip():
    a = synth.generate_clip(7, num_frames=6, image_size=(64, 48), num_tracks=50)
    b = synth.generate_clip(7, num_frames=6, image_size=(64, 48), num_tracks=50)
    np.testing.assert_array_equal(a.frames, b.frames)
    np.testing.assert_array_equal(a.tracks, b.tracks)
    np.testing.assert_array_equal(a.world_from_cam, b.world_from_cam)
    c = synth.generate_clip(8, num_frames=6, image_size=(64, 48), num_tracks=50)
    assert not np.array_equal(a.world_from_cam, c.world_from_cam)


def test_train_and_eval_seeds_are_disjoint():
    evals = synth.eval_seeds(100)
    assert all(synth.is_eval_seed(s) for s in evals)
    assert not any(synth.is_eval_seed(synth.train_seed(i)) for i in (0, 1, 10**8, 10**9 - 1))
    with pytest.raises(ValueError):
        synth.train_seed(synth.EVAL_SEED_BASE)
    # Evaluation scenes never use the (training-only) photographs.
    assert not synth.sample_scene(evals[0]).meta["photographs"]
    # Their difficulties cycle, so any 4 consecutive eval seeds cover all of them.
    metas = [sample_scene(s, ClipOptions(num_frames=4, render=False)).meta for s in evals[:20]]
    assert sorted(m["difficulty"] for m in metas[:4]) == sorted(synth.DIFFICULTIES)
    pairs = {(m["difficulty"], m["trajectory"]) for m in metas}
    assert len(pairs) == 20  # every difficulty with every moving camera path


def test_random_choices_stay_in_their_ranges():
    for seed in range(12):
        scene = sample_scene(seed)
        assert 24 <= scene.num_frames <= 120
        assert (scene.width, scene.height) in IMAGE_SIZES
        assert 40 <= scene.meta["fov_x_deg"] <= 90
        assert len(scene.meta["movers"]) <= 9


@pytest.mark.parametrize("difficulty", synth.DIFFICULTIES)
def test_difficulty_sets_the_movers(difficulty):
    clip = synth.generate_clip(synth.eval_seeds(1)[0] + 40, num_frames=8, image_size=(96, 72),
                               num_tracks=300, difficulty=difficulty, photometric=False)
    movers = clip.meta["movers"]
    if difficulty == "static":
        assert movers == [] and not clip.dynamic.any() and not clip.masks.any()
    elif difficulty == "mover_dominated":
        assert movers[0].endswith("dominant")
        assert np.median(clip.masks.mean(axis=(1, 2))) > 0.5
        assert clip.masks.mean(axis=(1, 2)).max() < 0.95  # some background stays visible
    else:
        lo, hi = (1, 3) if difficulty == "few_movers" else (4, 8)
        assert lo <= len(movers) <= hi


def test_every_trajectory_kind_is_smooth():
    for kind in synth.TRAJECTORY_KINDS:
        clip = synth.generate_clip(3, num_frames=30, num_tracks=0, trajectory=kind, render=False)
        centres = clip.world_from_cam[:, :3, 3]
        steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
        travel = np.linalg.norm(centres[-1] - centres[0])
        if kind == "nearly_static":
            assert travel < 0.05
        else:
            assert steps.max() < 0.5  # metres per frame: no jumps
        rotations = clip.world_from_cam[:, :3, :3]
        np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1),
                                   np.broadcast_to(np.eye(3), rotations.shape), atol=1e-9)


def test_render_false_gives_ground_truth_only():
    clip = synth.generate_clip(11, num_frames=10, num_tracks=100, render=False)
    assert clip.frames is None and clip.depth is None and clip.masks is None
    assert clip.tracks.shape == (100, 10, 2) and clip.visible.shape == (100, 10)
    with pytest.raises(ValueError, match="render=True"):
        synth.write_clip(clip, "/nonexistent")


def test_bad_options_are_rejected_with_the_valid_choices():
    with pytest.raises(ValueError, match="valid: static"):
        synth.generate_clip(1, difficulty="hard")
    with pytest.raises(ValueError, match="valid: sideways"):
        synth.generate_clip(1, trajectory="loop")
    with pytest.raises(TypeError, match="unknown clip options"):
        synth.generate_clip(1, frames=3)


def test_photometric_effects_change_pixels_not_ground_truth():
    kwargs = dict(num_frames=4, image_size=(96, 72), num_tracks=80)
    for seed in range(21, 60):
        if synth.generate_clip(seed, num_frames=2, num_tracks=0, render=False).meta["noise_sigma"]:
            break
    else:
        pytest.fail("no seed in 21..59 draws sensor noise")
    noisy = synth.generate_clip(seed, **kwargs)
    plain = synth.generate_clip(seed, photometric=False, **kwargs)
    bare = synth.generate_clip(seed, render=False, **kwargs)
    assert plain.meta["noise_sigma"] == 0 and plain.meta["flicker"] == 0
    assert np.abs(noisy.frames.astype(float) - plain.frames).mean() > 0.3
    np.testing.assert_array_equal(noisy.depth, plain.depth)
    for clip in (plain, bare):
        np.testing.assert_array_equal(noisy.tracks, clip.tracks)
        np.testing.assert_array_equal(noisy.visible, clip.visible)
