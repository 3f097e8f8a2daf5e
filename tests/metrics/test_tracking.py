"""Tests for metrics.tracking: TAP-Vid OA, <delta^x and AJ on hand cases and a loop reference."""

import math

import numpy as np
import pytest

from metrics.tracking import THRESHOLDS_PX, tapvid_metrics


def _clip(num_points: int = 3, num_frames: int = 6, seed: int = 0):
    """GT tracks [N, T, 2] in a 256 x 256 image, all visible, queries at frame 0."""
    rng = np.random.default_rng(seed)
    tracks = rng.uniform(20, 230, size=(num_points, num_frames, 2))
    visible = np.ones((num_points, num_frames), dtype=bool)
    return tracks, visible, np.zeros(num_points, dtype=int)


def test_perfect_prediction():
    tracks, visible, queries = _clip()
    for mode in ("first", "strided"):
        m = tapvid_metrics(
            tracks, visible, tracks.copy(), visible.copy(), queries, (256, 256), query_mode=mode
        )
        assert m.occlusion_accuracy == 1.0
        assert m.pts_within == (1.0,) * 5 and m.average_pts_within == 1.0
        assert m.jaccard == (1.0,) * 5 and m.average_jaccard == 1.0


def test_offset_of_3px():
    tracks, visible, queries = _clip()
    pred = tracks + np.array([3.0, 0.0])
    m = tapvid_metrics(tracks, visible, pred, visible, queries, (256, 256))
    assert m.pts_within == (0.0, 0.0, 1.0, 1.0, 1.0)
    assert m.average_pts_within == pytest.approx(3 / 5, abs=1e-15)
    assert m.jaccard == (0.0, 0.0, 1.0, 1.0, 1.0)  # far and visible: both FP and FN
    assert m.average_jaccard == pytest.approx(3 / 5, abs=1e-15)
    assert m.occlusion_accuracy == 1.0


def test_threshold_is_strict():
    tracks, visible, queries = _clip()
    pred = tracks + np.array([0.0, 4.0])
    m = tapvid_metrics(tracks, visible, pred, visible, queries, (256, 256))
    assert m.pts_within == (0.0, 0.0, 0.0, 1.0, 1.0)


@pytest.mark.parametrize("size, offset", [((512, 128), (6.0, 0.0)), ((512, 128), (0.0, 1.5))])
def test_rescaled_to_256(size, offset):
    tracks, visible, queries = _clip()
    tracks = tracks * np.array(size) / 256.0
    m = tapvid_metrics(tracks, visible, tracks + np.array(offset), visible, queries, size)
    assert m.average_pts_within == pytest.approx(3 / 5, abs=1e-15)  # 3 px at 256 x 256


def test_predicted_occlusion_of_a_visible_point():
    tracks, visible, queries = _clip(num_points=1, num_frames=5)
    pred_visible = visible.copy()
    pred_visible[0, 4] = False
    m = tapvid_metrics(tracks, visible, tracks, pred_visible, queries, (256, 256))
    assert m.num_evaluated == 4 and m.num_visible == 4
    assert m.occlusion_accuracy == pytest.approx(3 / 4)
    assert m.average_pts_within == 1.0  # positions are scored regardless of predicted visibility
    assert m.average_jaccard == pytest.approx(3 / 4)  # TP 3, FN 1


def test_predicted_visible_on_an_occluded_point():
    tracks, visible, queries = _clip(num_points=1, num_frames=5)
    gt_visible = visible.copy()
    gt_visible[0, 4] = False
    pred = tracks.copy()
    pred[0, 4] += 50.0  # where the occluded point is predicted does not matter for <delta
    m = tapvid_metrics(tracks, gt_visible, pred, visible, queries, (256, 256))
    assert m.num_visible == 3
    assert m.occlusion_accuracy == pytest.approx(3 / 4)
    assert m.average_pts_within == 1.0
    assert m.average_jaccard == pytest.approx(3 / 4)  # TP 3, FP 1


def test_query_modes():
    tracks, visible, _ = _clip(num_points=1, num_frames=5)
    queries = np.array([2])
    pred = tracks.copy()
    pred[0, 0] += 100.0  # wrong before the query
    pred[0, 2] += 100.0  # and at the query frame, which is never scored
    first = tapvid_metrics(tracks, visible, pred, visible, queries, (256, 256))
    assert first.num_evaluated == 2 and first.average_jaccard == 1.0
    strided = tapvid_metrics(
        tracks, visible, pred, visible, queries, (256, 256), query_mode="strided"
    )
    assert strided.num_evaluated == 4
    assert strided.average_pts_within == pytest.approx(3 / 4)
    assert strided.average_jaccard == pytest.approx(3 / 5)  # TP 3, FP 1, FN 1
    assert strided.occlusion_accuracy == 1.0


def test_non_finite_prediction_is_a_miss():
    tracks, visible, queries = _clip(num_points=1, num_frames=3)
    pred = tracks.copy()
    pred[0, 1] = np.nan
    m = tapvid_metrics(tracks, visible, pred, visible, queries, (256, 256))
    assert m.average_pts_within == pytest.approx(1 / 2)


def test_nothing_visible_gives_nan():
    tracks, visible, queries = _clip(num_frames=3)
    hidden = np.zeros_like(visible)
    m = tapvid_metrics(tracks, hidden, tracks, hidden, queries, (256, 256))
    assert m.occlusion_accuracy == 1.0
    assert math.isnan(m.average_pts_within) and math.isnan(m.average_jaccard)


def _loop_reference(gt, gt_vis, pred, pred_vis, queries, size, mode):
    """Entry-by-entry count from the paper's definitions, as a parity check."""
    scale = np.array([256.0 / size[0], 256.0 / size[1]])
    agree = total = 0
    within_counts = {d: 0 for d in THRESHOLDS_PX}
    tp = {d: 0 for d in THRESHOLDS_PX}
    fp = {d: 0 for d in THRESHOLDS_PX}
    fn = {d: 0 for d in THRESHOLDS_PX}
    visible_count = 0
    for i in range(gt.shape[0]):
        for t in range(gt.shape[1]):
            if (mode == "first" and t <= queries[i]) or (mode == "strided" and t == queries[i]):
                continue
            total += 1
            agree += gt_vis[i, t] == pred_vis[i, t]
            visible_count += gt_vis[i, t]
            dist = np.linalg.norm((pred[i, t] - gt[i, t]) * scale)
            for d in THRESHOLDS_PX:
                close = dist < d
                within_counts[d] += gt_vis[i, t] and close
                tp[d] += gt_vis[i, t] and pred_vis[i, t] and close
                fp[d] += pred_vis[i, t] and not (gt_vis[i, t] and close)
                fn[d] += gt_vis[i, t] and not (pred_vis[i, t] and close)
    delta = np.mean([within_counts[d] / visible_count for d in THRESHOLDS_PX])
    aj = np.mean([tp[d] / (tp[d] + fp[d] + fn[d]) for d in THRESHOLDS_PX])
    return agree / total, delta, aj


@pytest.mark.parametrize("mode", ["first", "strided"])
def test_matches_loop_reference_on_random_data(mode):
    rng = np.random.default_rng(3)
    n, t, size = 7, 9, (640, 360)
    gt = rng.uniform(0, 1, (n, t, 2)) * size
    pred = gt + rng.normal(scale=6.0, size=(n, t, 2))
    gt_vis = rng.uniform(size=(n, t)) < 0.7
    pred_vis = np.where(rng.uniform(size=(n, t)) < 0.2, ~gt_vis, gt_vis)
    queries = rng.integers(0, t - 1, size=n)
    m = tapvid_metrics(gt, gt_vis, pred, pred_vis, queries, size, query_mode=mode)
    oa, delta, aj = _loop_reference(gt, gt_vis, pred, pred_vis, queries, size, mode)
    assert m.occlusion_accuracy == pytest.approx(oa, abs=1e-12)
    assert m.average_pts_within == pytest.approx(delta, abs=1e-12)
    assert m.average_jaccard == pytest.approx(aj, abs=1e-12)
    assert 0.05 < aj < 0.95  # the case is not trivial


def test_to_dict_keys():
    tracks, visible, queries = _clip()
    d = tapvid_metrics(tracks, visible, tracks, visible, queries, (256, 256)).to_dict()
    assert d["pts_within_16"] == 1.0 and d["jaccard_1"] == 1.0 and d["average_jaccard"] == 1.0


def test_errors():
    tracks, visible, queries = _clip()
    with pytest.raises(ValueError, match="first"):
        tapvid_metrics(tracks, visible, tracks, visible, queries, (256, 256), query_mode="all")
    with pytest.raises(ValueError, match=r"\[3, 6, 2\]"):
        tapvid_metrics(tracks, visible, tracks[:, :5], visible, queries, (256, 256))
    with pytest.raises(TypeError, match="bool"):
        tapvid_metrics(tracks, visible, tracks, visible.astype(int), queries, (256, 256))
    with pytest.raises(ValueError, match="query_frame"):
        tapvid_metrics(tracks, visible, tracks, visible, queries + 6, (256, 256))
    with pytest.raises(ValueError, match="image_size"):
        tapvid_metrics(tracks, visible, tracks, visible, queries, (0, 256))
