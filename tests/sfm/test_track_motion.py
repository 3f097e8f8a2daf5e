import numpy as np
import pytest

from sfm.geometry import invert_poses
from sfm.synthetic import make_synthetic_clip
from sfm.track_motion import (
    UnexplainedTrackOptions,
    _track_medians,
    track_fit_errors,
    unexplained_tracks,
)


def _static_clip(seed: int = 0, motion: str = "sideways"):
    clip = make_synthetic_clip(seed, num_frames=32, num_tracks=600, image_size=(320, 240),
                               motion=motion, dynamic_fraction=0.0)
    rng = np.random.default_rng(seed)
    tracks = clip.tracks.astype(np.float64) + rng.normal(0, 0.3, clip.tracks.shape)
    return clip, tracks, invert_poses(clip.world_from_cam)


def _mover(tracks: np.ndarray, visible: np.ndarray, start: tuple[float, float],
           shift: tuple[float, float], count: int, rng: np.random.Generator) -> np.ndarray:
    """Turn `count` tracks into a compact blob crossing the image by `shift` px over the
    clip (a mover that occludes what lies behind it: the other tracks inside it are
    hidden), labelled nothing. Returns the blob's indices."""
    idx = rng.choice(len(tracks), count, replace=False)
    T = tracks.shape[1]
    path = np.asarray(start) + np.linspace(0, 1, T)[:, None] * np.asarray(shift)  # [T, 2]
    blob = rng.uniform(-20, 20, (count, 1, 2))
    tracks[idx] = path[None] + blob + rng.normal(0, 0.3, (count, T, 2))
    visible[idx] = True
    inside = np.all(np.abs(tracks - path[None]) < 20, axis=2)
    inside[idx] = False
    visible[inside] = False
    return idx


def test_a_mover_is_found_and_the_static_scene_is_not():
    clip, tracks, cam_from_world = _static_clip()
    visible = clip.visible.copy()
    rng = np.random.default_rng(1)
    mover = _mover(tracks, visible, (100, 120), (120, 0), 40, rng)
    static = np.ones(len(tracks), bool)
    trusted = np.ones(len(tracks), bool)
    trusted[mover] = False
    moving = unexplained_tracks(tracks, visible, static, cam_from_world, clip.K, trusted)
    assert moving[mover].mean() > 0.9
    others = np.setdiff1d(np.arange(len(tracks)), mover)
    assert moving[others].mean() < 0.01
    # tracks already labelled dynamic are never returned, and they count as moving
    # neighbours
    static[mover[:20]] = False
    again = unexplained_tracks(tracks, visible, static, cam_from_world, clip.K, trusted)
    assert not again[mover[:20]].any() and again[mover[20:]].mean() > 0.9


def test_a_lone_bad_track_needs_moving_neighbours():
    clip, tracks, cam_from_world = _static_clip(2)
    visible = clip.visible.copy()
    lone = _mover(tracks, visible, (60, 60), (120, 0), 1, np.random.default_rng(3))
    static = np.ones(len(tracks), bool)
    default = unexplained_tracks(tracks, visible, static, cam_from_world, clip.K, static)
    assert not default[lone].any()
    alone = unexplained_tracks(tracks, visible, static, cam_from_world, clip.K, static,
                               options=UnexplainedTrackOptions(min_neighbour_share=0.0))
    assert alone[lone].all()


def test_a_rotating_camera_explains_its_static_tracks_at_infinity():
    clip, tracks, cam_from_world = _static_clip(4, motion="pure_rotation")
    fit, _, _ = track_fit_errors(tracks, clip.visible, cam_from_world, clip.K)
    assert np.nanmedian(fit) < 1.0
    static = np.ones(len(tracks), bool)
    moving = unexplained_tracks(tracks, clip.visible, static, cam_from_world, clip.K, static)
    assert moving.mean() < 0.01


def test_short_tracks_and_unregistered_frames_are_not_judged():
    clip, tracks, cam_from_world = _static_clip(6)
    visible = clip.visible.copy()
    mover = _mover(tracks, visible, (200, 100), (-120, 0), 30, np.random.default_rng(7))
    visible[mover, 5:] = False  # 5 views only, under min_views
    cam_from_world = cam_from_world.copy()
    cam_from_world[20:] = np.nan  # not registered: ignored, not a failure
    fit, _, _ = track_fit_errors(tracks, visible, cam_from_world, clip.K)
    assert np.isnan(fit[mover]).all()
    static = np.ones(len(tracks), bool)
    moving = unexplained_tracks(tracks, visible, static, cam_from_world, clip.K, static)
    assert not moving[mover].any()


def test_wrong_cameras_relabel_nothing():
    clip, tracks, cam_from_world = _static_clip(9)
    wrong = cam_from_world.copy()
    wrong[:, :3, 3] += np.random.default_rng(9).normal(0, 1.0, (len(wrong), 3))
    static = np.ones(len(tracks), bool)
    fit, _, _ = track_fit_errors(tracks, clip.visible, wrong, clip.K)
    assert np.nanmean(fit > 3.0) > 0.3  # most tracks unexplained: the cameras are to blame
    # noise_factor 0: the limit is min_error_px alone (in a run the trusted points fit the
    # SfM's own cameras, so their noise level stays low even when the cameras are wrong)
    loose = UnexplainedTrackOptions(noise_factor=0.0, max_flagged_share=1.0,
                                    min_neighbour_share=0.0)
    assert unexplained_tracks(tracks, clip.visible, static, wrong, clip.K, static,
                              options=loose).mean() > 0.3
    guarded = UnexplainedTrackOptions(noise_factor=0.0, min_neighbour_share=0.0)
    assert not unexplained_tracks(tracks, clip.visible, static, wrong, clip.K, static,
                                  options=guarded).any()


def test_track_medians_match_numpy():
    rng = np.random.default_rng(8)
    track = rng.integers(0, 6, 200)
    values = rng.normal(size=200)
    values[:3] = np.inf
    out = _track_medians(values, track, 7, min_count=2)
    for i in range(6):
        assert out[i] == pytest.approx(np.median(values[track == i]))
    assert np.isnan(out[6])


def test_options_are_checked():
    with pytest.raises(ValueError, match="min_views"):
        UnexplainedTrackOptions(min_views=2)
    with pytest.raises(ValueError, match="min_neighbour_share"):
        UnexplainedTrackOptions(min_neighbour_share=1.0)
    with pytest.raises(ValueError, match="max_flagged_share"):
        UnexplainedTrackOptions(max_flagged_share=0.0)
