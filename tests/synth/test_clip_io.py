import json
import subprocess
import sys

import cv2
import numpy as np

import synth


def test_write_then_read_round_trips(tmp_path, small_clip):
    synth.write_clip(small_clip, tmp_path / "clip")
    back = synth.read_clip(tmp_path / "clip")
    np.testing.assert_array_equal(back.frames, small_clip.frames)  # PNG is lossless
    np.testing.assert_array_equal(back.masks, small_clip.masks)
    np.testing.assert_array_equal(back.depth, small_clip.depth)
    np.testing.assert_array_equal(back.tracks, small_clip.tracks)
    np.testing.assert_array_equal(back.visible, small_clip.visible)
    np.testing.assert_array_equal(back.dynamic, small_clip.dynamic)
    np.testing.assert_allclose(back.world_from_cam, small_clip.world_from_cam, atol=1e-8)
    np.testing.assert_allclose(back.K, small_clip.K)
    assert back.meta["seed"] == small_clip.meta["seed"]


def test_cli_writes_every_file(tmp_path):
    out = tmp_path / "clip"
    cmd = [sys.executable, "-m", "synth", str(out), "--seed", "1000000002", "--frames", "5",
           "--size", "80x64", "--tracks", "40"]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    assert "5 frames 80x64" in done.stdout
    for name in ("video.mp4", "gt_poses_tum.txt", "intrinsics.json", "depth.npz", "tracks.npz",
                 "scene.json"):
        assert (out / name).is_file(), name
    assert len(list((out / "frames").glob("*.png"))) == 5
    assert len(list((out / "masks").glob("*.png"))) == 5
    intr = json.loads((out / "intrinsics.json").read_text())
    assert (intr["width"], intr["height"]) == (80, 64)
    video = cv2.VideoCapture(str(out / "video.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 5
    tracks = np.load(out / "tracks.npz")
    assert tracks["tracks"].shape == (40, 5, 2)
    assert len(np.loadtxt(out / "gt_poses_tum.txt")) == 5
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left


def test_cli_refuses_bad_input_without_traceback(tmp_path):
    (tmp_path / "taken").mkdir()
    (tmp_path / "afile").write_text("x")
    for args in (["--seed", "1", str(tmp_path / "taken")],
                 ["--seed", "1", str(tmp_path / "afile" / "out")],
                 ["--seed", "1", "--size", "big", str(tmp_path / "x")],
                 ["--seed", "1", "--frames", "1", str(tmp_path / "y")]):
        done = subprocess.run([sys.executable, "-m", "synth", *args], capture_output=True,
                              text=True)
        assert done.returncode != 0
        assert "Traceback" not in done.stderr
        assert "error" in done.stderr
