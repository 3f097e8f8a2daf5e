"""Tests of the tracker network: shapes with dynamic N and S, masking before the query."""

import pytest
import torch

from models.tracker import DatapTracker, TrackerConfig


def _inputs(model: DatapTracker, S: int, N: int, H: int = 48, W: int = 64):
    torch.manual_seed(0)
    frames = torch.rand(1, S, 3, H, W)
    fmaps = model.encode(frames)
    query_xy = torch.rand(1, N, 2) * torch.tensor([W - 1.0, H - 1.0])
    query_t = torch.randint(0, S, (1, N))
    feat = model.query_features(fmaps, query_t, query_xy)
    coords = query_xy[:, None].repeat(1, S, 1, 1)
    return fmaps, feat, query_xy, query_t, coords, torch.ones(1, S, N), torch.full((1, N), 0.5)


@pytest.mark.parametrize(("S", "N"), [(4, 5), (3, 17), (1, 1)])
def test_step_shapes_dynamic(tiny_config, S, N):
    model = DatapTracker(tiny_config).eval()
    fmaps, feat, qxy, qt, coords, vis, dyn = _inputs(model, S, N)
    assert fmaps.shape == (1, S, tiny_config.feature_dim, 12, 16)
    c, v, d = model.step(fmaps, feat, qxy, qt, coords, vis, dyn, (64, 48))
    assert c.shape == (tiny_config.iterations, 1, S, N, 2)
    assert v.shape == (1, S, N) and d.shape == (1, N)
    assert torch.isfinite(c).all() and torch.isfinite(v).all() and torch.isfinite(d).all()


def test_frames_before_query_are_not_updated(tiny_config):
    model = DatapTracker(tiny_config).eval()
    fmaps, feat, qxy, _, coords, vis, dyn = _inputs(model, 4, 6)
    qt = torch.tensor([[0, 1, 2, 3, 5, -2]])
    with torch.no_grad():
        c, _, _ = model.step(fmaps, feat, qxy, qt, coords, vis, dyn, (64, 48))
    for n, q in enumerate(qt[0].tolist()):
        for t in range(4):
            moved = not torch.equal(c[-1, 0, t, n], coords[0, t, n])
            assert moved == (t >= q), (n, t)


def test_widths_follow_config():
    cfg = TrackerConfig(levels=2, radius=1, feature_dim=32)
    assert cfg.corr_dim == 2 * 9
    model = DatapTracker(cfg)
    assert model.step.input_proj.in_features == cfg.token_dim
