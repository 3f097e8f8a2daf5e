import numpy as np
import pytest

from sfm.errors import SfmInputError
from sfm.inputs import InputOptions, parse_intrinsics, prepare_tracks
from sfm.scene import Camera
from sfm.synthetic import make_synthetic_clip


@pytest.fixture(scope="module")
def clip():
    return make_synthetic_clip(0, num_frames=10, num_tracks=80)


def test_prepare_tracks_broadcasts_weight(clip):
    ts = prepare_tracks(clip.tracks, clip.visible, clip.image_size, 1.0 - clip.dynamic)
    assert ts.static_weight.shape == clip.visible.shape
    assert ts.xy.dtype == np.float64 and ts.num_frames == 10 and ts.num_tracks == 80


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda t, v, s, w: (t[:, :, :1], v, s, w), "tracks: expected shape"),
        (lambda t, v, s, w: (t, v[:, :5], s, w), "visible: expected shape"),
        (lambda t, v, s, w: (t[:, :2], v[:, :2], s, w), "too few frames"),
        (lambda t, v, s, w: (t, v, s, np.zeros(len(t))), "all tracks are dynamic"),
        (lambda t, v, s, w: (t, v, s, w[:3]), "static weight: expected shape"),
        (lambda t, v, s, w: (t, v, s, w * 2.0), "outside \\[0, 1\\]"),
        (lambda t, v, s, w: (t, v, (s[0] // 4, s[1] // 4), w), "outside the 160x120 image"),
        (lambda t, v, s, w: (t[:5], v[:5], s, w[:5]), "too few static tracks"),
    ],
)
def test_bad_inputs_raise_one_line(clip, mutate, message):
    args = mutate(clip.tracks.copy(), clip.visible.copy(), clip.image_size,
                  1.0 - clip.dynamic.astype(float))
    with pytest.raises(SfmInputError, match=message) as info:
        prepare_tracks(args[0], args[1], args[2], args[3])
    assert "\n" not in str(info.value)


def test_nan_at_visible_points_is_an_error(clip):
    tracks = clip.tracks.copy()
    i, j = np.argwhere(clip.visible)[3]
    tracks[i, j] = np.nan
    with pytest.raises(SfmInputError, match="NaN"):
        prepare_tracks(tracks, clip.visible, clip.image_size)
    hidden = np.argwhere(~clip.visible)[0]
    tracks = clip.tracks.copy()
    tracks[hidden[0], hidden[1]] = np.nan  # NaN where not visible is fine
    prepare_tracks(tracks, clip.visible, clip.image_size)


def test_a_few_points_outside_become_invisible(clip):
    tracks = clip.tracks.copy()
    i, j = np.argwhere(clip.visible)[0]
    tracks[i, j] = (-50.0, 10.0)
    ts = prepare_tracks(tracks, clip.visible, clip.image_size,
                        options=InputOptions(max_outside_fraction=0.05))
    assert not ts.visible[i, j]


def test_parse_intrinsics():
    assert parse_intrinsics(None, 10, 10) is None
    cam = parse_intrinsics((100, 110, 5, 6), 10, 10)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (100, 110, 5, 6)
    K = np.array([[100.0, 0, 5], [0, 100, 6], [0, 0, 1]])
    assert parse_intrinsics(K, 10, 10).cy == 6
    assert parse_intrinsics(Camera(1, 1, 7, 7, 0, 0), 10, 10).width == 10
    with pytest.raises(SfmInputError, match="fx, fy > 0"):
        parse_intrinsics((0, 1, 2, 3), 10, 10)
    with pytest.raises(SfmInputError, match="expected fx, fy, cx, cy"):
        parse_intrinsics((1, 2, 3), 10, 10)
