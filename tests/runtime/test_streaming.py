"""Streaming tracker: bounded buffers, coverage kept by new queries, tracks retired.

The backend here is a stand-in for the network: its step returns the LK-seeded positions
unchanged, so what is tested is the scheduling, not the model.
"""

import cv2
import numpy as np
import pytest

import synth
from runtime.lk_refine import RefineOptions, refine_tracks
from runtime.streaming import StreamOptions, track_stream
from runtime.windows import lk_seed


class LkOnlyBackend:
    """A TrackerBackend whose window step keeps its input positions (pure LK tracking)."""

    window, window_stride, window_init = 8, 4, "lk"

    def __init__(self, input_size=(128, 96)):  # the clip's own size: no resizing
        self.input_size = input_size
        self.encoded = 0
        self.max_window_tracks = 0

    def encode(self, frames):
        self.encoded += len(frames)
        return np.stack([cv2.resize(f.mean(0), (f.shape[2] // 4, f.shape[1] // 4))[None]
                         for f in frames]).astype(np.float32)

    def query_features(self, fmaps, query_t, query_xy):
        return np.zeros((len(query_xy), fmaps.shape[1]), np.float32)

    def step(self, fmaps, query_feat, query_xy, query_t, coords, vis, dyn):
        self.max_window_tracks = max(self.max_window_tracks, len(query_xy))
        logit = np.full(coords.shape[:2], 4.0, np.float32)
        return coords.copy(), logit, np.full(len(query_xy), -1.0, np.float32)


@pytest.fixture(scope="module")
def sideways_clip():
    return synth.generate_clip(synth.eval_seeds(1)[0], num_frames=30, image_size=(128, 96),
                               num_tracks=64, difficulty="static", trajectory="sideways")


def test_each_frame_encoded_once_and_tracks_follow_the_scene(sideways_clip):
    clip = sideways_clip
    backend = LkOnlyBackend()
    seen = []
    out = track_stream(iter(clip.frames), clip.num_frames, backend,
                       options=StreamOptions(num_tracks=64),
                       on_frame=lambda t, f, s: seen.append((t, s.shape)))
    assert backend.encoded == clip.num_frames
    assert [t for t, _ in seen] == list(range(clip.num_frames))
    N = out.tracks.shape[0]
    assert out.tracks.shape == (N, clip.num_frames, 2) and out.visible.shape == (N, clip.num_frames)
    assert out.dynamic.shape == (N,) and np.allclose(out.dynamic, 1 / (1 + np.e))
    first = out.query_frame == 0
    assert first.sum() >= 40
    # frames before a track's query are never visible; the query frame always is
    before = np.arange(clip.num_frames)[None] < out.query_frame[:, None]
    assert not out.visible[before].any()
    assert out.visible[np.arange(N), out.query_frame].all()
    # The stand-in step keeps LK's positions, so windowing must reproduce LK chained
    # frame to frame over the whole clip, across every window boundary.
    gray = [cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in clip.frames]  # model size = clip size
    chained = np.repeat(out.tracks[first, 0][None], clip.num_frames, 0)  # [T, n, 2]
    lk_seed(gray, chained, np.zeros(first.sum(), np.int64), 1, clip.num_frames)
    alive = out.visible[first]  # [n, T]
    np.testing.assert_allclose(out.tracks[first][alive], chained.transpose(1, 0, 2)[alive],
                               atol=1e-3)
    assert np.median(np.abs(chained[-1, :, 0] - chained[0, :, 0])) > 1.0  # it did move


def test_new_queries_cover_regions_entering_the_view(sideways_clip):
    clip = sideways_clip
    with_new = track_stream(iter(clip.frames), clip.num_frames, LkOnlyBackend(),
                            options=StreamOptions(num_tracks=64))
    without = track_stream(iter(clip.frames), clip.num_frames, LkOnlyBackend(),
                           options=StreamOptions(num_tracks=64, resample=False))
    assert (without.query_frame == 0).all()
    assert (with_new.query_frame > 0).any()
    last = clip.num_frames - 1
    assert with_new.visible[:, last].sum() > without.visible[:, last].sum()


def test_live_tracks_bounded_and_source_errors(sideways_clip):
    clip = sideways_clip
    backend = LkOnlyBackend()
    track_stream(iter(clip.frames), clip.num_frames, backend,
                 options=StreamOptions(num_tracks=32, max_live_factor=1.25))
    assert backend.max_window_tracks <= int(1.25 * 32)
    with pytest.raises(ValueError, match="ended after"):
        track_stream(iter(clip.frames[:10]), clip.num_frames, LkOnlyBackend())
    mixed = [clip.frames[0]] * 5 + [clip.frames[0][:50]] * 5
    with pytest.raises(ValueError, match="the first was"):
        track_stream(iter(mixed), 10, LkOnlyBackend())


def test_refine_in_the_stream_matches_refining_afterwards():
    clip = synth.generate_clip(synth.eval_seeds(1)[0], num_frames=20, image_size=(256, 192),
                               num_tracks=16, difficulty="static", trajectory="sideways")
    opts = StreamOptions(num_tracks=64)
    net = track_stream(iter(clip.frames), clip.num_frames, LkOnlyBackend(), options=opts)
    sharp = track_stream(iter(clip.frames), clip.num_frames, LkOnlyBackend(), options=opts,
                         refine=RefineOptions())
    np.testing.assert_array_equal(sharp.query_frame, net.query_frame)
    after = refine_tracks(clip.frames, net.tracks, net.visible, net.query_frame, (128, 96))
    both = net.visible & sharp.visible
    close = np.linalg.norm(sharp.tracks - after, axis=-1)[both] < 1e-3
    assert close.mean() > 0.95  # (the stream does not yet know which points leave the image)
    moved = np.linalg.norm(sharp.tracks - net.tracks, axis=-1)[both]
    assert np.median(moved) > 0.02  # full-resolution LK did change the half-resolution tracks
    before = np.arange(clip.num_frames)[None] < sharp.query_frame[:, None]
    np.testing.assert_allclose(sharp.tracks[before], net.tracks[before])
