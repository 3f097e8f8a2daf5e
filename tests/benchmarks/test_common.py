"""Tests for benchmarks.common: clip folders, tables and strict JSON."""

import json
import math
from pathlib import Path

import pytest

from benchmarks.common import (
    BenchmarkError,
    clip_fps,
    find_frames_dir,
    format_table,
    jsonable,
    list_frames,
    write_json,
)


def _touch(folder: Path, *names: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        (folder / name).write_bytes(b"")


def test_find_frames_dir_prefers_frames_then_image_l(tmp_path):
    _touch(tmp_path / "image_l", "000000.png")
    assert find_frames_dir(tmp_path) == tmp_path / "image_l"
    _touch(tmp_path / "frames", "000000.png")
    assert find_frames_dir(tmp_path) == tmp_path / "frames"
    assert find_frames_dir(tmp_path, "image_l") == tmp_path / "image_l"


def test_find_frames_dir_errors(tmp_path):
    with pytest.raises(BenchmarkError, match="does not exist"):
        find_frames_dir(tmp_path / "missing")
    with pytest.raises(BenchmarkError, match="frames, image_l"):
        find_frames_dir(tmp_path)
    with pytest.raises(BenchmarkError, match="rgb"):
        find_frames_dir(tmp_path, "rgb")


def test_list_frames_sorted_images_only(tmp_path):
    _touch(tmp_path, "000002.jpg", "000000.png", "000001.PNG", "notes.txt")
    assert list_frames(tmp_path) == ["000000.png", "000001.PNG", "000002.jpg"]
    _touch(tmp_path / "empty")
    with pytest.raises(BenchmarkError, match="no .png"):
        list_frames(tmp_path / "empty")


def test_clip_fps(tmp_path):
    with pytest.raises(BenchmarkError, match="--fps"):
        clip_fps(tmp_path)
    assert clip_fps(tmp_path, 10) == 10.0
    (tmp_path / "intrinsics.json").write_text(json.dumps({"fx": 1.0, "fps": 24}))
    assert clip_fps(tmp_path, 10) == 24.0


def test_format_table():
    rows = [{"name": "a", "x": 1.23456, "ok": True}, {"name": "long", "x": math.nan}]
    table = format_table(rows, [("name", "clip", ""), ("x", "x", ".2f"), ("ok", "ok", "")])
    assert table.splitlines() == [
        "| clip | x    | ok   |",
        "|------|------|------|",
        "| a    | 1.23 | True |",
        "| long | -    | -    |",
    ]


def test_json_is_strict(tmp_path):
    payload = {"a": math.nan, "b": (1.0, math.inf), "c": tmp_path, 3: [{"d": 2}]}
    assert jsonable(payload) == {"a": None, "b": [1.0, None], "c": str(tmp_path), "3": [{"d": 2}]}
    write_json(tmp_path / "sub" / "out.json", payload)
    assert json.loads((tmp_path / "sub" / "out.json").read_text())["a"] is None


def test_run_info_names_the_machine_and_the_numerical_packages():
    from benchmarks.common import NUMERIC_PACKAGES, package_versions, run_info

    info = run_info({"model": "x1"})
    assert info["cpu"] and info["cpu_count"] >= 1 and info["blas"]
    assert set(NUMERIC_PACKAGES) <= set(info["versions"]) and info["versions"]["model"] == "x1"
    import numpy

    assert info["versions"]["numpy"] == numpy.__version__
    assert package_versions(["no-such-distribution-here"]) == {
        "no-such-distribution-here": "missing"}
