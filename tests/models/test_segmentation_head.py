"""Segmentation head: shapes, permutation equivariance, masking, overfitting, ONNX parity."""

import warnings

import numpy as np
import pytest
import torch

from models.segmentation import (
    SegConfig,
    SegmentationHead,
    load_segmenter,
    onnx_parts,
    save_segmenter,
)

SMALL = SegConfig(dim=32, heads=2, time_layers=1, clusters=8, blocks_before=1, blocks_after=1,
                  filters=1, window=8, window_stride=4)


def _inputs(N=20, T=8, seed=0):
    gen = torch.Generator().manual_seed(seed)
    vis = (torch.rand(N, T, generator=gen) > 0.2).float()
    feats = torch.randn(N, T, 10, generator=gen) * vis[..., None]
    return feats, vis


def test_shapes_and_dynamic_sizes():
    torch.manual_seed(0)
    model = SegmentationHead(SMALL).eval()
    for N, T in ((20, 8), (3, 2), (50, 13)):
        assert model(*_inputs(N, T)).shape == (N,)


def test_permutation_equivariance_over_tracks():
    torch.manual_seed(0)
    model = SegmentationHead(SMALL).eval()
    feats, vis = _inputs(30, 8)
    perm = torch.randperm(30)
    with torch.no_grad():
        out = model(feats, vis)
        out_p = model(feats[perm], vis[perm])
    torch.testing.assert_close(out_p, out[perm], atol=1e-5, rtol=1e-5)


def test_invisible_frames_do_not_matter():
    torch.manual_seed(0)
    model = SegmentationHead(SMALL).eval()
    feats, vis = _inputs(25, 8)
    changed = feats + torch.randn_like(feats) * (1 - vis[..., None]) * 5
    with torch.no_grad():
        torch.testing.assert_close(model(changed, vis), model(feats, vis), atol=1e-4, rtol=1e-4)


def test_overfits_a_small_problem():
    """Movers have a large constant 2D motion, static tracks none: learnable in few steps."""
    torch.manual_seed(0)
    model = SegmentationHead(SMALL)
    feats, vis = _inputs(40, 8, seed=1)
    feats = feats * 0.1
    labels = (torch.arange(40) % 3 == 0).float()
    feats[..., 5] += labels[:, None] * vis * 1.0
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(60):
        loss = torch.nn.functional.binary_cross_entropy_with_logits(model(feats, vis), labels)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.1
    assert ((model(feats, vis) > 0).float() == labels).all()


def test_save_load_and_onnx_parity(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    model = SegmentationHead(SMALL).eval()
    path = tmp_path / "seg.pt"
    save_segmenter(model, path)
    loaded = load_segmenter(path)
    feats, vis = _inputs(12, 8)
    with torch.no_grad():
        torch.testing.assert_close(loaded(feats, vis), model(feats, vis))
    (part,) = onnx_parts(path)
    assert part.name == "segmentation" and part.meta["window"] == 8
    assert part.meta["feature_layout"][4] == "Z"
    onnx_path = tmp_path / "segmentation.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(part.module, part.example_inputs, str(onnx_path),
                          input_names=part.input_names, output_names=part.output_names,
                          dynamic_axes=part.dynamic_axes, dynamo=False, opset_version=17)
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    for inputs in [part.example_inputs, *part.parity_inputs, _inputs(5, 3)]:
        got = session.run(None, {"features": inputs[0].numpy(), "visible": inputs[1].numpy()})[0]
        with torch.no_grad():
            want = part.module(*inputs).numpy()
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, atol=part.tolerance["logit"])
