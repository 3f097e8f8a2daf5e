"""Tests of the validation scores."""

import math

import numpy as np

from models.evaluate import clip_scores, dynamic_auc, dynamic_f1
from models.windows import TrackResult


def test_dynamic_f1_and_auc_known_answers():
    gt = np.array([True, True, False, False])
    assert dynamic_f1(np.array([True, False, True, False]), gt) == 0.5
    assert math.isnan(dynamic_f1(np.zeros(4, bool), np.zeros(4, bool)))
    assert dynamic_auc(np.array([0.9, 0.8, 0.1, 0.2]), gt) == 1.0
    assert dynamic_auc(np.array([0.1, 0.2, 0.9, 0.8]), gt) == 0.0
    assert math.isnan(dynamic_auc(np.ones(4), np.ones(4, bool)))


def test_clip_scores_perfect_prediction():
    rng = np.random.default_rng(0)
    tracks = rng.uniform(0, 50, (5, 6, 2)).astype(np.float32)
    visible = rng.random((5, 6)) > 0.2
    tracks[0, 3] = np.nan  # behind the camera: counts as not visible
    qf = np.zeros(5, np.int64)
    visible[:, 0] = True
    pred_vis = visible & np.isfinite(tracks).all(-1)
    res = TrackResult(tracks=np.nan_to_num(tracks), visible=pred_vis,
                      visibility=pred_vis.astype(np.float32), dynamic=np.array([1, 0, 1, 0, 0.0]))
    s = clip_scores(res, tracks, visible, np.array([1, 0, 1, 0, 0], bool), qf, (64, 48))
    assert s["delta_avg"] == 1.0 and s["oa"] == 1.0 and s["aj"] == 1.0
    assert s["dyn_f1"] == 1.0 and s["dyn_auc"] == 1.0
