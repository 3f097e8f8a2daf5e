import subprocess
import sys

from runtime.cli import main


def test_demo_writes_the_bundled_clip(tmp_path, capsys):
    assert main(["--demo", "-o", str(tmp_path / "demo")]) == 0
    out = capsys.readouterr().out
    assert "demo clip: 48 frames 384x288" in out
    assert "not there yet" in out  # says plainly what is missing
    assert (tmp_path / "demo" / "video.mp4").is_file()
    assert len(list((tmp_path / "demo" / "frames").glob("*.png"))) == 48


def test_user_mistakes_give_one_line_and_exit_2(tmp_path):
    for args in ([], [str(tmp_path / "missing.mp4")]):
        done = subprocess.run([sys.executable, "-m", "runtime.cli", *args], capture_output=True,
                              text=True)
        assert done.returncode == 2
        assert "Traceback" not in done.stderr
        assert done.stderr.startswith("datap-run: error:")
