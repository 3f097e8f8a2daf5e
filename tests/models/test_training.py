"""Tests of the data sampling, the losses and a short overfit run."""

import numpy as np
import torch

from models.data import SampleOptions, make_sample
from models.losses import tracking_loss
from models.tracker import DatapTracker
from models.windows import track_windows


def _batch(sample):
    b = {k: torch.from_numpy(np.ascontiguousarray(v))[None] for k, v in sample.items()}
    qt = b["query_frame"]
    b["query_xy"] = b["tracks"][0, qt[0], torch.arange(qt.shape[1])][None]
    return b


def test_make_sample_layout_and_query_visible(tiny_clip):
    rng = np.random.default_rng(0)
    s = make_sample(tiny_clip, rng, SampleOptions(num_frames=8, num_tracks=20))
    assert s["frames"].shape == (8, 3, 64, 96) and s["frames"].dtype == np.float32
    assert s["tracks"].shape == (8, 20, 2) and s["visible"].shape == (8, 20)
    assert s["dynamic"].shape == (20,) and s["query_frame"].shape == (20,)
    assert s["visible"][s["query_frame"], np.arange(20)].all()


def test_loss_ignores_points_behind_the_camera(tiny_config, tiny_clip):
    model = DatapTracker(tiny_config)
    s = make_sample(tiny_clip, np.random.default_rng(1), SampleOptions(num_frames=6, num_tracks=8))
    b = _batch(s)
    out = track_windows(model, b["frames"], b["query_xy"], b["query_frame"])
    gt = b["tracks"].clone()
    gt[0, -1, 0] = float("nan")
    losses = tracking_loss(out, gt, b["visible"], b["dynamic"])
    assert all(torch.isfinite(v) for v in losses.values())


def test_overfit_one_clip(tiny_config, tiny_clip):
    torch.manual_seed(0)
    model = DatapTracker(tiny_config)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    s = make_sample(tiny_clip, np.random.default_rng(2),
                    SampleOptions(num_frames=6, num_tracks=24, jitter=0, noise_sigma=0))
    b = _batch(s)
    history = []
    for _ in range(40):
        out = track_windows(model, b["frames"], b["query_xy"], b["query_frame"])
        loss = tracking_loss(out, b["tracks"], b["visible"], b["dynamic"])["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
    assert np.mean(history[-5:]) < 0.6 * np.mean(history[:5]), history
