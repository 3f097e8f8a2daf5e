"""The window step exports to ONNX with dynamic track and frame counts, and matches torch."""

import warnings

import numpy as np
import pytest
import torch

from models.tracker import DatapTracker

ort = pytest.importorskip("onnxruntime")

NAMES = ["fmaps", "query_feat", "query_xy", "query_t", "coords", "vis", "dyn"]
DYNAMIC = {"fmaps": {1: "S"}, "query_feat": {1: "N"}, "query_xy": {1: "N"}, "query_t": {1: "N"},
           "coords": {1: "S", 2: "N"}, "vis": {1: "S", 2: "N"}, "dyn": {1: "N"}}


class _Step(torch.nn.Module):
    def __init__(self, model: DatapTracker, image_size: tuple[int, int]) -> None:
        super().__init__()
        self.model, self.image_size = model, image_size

    def forward(self, fmaps, query_feat, query_xy, query_t, coords, vis, dyn):
        c, v, d = self.model.step(fmaps, query_feat, query_xy, query_t, coords, vis, dyn,
                                  self.image_size)
        return c[-1], v, d


def _args(cfg, S: int, N: int, gen: torch.Generator):
    fmaps = torch.randn(1, S, cfg.feature_dim, 8, 12, generator=gen)
    qxy = torch.rand(1, N, 2, generator=gen) * 40
    qt = torch.randint(-2, S, (1, N), generator=gen)
    return (fmaps, torch.randn(1, N, cfg.feature_dim, generator=gen), qxy, qt,
            qxy[:, None].repeat(1, S, 1, 1), torch.ones(1, S, N), torch.full((1, N), 0.5))


def test_step_onnx_dynamic_shapes(tiny_config, tmp_path):
    torch.manual_seed(0)
    step = _Step(DatapTracker(tiny_config).eval(), (48, 32))
    gen = torch.Generator().manual_seed(0)
    path = tmp_path / "step.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(step, _args(tiny_config, 4, 6, gen), str(path), input_names=NAMES,
                          output_names=["coords_out", "vis_logit", "dyn_logit"],
                          dynamic_axes=DYNAMIC, dynamo=False, opset_version=17)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for S, N in ((4, 6), (3, 11), (2, 1)):
        args = _args(tiny_config, S, N, gen)
        got = session.run(None, {k: a.numpy() for k, a in zip(NAMES, args, strict=True)})
        with torch.no_grad():
            ref = step(*args)
        for g, r in zip(got, ref, strict=True):
            np.testing.assert_allclose(g, r.numpy(), atol=1e-4)
