"""`datap-run`: the demo end to end on the shipped ONNX models, and one-line user errors."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from runtime.cli import EXIT_USER_ERROR, build_parser, main


def test_demo_runs_the_whole_pipeline(tmp_path, capsys):
    out_dir = tmp_path / "demo"
    code = main(["--demo", "-o", str(out_dir), "-q", "--threads", "1"])
    printed = capsys.readouterr()
    assert code == 0, printed.err
    assert "demo clip: 48 frames 320x240" in printed.out
    summary = json.loads((out_dir / "summary.json").read_text())
    assert summary["frames"] == 48 and summary["depth"] == "builtin"
    assert summary["segmentation"] == "epipolar"  # the default with the default LK tracker
    assert set(summary["time_s"]) == {"track", "segment", "sfm", "fuse"}
    assert summary["registered"] >= 40 and summary["tracks"] > 300  # 48/48 when measured
    poses = np.loadtxt(out_dir / "poses_tum.txt", ndmin=2)
    assert len(poses) == summary["registered"]
    assert cv2.imread(str(out_dir / "preview.png")).shape[:2] == (240, 320 + 240)
    assert summary["points"] > 1000  # the fused cloud
    truth = json.loads((out_dir / "ground_truth_comparison.json").read_text())
    assert truth["true_focal_px"] > 0
    assert (out_dir / "clip" / "video.mp4").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left


@pytest.mark.parametrize("args, message", [
    ([], "give a video"),
    (["missing.mp4"], "no such file"),
    (["--demo", "--tracks", "3"], "--tracks"),
    (["--demo", "--intrinsics", "1,2"], "--intrinsics"),
    (["--demo", "--depth-model", "nowhere.onnx"], "no such file"),
    (["--demo", "--max-static-frames", "-1"], "--max-static-frames"),
    (["--demo", "-o", "afile"], "exists and is not a folder"),
    (["frames", "-o", "afile/out"], "afile is not a folder"),
])
def test_user_mistakes_give_one_line_and_exit_2(tmp_path, args, message):
    (tmp_path / "afile").write_text("a file where the output folder should go")
    (tmp_path / "frames").mkdir()  # never read: the output is checked before any work
    done = subprocess.run([sys.executable, "-m", "runtime.cli", *args], capture_output=True,
                          text=True, cwd=tmp_path)
    assert done.returncode == EXIT_USER_ERROR
    assert "Traceback" not in done.stderr
    assert done.stderr.startswith("datap-run: error:") and message in done.stderr
    assert done.stderr.count("\n") == 1


def test_options_reach_the_pipeline():
    args = build_parser().parse_args(["clip.mp4", "--tracker", "lk", "--segmentation",
                                      "epipolar", "--save-depth", "--resize", "640"])
    assert (args.tracker, args.segmentation, args.save_depth, args.resize) == (
        "lk", "epipolar", True, 640)


def test_fusion_flags_reach_the_pipeline_options(monkeypatch):
    import runtime.cli as cli

    seen = []
    monkeypatch.setattr(cli, "_run_demo", lambda args, options: seen.append(options) or 0)
    assert cli.main(["--demo", "--max-static-frames", "300", "--fast-fusion"]) == 0
    assert seen[0].fusion.max_static_frames == 300 and seen[0].fusion.photometric is None
    assert cli.main(["--demo"]) == 0
    assert seen[1].fusion.max_static_frames == 0 and seen[1].fusion.photometric is not None
    assert seen[1].relabel is not None
    assert cli.main(["--demo", "--keep-labels"]) == 0 and seen[2].relabel is None
    assert seen[1].feature_tracks.min_short_fraction > 0  # auto
    assert cli.main(["--demo", "--feature-tracks", "always"]) == 0
    assert seen[3].feature_tracks.min_short_fraction == 0
    assert cli.main(["--demo", "--feature-tracks", "off"]) == 0 and seen[4].feature_tracks is None
