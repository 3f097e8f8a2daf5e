"""OnnxSegmenter: windows over a long clip, late-starting tracks, the fusion rule, no torch."""

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

from runtime.segmentation import (
    DYNAMIC_THRESHOLD,
    fuse_dynamic,
    head_logits,
    seg_window_starts,
)


def test_window_starts():
    assert seg_window_starts(10, 24, 12) == [0]
    assert seg_window_starts(50, 24, 12) == [0, 12, 24, 26]
    assert seg_window_starts(36, 24, 12) == [0, 12]
    with pytest.raises(ValueError):
        seg_window_starts(10, 4, 5)


def test_fuse_dynamic_closed_form():
    params = {"w_head": 2.0, "w_tracker": 0.5, "bias": -1.0}
    p = fuse_dynamic(np.array([0.0, 1.0]), np.array([0.5, 0.8]), params)
    z = np.array([-1.0, 2.0 + 0.5 * np.log(4.0) - 1.0])
    np.testing.assert_allclose(p, 1 / (1 + np.exp(-z)))
    np.testing.assert_allclose(fuse_dynamic(np.array([1.0]), None, params), 1 / (1 + np.exp(-1)))
    assert fuse_dynamic(None, np.array([0.5]), params)[0] < DYNAMIC_THRESHOLD
    with pytest.raises(ValueError):
        fuse_dynamic(None, None, params)


def _export(tmp_path, fusion):
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnxruntime")
    from models.segmentation import SegConfig, SegmentationHead

    torch.manual_seed(0)
    cfg = SegConfig(dim=32, heads=2, time_layers=1, clusters=8, blocks_before=1,
                    blocks_after=1, filters=1, window=8, window_stride=4, fusion=fusion)
    model = SegmentationHead(cfg).eval()
    feats, vis = torch.randn(16, 8, 10), torch.ones(16, 8)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (feats, vis), str(tmp_path / "segmentation.onnx"),
                          input_names=["features", "visible"], output_names=["logit"],
                          dynamic_axes={"features": {0: "N", 1: "T"},
                                        "visible": {0: "N", 1: "T"}, "logit": {0: "N"}},
                          dynamo=False, opset_version=17)
    meta = dict(window=cfg.window, window_stride=cfg.window_stride, fusion=fusion)
    manifest = {"format": 1, "created": "test", "checkpoint": {},
                "models": {"segmentation": {"file": "segmentation.onnx", "sha256": "",
                                            "inputs": ["features", "visible"],
                                            "outputs": ["logit"], "meta": meta}}}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    return model, torch


def test_onnx_segmenter_windows_over_a_long_clip(tmp_path):
    fusion = {"depth": {"w_head": 1.5, "w_tracker": 0.7, "bias": -0.2},
              "no_depth": {"w_head": 1.0, "w_tracker": 1.0, "bias": 0.0}}
    model, torch = _export(tmp_path, fusion)
    from runtime.segmentation import OnnxSegmenter

    seg = OnnxSegmenter(tmp_path, threads=1)
    rng = np.random.default_rng(0)
    N, T = 30, 29  # windows 0, 4, ..., 20, 21
    tracks = np.cumsum(rng.normal(0, 1, (N, T, 2)), axis=1) + 60
    visible = np.ones((N, T), bool)
    visible[:5, :20] = False  # these start late: only the last windows see them
    visible[5, :] = False
    visible[5, 3] = True  # one visible frame: the head never sees it
    depth = rng.uniform(1, 5, (N, T))
    p_tr = rng.uniform(0.05, 0.95, N)

    def run_torch(f, v):
        with torch.no_grad():
            return model(torch.from_numpy(f), torch.from_numpy(v)).numpy()

    want = head_logits(run_torch, tracks, visible, depth, (128, 96), window=8, stride=4)
    got = seg.head_logits(tracks, visible, depth, (128, 96))
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert got[5] == 0.0 and np.all(got[np.arange(N) != 5] != 0.0)
    # a late-starting track's logit is the mean over the windows that see it
    later = [s for s in seg_window_starts(T, 8, 4) if visible[0, s:s + 8].sum() >= 2]
    assert later == [16, 20, 21]
    prob = seg.predict(tracks, visible, depth, (128, 96), p_tr)
    np.testing.assert_allclose(prob, fuse_dynamic(want, p_tr, fusion["depth"]), atol=1e-4)
    prob_nd = seg.predict(tracks, visible, None, (128, 96), p_tr)
    assert prob_nd.shape == (N,) and not np.allclose(prob_nd, prob)
    assert seg.classify(tracks, visible, None, (128, 96), p_tr).dtype == bool


def test_runtime_modules_import_without_torch():
    code = ("import sys; sys.modules['torch'] = None; "
            "import runtime.seg_features, runtime.motion_classical, runtime.segmentation")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
