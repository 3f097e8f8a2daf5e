"""The torch-free sliding-window loop (`runtime.windows`) on a numpy backend whose window
step knows the true motion: the loop must then return the true tracks, forward and
backward, through the resize to the model size and back. No torch in this file."""

import cv2
import numpy as np
import pytest

from runtime.lk_refine import RefineOptions
from runtime.windows import (
    image_to_model,
    lk_seed,
    merge_window,
    model_to_image,
    to_gray,
    track_video,
    window_starts,
)

VELOCITY = np.array([1.5, -0.75], np.float32)  # model px per frame


class OracleBackend:
    """Frame t is filled with grey value 10 t; the step reads each window frame's index from
    its features and returns query_xy + VELOCITY * (frame - query frame) as the positions."""

    window, window_stride, window_init = 4, 2, "copy"
    input_size = (48, 32)

    def __init__(self):
        self.windows = []

    def encode(self, frames):
        return frames[:, :1, ::4, ::4] * 25.5  # [T, 1, h, w]: the frame index

    def query_features(self, fmaps, query_t, query_xy):
        return fmaps[query_t, :, 0, 0]  # [N, 1]: the query's frame index

    def step(self, fmaps, query_feat, query_xy, query_t, coords, vis, dyn):
        S, N = coords.shape[:2]
        assert fmaps.shape[0] == S and query_feat.shape == (N, 1) and dyn.shape == (N,)
        self.windows.append((S, N))
        frame = fmaps[:, 0, 0, 0]  # [S] absolute frame index (reversed in the backward pass)
        dt = frame[:, None] - query_feat[None, :, 0]  # [S, N]
        out = query_xy[None] + VELOCITY * dt[..., None]  # [S, N, 2]
        return out.astype(np.float32), np.full((S, N), 4.0, np.float32), np.full(N, 1.0)


def _video(T=11, H=64, W=96):
    return np.stack([np.full((H, W, 3), 10 * t, np.uint8) for t in range(T)])


def test_oracle_tracks_forward_and_backward():
    frames = _video()
    T, H, W = frames.shape[:3]
    model, image = OracleBackend.input_size, (W, H)
    q_model = np.array([[10.0, 12.0], [20.0, 8.0], [30.0, 20.0]], np.float32)
    query_t = np.array([0, 5, 10])
    queries = np.concatenate([query_t[:, None], model_to_image(q_model, image, model)], 1)
    backend = OracleBackend()
    res = track_video(frames, queries, backend, backward=True)
    truth_model = q_model[:, None] + VELOCITY * (np.arange(T)[None, :, None]
                                                  - query_t[:, None, None])  # [N, T, 2]
    np.testing.assert_allclose(res.tracks, model_to_image(truth_model, image, model), atol=1e-3)
    assert res.visible.all() and res.tracks.dtype == np.float32
    np.testing.assert_allclose(res.visibility, 1 / (1 + np.exp(-4.0)), rtol=1e-6)
    np.testing.assert_allclose(res.dynamic, 1 / (1 + np.exp(-1.0)), rtol=1e-6)
    assert window_starts(T, 4, 2) == [0, 2, 4, 6, 7]
    # forward: all 5 windows; backward (2 tracks, reversed query frames 5 and 0): all 5 too
    assert [n for _, n in backend.windows] == [1, 2, 2, 2, 3] + [1, 2, 2, 2, 2]

    backend = OracleBackend()
    res = track_video(frames, queries, backend, backward=False)
    after = np.arange(T)[None] >= query_t[:, None]  # [N, T]
    np.testing.assert_allclose(res.tracks[after], model_to_image(truth_model, image,
                                                                 model)[after], atol=1e-3)
    assert (res.visible == after).all()
    # a track enters the first window that holds its query frame
    assert [n for _, n in backend.windows] == [1, 2, 2, 2, 3]


def test_track_video_rejects_bad_input():
    frames = _video(5)
    with pytest.raises(ValueError, match="frames"):
        track_video(frames[..., 0], np.zeros((1, 3)), OracleBackend())
    with pytest.raises(ValueError, match="queries"):
        track_video(frames, np.zeros((1, 2)), OracleBackend())
    with pytest.raises(ValueError, match="init must be one of"):
        track_video(frames, np.zeros((1, 3)), OracleBackend(), init="flow")
    with pytest.raises(ValueError, match="query frames"):
        track_video(frames, np.array([[5, 1.0, 1.0]]), OracleBackend())


def test_window_starts_cover_and_end_at_last_frame():
    for T in range(1, 30):
        starts = window_starts(T, 8, 4)
        assert starts[0] == 0 and min(starts[-1] + 8, T) == T
        assert set().union(*(range(s, min(s + 8, T)) for s in starts)) == set(range(T))
    with pytest.raises(ValueError, match="stride"):
        window_starts(10, 4, 0)


def test_merge_window_numpy():
    coords = np.zeros((1, 6, 2, 2), np.float32)
    vis = np.ones((1, 6, 2), np.float32)
    started = np.array([[[1, 0], [1, 1]]], np.float32)  # [1, S=2, N=2]
    new_c = np.full((1, 2, 2, 2), 3.0, np.float32)
    coords, vis = merge_window(coords, vis, new_c, np.full((1, 2, 2), 0.5), started, 2, 4)
    assert coords[0, :, 0, 0].tolist() == [0, 0, 3, 3, 3, 3]
    assert coords[0, :, 1, 0].tolist() == [0, 0, 0, 3, 3, 3]
    assert vis[0, :, 1].tolist() == [1, 1, 1, 0.5, 0.5, 0.5]


def test_image_model_round_trip():
    xy = np.random.default_rng(0).uniform(-0.5, 853.5, (50, 2))
    m = image_to_model(xy, (854, 480), (256, 192))
    np.testing.assert_allclose(model_to_image(m, (854, 480), (256, 192)), xy, atol=1e-3)
    np.testing.assert_allclose(image_to_model([[-0.5, -0.5]], (854, 480), (256, 192)),
                               [[-0.5, -0.5]], atol=1e-6)


def test_lk_seed_follows_a_shift():
    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur(rng.integers(0, 255, (80, 120)).astype(np.uint8), (5, 5), 1.5)
    gray = [np.roll(base, (0, 2 * t), axis=(0, 1)) for t in range(4)]  # 2 px right a frame
    coords = np.repeat(np.array([[[40.0, 30.0], [60.0, 50.0]]], np.float32), 4, axis=0)
    query_t = np.array([0, 2])
    lk_seed(gray, coords, query_t, 1, 4)
    np.testing.assert_allclose(coords[:, 0, 0], [40, 42, 44, 46], atol=0.1)
    np.testing.assert_allclose(coords[:, 1, 0], [60, 60, 60, 62], atol=0.1)  # starts at t=2
    np.testing.assert_allclose(coords[:, :, 1], [[30, 50]] * 4, atol=0.1)
    assert len(to_gray(np.zeros((2, 3, 8, 8), np.float32))) == 2


class BiasedOracle(OracleBackend):
    """The oracle's motion plus a constant 1.2 model px error on every frame but the query's;
    its features hold the frame's index in the batch, so any frames work."""

    def encode(self, frames):
        T = frames.shape[0]
        return np.arange(T, dtype=np.float32)[:, None, None, None] * np.ones((T, 1, 2, 2),
                                                                               np.float32)

    def step(self, fmaps, query_feat, query_xy, query_t, coords, vis, dyn):
        out, v, d = super().step(fmaps, query_feat, query_xy, query_t, coords, vis, dyn)
        moved = fmaps[:, 0, 0, 0][:, None] != query_feat[None, :, 0]  # [S, N]
        return out + 1.2 * moved[..., None], v, d


def test_track_video_refine_sharpens_the_network_with_lk():
    rng = np.random.default_rng(4)
    big = cv2.resize(rng.uniform(0, 255, (40, 50)).astype(np.float32), (200, 160),
                     interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)
    step = VELOCITY * 2  # image px per frame (image 96x64 = 2x the model's 48x32)
    frames = []
    for t in range(8):
        M = np.float32([[1, 0, step[0] * t], [0, 1, step[1] * t]])
        g = cv2.warpAffine(big, M, (200, 160), flags=cv2.INTER_CUBIC)[40:104, 40:136]
        frames.append(np.repeat(g[..., None], 3, axis=2))
    frames = np.stack(frames)
    q = np.array([[0, 25.0, 25.0], [0, 45.0, 40.0], [0, 55.0, 30.0]], np.float32)
    truth = q[:, None, 1:] + step * np.arange(8)[None, :, None]
    coarse = track_video(frames, q, BiasedOracle(), backward=False)
    sharp = track_video(frames, q, BiasedOracle(), backward=False, refine=RefineOptions())
    err_coarse = np.linalg.norm(coarse.tracks[:, 1:] - truth[:, 1:], axis=-1)
    err_sharp = np.linalg.norm(sharp.tracks[:, 1:] - truth[:, 1:], axis=-1)
    assert err_coarse.min() > 3.0  # 1.2 model px each way = 3.4 image px
    assert err_sharp.max() < 0.2
    np.testing.assert_array_equal(sharp.visible, coarse.visible)
