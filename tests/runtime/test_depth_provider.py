"""Depth providers: user ONNX models (MiDaS-style conventions), the built-in model through the
manifest, no depth, the spec parser, clear errors, and a torch-free import."""

import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from runtime.depth import (
    PRESETS,
    BuiltinDepth,
    DepthModelError,
    DepthProvider,
    NoDepth,
    OnnxDepth,
    make_depth_provider,
)

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)


class _MidasLike(torch.nn.Module):
    """Inverse depth = channel mean of the normalised input + 5 (a known closed form)."""

    def forward(self, x):
        return x.mean(1) + 5.0  # [B, H, W]


class _TwoInputs(torch.nn.Module):
    def forward(self, x, y):
        return x.mean(1) + y.mean(1)


def _export(module, path: Path, shape=(1, 3, 64, 64), dynamic_hw: bool = False, inputs=None):
    args = inputs or (torch.rand(*shape),)
    names = [f"in{i}" for i in range(len(args))]
    axes = {n: {2: "H", 3: "W"} for n in names} if dynamic_hw else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), input_names=names, output_names=["out"],
                          dynamic_axes=axes, dynamo=False, opset_version=17)
    return path


@pytest.fixture(scope="module")
def midas_model(tmp_path_factory) -> Path:
    return _export(_MidasLike(), tmp_path_factory.mktemp("m") / "midas_like.onnx")


def _expected_depth(value: int) -> float:
    normalised = (value / 255.0 - np.asarray(MEAN)) / np.asarray(STD)
    return 1.0 / (normalised.mean() + 5.0)


def test_onnx_depth_inverse_conversion_and_resize(midas_model):
    provider = OnnxDepth(midas_model, mean=MEAN, std=STD, output="inverse_depth")
    assert provider.input_size == (64, 64)  # read from the static input shape
    assert provider.space == "inverse_depth" and isinstance(provider, DepthProvider)
    frame = np.zeros((48, 80, 3), np.uint8)
    frame[:, :40] = 40
    frame[:, 40:] = 200
    depth = provider.predict(frame)
    assert depth.shape == (48, 80) and depth.dtype == np.float32
    np.testing.assert_allclose(depth[:, :30], _expected_depth(40), rtol=1e-4)
    np.testing.assert_allclose(depth[:, 50:], _expected_depth(200), rtol=1e-4)
    assert depth[0, 0] > depth[0, -1]  # darker = smaller inverse depth = farther


def test_onnx_depth_output_kinds(midas_model):
    frame = np.full((32, 32, 3), 128, np.uint8)
    raw = OnnxDepth(midas_model, mean=MEAN, std=STD, output="depth").predict_raw(frame)
    as_depth = OnnxDepth(midas_model, mean=MEAN, std=STD, output="depth").predict(frame)
    np.testing.assert_allclose(as_depth, raw, rtol=1e-6)
    as_log = OnnxDepth(midas_model, mean=MEAN, std=STD, output="log_depth").predict(frame)
    np.testing.assert_allclose(as_log, 1.0, rtol=1e-5)  # exp(raw - median) of a constant map


def test_presets_and_overrides(midas_model, tmp_path):
    dyn = _export(_MidasLike(), tmp_path / "dyn.onnx", dynamic_hw=True)
    p = OnnxDepth(dyn, preset="depth_anything")
    assert p.input_size == (518, 518) and p.multiple_of == 14
    np.testing.assert_allclose(p.mean, MEAN)
    p = OnnxDepth(dyn, preset="dpt", input_size=(96, 64))
    assert p.input_size == (96, 64) and p.output == "inverse_depth"
    keep = OnnxDepth(dyn, preset="depth_anything", input_size=(70, 70), keep_aspect=True)
    w, h = keep._network_size(160, 90)  # lower bound: both sides >= 70, multiples of 14
    assert (w % 14, h % 14) == (0, 0) and h >= 70 and w >= 70 and abs(w / h - 16 / 9) < 0.2
    depth = keep.predict(np.full((90, 160, 3), 99, np.uint8))
    assert depth.shape == (90, 160)
    np.testing.assert_allclose(depth, _expected_depth(99), rtol=1e-4)
    assert set(PRESETS) == {"midas_small", "dpt", "depth_anything"}


def test_errors(midas_model, tmp_path):
    with pytest.raises(DepthModelError, match="does not exist"):
        OnnxDepth(tmp_path / "missing.onnx")
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"this is not a protobuf" * 10)
    with pytest.raises(DepthModelError, match="not a usable ONNX model"):
        OnnxDepth(garbage)
    two = _export(_TwoInputs(), tmp_path / "two.onnx",
                  inputs=(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8)))
    with pytest.raises(DepthModelError, match="one input"):
        OnnxDepth(two)
    gray = _export(_MidasLike(), tmp_path / "gray.onnx", shape=(1, 1, 16, 16))
    with pytest.raises(DepthModelError, match=r"\[batch, 3, height, width\]"):
        OnnxDepth(gray)
    with pytest.raises(DepthModelError, match="fixed at 64x64"):
        OnnxDepth(midas_model, input_size=(32, 32))
    dyn = _export(_MidasLike(), tmp_path / "dyn.onnx", dynamic_hw=True)
    with pytest.raises(DepthModelError, match="dynamic"):
        OnnxDepth(dyn)
    with pytest.raises(DepthModelError, match="midas_small"):
        OnnxDepth(midas_model, preset="midas_huge")
    with pytest.raises(DepthModelError, match="inverse_depth"):
        OnnxDepth(midas_model, output="disparity")
    with pytest.raises(DepthModelError, match=r"\[H, W, 3\]"):
        OnnxDepth(midas_model).predict(np.zeros((8, 8), np.uint8))
    with pytest.raises(DepthModelError, match="builtin"):
        make_depth_provider("sometimes")
    with pytest.raises(DepthModelError, match="does not exist"):
        make_depth_provider("missing_model.onnx")


def test_no_depth_and_spec(midas_model):
    assert make_depth_provider("none").predict(np.zeros((4, 4, 3), np.uint8)) is None
    assert isinstance(make_depth_provider("none"), NoDepth)
    p = make_depth_provider(f"midas_small:{midas_model}")
    assert p.output == "inverse_depth" and p.input_size == (64, 64)
    assert isinstance(make_depth_provider(str(midas_model)), OnnxDepth)


def _export_builtin(model_dir: Path):
    from models.depth import DepthNet, DepthNetConfig, onnx_parts

    torch.manual_seed(0)
    net = DepthNet(DepthNetConfig(widths=(8, 12, 16), input_size=(64, 32))).eval()
    (part,) = onnx_parts(net)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(part.module, part.example_inputs, str(model_dir / "depth.onnx"),
                          input_names=part.input_names, output_names=part.output_names,
                          dynamic_axes=part.dynamic_axes, dynamo=False, opset_version=17)
    manifest = {"format": 1, "models": {"depth": {"file": "depth.onnx", "sha256": "",
                                                  "inputs": part.input_names,
                                                  "outputs": part.output_names,
                                                  "meta": part.meta}}}
    (model_dir / "manifest.json").write_text(json.dumps(manifest))
    return net


def test_builtin_matches_torch(tmp_path):
    from models.depth import predict_depth

    net = _export_builtin(tmp_path)
    provider = BuiltinDepth(tmp_path, threads=1)
    assert provider.name == "builtin" and provider.space == "depth"
    frame = np.random.default_rng(0).integers(0, 255, (32, 64, 3), dtype=np.uint8)
    ref = predict_depth(frame[None], net)[0]
    np.testing.assert_allclose(provider.predict(frame), ref, rtol=2e-3)
    assert provider.predict(np.zeros((45, 70, 3), np.uint8)).shape == (45, 70)


def test_builtin_missing_manifest(tmp_path):
    from runtime.sessions import ModelsMissingError

    with pytest.raises(ModelsMissingError):
        BuiltinDepth(tmp_path)


def test_runtime_depth_imports_without_torch(midas_model):
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import numpy as np\n"
        "import runtime.depth as d, runtime.depth_consistency as c\n"
        f"p = d.OnnxDepth({str(midas_model)!r})\n"
        "print(p.predict(np.zeros((20, 30, 3), np.uint8)).shape)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, cwd=Path(__file__).resolve().parents[2])
    assert out.returncode == 0, out.stderr
    assert "(20, 30)" in out.stdout
