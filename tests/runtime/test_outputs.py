import pytest

from runtime.outputs import OutputDirError, atomic_output_dir, check_output_dir


def test_success_replaces_the_destination(tmp_path):
    dest = tmp_path / "out"
    dest.mkdir()
    (dest / "old.txt").write_text("earlier run")
    with atomic_output_dir(dest) as staging:
        assert staging != dest and staging.parent == tmp_path
        (staging / "poses_tum.txt").write_text("0 0 0 0 0 0 0 1\n")
    assert (dest / "poses_tum.txt").is_file()
    assert not (dest / "old.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # nothing left behind


def test_failure_leaves_the_destination_untouched(tmp_path):
    dest = tmp_path / "out"
    dest.mkdir()
    (dest / "old.txt").write_text("earlier run")
    with pytest.raises(RuntimeError), atomic_output_dir(dest) as staging:
        (staging / "half.txt").write_text("half-written")
        raise RuntimeError("stage failed")
    assert (dest / "old.txt").read_text() == "earlier run"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_file_in_the_way_is_an_error(tmp_path):
    (tmp_path / "out").write_text("not a folder")
    with pytest.raises(OutputDirError, match="not a folder"), atomic_output_dir(tmp_path / "out"):
        pass


def test_check_output_dir_refuses_what_cannot_be_written_and_creates_nothing(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OutputDirError, match="is not a folder"):
        check_output_dir(tmp_path / "afile" / "deeper" / "out")
    with pytest.raises(OutputDirError, match="exists and is not a folder"):
        check_output_dir(tmp_path / "afile")
    assert check_output_dir(tmp_path / "new" / "out") == tmp_path / "new" / "out"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]  # no probe, no parents
