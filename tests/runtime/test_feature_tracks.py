"""runtime.feature_tracks: SIFT tracks chained over matched frames, on a texture seen
through a shift and through a zoom (the scale change LK cannot follow), and the chaining
rules on hand-made matches."""

import tracemalloc

import cv2
import numpy as np
import pytest

from runtime.feature_tracks import FeatureTracker, FeatureTrackOptions, chain_matches
from runtime.lk_backend import LkTracker
from runtime.streaming import track_stream


def _texture(size: int = 900, seed: int = 0) -> np.ndarray:
    """[size, size] uint8 blobs at several scales (SIFT finds keypoints at each)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((size, size), np.float32)
    for sigma in (2.0, 4.0, 8.0):
        noise = rng.normal(size=(size, size)).astype(np.float32)
        img += cv2.GaussianBlur(noise, (0, 0), sigma) * sigma
    img -= img.min()
    return (255 * img / img.max()).astype(np.uint8)


def _views(texture: np.ndarray, warps: list[np.ndarray], size=(320, 240)) -> list[np.ndarray]:
    """Grey frames [H, W] of texture through 2x3 affine maps (texture -> frame pixels)."""
    return [cv2.warpAffine(texture, M, size, flags=cv2.INTER_LINEAR) for M in warps]


def _zoom(scale: float, size=(320, 240), centre=(450.0, 450.0)) -> np.ndarray:
    """Texture -> frame map showing the texture around centre enlarged by scale."""
    w, h = size
    return np.array([[scale, 0, w / 2 - scale * centre[0]],
                     [0, scale, h / 2 - scale * centre[1]]], np.float64)


def _tracks_of(frames: list[np.ndarray], **options) -> tuple[np.ndarray, np.ndarray]:
    tracker = FeatureTracker(FeatureTrackOptions(**options))
    for f in frames:
        tracker.add(f)
    return tracker.tracks()


def _error_px(tracks: np.ndarray, visible: np.ndarray, warps: list[np.ndarray]) -> np.ndarray:
    """Per-observation distance [M] from where each track's first position maps to."""
    errors = []
    for n in range(len(tracks)):
        frames = np.flatnonzero(visible[n])
        A0 = np.vstack([warps[frames[0]], [0, 0, 1]])
        src = np.linalg.solve(A0, [*tracks[n, frames[0]], 1.0])  # texture coordinates
        for t in frames[1:]:
            errors.append(np.linalg.norm(warps[t] @ src - tracks[n, t]))
    return np.array(errors)


def test_tracks_follow_a_shift():
    warps = [np.array([[1.0, 0, -300 + 4 * t], [0, 1, -300 + 3 * t]]) for t in range(6)]
    tracks, visible = _tracks_of(_views(_texture(), warps))
    assert tracks.shape[1:] == (6, 2) and visible.shape == tracks.shape[:2]
    assert len(tracks) >= 100 and visible.sum(axis=1).min() >= 2
    assert np.median(visible.sum(axis=1)) >= 4  # chained across frames, not pairs only
    err = _error_px(tracks, visible, warps)
    assert np.median(err) < 0.3 and np.mean(err > 2.0) < 0.02


def test_tracks_follow_a_zoom_that_lk_drifts_on():
    # 20 % larger each frame: a patch LK follows at a fixed size no longer matches
    warps = [_zoom(1.2 ** t) for t in range(5)]
    frames = _views(_texture(), warps)
    tracks, visible = _tracks_of(frames)
    assert len(tracks) >= 40 and (visible.sum(axis=1) >= 3).sum() >= 20
    err = _error_px(tracks, visible, warps)
    assert np.median(err) < 0.5 and np.mean(err > 2.0) < 0.03
    # the classical tracker on the same frames keeps its tracks, but they drift (median
    # 1.0 px, 21 % over 2 px, where these are 0.18 px and 0.7 %)
    rgb = np.stack([np.repeat(f[:, :, None], 3, axis=2) for f in frames])
    stream = track_stream(rgb, len(frames), LkTracker((320, 240)))
    err_lk = _error_px(stream.tracks, stream.visible, warps)
    assert np.mean(err_lk > 2.0) > 10 * max(np.mean(err > 2.0), 0.005)


def test_input_pixels_when_frames_are_detected_smaller():
    warps = [np.array([[1.0, 0, -250 + 5 * t], [0, 1, -300]]) for t in range(4)]
    frames = _views(_texture(1200), warps, size=(640, 480))
    tracks, visible = _tracks_of(frames, max_long_side=320)  # detected at half size
    err = _error_px(tracks, visible, warps)
    assert len(tracks) >= 30 and np.median(err) < 1.0  # in the 640x480 frames' pixels


def test_chain_matches_joins_components_and_drops_conflicts():
    # keypoints: frame 0: a, b; frame 1: c, d; frame 2: e, f; frame 3: g
    xy = np.arange(14, dtype=np.float64).reshape(7, 2)
    frame_of = np.array([0, 0, 1, 1, 2, 2, 3])
    edges = np.array([[0, 2], [2, 4],  # a-c-e: one track over frames 0-2
                      [1, 3], [3, 5], [5, 6], [1, 5]])  # b-d-f-g (and b-f: a loop, fine)
    tracks, visible = chain_matches(xy, frame_of, edges, 4)
    assert visible.tolist() == [[True, True, True, False], [True, True, True, True]]
    assert np.array_equal(tracks[0, :3], xy[[0, 2, 4]])
    assert np.array_equal(tracks[1], xy[[1, 3, 5, 6]])
    longest, _ = chain_matches(xy, frame_of, edges, 4, max_tracks=1)  # the 4-frame one
    assert len(longest) == 1 and np.array_equal(longest[0], xy[[1, 3, 5, 6]])
    # a second keypoint of frame 2 matched into b-d-f-g: neither f nor it is kept there
    xy8 = np.vstack([xy, [[99.0, 99.0]]])
    tracks, visible = chain_matches(xy8, np.append(frame_of, 2), np.vstack([edges, [[3, 7]]]), 4)
    assert visible.tolist() == [[True, True, True, False], [True, True, False, True]]
    assert np.array_equal(tracks[1, [0, 1, 3]], xy[[1, 3, 6]]) and not tracks[1, 2].any()
    # a wrong match joins the two: frames 0-2 now hold two keypoints each, only g is left
    joined = np.concatenate([edges, [[4, 6]]])
    tracks, visible = chain_matches(xy, frame_of, joined, 4)
    assert len(tracks) == 0  # one visible frame is no track
    # nothing matched: no tracks, the right shapes
    tracks, visible = chain_matches(xy, frame_of, np.zeros((0, 2), np.int64), 4)
    assert tracks.shape == (0, 4, 2) and visible.shape == (0, 4)


def test_frames_without_keypoints_give_no_tracks():
    blank = [np.full((240, 320), 128, np.uint8)] * 3
    tracks, visible = _tracks_of(blank)
    assert tracks.shape == (0, 3, 2) and visible.shape == (0, 3)


@pytest.mark.parametrize("field, value", [("ratio", 1.5), ("max_gap", 0), ("max_tracks", 0),
                                          ("min_short_fraction", 1.5)])
def test_bad_options_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        FeatureTrackOptions(**{field: value})


def test_chain_matches_on_a_long_clip_needs_no_component_by_frame_table():
    # 300,000 keypoints over 1,000 frames, almost all unmatched: a [components, frames]
    # count table would take 2.4 GB; two tracks come out
    K, T = 300_000, 1000
    frame_of = np.arange(K) % T
    xy = np.zeros((K, 2))
    edges = np.array([[0, 1], [1, 2], [5, 6]])  # frames 0-1-2 and 5-6
    tracemalloc.start()  # numpy reports its buffers to tracemalloc
    try:
        tracks, visible = chain_matches(xy, frame_of, edges, T)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert visible.shape == (2, T) and visible.sum(axis=1).tolist() == [3, 2]
    assert peak < 200e6  # the table would be 2.4 GB
