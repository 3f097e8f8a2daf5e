from dataclasses import replace

import numpy as np
import pytest
from conftest import pose_errors

from sfm import (
    SKIPPABLE_STAGES,
    STAGES,
    PipelineOptions,
    SfmCancelled,
    SfmInputError,
    reconstruct,
)
from sfm.geometry import rotation_angle_deg
from sfm.parallel import can_fork
from sfm.synthetic import corrupt_tracks, make_synthetic_clip


def _run(clip, labels=None, tracks=None, **kw):
    labels = clip.dynamic if labels is None else labels
    tracks = clip.tracks if tracks is None else tracks
    return reconstruct(tracks, clip.visible, clip.image_size, static_weight=1.0 - labels, **kw)


@pytest.mark.parametrize("motion", ["orbit", "sideways", "forward", "handheld"])
def test_noiseless_scene_is_exact(motion):
    clip = make_synthetic_clip(0, num_frames=30, num_tracks=300, motion=motion)
    rec = _run(clip)
    assert rec.status == "ok" and rec.registered.all()
    rot, cmax, _ = pose_errors(rec.world_from_cam, clip.world_from_cam)
    assert rot < 0.01 and cmax < 1e-3
    assert rec.camera.fx == pytest.approx(clip.K[0, 0], rel=1e-3)
    assert rec.focal_source == "self_calibrated"
    assert list(rec.timings_s) == list(STAGES) and "retry" not in rec.stats
    static_pts = rec.point_inlier & ~clip.dynamic
    assert static_pts.sum() > 0.8 * (~clip.dynamic).sum()
    assert np.nanmedian(rec.point_error_px[static_pts]) < 0.01


@pytest.mark.parametrize(("motion", "seed"), [("orbit", 1), ("sideways", 2), ("handheld", 3)])
def test_noise_outliers_and_mislabels(motion, seed):
    clip = make_synthetic_clip(seed, num_frames=40, num_tracks=500, motion=motion)
    xy, labels, outlier = corrupt_tracks(clip.tracks, clip.visible, clip.dynamic,
                                         clip.image_size, seed=seed)
    rec = _run(clip, labels, xy)
    assert rec.status == "ok" and rec.registered.all()
    rot, cmax, rms = pose_errors(rec.world_from_cam, clip.world_from_cam)
    assert rot < 0.3 and cmax < 0.01 and rms < 0.005
    assert rec.camera.fx == pytest.approx(clip.K[0, 0], rel=0.02)
    # outliers and wrongly labelled movers are mostly rejected
    bad = (outlier | (clip.dynamic & ~labels)) & rec.point_inlier
    assert bad.sum() < 0.3 * (outlier | (clip.dynamic & ~labels)).sum()


def test_known_intrinsics_are_kept():
    clip = make_synthetic_clip(4, num_frames=24, num_tracks=300, motion="orbit")
    rng = np.random.default_rng(0)
    rec = _run(clip, tracks=clip.tracks + rng.normal(0, 0.5, clip.tracks.shape),
               intrinsics=clip.K)
    assert rec.focal_source == "given" and rec.camera.fx == clip.K[0, 0]
    assert "self_calibration" not in rec.stats
    rot, cmax, _ = pose_errors(rec.world_from_cam, clip.world_from_cam)
    assert rot < 0.2 and cmax < 0.01


def test_pure_rotation_is_flagged():
    clip = make_synthetic_clip(0, num_frames=30, num_tracks=300, motion="pure_rotation")
    rng = np.random.default_rng(1)
    rec = _run(clip, tracks=clip.tracks + rng.normal(0, 0.5, clip.tracks.shape))
    assert rec.status == "pure_rotation"
    assert np.allclose(rec.world_from_cam[rec.registered][:, :3, 3], 0)
    assert not rec.point_inlier.any()
    R_est = rec.world_from_cam[:, :3, :3]
    R_gt = clip.world_from_cam[:, :3, :3]
    rel_est = np.swapaxes(R_est[0], 0, 1) @ R_est[-1]
    rel_gt = np.swapaxes(R_gt[0], 0, 1) @ R_gt[-1]
    assert rotation_angle_deg(rel_est.T @ rel_gt) < 0.2
    assert rec.camera.fx == pytest.approx(clip.K[0, 0], rel=0.03)
    # the relaxed retry (sfm.retry) ran, found no translation either, and was not kept
    assert rec.stats["retry"]["kept"] is False
    assert rec.stats["retry"]["status"] == "pure_rotation" and "retry" in rec.timings_s


def test_static_camera_is_flagged():
    clip = make_synthetic_clip(0, num_frames=20, num_tracks=200, motion="static")
    rec = _run(clip)
    assert rec.status == "static_camera" and rec.focal_source == "default"
    assert np.allclose(rec.cam_from_world, np.eye(4))
    assert "static camera" in rec.message


def test_progress_can_cancel_and_reports_stages():
    clip = make_synthetic_clip(0, num_frames=12, num_tracks=150)
    seen = []

    def progress(stage, fraction):
        seen.append(stage)
        return stage != "rotation_averaging"

    with pytest.raises(SfmCancelled, match="rotation_averaging"):
        _run(clip, progress=progress)
    assert seen[0] == "self_calibration"


def test_skip_stages():
    clip = make_synthetic_clip(0, num_frames=16, num_tracks=200)
    rec = _run(clip, options=PipelineOptions(skip=SKIPPABLE_STAGES))
    assert rec.focal_source == "default" and "bundle_adjustment" not in rec.stats
    with pytest.raises(ValueError, match="cannot be skipped"):
        _run(clip, options=PipelineOptions(skip=("view_graph",)))
    with pytest.raises(ValueError, match="unknown stage"):
        _run(clip, options=PipelineOptions(skip=("nope",)))
    with pytest.raises(ValueError, match="self_calibration_method must be one of"):
        _run(clip, options=PipelineOptions(self_calibration_method="kruppa"))


def test_focal_search_is_recorded_and_two_view_still_available():
    clip = make_synthetic_clip(2, num_frames=24, num_tracks=250, motion="orbit")
    rec = _run(clip)
    sc = rec.stats["self_calibration"]
    assert sc["source"] == "focal_search" and len(sc["focal_search"]["scores"]) >= 9
    assert sc["focal_px"] == pytest.approx(clip.K[0, 0], rel=0.03)
    rec2 = _run(clip, options=PipelineOptions(self_calibration_method="two_view"))
    assert rec2.stats["self_calibration"]["source"] == "fundamental"
    assert "focal_search" not in rec2.stats["self_calibration"]
    # the candidates in two forked workers: the same search, the same reconstruction
    rec3 = _run(clip, options=PipelineOptions(workers=2))
    assert rec3.stats["self_calibration"] == sc
    np.testing.assert_array_equal(rec3.cam_from_world, rec.cam_from_world)


def test_bad_input_errors():
    clip = make_synthetic_clip(0, num_frames=12, num_tracks=150)
    with pytest.raises(SfmInputError, match="all tracks are dynamic"):
        _run(clip, labels=np.ones(150, bool))
    with pytest.raises(SfmInputError, match="too few frames"):
        reconstruct(clip.tracks[:, :2], clip.visible[:, :2], clip.image_size)


def test_options_round_trip_to_dict():
    d = PipelineOptions().to_dict()
    assert d["bundle_adjustment"]["loss"] == "cauchy" and "view_graph" in d


def test_collapsed_positioning_is_refused():
    from sfm.errors import PositioningCollapsed
    from sfm.pipeline import _check_positioning
    from sfm.scene import Observations

    R = np.tile(np.eye(3), (3, 1, 1))
    t = np.array([[0.0, 0, 0], [-1.0, 0, 0], [-2.0, 0, 0]])  # centres 0, 1, 2 on x
    obs = Observations(np.array([0, 0, 1]), np.array([0, 1, 2]), np.zeros((3, 2)), np.ones(3))
    far = np.array([[0.5, 0.0, 5.0], [1.5, 0.0, 4.0]])
    _check_positioning(R, t, far, obs)  # points 4-5 deep for a path of 2: fine
    near = np.array([[0.0, 0.0, 1e-4], [2.0, 0.0, 1e-4]])  # points on the cameras
    with pytest.raises(PositioningCollapsed, match="positioning collapsed"):
        _check_positioning(R, t, near, obs)
    # a far point carries the scale while the rest sit on the (nearly coincident) cameras:
    # depth vs path length alone would pass it
    t_small = 1e-6 * t
    far_and_near = np.array([[0.0, 0.0, 5e4], [1e-6, 0.0, 1e-4]])
    obs3 = Observations(np.array([0, 1, 1, 1]), np.array([0, 0, 1, 2]), np.zeros((4, 2)),
                        np.ones(4))
    _check_positioning(R, t_small, np.array([[0.0, 0.0, 2e-4], [1e-6, 0.0, 1e-4]]), obs3)
    with pytest.raises(PositioningCollapsed):
        _check_positioning(R, t_small, far_and_near, obs3)


def test_a_focal_beyond_the_credible_field_of_view_ends_as_rotation_only():
    # the noiseless orbit's focal is exact (about 64 deg); demanding a 70 deg minimum view
    # makes it "run off", which must give the flagged rotation-only result, not a path
    clip = make_synthetic_clip(0, num_frames=20, num_tracks=200, motion="orbit")
    rec = _run(clip, options=PipelineOptions(min_credible_fov_deg=70.0))
    assert rec.status == "pure_rotation"
    assert "focal ran off" in rec.message
    assert rec.stats["diverged_focal_px"] == pytest.approx(clip.K[0, 0], rel=1e-3)
    # given intrinsics are never second-guessed
    rec = _run(clip, intrinsics=clip.K, options=PipelineOptions(min_credible_fov_deg=70.0))
    assert rec.status == "ok"


def test_a_focal_that_leaves_the_search_range_in_ba_is_held():
    # the noiseless orbit's exact focal is a 64 deg view; with the search limited to 70-115
    # deg, BA's free focal (the exact one) lies outside that range: BA runs again with the
    # focal held at the search's estimate
    from sfm.focal_search import FocalSearchOptions

    clip = make_synthetic_clip(0, num_frames=20, num_tracks=200, motion="orbit")
    rec = _run(clip, options=PipelineOptions(
        focal_search=FocalSearchOptions(min_fov_deg=70.0, max_fov_deg=115.0)))
    assert rec.status == "ok" and rec.registered.all()
    searched = rec.stats["self_calibration"]["focal_px"]
    assert 2 * np.degrees(np.arctan2(clip.image_size[0] / 2, searched)) >= 70.0 - 1e-6
    assert rec.camera.fx == pytest.approx(searched, rel=1e-12)
    held = rec.stats["focal_held"][0]
    assert held["start_px"] == pytest.approx(searched, rel=1e-12)
    assert held["free_ba_px"] == pytest.approx(clip.K[0, 0], rel=1e-2)
    assert rec.stats["calibration_passes"] == 1  # the focal did not move: no second pass
    # inside the range nothing is held
    assert "focal_held" not in _run(clip).stats


def test_too_few_registered_frames_end_as_rotation_only():
    # every frame registers on the noiseless orbit; asking for more than all of them
    # exercises the fallback: rotations from rotation averaging, no invented path
    clip = make_synthetic_clip(0, num_frames=20, num_tracks=200, motion="orbit")
    rec = _run(clip, options=PipelineOptions(min_registered_fraction=1.01))
    assert rec.status == "pure_rotation" and "20 of 20 frames kept a 3D path" in rec.message
    assert rec.registered.all() and not rec.point_inlier.any()
    R_est, R_gt = rec.world_from_cam[:, :3, :3], clip.world_from_cam[:, :3, :3]
    rel_est = np.swapaxes(R_est[0], 0, 1) @ R_est[-1]
    rel_gt = np.swapaxes(R_gt[0], 0, 1) @ R_gt[-1]
    assert rotation_angle_deg(rel_est.T @ rel_gt) < 0.1


@pytest.mark.parametrize("second_pass, reason", [
    ("collapses", "collapsed for the test"),
    ("loses_frames", "it registered fewer frames than the first (16 against 24)"),
])
def test_a_failed_recalibration_pass_keeps_the_first_pass(monkeypatch, second_pass, reason):
    import sfm.pipeline as pipeline
    from sfm.errors import PositioningCollapsed

    clip = make_synthetic_clip(4, num_frames=24, num_tracks=300, motion="sideways")
    xy, labels, _ = corrupt_tracks(clip.tracks, clip.visible, clip.dynamic, clip.image_size,
                                   seed=4)
    # any focal change in BA asks for a second pass; two-view self-calibration, so that
    # _position runs once per pass (the focal search would call it per candidate)
    opts = PipelineOptions(recalibration_threshold=0.0, self_calibration_method="two_view")
    first = _run(clip, labels=labels, tracks=xy,
                 options=PipelineOptions(max_calibration_passes=1,
                                         self_calibration_method="two_view"))
    position, calls = pipeline._position, []

    def spoil_the_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2 and second_pass == "collapses":
            raise PositioningCollapsed("collapsed for the test")
        pos, R, obs = position(*args, **kwargs)
        if len(calls) == 2:  # the second pass positions only the first 16 frames
            pos.t[16:] = np.nan
        return pos, R, obs

    monkeypatch.setattr(pipeline, "_position", spoil_the_second)
    rec = _run(clip, labels=labels, tracks=xy, options=opts)
    assert len(calls) == 2 and rec.stats["calibration_passes"] == 2
    assert rec.status == "ok" and rec.registered.all()
    assert rec.stats["recalibration_failed"] == reason
    assert rec.camera.fx == pytest.approx(first.camera.fx, rel=1e-9)
    np.testing.assert_allclose(rec.cam_from_world, first.cam_from_world, atol=1e-9)


def _spy_positioning(monkeypatch, collapse_call: int | None = None) -> list:
    """Record the rotations each global positioning call starts from; optionally make call
    number collapse_call (1-based) collapse."""
    import sfm.pipeline as pipeline
    from sfm.errors import PositioningCollapsed

    position, starts = pipeline._position, []

    def spy(R, *args, **kwargs):
        starts.append(R.copy())
        if len(starts) == collapse_call:
            raise PositioningCollapsed("collapsed for the test")
        return position(R, *args, **kwargs)

    monkeypatch.setattr(pipeline, "_position", spy)
    return starts


def _without_and_with_repositioning(monkeypatch, collapse_call: int | None = None):
    """A noisy handheld clip reconstructed (known intrinsics) without the repositioning
    pass, then with it under `_spy_positioning`: (clip, without, with, positioning starts)."""
    clip = make_synthetic_clip(2, num_frames=30, num_tracks=400, motion="handheld")
    xy, labels, _ = corrupt_tracks(clip.tracks, clip.visible, clip.dynamic, clip.image_size,
                                   seed=2)
    once = _run(clip, labels=labels, tracks=xy, intrinsics=clip.K)
    starts = _spy_positioning(monkeypatch, collapse_call)
    rec = _run(clip, labels=labels, tracks=xy, intrinsics=clip.K,
               options=PipelineOptions(repositioning_passes=1))
    return clip, once, rec, starts


def test_the_repositioning_pass_starts_from_the_adjusted_rotations(monkeypatch):
    clip, once, rec, starts = _without_and_with_repositioning(monkeypatch)
    assert len(starts) == 2 and rec.stats["repositioning_passes"] == 1
    # the second positioning starts from the first pass's BA rotations, not the averaged ones
    np.testing.assert_allclose(starts[1], once.cam_from_world[:, :3, :3], atol=1e-12)
    assert np.degrees(np.abs(starts[1] - starts[0]).max()) > 1e-3
    assert rec.status == "ok" and rec.registered.all()
    rot, cmax, _ = pose_errors(rec.world_from_cam, clip.world_from_cam)
    _, cmax0, _ = pose_errors(once.world_from_cam, clip.world_from_cam)
    assert rot < 0.3 and cmax < 0.01
    assert cmax < 1.5 * cmax0


def test_a_collapsed_repositioning_pass_keeps_the_previous_pass(monkeypatch):
    _, once, rec, starts = _without_and_with_repositioning(monkeypatch, collapse_call=2)
    assert len(starts) == 2 and "repositioning_passes" not in rec.stats
    assert rec.stats["repositioning_failed"] == "collapsed for the test"
    np.testing.assert_allclose(rec.cam_from_world, once.cam_from_world, atol=1e-9)


def test_the_recalibration_pass_holds_the_refitted_camera(monkeypatch):
    # the focal search made to miss by 12 %: the first pass's BA moves the focal back, the
    # camera is refitted over every static track and the second pass runs at it, held
    import sfm.pipeline as pipeline
    from sfm.focal_search import FocalSearchResult

    clip = make_synthetic_clip(3, num_frames=30, num_tracks=400, motion="handheld")
    xy, labels, _ = corrupt_tracks(clip.tracks, clip.visible, clip.dynamic, clip.image_size,
                                   seed=3)
    wrong = 1.12 * clip.K[0, 0]
    monkeypatch.setattr(pipeline, "search_focal", lambda *a, **k: FocalSearchResult(
        wrong, np.array([wrong]), np.array([0.5]), 0, False))
    rec = _run(clip, labels=labels, tracks=xy, options=PipelineOptions(camera_refit=True))
    assert rec.status == "ok" and rec.registered.all()
    assert rec.stats["calibration_passes"] == 2
    refit = rec.stats["camera_refit"]
    assert abs(refit["ba_px"] / wrong - 1) > 0.03
    assert rec.camera.fx == refit["refit_px"]  # held through the second pass
    assert [rec.camera.cx, rec.camera.cy] == refit["refit_principal_point"]
    assert abs(rec.camera.fx / clip.K[0, 0] - 1) < 0.02
    rot, cmax, _ = pose_errors(rec.world_from_cam, clip.world_from_cam)
    assert rot < 0.3 and cmax < 0.01


def _search_with_two_basins(monkeypatch, best_px: float, second_px: float) -> None:
    """The focal search made to answer best_px, with a second basin at second_px."""
    import sfm.pipeline as pipeline
    from sfm.focal_search import FocalSearchResult

    between = float(np.sqrt(best_px * second_px))
    # worse candidates beyond both: a minimum at the range's end is no basin
    lo, hi = min(best_px, second_px) / 1.5, max(best_px, second_px) * 1.5
    candidates = np.sort([lo, best_px, between, second_px, hi])
    scores = np.select([candidates == best_px, candidates == between, candidates == second_px],
                       [0.5, 2.0, 0.6], 3.0)
    monkeypatch.setattr(pipeline, "search_focal", lambda *a, **k: FocalSearchResult(
        best_px, candidates, scores, int(np.argmin(scores)), False))


def _held_focal_runs(monkeypatch, best: float, second: float):
    """A noisy orbit clip with outliers and mislabels, run with BA holding the camera (each
    run ends at the focal it starts from) from a search with basins at best and second
    times the true focal. Returns (clip, reconstruction)."""
    import sfm.pipeline as pipeline

    clip = make_synthetic_clip(4, num_frames=30, num_tracks=400, motion="orbit")
    xy, labels, _ = corrupt_tracks(clip.tracks, clip.visible, clip.dynamic, clip.image_size,
                                   seed=4)
    _search_with_two_basins(monkeypatch, best * clip.K[0, 0], second * clip.K[0, 0])
    ba_options = pipeline._ba_options
    monkeypatch.setattr(pipeline, "_ba_options", lambda *a: replace(
        ba_options(*a), refine_focal=False, refine_principal_point=False))
    return clip, _run(clip, labels=labels, tracks=xy)


def test_the_second_basin_run_is_kept_when_it_fits_better(monkeypatch):
    clip, rec = _held_focal_runs(monkeypatch, 0.75, 1.0)
    true_f = clip.K[0, 0]
    hyp = rec.stats["focal_hypotheses"]
    assert hyp["start_px"] == [0.75 * true_f, true_f]
    assert hyp["status"] == ["ok", "ok"] and hyp["scores"][1] < 0.9 * hyp["scores"][0]
    assert hyp["kept"] == 1 and rec.camera.fx == true_f
    assert rec.stats["self_calibration"]["source"] == "focal_search_second_basin"
    rot, cmax, _ = pose_errors(rec.world_from_cam, clip.world_from_cam)
    assert rot < 0.3 and cmax < 0.01


def test_the_best_basin_run_stays_when_the_second_fits_worse(monkeypatch):
    clip, rec = _held_focal_runs(monkeypatch, 1.0, 1.6)
    hyp = rec.stats["focal_hypotheses"]
    assert hyp["kept"] == 0 and hyp["scores"][0] < 0.9 * hyp["scores"][1]
    assert rec.camera.fx == clip.K[0, 0]
    assert rec.stats["self_calibration"]["source"] == "focal_search"


def test_the_two_basin_runs_side_by_side_give_the_serial_result(monkeypatch):
    # workers=2: the second basin's run in a forked child while the first runs here
    clip, serial = _held_focal_runs(monkeypatch, 0.75, 1.0)
    xy, labels, _ = corrupt_tracks(clip.tracks, clip.visible, clip.dynamic, clip.image_size,
                                   seed=4)
    side = _run(clip, labels=labels, tracks=xy, options=PipelineOptions(workers=2))
    assert side.stats["focal_hypotheses"] == serial.stats["focal_hypotheses"]
    np.testing.assert_array_equal(side.cam_from_world, serial.cam_from_world)
    np.testing.assert_array_equal(side.points, serial.points)
    assert side.camera == serial.camera
    # the child's stage seconds are counted: BA ran in both runs
    assert side.timings_s["bundle_adjustment"] > 0 and set(side.timings_s) == set(
        serial.timings_s)


def _late_second_basin(monkeypatch, second_px: float, go) -> None:
    """The second basin's run (from second_px) made to start once go() is true, or after
    20 s (so that a parent which never reports its wait fails the test, not hangs it)."""
    import time

    import sfm.pipeline as pipeline

    attempt = pipeline._attempt_at

    def late(ts, static, camera, *rest):
        give_up = time.perf_counter() + 20.0
        while camera.fx == second_px and not go() and time.perf_counter() < give_up:
            time.sleep(0.05)
        return attempt(ts, static, camera, *rest)

    monkeypatch.setattr(pipeline, "_attempt_at", late)


@pytest.mark.skipif(not can_fork(), reason="the second basin runs beside only when forked")
def test_the_wait_for_the_second_basin_reports_progress_and_can_be_cancelled(monkeypatch,
                                                                              tmp_path):
    import time

    from sfm.pipeline import SECOND_BASIN_WAIT

    clip = make_synthetic_clip(4, num_frames=30, num_tracks=400, motion="orbit")
    _search_with_two_basins(monkeypatch, 0.75 * clip.K[0, 0], clip.K[0, 0])
    # the second basin's run (a forked child) starts when the parent has waited a while:
    # the parent's progress callback leaves a file the child can see
    waited = tmp_path / "waited"
    _late_second_basin(monkeypatch, clip.K[0, 0], waited.exists)
    seen = []

    def progress(stage: str, fraction: float) -> bool:
        seen.append(stage)
        if seen.count(SECOND_BASIN_WAIT) >= 3:
            waited.touch()
        return True

    rec = _run(clip, options=PipelineOptions(workers=2), progress=progress)
    assert rec.status == "ok" and rec.stats["focal_hypotheses"]["status"] == ["ok", "ok"]
    # the wait comes after the first run's stages
    assert seen.index(SECOND_BASIN_WAIT) > seen.index("final_triangulation")

    waited.unlink()  # now the second basin's run never starts: the wait is cancelled
    start = time.perf_counter()
    with pytest.raises(SfmCancelled):
        _run(clip, options=PipelineOptions(workers=2),
             progress=lambda stage, fraction: stage != SECOND_BASIN_WAIT)
    assert time.perf_counter() - start < 60


def test_no_second_run_without_a_second_basin_within_the_ratio(monkeypatch):
    clip = make_synthetic_clip(4, num_frames=30, num_tracks=400, motion="orbit")
    _search_with_two_basins(monkeypatch, clip.K[0, 0], 1.6 * clip.K[0, 0])  # 0.6 vs 0.5
    rec = _run(clip, options=PipelineOptions(focal_second_basin_max_score_ratio=1.1))
    assert rec.status == "ok" and "focal_hypotheses" not in rec.stats


def test_a_failed_best_basin_run_leaves_the_second_basin_run(monkeypatch):
    import sfm.pipeline as pipeline
    from sfm import SfmError

    clip = make_synthetic_clip(4, num_frames=30, num_tracks=400, motion="orbit")
    _search_with_two_basins(monkeypatch, 0.8 * clip.K[0, 0], clip.K[0, 0])
    real = pipeline._reconstruct_at
    calls = []

    def first_fails(*args, fail_all=False):
        calls.append(args[2].fx)
        if len(calls) == 1 or fail_all:
            raise SfmError(f"spoiled run {len(calls)}")
        return real(*args)

    monkeypatch.setattr(pipeline, "_reconstruct_at", first_fails)
    rec = _run(clip)
    assert calls == [0.8 * clip.K[0, 0], clip.K[0, 0]]
    assert rec.status == "ok" and rec.stats["focal_hypotheses"]["kept"] == 1
    assert rec.stats["focal_hypotheses"]["first_failed"] == "spoiled run 1"
    # both fail: the best basin's error is the one reported, after the relaxed retry
    # (sfm.retry), whose two basin runs fail too
    calls.clear()
    monkeypatch.setattr(pipeline, "_reconstruct_at",
                        lambda *args: first_fails(*args, fail_all=True))
    with pytest.raises(SfmError, match="spoiled run 1"):
        _run(clip)
    assert len(calls) == 4


@pytest.mark.parametrize("after_rotation", [False, True])
def test_a_rotation_only_best_basin_run_and_the_second_basin(monkeypatch, after_rotation):
    import sfm.pipeline as pipeline

    clip = make_synthetic_clip(4, num_frames=30, num_tracks=400, motion="orbit")
    _search_with_two_basins(monkeypatch, 0.8 * clip.K[0, 0], clip.K[0, 0])
    real = pipeline._reconstruct_at
    calls = []

    def best_ends_rotation_only(*args):
        calls.append(args[2].fx)
        rec = real(*args)
        if len(calls) == 1:
            rec.status = "pure_rotation"
        return rec

    monkeypatch.setattr(pipeline, "_reconstruct_at", best_ends_rotation_only)
    rec = _run(clip, options=PipelineOptions(
        focal_second_basin_after_rotation=after_rotation,
        retry=replace(PipelineOptions().retry, enabled=False)))
    if not after_rotation:  # the second basin's run is not even made
        assert calls == [0.8 * clip.K[0, 0]] and rec.status == "pure_rotation"
        return
    assert calls == [0.8 * clip.K[0, 0], clip.K[0, 0]]
    assert rec.status == "ok" and rec.registered.all()
    assert rec.stats["focal_hypotheses"]["first_status"] == "pure_rotation"
    assert rec.stats["focal_hypotheses"]["kept"] == 1


def test_the_second_basin_run_is_abandoned_only_when_it_heads_for_the_best_basin():
    from sfm.errors import SecondBasinAbandoned
    from sfm.pipeline import _abandon_second_basin

    second = {"self_calibration": {"best_basin_px": 200.0}}
    with pytest.raises(SecondBasinAbandoned, match="722.0 to 368.0 px"):
        _abandon_second_basin(second, 722.0, 368.0, PipelineOptions())  # nearer 200 than 722
    _abandon_second_basin(second, 722.0, 400.0, PipelineOptions())  # nearer its own start
    _abandon_second_basin(second, 722.0, 368.0,
                          PipelineOptions(focal_second_basin_abandon=False))
    _abandon_second_basin({"self_calibration": {}}, 722.0, 210.0, PipelineOptions())  # best


def test_an_abandoned_second_basin_run_is_finished_when_the_best_basin_run_failed(monkeypatch):
    import sfm.pipeline as pipeline
    from sfm import SfmError
    from sfm.errors import SecondBasinAbandoned

    clip = make_synthetic_clip(4, num_frames=30, num_tracks=400, motion="orbit")
    _search_with_two_basins(monkeypatch, 0.8 * clip.K[0, 0], clip.K[0, 0])
    real = pipeline._reconstruct_at
    told = []

    def spoiled(ts, static, camera, source, given, opts, run, stats):
        told.append(stats["self_calibration"].get("best_basin_px"))
        if camera.fx != clip.K[0, 0]:
            raise SfmError("spoiled best basin")
        if told[-1] is not None:  # told where the best basin is: it heads there
            raise SecondBasinAbandoned("abandoned")
        return real(ts, static, camera, source, given, opts, run, stats)

    monkeypatch.setattr(pipeline, "_reconstruct_at", spoiled)
    rec = _run(clip)
    assert told == [None, 0.8 * clip.K[0, 0], None]  # best, second (abandoned), second again
    assert rec.status == "ok" and rec.stats["focal_hypotheses"]["kept"] == 1
    assert rec.stats["focal_hypotheses"]["first_failed"] == "spoiled best basin"


def test_isolated_frames_are_the_few_cameras_far_from_all_others():
    from sfm.pipeline import _isolated_frames

    R = np.tile(np.eye(3), (6, 1, 1))
    path = np.array([[0.1 * k, 0.0, 0.0] for k in range(6)])  # centres along x, 0.1 apart
    assert not _isolated_frames(R, -path).any()  # t = -c for R = I
    far = path.copy()
    far[0] = [98.0, 0.0, 0.0]  # the root carrying the norm of a collapsed solution
    assert _isolated_frames(R, -far).tolist() == [True, False, False, False, False, False]
    unposed = -far
    unposed[3] = np.nan
    assert _isolated_frames(R, unposed).tolist() == [True, False, False, False, False, False]
    assert not _isolated_frames(R[:2], -far[:2]).any()  # two cameras: nothing to compare


def test_a_collapse_carried_by_the_root_leaves_it_out_and_reroots(monkeypatch):
    import sfm.pipeline as pipeline
    from sfm.global_positioning import PositioningResult
    from sfm.scene import Observations

    T = 6
    R = np.tile(np.eye(3), (T, 1, 1))
    obs = Observations(np.repeat(np.arange(4), T), np.tile(np.arange(T), 4),
                       np.zeros((4 * T, 2)), np.ones(4 * T))
    obs.frame[-3:] = 5  # frame 5 has the most observations: the next root
    points = np.array([[0.0, 0.0, 1e-12]] * 4)
    calls = []

    def fake_positioning(R_in, K, obs_in, N, root, opts):
        calls.append((root, np.isfinite(R_in).all(axis=(1, 2)).copy(), len(obs_in)))
        t = np.zeros((T, 3))
        if len(calls) == 1:  # root at 98 from five cameras on one point: collapsed
            t[:] = -np.array([98.0, 0.0, 0.0])
            t[root] = 0.0
            return PositioningResult(t, points, np.zeros(len(obs_in)), np.ones(len(obs_in)))
        t = -np.array([[0.1 * k, 0.0, 0.0] for k in range(T)])
        t[~calls[-1][1]] = np.nan
        t = t - t[root]
        pts = np.array([[0.2, 0.0, 3.0]] * 4)
        return PositioningResult(t, pts, np.zeros(len(obs_in)), np.ones(len(obs_in)))

    monkeypatch.setattr(pipeline, "global_positioning", fake_positioning)
    pos, R_used, obs_used = pipeline._position(R, np.eye(3), obs, 4, 0,
                                               pipeline.GlobalPositioningOptions())
    assert [c[0] for c in calls] == [0, 5]
    assert calls[1][1].tolist() == [False, True, True, True, True, True]
    assert not np.isfinite(R_used[0]).any() and (obs_used.frame != 0).all()
    assert np.isfinite(pos.t[1:]).all()
