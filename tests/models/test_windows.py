"""Tests of the sliding-window scheduling and the numpy predictor."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from models.predictor import TorchBackend
from models.tracker import DatapTracker
from models.windows import (
    _forward_pass,
    image_to_model,
    merge_window,
    model_to_image,
    to_gray,
    track_video,
    track_windows,
    window_starts,
)
from models.windows import window_starts as ws


@pytest.mark.parametrize(("T", "S", "stride", "expected"), [
    (8, 8, 4, [0]), (5, 8, 4, [0]), (16, 8, 4, [0, 4, 8]), (18, 8, 4, [0, 4, 8, 10]),
    (12, 8, 8, [0, 4]), (9, 4, 2, [0, 2, 4, 5]),
])
def test_window_starts(T, S, stride, expected):
    starts = window_starts(T, S, stride)
    assert starts == expected
    covered = set()
    for s in starts:
        covered |= set(range(s, min(s + S, T)))
    assert covered == set(range(T))


def test_window_starts_rejects_bad_stride():
    with pytest.raises(ValueError, match="stride"):
        ws(10, 4, 5)


def test_merge_window_overlap_and_carry_forward():
    T, N = 10, 3
    coords = np.zeros((1, T, N, 2), np.float32)
    vis = np.ones((1, T, N), np.float32)
    new_c = np.arange(4, dtype=np.float32)[None, :, None, None] + 1 + np.zeros((1, 4, N, 2))
    new_v = np.full((1, 4, N), 0.25, np.float32)
    started = np.ones((1, 4, N), np.float32)
    started[0, :2, 1] = 0  # track 1 starts at window frame 2
    started[0, :, 2] = 0  # track 2 has not started in this window
    coords, vis = merge_window(coords, vis, new_c, new_v, started, 4, 8)
    assert coords[0, 4:8, 0, 0].tolist() == [1, 2, 3, 4]
    assert coords[0, 8:, 0, 0].tolist() == [4, 4]  # carried forward from the last frame
    assert coords[0, 4:8, 1, 0].tolist() == [0, 0, 3, 4]
    assert coords[0, :, 2, 0].tolist() == [0] * T and vis[0, :, 2].tolist() == [1] * T
    assert coords[0, :4].sum() == 0 and vis[0, 9, 0] == 0.25


@pytest.mark.parametrize("init", ["copy", "lk"])
def test_numpy_schedule_matches_torch_training_schedule(tiny_config, init):
    """Queries start mid-clip: the numpy predictor (active tracks only) equals the batched
    torch schedule (all tracks, masked), with either window initialisation."""
    torch.manual_seed(0)
    model = DatapTracker(replace(tiny_config, window_init=init)).eval()
    T, N, H, W = 9, 7, 32, 48
    frames = torch.rand(1, T, 3, H, W)
    query_t = torch.tensor([[0, 1, 3, 4, 6, 8, 2]])
    query_xy = torch.rand(1, N, 2) * torch.tensor([W - 1.0, H - 1.0])
    with torch.no_grad():
        out = track_windows(model, frames, query_xy, query_t)
    backend = TorchBackend(model, (W, H))
    fmaps = backend.encode(frames[0].numpy())
    gray = to_gray(frames[0].numpy()) if init == "lk" else None
    coords, vis, dyn = _forward_pass(backend, fmaps, query_t[0].numpy(), query_xy[0].numpy(),
                                     gray)
    # LK amplifies float-order differences: it stops at 0.01 px steps on fixed-point
    # weights, so a feature differing in the last bit can move a point by a few hundredths
    # of a pixel (0.024 px on this VM's CPU; a schedule error moves points by pixels)
    atol = 1e-4 if init == "copy" else 0.05
    np.testing.assert_allclose(coords, out["tracks"][0].numpy(), atol=atol)
    np.testing.assert_allclose(vis, out["vis"][0].numpy(), atol=1e-5 if init == "copy" else 1e-3)
    np.testing.assert_allclose(dyn, out["dyn_logit_mean"][0].numpy(),
                               atol=1e-5 if init == "copy" else 1e-3)
    cfg = tiny_config
    assert len(out["starts"]) == len(window_starts(T, cfg.window, cfg.window_stride))


def test_track_video_outputs(tiny_config):
    model = DatapTracker(tiny_config)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (7, 40, 60, 3), dtype=np.uint8)
    queries = np.array([[0, 10.0, 5.0], [3, 30.5, 20.0], [6, 59.0, 39.0]], np.float32)
    for backward in (True, False):
        res = track_video(frames, queries, TorchBackend(model, (48, 32)), backward=backward)
        assert res.tracks.shape == (3, 7, 2) and res.visible.shape == (3, 7)
        assert res.dynamic.shape == (3,)
        np.testing.assert_allclose(res.tracks[[0, 1, 2], [0, 3, 6]], queries[:, 1:])
        assert res.visible[[0, 1, 2], [0, 3, 6]].all()
        if not backward:
            assert not res.visible[1, :3].any() and not res.visible[2, :6].any()
    with pytest.raises(ValueError, match="query frames"):
        track_video(frames, np.array([[7, 1.0, 1.0]]), TorchBackend(model, (48, 32)))


def test_resize_round_trip():
    xy = np.array([[0.0, 0.0], [853.0, 479.0], [-0.5, -0.5]])
    m = image_to_model(xy, (854, 480), (256, 192))
    np.testing.assert_allclose(m[2], [-0.5, -0.5], atol=1e-6)  # the image corner stays the corner
    np.testing.assert_allclose(model_to_image(m, (854, 480), (256, 192)), xy, atol=1e-3)


def test_lk_init_runs_and_rejects_unknown(tiny_config):
    model = DatapTracker(tiny_config)
    frames = np.random.default_rng(1).integers(0, 255, (9, 32, 48, 3), dtype=np.uint8)
    queries = np.array([[0, 10.0, 5.0], [5, 20.0, 10.0]], np.float32)
    res = track_video(frames, queries, TorchBackend(model, (48, 32)), init="lk")
    assert np.isfinite(res.tracks).all()
    with pytest.raises(ValueError, match="init must be one of"):
        track_video(frames, queries, TorchBackend(model, (48, 32)), init="dis")
