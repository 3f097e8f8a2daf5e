"""`python -m runtime.fuse`: re-fusion of a saved run with other settings."""

import json

import numpy as np
import pytest

import synth
from runtime.fuse import main
from runtime.fusion import read_ply
from runtime.results import Result


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory):
    clip = synth.generate_clip(1_000_000_010, num_frames=6, image_size=(96, 72),
                               num_tracks=300, difficulty="many_movers", photometric=False)
    T, N = clip.num_frames, clip.tracks.shape[0]
    rel = clip.depth * np.linspace(0.5, 1.5, T)[:, None, None] + 0.2
    result = Result(image_size=clip.image_size, fps=24.0, world_from_cam=clip.world_from_cam,
                    registered=np.ones(T, bool), intrinsics=tuple(clip.K[[0, 1, 0, 1],
                                                                         [0, 1, 2, 2]]),
                    status="ok", message="", tracks=clip.tracks, visible=clip.visible,
                    dynamic=clip.dynamic.astype(np.float32), is_dynamic=clip.dynamic,
                    query_frame=np.zeros(N, np.int64), points=np.zeros((1, 3)),
                    colors=np.zeros((1, 3)), frame_index=np.full(1, -1, np.int32),
                    sfm_points=np.where(~clip.dynamic[:, None], clip.points_world[:, 0], np.nan),
                    work_frames=clip.frames, work_K=clip.K, depth_maps=rel,
                    aligned_depth=clip.depth)
    out = tmp_path_factory.mktemp("run") / "clip_datap"
    result.save(out, save_depth=True)
    return out


def test_refuse_rewrites_the_clouds(saved_run, capsys):
    assert len(read_ply(saved_run / "points.ply")["positions"]) == 1  # the saved placeholder
    assert main([str(saved_run), "-q"]) == 0
    points = read_ply(saved_run / "points.ply")
    static = read_ply(saved_run / "static.ply")
    dynamic = read_ply(saved_run / "dynamic.ply")
    assert len(static["positions"]) > 500 and "frame_index" not in static
    assert len(dynamic["positions"]) > 0 and (dynamic["frame_index"] >= 0).all()
    assert len(points["positions"]) == len(static["positions"]) + len(dynamic["positions"])
    assert not list(saved_run.glob(".*tmp*"))  # no temporary files left behind
    summary = json.loads((saved_run / "summary.json").read_text())
    assert summary["points"] == len(points["positions"])
    # Other settings give another cloud: coarser voxels, no dynamic points.
    assert main([str(saved_run), "-q", "--voxel-frac", "0.02", "--no-dynamic"]) == 0
    coarse = read_ply(saved_run / "points.ply")
    assert len(coarse["positions"]) != len(static["positions"])
    assert (coarse["frame_index"] == -1).all()
    assert len(read_ply(saved_run / "dynamic.ply")["positions"]) == 0
    # every voxel seen by one frame is enough: more points than with two
    assert main([str(saved_run), "-q", "--no-dynamic", "--min-views", "1"]) == 0
    one_view = read_ply(saved_run / "points.ply")
    assert main([str(saved_run), "-q", "--no-dynamic", "--min-views", "2"]) == 0
    assert len(one_view["positions"]) > len(read_ply(saved_run / "points.ply")["positions"])
    # the multi-view depth check off keeps at least as many points; a stricter one fewer
    assert main([str(saved_run), "-q", "--no-dynamic", "--consistency-tol", "0"]) == 0
    unchecked = len(read_ply(saved_run / "points.ply")["positions"])
    assert main([str(saved_run), "-q", "--no-dynamic", "--consistency-tol", "0.001",
                 "--consistency-views", "3"]) == 0
    strict = len(read_ply(saved_run / "points.ply")["positions"])
    assert strict < unchecked
    # the sweep's matches kept to the matched pixels; a bad value is one clear line
    assert main([str(saved_run), "-q", "--no-dynamic", "--propagate-sigma", "0"]) == 0
    assert main([str(saved_run), "-q", "--propagate-sigma", "-1"]) == 2
    assert "propagate_sigma" in capsys.readouterr().err
    # and the TSDF is still there
    assert main([str(saved_run), "-q", "--no-dynamic", "--static-method", "tsdf",
                 "--no-photometric"]) == 0


def test_clear_errors(tmp_path, capsys):
    assert main([str(tmp_path / "nope")]) == 2
    assert "no such output folder" in capsys.readouterr().err
    assert main([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "run datap-run with --save-depth" in err and "Traceback" not in err
    assert main([str(tmp_path), "--voxel-frac", "-1"]) == 2
    assert "voxel_frac" in capsys.readouterr().err
    assert main([str(tmp_path), "--consistency-views", "99"]) == 2
    assert "min_agreeing" in capsys.readouterr().err
