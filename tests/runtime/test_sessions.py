"""`runtime.sessions`: the shipped models and manifest, `OnnxTracker` against the torch
backend on the same weights, the numpy query sampler, and the runtime without torch."""

import json
import shutil
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from export.to_onnx import SourcedParts, export_models
from models.predictor import DEFAULT_CHECKPOINT, TorchBackend
from models.tracker import DatapTracker, TrackerConfig
from models.tracker_export import tracker_parts
from runtime.sessions import (
    ModelsMissingError,
    OnnxTracker,
    assets_dir,
    load_manifest,
    manifest_problems,
    sample_query_features,
)
from runtime.windows import track_video

pytest.importorskip("onnxruntime")

ROOT = Path(__file__).resolve().parents[2]
TINY = TrackerConfig(feature_dim=16, encoder_widths=(8, 12, 16), levels=2, radius=2,
                     hidden_dim=32, heads=2, layers=1, virtual_tracks=4, iterations=2,
                     window=4, window_stride=2)
SIZE = (64, 48)  # (W, H) model input of the tiny export


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """(torch model, folder of its export at SIZE)."""
    torch.manual_seed(0)
    model = DatapTracker(TINY).eval()
    out = tmp_path_factory.mktemp("tiny") / "assets"
    info = dict(path="tiny.pt", sha256="0" * 64, step=0, config=None)
    export_models([SourcedParts("tracker", Path("tiny.pt"),
                                tracker_parts(model, SIZE, clip_seed=None), info)], out)
    return model, out


def _clip():
    import synth

    clip = synth.generate_clip(synth.eval_seeds(1)[0], num_frames=9, image_size=(96, 72),
                               num_tracks=40)
    qf = clip.query_frame.astype(np.int64)
    queries = np.concatenate([qf[:, None].astype(np.float32),
                              clip.tracks[np.arange(qf.size), qf]], 1)
    return clip.frames, queries


@pytest.mark.parametrize("init", ["copy", "lk"])
def test_onnx_tracker_matches_torch_backend(tiny, init):
    model, folder = tiny
    frames, queries = _clip()
    onnx = OnnxTracker(folder, threads=1)
    assert (onnx.window, onnx.window_stride, onnx.window_init) == (4, 2, "lk")
    assert onnx.input_size == SIZE
    torch.set_num_threads(1)
    ref = track_video(frames, queries, TorchBackend(model, SIZE), init=init)
    got = track_video(frames, queries, onnx, init=init)
    diff = np.abs(got.tracks - ref.tracks).max(-1)  # [N, T] px
    if init == "copy":  # the networks alone: the 1e-2 px target, with a wide margin
        assert diff.max() < 1e-2
    else:
        # OpenCV's LK stops at 0.01 px steps and uses fixed-point weights, so it is
        # discontinuous in its start point: float rounding differences of the networks
        # (1e-5 px) can come out of a seeding step as ~1e-2 px (torch at 1 and at 2
        # threads differ the same way). Most positions still agree to 1e-4 px.
        assert np.median(diff) < 1e-4 and diff.max() < 0.1
    np.testing.assert_allclose(got.visibility, ref.visibility, atol=1e-3)
    np.testing.assert_allclose(got.dynamic, ref.dynamic, atol=1e-3)


def test_onnx_tracker_step_shapes_and_errors(tiny, tmp_path):
    _, folder = tiny
    onnx = OnnxTracker(folder)
    fmaps = onnx.encode(np.random.default_rng(0).random((3, 3, 48, 64), np.float32))
    assert fmaps.shape == (3, 16, 12, 16)
    with pytest.raises(ValueError, match="frames: expected"):
        onnx.encode(np.zeros((2, 3, 32, 64), np.float32))
    n = 5
    qxy = np.full((n, 2), 20.0, np.float32)
    c, v, d = onnx.step(fmaps, np.zeros((n, 16)), qxy, np.zeros(n, int),
                        np.repeat(qxy[None], 3, 0), np.ones((3, n)), np.full(n, 0.5))
    assert c.shape == (3, n, 2) and v.shape == (3, n) and d.shape == (n,)
    with pytest.raises(ModelsMissingError, match="manifest.json missing"):
        OnnxTracker(tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(folder, broken)
    with open(broken / "window_step.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(ModelsMissingError, match="sha256"):
        OnnxTracker(broken)
    assert manifest_problems(broken) == [
        f"window_step: {broken / 'window_step.onnx'} does not match its manifest sha256"]


def test_sample_query_features_matches_torch_and_closed_form():
    rng = np.random.default_rng(0)
    fmaps = rng.standard_normal((4, 6, 12, 16)).astype(np.float32)
    qt = rng.integers(0, 4, 200)
    qxy = rng.uniform(-8, 70, (200, 2)).astype(np.float32)  # some outside the map
    ref = DatapTracker(replace(TINY, feature_dim=6)).query_features(
        torch.from_numpy(fmaps)[None], torch.from_numpy(qt)[None], torch.from_numpy(qxy)[None])
    np.testing.assert_allclose(sample_query_features(fmaps, qt, qxy, 4), ref[0].numpy(),
                               atol=1e-6)
    # a linear ramp is reproduced exactly between pixel centres: f = 2 x_feat + 3 y_feat
    yy, xx = np.mgrid[0:12, 0:16].astype(np.float32)
    ramp = (2 * xx + 3 * yy)[None, None]  # [1, 1, 12, 16]
    xy_img = np.array([[1.5, 1.5], [10.0, 7.25], [61.5, 45.5]], np.float32)  # inside
    x_feat = (xy_img - 1.5) / 4
    np.testing.assert_allclose(sample_query_features(ramp, np.zeros(3, int), xy_img, 4)[:, 0],
                               2 * x_feat[:, 0] + 3 * x_feat[:, 1], atol=1e-5)
    with pytest.raises(ValueError, match="query_t"):
        sample_query_features(fmaps, np.array([4]), qxy[:1], 4)


def test_shipped_assets_match_manifest_and_checkpoint():
    folder = assets_dir()
    manifest = load_manifest()
    assert manifest_problems() == []
    assert {"encoder", "window_step"} <= set(manifest["models"])
    for entry in manifest["models"].values():
        assert (folder / entry["file"]).stat().st_size < 20e6
    from export.manifest import sha256_file

    assert manifest["checkpoint"]["sha256"] == sha256_file(DEFAULT_CHECKPOINT), (
        "runtime/assets was exported from another checkpoint: run "
        "`python -m export.to_onnx models/checkpoints/datap_tracker.pt`")
    meta = manifest["models"]["window_step"]["meta"]
    cfg = manifest["checkpoint"]["config"]
    assert (meta["window"], meta["window_stride"], meta["window_init"]) == (
        cfg["window"], cfg["window_stride"], cfg["window_init"])
    assert manifest["models"]["encoder"]["meta"]["input_size"] == [256, 192]
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert 'runtime = ["assets/*"]' in pyproject


def test_runtime_runs_without_torch(tiny):
    """runtime.sessions and runtime.windows import, and the tracker runs, with torch blocked."""
    _, folder = tiny
    code = textwrap.dedent(f"""
        import sys
        sys.modules["torch"] = None  # any `import torch` now raises ImportError
        import numpy as np
        import runtime.sessions, runtime.windows
        from runtime.sessions import OnnxTracker
        from runtime.windows import track_video
        frames = np.random.default_rng(0).integers(0, 255, (6, 48, 64, 3), dtype=np.uint8)
        res = track_video(frames, np.array([[0, 10.0, 10.0], [3, 30.0, 20.0]]),
                          OnnxTracker({str(folder)!r}, threads=1))
        assert res.tracks.shape == (2, 6, 2) and np.isfinite(res.tracks).all()
        loaded = [m for m, mod in sys.modules.items() if mod is not None]
        assert not [m for m in loaded if m.split(".")[0] == "torch"]
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


@pytest.fixture(scope="module")
def reference_clip():
    """(clip, queries [N, 3]) of the committed checkpoint's reference clip."""
    import synth
    from models.release import REFERENCE_CLIP

    opts = dict(REFERENCE_CLIP)
    clip = synth.generate_clip(opts.pop("seed"), **opts)
    qf = clip.query_frame.astype(np.int64)
    queries = np.concatenate([qf[:, None].astype(np.float32),
                              clip.tracks[np.arange(qf.size), qf]], 1)
    return clip, queries


def test_shipped_tracker_reproduces_reference_scores(reference_clip):
    """The shipped ONNX tracker scores what the committed checkpoint's torch run scored."""
    from models.evaluate import clip_scores
    from models.release import expected_path

    clip, queries = reference_clip
    res = track_video(clip.frames, queries, OnnxTracker(threads=1))
    scores = clip_scores(res, clip.tracks, clip.visible, clip.dynamic,
                         clip.query_frame.astype(np.int64), clip.image_size)
    expected = json.loads(expected_path(DEFAULT_CHECKPOINT).read_text())["scores"]
    for key in ("delta_avg", "oa", "aj"):
        assert abs(scores[key] - expected[key]) <= 0.01, key
    assert abs(float(np.abs(res.tracks).mean()) - expected["mean_abs_track_px"]) < 0.05


def test_shipped_tracker_matches_torch_without_lk(reference_clip):
    """With copy initialisation (no LK in the loop) the whole clip agrees to 1e-2 px."""
    from models.predictor import load_tracker

    clip, queries = reference_clip
    torch.set_num_threads(1)
    ref = track_video(clip.frames, queries, TorchBackend(load_tracker(), clip.image_size),
                      init="copy")
    got = track_video(clip.frames, queries, OnnxTracker(threads=1), init="copy")
    assert np.abs(got.tracks - ref.tracks).max() < 1e-2
    assert np.abs(got.visibility - ref.visibility).max() < 1e-3
    assert np.abs(got.dynamic - ref.dynamic).max() < 1e-3
