import json

import numpy as np
import pytest

from sfm.cli import main
from sfm.synthetic import make_synthetic_clip
from sfm.tum import read_tum


@pytest.fixture(scope="module")
def npz(tmp_path_factory):
    clip = make_synthetic_clip(0, num_frames=16, num_tracks=200)
    d = tmp_path_factory.mktemp("cli")
    np.savez(d / "tracks.npz", tracks=clip.tracks, visible=clip.visible,
             dynamic=clip.dynamic.astype(np.float32), width=clip.width, height=clip.height)
    np.savez(d / "nosize.npz", tracks=clip.tracks, visible=clip.visible)
    return d, clip


def test_cli_writes_outputs(npz, tmp_path, capsys):
    d, clip = npz
    assert main([str(d / "tracks.npz"), "-o", str(tmp_path / "out"), "--fps", "10"]) == 0
    ts, poses = read_tum(tmp_path / "out" / "poses_tum.txt")
    cams = json.loads((tmp_path / "out" / "cameras.json").read_text())
    assert len(ts) == sum(cams["registered"]) == 16 and np.allclose(np.diff(ts), 0.1)
    assert cams["status"] == "ok" and cams["width"] == clip.width
    assert abs(cams["fx"] / clip.K[0, 0] - 1) < 1e-2
    assert (tmp_path / "out" / "options.json").exists()
    assert np.load(tmp_path / "out" / "points.npz")["points"].shape == (200, 3)
    assert "frames registered" in capsys.readouterr().out


def test_cli_with_size_and_intrinsics(npz, tmp_path):
    d, clip = npz
    K = clip.K
    intr = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    assert main([str(d / "nosize.npz"), "-o", str(tmp_path / "o"), "--size", "640x480",
                 "--intrinsics", intr]) == 0
    assert json.loads((tmp_path / "o" / "cameras.json").read_text())["focal_source"] == "given"


@pytest.mark.parametrize(("args", "message"), [
    (["nosize.npz"], "pass --size"),
    (["missing.npz"], "no such file"),
    (["tracks.npz", "--size", "10x10"], "outside the 10x10 image"),
    (["tracks.npz", "--intrinsics", "1,2"], "fx,fy,cx,cy"),
    (["tracks.npz", "--size", "big"], "WxH"),
])
def test_cli_errors_are_one_line(npz, tmp_path, capsys, args, message):
    d, _ = npz
    argv = [str(d / args[0]), "-o", str(tmp_path / "x"), *args[1:]]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith("error: ") and err.count("\n") == 1
