"""Tests of benchmarks/end_to_end.py: metrics, aggregation, goals, tables, one slow smoke run."""

import json
import math

import numpy as np
import pytest

from benchmarks import end_to_end as e2e


def _poses(centres: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(centres), 1, 1))
    out[:, :3, 3] = centres
    return out


# --- camera_centre_spread ---------------------------------------------------------------
def test_spread_is_zero_for_a_still_camera():
    pts = np.random.default_rng(0).normal(size=(50, 3)) + [0, 0, 5]
    assert e2e.camera_centre_spread(_poses(np.zeros((10, 3))), pts) == 0.0


def test_spread_matches_closed_form_and_is_scale_free():
    # centres at +-a on x: RMS distance from the mean is a; points all at distance 10
    a = 0.3
    centres = np.array([[a, 0, 0], [-a, 0, 0]] * 5)
    dirs = np.random.default_rng(1).normal(size=(40, 3))
    pts = 10.0 * dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    value = e2e.camera_centre_spread(_poses(centres), pts)
    assert value == pytest.approx(a / 10.0, rel=1e-9)
    assert e2e.camera_centre_spread(_poses(7 * centres), 7 * pts) == pytest.approx(value)


def test_spread_skips_nan_rows_and_handles_empty():
    centres = np.array([[0.1, 0, 0], [-0.1, 0, 0], [np.nan, 0, 0]])
    pts = np.array([[0, 0, 2.0], [0, 0, -2.0], [np.nan] * 3])
    assert e2e.camera_centre_spread(_poses(centres), pts) == pytest.approx(0.05)
    assert math.isnan(e2e.camera_centre_spread(np.zeros((0, 4, 4)), pts))
    assert math.isnan(e2e.camera_centre_spread(_poses(centres), np.zeros((0, 3))))
    with pytest.raises(ValueError, match="4, 4"):
        e2e.camera_centre_spread(np.zeros((3, 3, 4)), pts)


# --- dynamic_precision --------------------------------------------------------------------
def test_dynamic_precision_counts_visible_samples_on_the_mask():
    masks = np.zeros((2, 10, 20), bool)
    masks[:, :, 10:] = True  # right half moves
    tracks = np.array([[[15, 5], [15, 5]],  # dynamic, on mask twice
                       [[2, 5], [15, 5]],  # dynamic, off then on
                       [[3, 3], [3, 3]]], float)  # static: ignored
    visible = np.array([[True, True], [True, False], [True, True]])
    is_dyn = np.array([True, True, False])
    prec, n = e2e.dynamic_precision(tracks, visible, is_dyn, masks)
    assert n == 2 and prec == pytest.approx(2 / 3)
    prec, n = e2e.dynamic_precision(tracks, visible, np.zeros(3, bool), masks)
    assert math.isnan(prec) and n == 0
    with pytest.raises(ValueError, match="shapes"):
        e2e.dynamic_precision(tracks[:, :1], visible, is_dyn, masks)


def test_dynamic_recall_and_the_labels_before_the_sfm():
    masks = np.zeros((2, 10, 20), bool)
    masks[:, :, 10:] = True
    tracks = np.array([[[15, 5], [15, 5]],  # on the mask twice, dynamic
                       [[12, 5], [12, 5]],  # on the mask twice, found moving by the SfM
                       [[18, 5], [3, 3]],  # on then off, static
                       [[3, 3], [3, 3]]], float)  # off, static
    visible = np.ones((4, 2), bool)
    is_dyn = np.array([True, True, False, False])
    assert e2e.dynamic_recall(tracks, visible, is_dyn, masks) == pytest.approx(4 / 5)
    assert math.isnan(e2e.dynamic_recall(tracks, visible, is_dyn, np.zeros_like(masks)))
    row = e2e.mask_rows(tracks, visible, is_dyn, masks, np.array([False, True, False, False]))
    assert row["dyn_precision"] == 1.0 and row["dyn_recall"] == pytest.approx(4 / 5)
    assert row["tracks_moving_after_sfm"] == 1 and row["tracks_dynamic"] == 2
    assert row["dyn_precision_seg"] == 1.0 and row["dyn_recall_seg"] == pytest.approx(2 / 5)
    same = e2e.mask_rows(tracks, visible, is_dyn, masks, None)
    assert same["dyn_recall_seg"] == same["dyn_recall"]


# --- pose_row -----------------------------------------------------------------------------
def test_pose_row_is_exact_for_a_scaled_copy_and_flags_missing_frames():
    rng = np.random.default_rng(2)
    gt = _poses(np.cumsum(rng.normal(size=(20, 3)), 0))
    t = np.arange(20) / 10.0
    est = gt.copy()
    est[:, :3, 3] *= 3.0  # Sim(3) removes the scale
    row = e2e.pose_row(t, gt, t, est)
    assert row["ate"] < 1e-9 and not row["failed"] and row["registered"] == "20/20"
    row = e2e.pose_row(t, gt, t[:10], est[:10])
    assert row["failed"] and row["registered_fraction"] == pytest.approx(0.5)


# --- aggregation and goals ----------------------------------------------------------------
def _row(group, clip, variant, ate_pct=None, failed=False, wall=10.0, na=False):
    return dict(group=group, clip=clip, variant=variant, ate_pct=ate_pct, ate=ate_pct,
                failed=None if na else failed, wall_s=None if na else wall, na=na,
                registered_fraction=None if na else (0.5 if failed else 1.0))


def test_aggregate_medians_skip_failures_and_count_na():
    rows = [_row("static", "a", "datap", 1.0), _row("static", "b", "datap", 3.0),
            _row("static", "c", "datap", failed=True), _row("static", "d", "datap", na=True)]
    (agg,) = e2e.aggregate_rows(rows)
    assert agg["clips"] == 4 and agg["na"] == 1 and agg["failures"] == 1
    assert agg["failures_str"] == "1/3" and agg["ate_pct"] == pytest.approx(2.0)
    assert agg["wall_s"] == pytest.approx(30.0)
    assert agg["registered_fraction"] == pytest.approx(2.5 / 3)


def test_mover_goal_uses_the_better_mapper_and_paired_clips():
    g = "mover_dominated"
    rows = [_row(g, "a", "datap", 1.0), _row(g, "b", "datap", 1.0, wall=5),
            _row(g, "c", "datap", failed=True),
            _row(g, "a", "colmap_global", 6.0), _row(g, "b", "colmap_global", 6.0, wall=50),
            _row(g, "c", "colmap_global", failed=True),
            _row(g, "a", "colmap_incremental", 2.0), _row(g, "b", "colmap_incremental", 2.0)]
    goals = {x["goal"]: x for x in e2e.goal_checks(rows)}
    ate = goals["ATE <= 1/3 of the better COLMAP mapper"]
    assert ate["peer"] == "colmap_incremental" and ate["met"] is False  # 1 > 2 / 3
    fail = goals["no failure where COLMAP fails"]
    assert fail["met"] is True  # the better mapper (incremental) did not fail on c
    assert goals["wall time below COLMAP global"]["met"] is True
    rows[6]["ate_pct"] = rows[7]["ate_pct"] = 4.0  # now 1 <= 4 / 3
    assert {x["goal"]: x for x in e2e.goal_checks(rows)}[ate["goal"]]["met"] is True


def test_static_goal_against_global_and_na_subject():
    rows = [_row("static", "a", "datap", na=True), _row("static", "a", "no_depth", 0.5),
            _row("static", "a", "colmap_global", 0.4)]
    assert e2e.goal_subject(rows) == "no_depth"
    assert e2e.goal_subject([*rows, _row("static", "a", "default", 0.3)]) == "default"
    (ate,) = [x for x in e2e.goal_checks(rows, "no_depth") if x["goal"].startswith("ATE")]
    assert ate["met"] is False
    (na,) = [x for x in e2e.goal_checks(rows, "datap") if x["goal"].startswith("ATE")]
    assert na["met"] is None


def test_render_tables_has_a_goal_column_and_every_group():
    rows = [_row("static", "a", "datap", 0.5), _row("static", "a", "colmap_global", 0.4),
            dict(_row("static_camera", "cup", "datap"), spread=0.01)]
    subject = e2e.goal_subject(rows)
    text = e2e.render_tables(rows, e2e.aggregate_rows(rows), e2e.goal_checks(rows), subject)
    assert "#### static\n" in text and "#### static_camera" in text
    assert "goal met?" in text and "**no**" in text and "0.0100" in text


def test_cli_rejects_unknown_variant(capsys):
    assert e2e.main(["--variants", "nope", "--clips", "0", "--real", "none"]) == 2
    assert "valid" in capsys.readouterr().err


def test_combine_merges_later_rows_over_earlier(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(dict(rows=[_row("static", "x", "datap", 1.0)])))
    b.write_text(json.dumps(dict(rows=[_row("static", "x", "datap", 2.0),
                                       _row("static", "x", "colmap_global", 3.0)])))
    out = tmp_path / "c.json"
    assert e2e.main(["--from-json", str(a), str(b), "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert [r["ate_pct"] for r in data["rows"]] == [2.0, 3.0]
    assert (tmp_path / "c.md").read_text().count("#### static") == 1


# --- smoke ------------------------------------------------------------------------------
@pytest.mark.slow
def test_smoke_one_short_clip_classical(tmp_path):
    out = tmp_path / "e2e.json"
    rc = e2e.main(["--clips", "1", "--frames", "10", "--variants", "baseline", "--real", "none",
                   "--json", str(out), "--work-dir", str(tmp_path / "work"),
                   "--images", str(tmp_path / "img")])
    assert rc == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert row["variant"] == "baseline" and row["group"] == "static"
    assert not row["failed"] and row["ate_pct"] < 5.0 and row["wall_s"] > 0


def test_all_goals_adds_the_baseline_and_the_table_shows_both():
    rows = [_row("static", "a", "datap", 0.5), _row("static", "a", "baseline", 0.3),
            _row("static", "a", "colmap_global", 0.4)]
    goals = e2e.all_goals(rows, "datap")
    ate = {g["ours"]: g["met"] for g in goals if g["goal"].startswith("ATE")}
    assert ate == {"datap": False, "baseline": True}
    text = e2e.render_tables(rows, e2e.aggregate_rows(rows), goals, "datap")
    assert text.count("ATE no worse than COLMAP global: yes") == 1


def test_still_camera_rates_from_the_median_background(tmp_path):
    import types

    import cv2

    from benchmarks.end_to_end import ClipInput, still_camera_rates

    rng = np.random.default_rng(0)
    background = rng.integers(0, 60, (120, 160, 3), dtype=np.uint8)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    for t in range(30):
        frame = background.copy()
        if t < 5:  # a bright square over (20..60, 30..70) at the start only
            frame[30:70, 20:60] = 250
        writer.write(frame)
    writer.release()
    frames = tmp_path / "frames"
    frames.mkdir()
    first = background.copy()
    first[30:70, 20:60] = 250
    cv2.imwrite(str(frames / "000000.png"), first)
    # tracks in pixels of a 2x larger input: two on the square, three on the background
    xy0 = np.array([[80, 100], [60, 80], [250, 200], [300, 40], [200, 220]], float)
    result = types.SimpleNamespace(
        image_size=(320, 240), query_frame=np.array([0, 0, 0, 0, 0]),
        tracks=np.repeat(xy0[:, None], 3, axis=1),
        is_dynamic=np.array([True, False, False, False, True]))
    clip = ClipInput("static_camera", "clip", frames, 10.0, video=video)
    rates = still_camera_rates(result, clip)
    assert rates["moving_tracks"] == 2 and rates["background_tracks"] == 3
    assert rates["moving_called_dynamic"] == 0.5
    assert rates["background_called_static"] == pytest.approx(2 / 3)
