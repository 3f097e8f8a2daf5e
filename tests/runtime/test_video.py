import cv2
import numpy as np
import pytest

from runtime.video import InputError, open_frames


def _frames(count: int, size=(64, 48)) -> list[np.ndarray]:
    """Distinct RGB frames: frame k has value 10k in the red channel."""
    out = []
    for k in range(count):
        rgb = np.zeros((size[1], size[0], 3), np.uint8)
        rgb[..., 0] = 10 * k
        rgb[..., 1] = np.arange(size[0], dtype=np.uint8)[None] * 2
        out.append(rgb)
    return out


def _write_video(path, frames, fps=12.0):
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (width, height))
    for rgb in frames:
        writer.write(rgb[:, :, ::-1].copy())
    writer.release()


def test_video_file_streams_rgb_with_stride_and_limit(tmp_path):
    _write_video(tmp_path / "clip.avi", _frames(10))
    source = open_frames(tmp_path / "clip.avi", stride=2, max_frames=4)
    assert source.info.num_frames == 4 and len(source) == 4
    assert source.info.input_size == (64, 48)
    assert source.info.fps == pytest.approx(6.0)  # 12 fps, every 2nd frame
    frames = source.read_all()
    assert frames.shape == (4, 48, 64, 3) and frames.dtype == np.uint8
    # Red carries the frame number (MJPG is lossy: allow a few levels).
    np.testing.assert_allclose(frames[..., 0].mean(axis=(1, 2)), [0, 20, 40, 60], atol=4)
    assert frames[..., 2].mean() < 8  # channel order is RGB, not BGR


def test_image_folder_grey_and_colour_resized(tmp_path):
    for k, rgb in enumerate(_frames(5, size=(200, 100))):
        image = rgb[:, :, 0] if k % 2 else rgb[:, :, ::-1]  # mix grey and colour files
        cv2.imwrite(str(tmp_path / f"{k:03d}.png"), image)
    (tmp_path / "notes.txt").write_text("ignored")
    source = open_frames(tmp_path, fps=5, resize_long_side=100)
    assert source.info.output_size == (100, 50) and source.info.input_size == (200, 100)
    assert source.info.fps == 5
    frames = source.read_all()
    assert frames.shape == (5, 50, 100, 3)
    np.testing.assert_allclose(frames[:, 10, 10, 0], [0, 10, 20, 30, 40], atol=1)
    assert (frames[1, ..., 0] == frames[1, ..., 2]).all()  # the grey file comes out grey


@pytest.mark.parametrize("case", ["missing", "corrupt", "empty_dir", "mixed", "too_few",
                                  "bad_stride"])
def test_bad_input_is_one_clear_error(tmp_path, case):
    if case == "missing":
        target, kwargs, match = tmp_path / "nope.mp4", {}, "no such file"
    elif case == "corrupt":
        target = tmp_path / "broken.mp4"
        target.write_bytes(np.random.default_rng(0).bytes(5000))
        kwargs, match = {}, "cannot|corrupt|decode"
    elif case == "empty_dir":
        target, kwargs, match = tmp_path, {}, "no images"
    elif case == "mixed":
        cv2.imwrite(str(tmp_path / "a.png"), np.zeros((10, 20, 3), np.uint8))
        cv2.imwrite(str(tmp_path / "b.png"), np.zeros((12, 20, 3), np.uint8))
        cv2.imwrite(str(tmp_path / "c.png"), np.zeros((10, 20, 3), np.uint8))
        target, kwargs, match = tmp_path, {}, "different sizes: 20x10 .*20x12"
    elif case == "too_few":
        _write_video(tmp_path / "short.avi", _frames(2))
        target, kwargs, match = tmp_path / "short.avi", {}, "at least 3"
    else:
        _write_video(tmp_path / "ok.avi", _frames(4))
        target, kwargs, match = tmp_path / "ok.avi", {"stride": 0}, "stride"
    with pytest.raises(InputError, match=match):
        open_frames(target, **kwargs)
