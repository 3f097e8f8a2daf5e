"""LK refinement of network tracks: sharpens where LK works, keeps the network elsewhere."""

import cv2
import numpy as np
import pytest

from runtime.lk_refine import RefineOptions, refine_tracks


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """[h, w] uint8 smooth random texture (corners everywhere)."""
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, (h // 4, w // 4)).astype(np.float32)
    return cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC).clip(0, 255).astype(np.uint8)


def _translating_clip(T: int = 8, shift: tuple[float, float] = (1.7, -0.9)):
    """Grey frames [T] of a texture moving by shift px a frame, and the motion [T, 2]."""
    big = _texture(200, 260)
    motion = np.arange(T)[:, None] * np.asarray(shift)[None]
    frames = []
    for dx, dy in motion:
        M = np.float32([[1, 0, dx], [0, 1, dy]])
        frames.append(cv2.warpAffine(big, M, (260, 200), flags=cv2.INTER_CUBIC)[20:180, 20:240])
    return frames, motion


def _points(n: int = 40, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(40, 180, n), rng.uniform(40, 120, n)], axis=1)


def test_refinement_recovers_subpixel_positions_from_noisy_network_tracks():
    frames, motion = _translating_clip()
    p0 = _points()
    truth = p0[:, None] + motion[None]  # [N, T, 2]
    rng = np.random.default_rng(2)
    net = truth + rng.normal(0, 1.5, truth.shape)  # a network good to ~1.5 px
    net[:, 0] = p0  # the query frame is exact
    visible = np.ones(truth.shape[:2], bool)
    refined = refine_tracks(frames, net, visible, np.zeros(len(p0), np.int64), (110, 80))
    err_net = np.linalg.norm(net[:, 1:] - truth[:, 1:], axis=-1)
    err_ref = np.linalg.norm(refined[:, 1:] - truth[:, 1:], axis=-1)
    assert np.median(err_net) > 1.0
    assert np.median(err_ref) < 0.1


def test_frames_before_the_query_are_refined_backwards():
    frames, motion = _translating_clip()
    p3 = _points() + motion[3]
    truth = p3[:, None] + (motion - motion[3])[None]
    net = truth + np.random.default_rng(3).normal(0, 1.0, truth.shape)
    net[:, 3] = p3
    visible = np.ones(truth.shape[:2], bool)
    refined = refine_tracks(frames, net, visible, np.full(len(p3), 3), (110, 80))
    assert np.median(np.linalg.norm(refined[:, :3] - truth[:, :3], axis=-1)) < 0.1
    np.testing.assert_allclose(refined[:, 3], p3, atol=1e-4)


def test_where_lk_fails_the_network_positions_are_kept():
    frames, motion = _translating_clip()
    # frame 4 blank (a cut, a flash): LK has nothing to follow into it or out of it
    frames[4] = np.full_like(frames[4], 128)
    p0 = _points()
    truth = p0[:, None] + motion[None]
    net = truth + 0.7
    net[:, 0] = p0
    visible = np.ones(truth.shape[:2], bool)
    refined = refine_tracks(frames, net, visible, np.zeros(len(p0), np.int64), (110, 80))
    np.testing.assert_allclose(refined[:, 4], net[:, 4], atol=1e-4)  # back to the network
    # and LK restarts from the network's positions afterwards: frame 6 follows frame 5
    assert np.median(np.linalg.norm(refined[:, 6] - refined[:, 5] - (motion[6] - motion[5]),
                                    axis=-1)) < 0.1


def test_invisible_frames_and_the_gate_keep_network_positions():
    frames, motion = _translating_clip()
    p0 = _points()
    truth = p0[:, None] + motion[None]
    net = truth.copy()
    net[:, 1:] += 3.0  # 3 px off: a gate of 1 model px (2 input px here) refuses LK's fix
    visible = np.ones(truth.shape[:2], bool)
    visible[:, 2] = False
    gated = refine_tracks(frames, net, visible, np.zeros(len(p0), np.int64), (110, 80),
                          RefineOptions(gate_model_px=1.0))
    np.testing.assert_allclose(gated[:, 1], net[:, 1], atol=1e-4)
    free = refine_tracks(frames, net, visible, np.zeros(len(p0), np.int64), (110, 80))
    np.testing.assert_allclose(free[:, 2], net[:, 2], atol=1e-4)  # invisible: untouched
    assert np.median(np.linalg.norm(free[:, 1] - truth[:, 1], axis=-1)) < 0.1


def test_rgb_frames_and_bad_shapes():
    frames, motion = _translating_clip(T=4)
    rgb = [np.repeat(f[..., None], 3, axis=2) for f in frames]
    p0 = _points(10)
    net = p0[:, None] + motion[None]
    out = refine_tracks(np.stack(rgb), net, np.ones(net.shape[:2], bool), np.zeros(10, int),
                        (110, 80))
    assert out.shape == net.shape and out.dtype == np.float32
    with pytest.raises(ValueError, match="frames"):
        refine_tracks(rgb[:3], net, np.ones(net.shape[:2], bool), np.zeros(10, int), (110, 80))
    with pytest.raises(ValueError, match="expected tracks"):
        refine_tracks(rgb, net[..., 0], np.ones(net.shape[:2], bool), np.zeros(10, int),
                      (110, 80))
