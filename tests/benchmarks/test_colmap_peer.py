"""Tests for benchmarks.colmap_peer: poses out of a Reconstruction, failure rows, the CLI."""

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from benchmarks.colmap_peer import (
    ColmapOptions,
    main,
    registered_poses,
    run_clip,
)
from sfm.tum import read_tum, write_tum


def _reconstruction(poses: dict[str, np.ndarray | None]) -> pycolmap.Reconstruction:
    """A Reconstruction with one camera and an image per name; cam_from_world [3, 4] or None."""
    reconstruction = pycolmap.Reconstruction()
    reconstruction.add_camera_with_trivial_rig(
        pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 100.0, 64, 48)
    )
    for image_id, (name, cam_from_world) in enumerate(poses.items(), start=1):
        image = pycolmap.Image(name=name, camera_id=1, image_id=image_id)
        if cam_from_world is None:
            reconstruction.add_image_with_trivial_frame(image)
        else:
            rotation = pycolmap.Rotation3d(cam_from_world[:, :3])
            rigid = pycolmap.Rigid3d(rotation, cam_from_world[:, 3])
            reconstruction.add_image_with_trivial_frame(image, rigid)
    return reconstruction


def test_registered_poses_inverts_and_orders_by_frame(tmp_path):
    rotations = Rotation.from_rotvec([[0.1, 0.2, 0.3], [0.0, -0.5, 0.1]]).as_matrix()
    cam_from_world = [np.hstack([r, [[1.0], [-2.0], [0.5 * i]]]) for i, r in enumerate(rotations)]
    reconstruction = _reconstruction(
        {
            "000003.png": cam_from_world[0],
            "000001.png": cam_from_world[1],
            "000002.png": None,  # not registered
            "other.png": cam_from_world[0],  # not a frame of the clip
        }
    )
    names = [f"{i:06d}.png" for i in range(5)]
    indices, world_from_cam = registered_poses(reconstruction, names)
    np.testing.assert_array_equal(indices, [1, 3])
    for pose, expected in zip(world_from_cam, [cam_from_world[1], cam_from_world[0]], strict=True):
        np.testing.assert_allclose(pose[:3, :3], expected[:, :3].T, atol=1e-12)
        # the camera centre is -R^T t
        np.testing.assert_allclose(pose[:3, 3], -expected[:, :3].T @ expected[:, 3], atol=1e-12)
        np.testing.assert_allclose(pose[3], [0, 0, 0, 1])
    # through a TUM file and back, at frame / fps
    write_tum(tmp_path / "est.txt", indices / 10.0, world_from_cam)
    t, back = read_tum(tmp_path / "est.txt")
    np.testing.assert_allclose(t, [0.1, 0.3])
    np.testing.assert_allclose(back, world_from_cam, atol=1e-8)


def test_registered_poses_of_empty_reconstruction():
    indices, poses = registered_poses(pycolmap.Reconstruction(), ["a.png"])
    assert indices.shape == (0,) and poses.shape == (0, 4, 4)


def _blank_clip(root, num_frames=4):
    """A clip of featureless grey frames with a GT trajectory: COLMAP registers nothing."""
    (root / "frames").mkdir(parents=True)
    for i in range(num_frames):
        cv2.imwrite(str(root / "frames" / f"{i:06d}.png"), np.full((48, 64), 128, np.uint8))
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    poses[:, 0, 3] = np.arange(num_frames)
    write_tum(root / "gt_poses_tum.txt", np.arange(num_frames) / 10.0, poses)
    return root


def test_nothing_registered_is_a_failed_row(tmp_path):
    clip = _blank_clip(tmp_path / "blank")
    results = run_clip(clip, tmp_path / "work", fps=10.0, options=ColmapOptions(num_threads=1))
    assert [r.mapper for r in results] == ["incremental", "global"]
    for result in results:
        assert result.failed and result.num_registered == 0
        assert result.metrics is not None and result.metrics.num_frames == 4
        assert np.isnan(result.metrics.ate)
        assert result.total_s == pytest.approx(result.extract_s + result.match_s + result.mapping_s)
        row = result.to_dict()
        assert row["failed"] is True and row["registered_fraction"] == 0.0
    assert (tmp_path / "work" / "incremental_poses_tum.txt").read_text() == ""


def test_options_and_mapper_are_checked():
    with pytest.raises(ValueError, match="sequential"):
        ColmapOptions(matcher="vocab_tree")
    with pytest.raises(ValueError, match="incremental"):
        run_clip("unused", "unused", mappers=["hierarchical"])


def test_cli_errors_without_traceback(tmp_path, capsys):
    assert main([str(tmp_path / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "clip" / "frames").mkdir(parents=True)
    assert main([str(tmp_path / "clip")]) == 2
    assert "no .png" in capsys.readouterr().err
    cv2.imwrite(str(tmp_path / "clip" / "frames" / "000000.png"), np.zeros((8, 8), np.uint8))
    assert main([str(tmp_path / "clip")]) == 2
    assert "--fps" in capsys.readouterr().err


def test_cli_writes_table_and_json(tmp_path, capsys):
    clip = _blank_clip(tmp_path / "blank")
    out = tmp_path / "out.json"
    argv = [str(clip), "--fps", "10", "--threads", "1", "--work-dir", str(tmp_path / "w")]
    assert main([*argv, "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| blank | incremental | 0/4" in table and "| blank | global      | 0/4" in table
    payload = json.loads(out.read_text())
    assert [r["mapper"] for r in payload["results"]] == ["incremental", "global"]
    assert payload["results"][0]["ate"] is None and payload["options"]["matcher"] == "sequential"


@pytest.mark.slow
def test_recovers_a_generated_static_clip(tmp_path):
    """End to end on a small `synth` clip (about 15 s on two cores)."""
    pytest.importorskip("synth")
    clip = tmp_path / "clip"
    subprocess.run(
        [sys.executable, "-m", "synth", str(clip), "--seed", "7", "--frames", "24",
         "--size", "192x144", "--difficulty", "static", "--trajectory", "sideways",
         "--tracks", "16", "--no-video"],
        check=True, capture_output=True,
    )  # fmt: skip
    results = run_clip(clip, tmp_path / "work")
    for result in results:
        assert not result.failed, result.mapper
        assert result.num_registered == 24
        assert result.metrics.ate < 0.02 * result.gt_extent, result.mapper
        assert result.metrics.rpe_rot_deg < 0.5, result.mapper
    shutil.rmtree(tmp_path / "work")
