"""Tests for metrics.segmentation: hand-computed scores and the empty-set convention."""

import math

import numpy as np
import pytest

from metrics.segmentation import binary_scores


def test_hand_case_per_track():
    pred = np.array([True, True, False, False, True])
    gt = np.array([True, False, True, False, True])
    scores = binary_scores(pred, gt)
    assert (scores.tp, scores.fp, scores.fn, scores.tn) == (2, 1, 1, 1)
    assert scores.precision == pytest.approx(2 / 3, abs=1e-15)
    assert scores.recall == pytest.approx(2 / 3, abs=1e-15)
    assert scores.f1 == pytest.approx(2 / 3, abs=1e-15)
    assert scores.iou == pytest.approx(0.5, abs=1e-15)


def test_hand_case_per_pixel_with_unequal_precision_and_recall():
    gt = np.zeros((2, 3, 4), dtype=bool)
    gt[0, :, :2] = True  # 6 dynamic pixels in frame 0
    pred = np.zeros_like(gt)
    pred[0, :2, :2] = True  # 4 of them found
    pred[1, 0, 0] = True  # 1 false alarm
    scores = binary_scores(pred, gt)
    assert (scores.tp, scores.fp, scores.fn, scores.tn) == (4, 1, 2, 17)
    assert scores.precision == pytest.approx(4 / 5)
    assert scores.recall == pytest.approx(4 / 6)
    assert scores.f1 == pytest.approx(2 * 4 / (2 * 4 + 1 + 2))
    assert scores.iou == pytest.approx(4 / 7)
    flat = binary_scores(pred.ravel(), gt.ravel())
    assert flat == scores


def test_nothing_predicted():
    scores = binary_scores(np.zeros(4, dtype=bool), np.array([True, False, True, False]))
    assert math.isnan(scores.precision)
    assert scores.recall == 0.0 and scores.f1 == 0.0 and scores.iou == 0.0


def test_nothing_dynamic_in_ground_truth():
    scores = binary_scores(np.array([True, False, False]), np.zeros(3, dtype=bool))
    assert scores.precision == 0.0
    assert math.isnan(scores.recall)
    assert scores.f1 == 0.0 and scores.iou == 0.0


def test_both_empty_is_undefined():
    scores = binary_scores(np.zeros(3, dtype=bool), np.zeros(3, dtype=bool))
    assert all(math.isnan(v) for v in (scores.precision, scores.recall, scores.f1, scores.iou))
    assert scores.tn == 3


def test_perfect_prediction():
    gt = np.array([[True, False], [False, True]])
    scores = binary_scores(gt.copy(), gt)
    assert (scores.precision, scores.recall, scores.f1, scores.iou) == (1.0, 1.0, 1.0, 1.0)
    assert scores.to_dict()["tp"] == 2


def test_errors():
    with pytest.raises(TypeError, match="bool"):
        binary_scores(np.array([0, 255]), np.array([True, False]))
    with pytest.raises(ValueError, match="same shape"):
        binary_scores(np.zeros(3, dtype=bool), np.zeros(4, dtype=bool))
