"""`python -m export.to_onnx`: a tiny tracker exported through the CLI, its manifest and
parity checks, and the failures that must leave no output behind."""

import json
import logging

import numpy as np
import pytest
import torch

from export import parity, to_onnx
from export.manifest import sha256_file
from export.parity import ParityResult, compare_outputs, max_abs_diff
from export.parts import OnnxPart
from models.predictor import save_tracker
from models.tracker import DatapTracker, TrackerConfig

pytest.importorskip("onnxruntime")

TINY = TrackerConfig(feature_dim=16, encoder_widths=(8, 12, 16), levels=2, radius=2,
                     hidden_dim=32, heads=2, layers=1, virtual_tracks=4, iterations=2,
                     window=4, window_stride=2)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_tracker(DatapTracker(TINY), path, step=123)
    return path


@pytest.fixture(scope="module")
def exported(tiny_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "assets"
    assert to_onnx.main([str(tiny_checkpoint), "-o", str(out)]) == 0
    return out


def test_manifest_contents(exported, tiny_checkpoint):
    manifest = json.loads((exported / "manifest.json").read_text())
    assert manifest["format"] == 1 and manifest["created"].endswith("+00:00")
    ckpt = manifest["checkpoint"]
    assert ckpt["sha256"] == sha256_file(tiny_checkpoint) and ckpt["step"] == 123
    assert ckpt["config"]["window"] == 4 and ckpt["config"]["feature_dim"] == 16
    # the tracker's two parts, plus depth / segmentation when their checkpoints are committed
    assert {"encoder", "window_step"} <= set(manifest["models"])
    assert set(manifest["models"]) <= {"encoder", "window_step", "depth", "segmentation"}
    for name, entry in manifest["models"].items():
        assert entry["file"] == f"{name}.onnx"
        assert entry["sha256"] == sha256_file(exported / entry["file"])
        assert entry["meta"]["opset"] == 17
        if name in ("encoder", "window_step"):  # the tiny tracker's own checkpoint
            assert entry["meta"]["input_size"] == [256, 192]
            assert "step123" in entry["version"]
    enc, step = manifest["models"]["encoder"], manifest["models"]["window_step"]
    assert enc["inputs"] == [dict(name="frames", dtype="float32", shape=["T", 3, 192, 256])]
    assert enc["outputs"][0]["shape"] == ["T", 16, 48, 64]
    assert enc["meta"]["normalisation"] == "rgb_0_1" and enc["meta"]["stride"] == 4
    meta = step["meta"]
    assert (meta["window"], meta["window_stride"], meta["iterations"]) == (4, 2, 2)
    assert meta["window_init"] == "lk" and meta["feature_dim"] == 16
    shapes = {i["name"]: i["shape"] for i in step["inputs"] + step["outputs"]}
    assert shapes["coords"] == ["S", "N", 2] and shapes["query_t"] == ["N"]
    assert shapes["coords_out"] == ["S", "N", 2] and shapes["dyn_logit"] == ["N"]
    assert step["dynamic_axes"]["coords"] == {"0": "S", "1": "N"}


def test_parity_ran_on_random_and_generated_inputs(exported):
    checks = json.loads((exported / "manifest.json").read_text())["parity"]
    step_cases = {c["case"] for c in checks["window_step"]}
    assert step_cases == {"example", "parity[0]", "parity[1]", "parity[2]"}  # [2]: the clip
    assert {c["compared"] for c in checks["window_step"] if c["output"] == "vis_logit"} == {
        "sigmoid"}
    for c in checks["window_step"] + checks["encoder"]:
        assert 0 <= c["max_diff"] <= c["tolerance"]
    assert max(c["max_diff"] for c in checks["window_step"]
               if c["output"] == "coords_out") <= 1e-2


def test_broken_reference_fails_and_writes_nothing(tiny_checkpoint, tmp_path, monkeypatch,
                                                   capsys):
    real = parity.torch_reference

    def shifted(part, inputs):
        out = real(part, inputs)
        return [o + 0.05 for o in out] if part.name == "window_step" else out

    monkeypatch.setattr(parity, "torch_reference", shifted)
    out = tmp_path / "assets"
    assert to_onnx.main([str(tiny_checkpoint), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "window_step / example / coords_out" in err and "FAIL" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []  # no staging folder left


class _TracedDifferently(torch.nn.Module):
    """Exports x * 2 (the traced branch) but computes x * 2 + 0.1 in eager mode."""

    def forward(self, x):
        return x * 2 if torch.jit.is_tracing() else x * 2 + 0.1


def test_broken_part_keeps_previous_output(tiny_checkpoint, tmp_path, monkeypatch, capsys):
    out = tmp_path / "assets"
    out.mkdir()
    (out / "manifest.json").write_text("previous")
    broken = OnnxPart(name="broken", module=_TracedDifferently(),
                      example_inputs=(torch.rand(3, 5),), input_names=["x"],
                      output_names=["y"], dynamic_axes={"x": {0: "N"}, "y": {0: "N"}},
                      tolerance={"y": 1e-3}, parity_inputs=[(torch.rand(7, 5),)])
    info = dict(path="tiny.pt", sha256="0" * 64, step=1, config=None)
    monkeypatch.setattr(to_onnx, "collect_parts", lambda *a: [
        to_onnx.SourcedParts("tracker", tiny_checkpoint, [broken], info)])
    assert to_onnx.main([str(tiny_checkpoint), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "broken / example / y: max |diff| 0.1" in err and "broken / parity[0] / y" in err
    assert (out / "manifest.json").read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["assets"]


def test_missing_checkpoints_are_user_errors(tiny_checkpoint, tmp_path, capsys):
    assert to_onnx.main([str(tmp_path / "nope.pt"), "-o", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert to_onnx.main([str(tiny_checkpoint), "-o", str(tmp_path / "o"),
                         "--depth", str(tmp_path / "depth.pt")]) == 2
    assert "depth checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_optional_parts_skip_missing_modules(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(to_onnx.importlib.util, "find_spec", lambda name: None)
    with caplog.at_level(logging.WARNING):
        assert to_onnx.optional_parts("depth", tmp_path / "depth.pt") is None
    assert "models.depth does not exist yet" in caplog.text


def test_compare_outputs_logits_as_probabilities():
    part = OnnxPart(name="p", module=None, example_inputs=(), input_names=[],
                    output_names=["xy", "vis_logit"], tolerance={"xy": 1e-2, "vis_logit": 1e-3})
    ref = [np.zeros((2, 2)), np.array([20.0, 0.0])]
    # far-saturated logits differ a lot but their probabilities do not
    res = compare_outputs(part, "c", [np.full((2, 2), 5e-3), np.array([25.0, 1e-3])], ref)
    assert [r.compared for r in res] == ["raw", "sigmoid"] and all(r.ok for r in res)
    res = compare_outputs(part, "c", [np.full((2, 2), 0.02), np.array([20.0, 0.01])], ref)
    assert [r.ok for r in res] == [False, False]
    assert res[1].max_diff == pytest.approx(0.0025, rel=1e-2)  # sigmoid'(0) * 0.01
    part.meta["output_kinds"] = {"vis_logit": "raw"}
    assert compare_outputs(part, "c", ref, ref)[1].compared == "raw"


def test_max_abs_diff_nan_and_shape():
    assert max_abs_diff(np.array([1.0, np.nan]), np.array([1.5, np.nan])) == 0.5
    assert max_abs_diff(np.array([np.nan]), np.array([1.0])) == np.inf
    assert max_abs_diff(np.zeros(3), np.zeros(4)) == np.inf
    assert not ParityResult("p", "c", "o", np.inf, 1.0, "raw").ok


def test_skip_parity_exports_unchecked(tmp_path):
    """--skip-parity writes even a part that would fail the check, and says so."""
    part = OnnxPart(name="broken", module=_TracedDifferently(),
                    example_inputs=(torch.rand(3, 5),), input_names=["x"], output_names=["y"],
                    dynamic_axes={"x": {0: "N"}, "y": {0: "N"}})
    info = dict(path="x.pt", sha256="1" * 64, step=None, config=None)
    manifest = to_onnx.export_models([to_onnx.SourcedParts("tracker", tmp_path, [part], info)],
                                     tmp_path / "out", skip_parity=True)
    assert manifest["parity"] is None
    entry = manifest["models"]["broken"]
    assert entry["inputs"] == [dict(name="x", dtype="float32", shape=["N", 5])]
    assert entry["version"] == "broken-stepna-111111111111"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["broken.onnx",
                                                                     "manifest.json"]


@pytest.mark.slow
def test_reexport_reproduces_shipped_assets(tmp_path):
    """Exporting the committed checkpoint again gives the shipped ONNX files byte for byte."""
    from models.predictor import DEFAULT_CHECKPOINT
    from runtime.sessions import assets_dir, load_manifest

    assert to_onnx.main([str(DEFAULT_CHECKPOINT), "-o", str(tmp_path / "a")]) == 0
    new, shipped = load_manifest(tmp_path / "a"), load_manifest(assets_dir())
    for name in ("encoder", "window_step"):
        assert new["models"][name]["sha256"] == shipped["models"][name]["sha256"], name
