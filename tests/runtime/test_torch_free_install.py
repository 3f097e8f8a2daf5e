"""The product installs and runs without torch: a fresh virtual environment with only the
runtime dependencies, `datap-run` end to end on a generated clip's video.

Slowest test of the default run (a pip install, ~2 minutes), kept there on purpose: it is
the check that the package users install works.
"""

import json
import subprocess
import sys
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
OUTPUTS = ("poses_tum.txt", "cameras.json", "tracks.npz", "points.ply", "static.ply",
           "dynamic.ply", "summary.json", "preview.png")


def _run(args: list[str], **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, timeout=900, **kwargs)


@pytest.fixture(scope="module")
def runtime_venv(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("torch_free") / "venv"
    venv.create(root, with_pip=True)
    python = root / "bin" / "python"
    done = _run([str(python), "-m", "pip", "install", "-q", str(REPO)])
    assert done.returncode == 0, done.stderr[-3000:]
    return root


def test_torch_is_not_importable_there(runtime_venv):
    python = runtime_venv / "bin" / "python"
    probe = _run([str(python), "-c", "import torch"])
    assert probe.returncode != 0 and "No module named 'torch'" in probe.stderr
    imported = _run([str(python), "-c",
                     "import sys, runtime.pipeline, runtime.cli, sfm, synth; "
                     "print('torch' in sys.modules)"])
    assert imported.returncode == 0, imported.stderr[-2000:]
    assert imported.stdout.strip() == "False"


def test_datap_run_on_a_generated_video(runtime_venv, tmp_path):
    bin_dir = runtime_venv / "bin"
    clip = tmp_path / "clip"
    made = _run([str(bin_dir / "python"), "-m", "synth", str(clip), "--seed", "1000000006",
                 "--frames", "48", "--size", "320x240", "--tracks", "64"])
    assert made.returncode == 0, made.stderr[-2000:]
    out = tmp_path / "result"
    run = _run([str(bin_dir / "datap-run"), str(clip / "video.mp4"), "-o", str(out), "-q",
                "--threads", "2"], cwd=tmp_path)
    assert run.returncode in (0, 3), run.stdout[-2000:] + run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    for name in OUTPUTS:
        assert (out / name).is_file(), f"{name} missing; stdout: {run.stdout[-1000:]}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 48 and summary["image_size"] == [320, 240]
    assert summary["tracks"] > 300 and summary["depth"] == "builtin"


ONNX_PATH = """
import json, sys, numpy as np, synth
from runtime.sessions import OnnxTracker
from runtime.streaming import StreamOptions, track_stream
from runtime.segmentation import OnnxSegmenter
from runtime.depth import BuiltinDepth
clip = synth.generate_clip(1000000006, num_frames=12, image_size=(320, 240), num_tracks=16)
s = track_stream(iter(clip.frames), 12, OnnxTracker(threads=2),
                 options=StreamOptions(num_tracks=128))
d = BuiltinDepth(threads=2).predict(clip.frames[0])
p = OnnxSegmenter(threads=2).predict(s.tracks, s.visible, None, (320, 240), s.dynamic)
print(json.dumps(dict(tracks=int(s.tracks.shape[0]), depth_shape=list(d.shape),
                      depth_positive=bool(np.nanmin(d) > 0), probs=int(p.shape[0]),
                      torch="torch" in sys.modules)))
"""


def test_the_shipped_onnx_models_run_there(runtime_venv):
    """The DATAP tracker, the depth network and the segmentation head (the non-default
    tracker path) run from the installed package data."""
    done = _run([str(runtime_venv / "bin" / "python"), "-c", ONNX_PATH])
    assert done.returncode == 0, done.stderr[-3000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["tracks"] > 50 and got["probs"] == got["tracks"]
    assert got["depth_shape"] == [240, 320] and got["depth_positive"]
    assert not got["torch"]


def test_a_user_mistake_is_one_line_and_writes_nothing(runtime_venv, tmp_path):
    datap_run = runtime_venv / "bin" / "datap-run"
    bad = tmp_path / "not_a_video.mp4"
    bad.write_bytes(b"\x00" * 1000)
    run = _run([str(datap_run), str(bad), "-o", str(tmp_path / "out")])
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and run.stderr.startswith("datap-run: error:")
    assert not (tmp_path / "out").exists()


if sys.platform == "win32":  # venv layout differs; the product is tested on Linux here
    pytest.skip("POSIX venv layout", allow_module_level=True)
