import json
import subprocess
import sys

import cv2
import numpy as np

from runtime.cli import main


def test_demo_runs_what_exists_and_says_what_does_not(tmp_path, capsys):
    out_dir = tmp_path / "demo"
    assert main(["--demo", "-o", str(out_dir)]) == 0
    out = capsys.readouterr().out
    assert "demo clip: 48 frames 384x288" in out
    assert "not there yet" in out  # says plainly what is missing
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["registered"] == 48 and summary["status"] == "ok"
    assert abs(summary["focal_px"] / summary["true_focal_px"] - 1) < 0.02
    assert len(np.loadtxt(out_dir / "poses_tum.txt")) == 48
    assert cv2.imread(str(out_dir / "preview.png")).shape[:2] == (288, 384 + 288)
    assert (out_dir / "clip" / "video.mp4").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left


def test_user_mistakes_give_one_line_and_exit_2(tmp_path):
    for args in ([], [str(tmp_path / "missing.mp4")]):
        done = subprocess.run([sys.executable, "-m", "runtime.cli", *args], capture_output=True,
                              text=True)
        assert done.returncode == 2
        assert "Traceback" not in done.stderr
        assert done.stderr.startswith("datap-run: error:")
