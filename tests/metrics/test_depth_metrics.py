"""Depth metrics: AbsRel, delta1 and per-frame scale/shift alignment against closed forms."""

import numpy as np
import pytest

from metrics.depth import abs_rel, align_prediction, delta1, depth_errors, transferred_errors


def _gt(H=12, W=16, seed=0):
    return np.random.default_rng(seed).uniform(1.0, 30.0, (H, W))


def test_abs_rel_and_delta1_closed_form():
    gt = np.array([1.0, 2.0, 4.0, 10.0])
    pred = np.array([1.1, 2.0, 2.0, 13.0])
    assert abs_rel(pred, gt) == pytest.approx((0.1 + 0 + 0.5 + 0.3) / 4)
    assert delta1(pred, gt) == pytest.approx(2 / 4)  # 1.1, 1.0 pass; 2.0 (x2), 1.3 fail
    assert abs_rel(gt, gt) == 0.0 and delta1(gt, gt) == 1.0


def test_alignment_recovers_inverse_affine_exactly():
    gt = _gt()
    pred_inv = 3.0 / gt + 0.05  # inverse depth up to scale and shift
    aligned = align_prediction(1.0 / pred_inv, gt)
    np.testing.assert_allclose(aligned, gt, rtol=1e-8)
    scores = depth_errors((1.0 / pred_inv)[None].repeat(3, 0), gt[None].repeat(3, 0))
    assert scores["abs_rel"] == pytest.approx(0.0, abs=1e-8) and scores["delta1"] == 1.0


def test_scale_alignment_and_none():
    gt = _gt(seed=1)
    np.testing.assert_allclose(align_prediction(gt * 0.2, gt, align="scale"), gt, rtol=1e-9)
    assert depth_errors(gt * 0.2, gt, align="none")["abs_rel"] == pytest.approx(0.8)
    # A constant prediction gets the best constant after alignment: not zero error.
    assert depth_errors(np.ones_like(gt), gt)["abs_rel"] > 0.3


def test_invalid_pixels_are_ignored():
    gt = _gt(seed=2)
    pred = gt.copy()
    gt_bad = gt.copy()
    gt_bad[:2] = np.nan
    pred[:2] = 1e6
    assert depth_errors(pred, gt_bad)["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    valid = np.ones_like(gt, bool)
    valid[:2] = False
    assert depth_errors(pred, gt, valid=valid)["delta1"] == pytest.approx(1.0)


def test_transferred_errors_closed_form():
    # static pixels exact up to scale, movers twice as far: the static fit carries the scale
    # over, so the movers come out exactly 2x too far (AbsRel 1, delta1 0, bias log 2)
    T, H, W = 3, 12, 16
    gt = np.stack([_gt(H, W, seed=s) for s in range(T)])
    movers = np.zeros((T, H, W), bool)
    movers[:, 4:8, 5:10] = True
    gt[movers] = np.clip(gt[movers], 1.0, 10.0)  # 2x stays below the static max (clamp)
    pred = 0.5 * np.where(movers, 2.0 * gt, gt)
    static = ~movers
    movers[2, 4:8, 5:10] = False
    movers[2, 0, 0] = True  # one mover pixel: frame 2 does not qualify
    out = transferred_errors(pred, gt, static, movers)
    assert out["frames"] == 2
    assert out["abs_rel"] == pytest.approx(1.0)
    assert out["delta1"] == 0.0
    assert out["log_bias"] == pytest.approx(np.log(2.0))
    same = transferred_errors(pred, gt, static, static)
    assert same["frames"] == 3 and same["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    assert same["log_bias"] == pytest.approx(0.0, abs=1e-9)
    none = transferred_errors(pred, gt, static, np.zeros_like(movers))
    assert none["frames"] == 0 and np.isnan(none["abs_rel"])


def test_errors():
    with pytest.raises(ValueError, match="same shape"):
        abs_rel(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="align must be one of"):
        align_prediction(np.ones((2, 2)), np.ones((2, 2)), align="median")
    with pytest.raises(ValueError, match="no valid pixels"):
        align_prediction(np.ones((2, 2)), np.full((2, 2), np.nan))
