"""Gain compensation of the frames LK sees: exact gains recovered, flicker removed in the
stream, nothing changed on a clip without it."""

import cv2
import numpy as np
import pytest

import synth
from runtime.gain import GainCompensation, apply_gain, gain_ratio
from runtime.streaming import StreamOptions, track_stream
from tests.runtime.test_streaming import LkOnlyBackend


def _texture(seed: int = 0, size: tuple[int, int] = (160, 120)) -> np.ndarray:
    """[H, W] uint8 smooth random texture in 40..200."""
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.normal(size=size[::-1]).astype(np.float32), (0, 0), 2.0)
    noise = (noise - noise.min()) / np.ptp(noise)
    return (40 + 160 * noise).astype(np.uint8)


def _scaled(gray: np.ndarray, gain: float) -> np.ndarray:
    return np.clip(gray.astype(np.float32) * gain + 0.5, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("gain", [0.85, 1.0, 1.12])
def test_gain_ratio_recovers_a_frame_wide_gain(gain):
    base = _texture()
    assert gain_ratio(base, _scaled(base, gain)) == pytest.approx(gain, abs=0.004)
    moved = np.roll(base, 2, axis=1)  # a small motion barely moves the median ratio
    assert gain_ratio(base, _scaled(moved, gain)) == pytest.approx(gain, abs=0.02)


def test_gain_ratio_without_mid_range_pixels_and_size_mismatch():
    dark = np.zeros((40, 40), np.uint8)
    assert gain_ratio(dark, dark) == 1.0
    with pytest.raises(ValueError, match="differ in size"):
        gain_ratio(dark, np.zeros((40, 41), np.uint8))


def test_compensation_undoes_flicker_and_leaks_back_to_one():
    base = _texture()
    gains = 1.0 + 0.1 * np.sin(np.arange(30) * 1.7)
    comp = GainCompensation(leak=0.0)
    means = [apply_gain(_scaled(base, g), comp.update(_scaled(base, g))).mean() for g in gains]
    np.testing.assert_allclose(means, means[0], rtol=0.01)
    assert np.ptp([_scaled(base, g).mean() for g in gains]) > 0.15 * means[0]  # it did flicker
    # a lasting step in brightness is followed at once, then slowly let go
    leaky = GainCompensation(leak=0.1)
    factors = [leaky.update(_scaled(base, 1.0 if t == 0 else 1.2)) for t in range(40)]
    assert factors[0] == 1.0 and factors[1] == pytest.approx(1.2 ** -0.9, rel=0.01)
    assert factors[-1] == 1.0
    with pytest.raises(ValueError, match="leak"):
        GainCompensation(leak=1.0)


def test_apply_gain_leaves_the_frame_alone_near_one():
    base = _texture()
    assert apply_gain(base, 1.002) is base
    assert apply_gain(base, 1.1).dtype == np.uint8


@pytest.fixture(scope="module")
def flicker_pair():
    clip = synth.generate_clip(synth.eval_seeds(1)[0], num_frames=24, image_size=(128, 96),
                               num_tracks=16, difficulty="static", trajectory="sideways",
                               photometric=False)
    gains = 1.0 + 0.1 * np.sin(np.cumsum(np.random.default_rng(3).uniform(0.5, 2.5, 24)))
    gains[0] = 1.0  # the same first frame, so the same queries
    flicker = np.clip(clip.frames * gains[:, None, None, None] + 0.5, 0, 255).astype(np.uint8)
    return clip, flicker


def test_stream_tracks_through_flicker_as_without_it(flicker_pair):
    clip, flicker = flicker_pair
    opts = StreamOptions(num_tracks=64, resample=False)
    clean = track_stream(iter(clip.frames), clip.num_frames, LkOnlyBackend(), options=opts)
    off = StreamOptions(num_tracks=64, resample=False, gain_compensation=False)
    clean_off = track_stream(iter(clip.frames), clip.num_frames, LkOnlyBackend(), options=off)
    np.testing.assert_array_equal(clean.tracks, clean_off.tracks)  # no flicker: untouched
    comp = track_stream(iter(flicker), clip.num_frames, LkOnlyBackend(), options=opts)
    raw = track_stream(iter(flicker), clip.num_frames, LkOnlyBackend(), options=off)

    def error(out):
        both = out.visible & clean.visible
        return np.median(np.linalg.norm(out.tracks - clean.tracks, axis=-1)[both])

    assert error(comp) < 0.1 < error(raw)
