import numpy as np
import pytest

from runtime.static_camera import StaticCameraOptions, detect_static_camera, track_excursion_px

W, H, T = 320, 240, 40


def _tracks(num_still: int, num_moving: int, *, camera_flow=(0.0, 0.0), region=None,
            seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Background tracks (moving with the camera's image flow per frame, 0.2 px noise) and
    movers crossing the image; returns tracks [N, T, 2], visible [N, T], moving [N]."""
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = region or (0.0, W, 0.0, H)
    start = np.c_[rng.uniform(x0, x1, num_still), rng.uniform(y0, y1, num_still)]
    t = np.arange(T)[None, :, None]
    still = start[:, None, :] + t * np.asarray(camera_flow) + rng.normal(0, 0.2,
                                                                       (num_still, T, 2))
    mstart = np.c_[rng.uniform(0, W / 2, num_moving), rng.uniform(0, H, num_moving)]
    movers = mstart[:, None, :] + t * np.array([3.0, 0.5])
    tracks = np.concatenate([still, movers])
    visible = np.ones(tracks.shape[:2], bool)
    moving = np.r_[np.zeros(num_still, bool), np.ones(num_moving, bool)]
    return tracks, visible, moving


def test_excursion_is_the_largest_distance_from_the_median_position():
    tracks = np.zeros((2, 5, 2))
    tracks[0, :, 0] = [0, 0, 0, 0, 3]  # median 0, one excursion of 3 px
    tracks[1, :, 1] = [1, 2, 3, 4, 5]
    visible = np.ones((2, 5), bool)
    visible[0, 4] = False  # the jump is not visible
    assert np.allclose(track_excursion_px(tracks, visible), [0.0, 2.0])
    assert np.isnan(track_excursion_px(tracks, np.zeros((2, 5), bool))).all()


def test_still_camera_with_a_dominant_mover():
    tracks, visible, moving = _tracks(60, 400)  # 13 % of the tracks stay put
    result = detect_static_camera(tracks, visible, (W, H))
    assert result.still
    assert np.array_equal(result.dynamic, moving)
    assert result.fraction == pytest.approx(60 / 460)
    assert min(result.extent) > 0.9
    assert result.to_dict()["tracks_dynamic"] == 400


def test_moving_camera_is_not_still():
    tracks, visible, _ = _tracks(300, 100, camera_flow=(0.3, 0.0))  # 12 px over the clip
    assert not detect_static_camera(tracks, visible, (W, H)).still


def test_a_still_band_is_not_a_still_camera():
    # a car bonnet: stationary tracks only along the bottom of a moving-camera image
    tracks, visible, _ = _tracks(80, 300, region=(0.0, W, 0.85 * H, H))
    result = detect_static_camera(tracks, visible, (W, H))
    assert result.fraction > 0.2 and not result.still


def test_short_tracks_and_few_stationary_ones_do_not_count():
    tracks, visible, _ = _tracks(15, 300)
    assert not detect_static_camera(tracks, visible, (W, H)).still  # 15 < min_tracks
    tracks, visible, _ = _tracks(100, 300)
    visible[:100, 5:] = False  # the stationary tracks are visible in 5 of 40 frames only
    result = detect_static_camera(tracks, visible, (W, H))
    assert result.counted == 300 and not result.still
    loose = StaticCameraOptions(min_frames=2, min_frame_fraction=0.0)
    assert detect_static_camera(tracks, visible, (W, H), loose).still
