"""runtime.Pipeline end to end with the classical tracker (no model files needed), and its
input checks; the shipped network tracker's LK refinement on and off. The whole
shipped-model path is covered by test_torch_free_install.py."""

import json

import numpy as np
import pytest

import sfm
import synth
from runtime.depth import NoDepth
from runtime.pipeline import InputError, Pipeline, PipelineOptions


@pytest.fixture(scope="module")
def easy_clip():
    return synth.generate_clip(synth.eval_seeds(1)[0], num_frames=32, image_size=(320, 240),
                               num_tracks=16, difficulty="static", trajectory="sideways",
                               photometric=False)


def _lk_pipeline(**changes) -> Pipeline:
    options = PipelineOptions(tracker="lk", segmentation="epipolar", num_tracks=400, **changes)
    return Pipeline(options, depth=NoDepth())


@pytest.fixture(scope="module")
def easy_result(easy_clip):
    return _lk_pipeline().run(easy_clip.frames, fps=easy_clip.fps, progress=False)


def test_reconstructs_a_static_scene(easy_clip, easy_result):
    res = easy_result
    assert res.status == "ok" and res.registered.mean() >= 0.9
    T = easy_clip.num_frames
    assert res.world_from_cam.shape == (T, 4, 4) and res.tracks.shape[1:] == (T, 2)
    assert res.tracks.shape[0] >= 200 and not res.is_dynamic.mean() > 0.2
    fx = res.intrinsics[0]
    assert abs(fx / easy_clip.K[0, 0] - 1) < 0.3  # self-calibrated from classical tracks
    # camera centres follow the true path up to a similarity: compare directions of travel
    c = res.world_from_cam[res.registered, :3, 3]
    g = easy_clip.world_from_cam[res.registered, :3, 3]
    d_est, d_gt = c[-1] - c[0], g[-1] - g[0]
    d_gt_cam = easy_clip.world_from_cam[0, :3, :3].T @ d_gt  # in the first camera's axes
    d_est_cam = res.world_from_cam[res.registered][0, :3, :3].T @ d_est
    cos = d_est_cam @ d_gt_cam / np.linalg.norm(d_est_cam) / np.linalg.norm(d_gt_cam)
    assert cos > 0.95


def test_save_writes_every_output(easy_result, tmp_path):
    out = easy_result.save(tmp_path / "out", video=True)
    for name in ("poses_tum.txt", "cameras.json", "tracks.npz", "points.ply", "static.ply",
                 "dynamic.ply", "summary.json", "preview.png", "tracks.mp4"):
        assert (out / name).is_file(), name
    cams = json.loads((out / "cameras.json").read_text())
    assert cams["width"] == 320 and len(cams["registered"]) == 32
    lines = (out / "poses_tum.txt").read_text().splitlines()
    assert len(lines) == int(easy_result.registered.sum())
    with np.load(out / "tracks.npz") as t:
        assert t["tracks"].shape == easy_result.tracks.shape
        assert set(t.files) >= {"tracks", "visible", "dynamic", "query_frame"}


def test_resize_reports_input_pixels(easy_clip, easy_result):
    small = _lk_pipeline(resize_long_side=200).run(easy_clip.frames[:12], progress=False,
                                                   fps=easy_clip.fps)
    assert small.image_size == (320, 240)
    xy = small.tracks[small.visible]
    assert xy[:, 0].max() > 200  # in 320-wide input pixels, not the 200-wide read size


def test_bad_inputs_are_input_errors(easy_clip):
    pipe = _lk_pipeline()
    with pytest.raises(InputError, match="at least 3"):
        pipe.run(easy_clip.frames[:2], progress=False)
    with pytest.raises(InputError, match="different sizes"):
        pipe.run([easy_clip.frames[0], easy_clip.frames[1][:100], easy_clip.frames[2]],
                 progress=False)
    blank = np.full((8, 120, 160, 3), 90, np.uint8)
    with pytest.raises(InputError, match="untextured"):
        pipe.run(blank, progress=False)
    with pytest.raises(ValueError, match="segmentation"):
        PipelineOptions(segmentation="magic")
    with pytest.raises(ValueError, match="tracker"):
        PipelineOptions(tracker="sift")


def _still_camera_frames(num_frames: int = 24) -> tuple[np.ndarray, tuple[int, int]]:
    """A still camera: a fixed textured background, and a textured square covering most of
    the frame that slides across it (box.mp4-like); returns frames and the square's size."""
    import cv2

    rng = np.random.default_rng(3)
    H, W, side = 240, 320, 170
    background = cv2.GaussianBlur(rng.uniform(0, 255, (H, W, 3)).astype(np.float32), (0, 0), 2)
    square = cv2.GaussianBlur(rng.uniform(0, 255, (side, side, 3)).astype(np.float32), (0, 0), 2)
    frames = []
    for t in range(num_frames):
        frame = background.copy()
        x, y = 20 + 4 * t, 30 + t
        frame[y:y + side, x:x + side] = square
        frames.append(np.clip(frame, 0, 255).astype(np.uint8))
    return np.stack(frames), (side, side)


def test_a_still_camera_with_a_dominant_mover_is_reported_still():
    frames, _ = _still_camera_frames()
    result = _lk_pipeline().run(frames, fps=24, progress=False)
    assert result.status == "static_camera"
    assert result.info["segmentation"] == "static_camera"
    assert result.info["static_camera_test"]["still"]
    # the tracks that start on the square (x 20-190, y 30-200 at frame 0) are dynamic
    q = result.query_frame == 0
    start = result.tracks[q, 0]
    inside = ((start[:, 0] > 30) & (start[:, 0] < 180) & (start[:, 1] > 40)
              & (start[:, 1] < 190))
    assert inside.sum() > 20 and result.is_dynamic[q][inside].mean() > 0.9
    far = (start[:, 0] > 290) | (start[:, 1] > 228)  # background the square never covers
    assert far.sum() > 5 and result.is_dynamic[q][far].mean() < 0.1
    off = _lk_pipeline(static_camera_test=None).run(frames, fps=24, progress=False)
    assert off.info["segmentation"] == "epipolar" and "static_camera_test" not in off.info


def test_network_tracks_are_refined_by_lk_unless_turned_off(easy_clip):
    # the shipped ONNX tracker works at 256x192; the frames are 320x240
    kw = dict(tracker="datap", segmentation="tracker", num_tracks=100, fuse=False, threads=1)
    frames = easy_clip.frames[:16]
    sharp = Pipeline(PipelineOptions(**kw), depth=NoDepth()).run(frames, fps=24,
                                                                 progress=False)
    raw = Pipeline(PipelineOptions(refine=None, **kw), depth=NoDepth()).run(frames, fps=24,
                                                                            progress=False)
    np.testing.assert_array_equal(sharp.query_frame, raw.query_frame)
    both = sharp.visible & raw.visible
    both[np.arange(len(both)), raw.query_frame] = False
    assert both.sum() > 500
    moved = np.linalg.norm(sharp.tracks - raw.tracks, axis=-1)[both]
    assert 0.05 < np.median(moved) < 2.0  # sub-pixel corrections, not different tracks


class _InvertedDepth:
    """A depth 'network' that puts near things far: no frame can be aligned to the SfM."""

    name, space = "inverted", "depth"

    def __init__(self, clip):
        self.depth = {i: 1.0 / d for i, d in enumerate(clip.depth)}
        self.frames = {f.tobytes(): i for i, f in enumerate(clip.frames)}

    def predict(self, frame):
        return self.depth[self.frames[frame.tobytes()]].astype(np.float32)


def test_depth_against_the_reconstruction_is_flagged_and_the_cloud_kept(easy_clip,
                                                                        easy_result):
    clip = easy_clip
    options = PipelineOptions(tracker="lk", segmentation="epipolar", num_tracks=400)
    result = Pipeline(options, depth=_InvertedDepth(clip)).run(clip.frames, fps=clip.fps,
                                                               progress=False)
    s = result.summary()
    assert result.status == "ok" and s["depth_agreement"] < -0.5
    assert s["static_cloud"] == "sfm_points" and s["depth_aligned_frames"] == 0
    static = result.frame_index < 0
    assert 0 < static.sum() == int(np.isfinite(result.points[static]).all(1).sum())
    assert not easy_result.depth_suspect  # no depth: nothing to disagree with


def _run_with_sfm_stats(clip, monkeypatch, capsys, out_dir, stats: dict):
    """The pipeline on the clip's first 16 frames with these entries added to the SfM's
    stats (sfm's own tests make them happen), and what the CLI's summary prints."""
    import sfm
    from runtime.cli import _print_summary

    real = sfm.reconstruct

    def with_stats(*args, **kwargs):
        rec = real(*args, **kwargs)
        rec.stats.update(stats)
        return rec

    monkeypatch.setattr(sfm, "reconstruct", with_stats)
    result = _lk_pipeline(fuse=False).run(clip.frames[:16], fps=24, progress=False)
    _print_summary(result, out_dir)
    return result.summary(), capsys.readouterr().out


def test_a_held_focal_is_reported(easy_clip, monkeypatch, capsys, tmp_path):
    # the SfM holds a focal that BA took out of the plausible range
    summary, out = _run_with_sfm_stats(easy_clip, monkeypatch, capsys, tmp_path, {
        "focal_held": [{"start_px": 300.0, "free_ba_px": 4659.4, "fov_deg": 7.8734}]})
    assert summary["focal_held_free_fov_deg"] == [7.87]
    assert "a 7.9 deg view, outside the plausible range" in out


def test_a_second_focal_hypothesis_is_reported(easy_clip, monkeypatch, capsys, tmp_path):
    # the SfM ran from two focals
    summary, out = _run_with_sfm_stats(easy_clip, monkeypatch, capsys, tmp_path, {
        "focal_hypotheses": {"start_px": [166.3, 520.8], "focal_px": [182.6, 305.0],
                             "status": ["ok", "ok"], "scores": [0.6158, 0.4876], "kept": 1}})
    assert summary["sfm_focal_hypotheses"]["kept"] == 1
    assert "ran from 166 and 521 px" in out and "ended at 305 px against 183 px" in out


@pytest.mark.parametrize(("first", "said"), [("pure_rotation", "found no camera translation"),
                                             ("ok", "registered 7 of 16 frames")])
def test_a_kept_retry_is_reported(easy_clip, monkeypatch, capsys, tmp_path, first, said):
    # the SfM's first run failed and its relaxed retry (sfm.retry) was kept
    retry = {"first": {"status": first, "registered": 7, "message": "..."}, "seconds": 1.25,
             "kept": True, "status": "ok", "registered": 15}
    summary, out = _run_with_sfm_stats(easy_clip, monkeypatch, capsys, tmp_path,
                                       {"retry": retry})
    assert summary["sfm_retry"] == {"kept": True, "first_status": first, "first_registered": 7,
                                    "retry_status": "ok", "retry_registered": 15,
                                    "seconds": 1.25}
    assert f"note: the first reconstruction {said}; a second one" in out
    assert "registered 15 of 16 and was kept" in out


def test_tracks_the_sfm_finds_moving_become_dynamic(easy_clip, monkeypatch, tmp_path):
    import sfm

    calls = []

    def found(tracks, visible, static, cam_from_world, K, trusted, k1, options):
        calls.append((static.copy(), options))
        moving = np.zeros(len(static), bool)
        moving[np.flatnonzero(static)[:5]] = True
        return moving

    monkeypatch.setattr(sfm, "unexplained_tracks", found)
    res = _lk_pipeline().run(easy_clip.frames, fps=easy_clip.fps, progress=False)
    assert len(calls) == 1 and res.moving_after_sfm.sum() == 5
    moved = res.moving_after_sfm
    assert calls[0][0][moved].all()  # only static-labelled tracks were offered
    assert res.is_dynamic[moved].all() and np.all(res.dynamic[moved] == 1.0)
    assert res.summary()["tracks_moving_after_sfm"] == 5
    with np.load(res.save(tmp_path / "out") / "tracks.npz") as t:
        assert t["moving_after_sfm"].sum() == 5 and t["is_dynamic"][t["moving_after_sfm"]].all()
    kept = _lk_pipeline(relabel=None).run(easy_clip.frames, fps=easy_clip.fps, progress=False)
    assert len(calls) == 1 and not kept.moving_after_sfm.any()
    assert kept.summary()["tracks_moving_after_sfm"] == 0


@pytest.mark.parametrize("read_size, work_size", [
    ((320, 240), (320, 240)),    # small enough already
    ((854, 480), (480, 270)),    # long side 480
    ((368, 480), (368, 480)),
    ((1226, 370), (795, 240)),   # KITTI: 480x145 would be too short
    ((370, 1226), (240, 795)),
    ((2000, 100), (2000, 100)),  # never above the frames' own size
])
def test_the_classical_tracker_keeps_a_short_side_of_240(read_size, work_size):
    from runtime.pipeline import lk_work_size

    assert lk_work_size(read_size) == work_size
    tracker = Pipeline(PipelineOptions(tracker="lk")).tracker(read_size)
    assert tuple(tracker.input_size) == work_size


def test_feature_tracks_join_the_trackers_and_change_the_sfm(easy_clip,
                                                                         easy_result):
    from runtime.feature_tracks import FeatureTrackOptions
    from runtime.pipeline import FEATURE_MIN_SIGMA_PX

    assert easy_result.summary()["feature_tracks"] == 0  # its LK tracks are long: none added
    pipe = _lk_pipeline(feature_tracks=FeatureTrackOptions(min_short_fraction=0.0), fuse=False)
    res = pipe.run(easy_clip.frames, fps=easy_clip.fps, progress=False)
    added = res.summary()["feature_tracks"]
    assert added >= 50 and len(res.tracks) == len(easy_result.tracks) + added
    # the tracker's own tracks come first, unchanged
    n = len(easy_result.tracks)
    assert np.array_equal(res.tracks[:n], easy_result.tracks)
    assert res.status == "ok" and res.registered.mean() >= 0.9
    feature_visible = res.visible[n:]
    assert feature_visible.sum(axis=1).min() >= 2
    assert np.array_equal(res.query_frame[n:], feature_visible.argmax(axis=1))
    with_features = pipe._sfm_options(feature_tracks=True)
    assert with_features.track_rejection.min_sigma_px == FEATURE_MIN_SIGMA_PX
    assert not with_features.refine_principal_point
    assert pipe._sfm_options() == sfm.PipelineOptions(workers=pipe._workers())


def test_feature_tracks_are_wanted_where_the_tracks_are_short():
    from runtime.feature_tracks import FeatureTrackOptions
    from runtime.pipeline import wants_feature_tracks

    visible = np.zeros((10, 20), bool)
    visible[:, :10] = True  # ten 10-frame tracks
    visible[:4, 2:] = False  # four of them 2 frames long: 40 %
    auto = FeatureTrackOptions(min_short_fraction=0.45)
    assert not wants_feature_tracks(visible, auto)
    visible[4, 2:] = False  # 50 %
    assert wants_feature_tracks(visible, auto)
    assert wants_feature_tracks(np.ones((3, 5), bool), FeatureTrackOptions(min_short_fraction=0))
    assert not wants_feature_tracks(visible, None)
