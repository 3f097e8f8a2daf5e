"""Long clips: evenly spaced keyframes, the other frames posed by PnP from the keyframes'
points; the pipeline's keyframe mode against the truth and its fallback."""

import numpy as np
import pytest
from conftest import pose_errors

from sfm import PipelineOptions, reconstruct
from sfm.keyframes import keyframe_indices, register_by_pnp
from sfm.synthetic import make_synthetic_clip


def test_keyframes_are_evenly_spaced_with_both_ends():
    keys = keyframe_indices(100, 10)
    assert keys[0] == 0 and keys[-1] == 99 and len(keys) == 10
    assert np.ptp(np.diff(keys)) <= 1
    np.testing.assert_array_equal(keyframe_indices(5, 10), np.arange(5))


def test_pnp_recovers_the_missing_poses_of_a_noiseless_clip():
    clip = make_synthetic_clip(0, num_frames=12, num_tracks=200, motion="handheld")
    static = ~clip.dynamic
    points = np.where(static[:, None], clip.points_world[:, 0], np.nan)
    truth = np.linalg.inv(clip.world_from_cam)
    known = truth.copy()
    known[1:11] = np.nan
    usable = clip.visible & static[:, None]
    out = register_by_pnp(points, clip.tracks, usable, clip.K, 0.0, known, np.arange(1, 11))
    np.testing.assert_allclose(out, truth, atol=1e-6)
    # a frame that sees too few points stays unposed
    few = usable.copy()
    few[np.flatnonzero(few[:, 5])[8:], 5] = False
    out = register_by_pnp(points, clip.tracks, few, clip.K, 0.0, known, np.array([5]))
    assert np.isnan(out[5]).all()


def test_a_long_clip_runs_on_keyframes_and_poses_every_frame():
    clip = make_synthetic_clip(1, num_frames=40, num_tracks=300, motion="sideways")
    rng = np.random.default_rng(0)
    noisy = clip.tracks + rng.normal(0, 0.3, clip.tracks.shape)
    opts = PipelineOptions(max_full_frames=14)
    rec = reconstruct(noisy, clip.visible, clip.image_size,
                      static_weight=1.0 - clip.dynamic, options=opts)
    assert rec.status == "ok" and rec.registered.all()
    assert rec.stats["num_keyframes"] == 14 and "keyframes" in rec.message
    rot, cmax, _ = pose_errors(rec.world_from_cam, clip.world_from_cam)
    assert rot < 0.2 and cmax < 0.01
    assert rec.camera.fx == pytest.approx(clip.K[0, 0], rel=0.02)
    assert rec.point_inlier.sum() > 0.5 * (~clip.dynamic).sum()


def test_keyframes_without_a_3d_result_fall_back_to_every_frame():
    clip = make_synthetic_clip(0, num_frames=30, num_tracks=300, motion="pure_rotation")
    rng = np.random.default_rng(1)
    rec = reconstruct(clip.tracks + rng.normal(0, 0.5, clip.tracks.shape), clip.visible,
                      clip.image_size, static_weight=1.0 - clip.dynamic,
                      options=PipelineOptions(max_full_frames=10))
    assert rec.status == "pure_rotation" and rec.registered.sum() == 30
    assert "num_keyframes" not in rec.stats
    assert rec.stats["keyframe_attempt"]["status"] == "pure_rotation"
    assert rec.timings_s["keyframe_attempt"] > 0
