"""Consistent video depth: robust scale/shift fits, bilinear sampling, and per-frame scale /
shift flicker removed through static tracks of a generated clip."""

import numpy as np
import pytest

from runtime.depth_consistency import align_scale_shift, consistent_video_depth, sample_bilinear


def test_align_scale_shift_exact():
    rng = np.random.default_rng(0)
    src = rng.uniform(0.1, 3.0, 200)
    dst = 2.5 * src - 0.7
    for robust in (True, False):
        s, t = align_scale_shift(src, dst, robust=robust)
        assert s == pytest.approx(2.5, abs=1e-9) and t == pytest.approx(-0.7, abs=1e-9)


def test_align_scale_shift_outliers_and_weights():
    rng = np.random.default_rng(1)
    src = rng.uniform(0.1, 3.0, 500)
    dst = 0.4 * src + 1.5 + rng.normal(0, 1e-3, 500)
    bad = rng.random(500) < 0.25
    dst_out = dst.copy()
    dst_out[bad] = rng.uniform(-20, 20, bad.sum())
    s, t = align_scale_shift(src, dst_out, robust=True)
    assert s == pytest.approx(0.4, abs=0.01) and t == pytest.approx(1.5, abs=0.02)
    s_ls, t_ls = align_scale_shift(src, dst_out, robust=False)
    assert abs(s_ls - 0.4) + abs(t_ls - 1.5) > 0.1  # plain least squares is pulled off
    s_w, t_w = align_scale_shift(src, dst_out, weights=(~bad).astype(float), robust=False)
    assert s_w == pytest.approx(0.4, abs=1e-3) and t_w == pytest.approx(1.5, abs=1e-3)
    dst_nan = dst.copy()
    dst_nan[:10] = np.nan
    assert align_scale_shift(src, dst_nan)[0] == pytest.approx(0.4, abs=1e-3)


def test_align_scale_shift_errors():
    with pytest.raises(ValueError, match="same size"):
        align_scale_shift(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="two pairs"):
        align_scale_shift(np.ones(5), np.arange(5.0))
    with pytest.raises(ValueError, match="weights"):
        align_scale_shift(np.arange(3.0), np.arange(3.0), weights=np.ones(2))


def test_sample_bilinear_plane_and_outside():
    H, W = 7, 9
    y, x = np.mgrid[0:H, 0:W].astype(float)
    img = 2.0 * x - 3.0 * y + 1.0
    xy = np.array([[0.0, 0.0], [3.25, 4.5], [8.0, 6.0], [-0.5, 2.0], [2.0, 6.5]])
    v = sample_bilinear(img, xy)
    np.testing.assert_allclose(v[:3], 2 * xy[:3, 0] - 3 * xy[:3, 1] + 1, atol=1e-12)
    assert np.isnan(v[3:]).all()


@pytest.fixture(scope="module")
def clip():
    import synth

    c = synth.generate_clip(synth.eval_seeds(3)[2], num_frames=12, image_size=(96, 64),
                            num_tracks=300, dynamic_query_fraction=0.2)
    return dict(depth=c.depth.astype(np.float64), tracks=c.tracks.astype(np.float64),
                visible=c.visible.astype(bool), dynamic=c.dynamic.astype(bool))


def _rel_after_one_scale(pred: np.ndarray, gt: np.ndarray) -> float:
    """AbsRel after ONE scale for the whole video (per-frame flicker is not forgiven)."""
    k = np.median(gt / pred)
    return float(np.mean(np.abs(pred * k - gt) / gt))


def test_consistent_depth_removes_per_frame_scales(clip):
    gt = clip["depth"]
    rng = np.random.default_rng(0)
    scales = np.exp(rng.normal(0, 0.5, len(gt)))
    pred = gt * scales[:, None, None]
    out = consistent_video_depth(pred, clip["tracks"], clip["visible"],
                                 1.0 - clip["dynamic"])
    assert out.shape == gt.shape and out.dtype == np.float32
    assert _rel_after_one_scale(pred, gt) > 0.2
    assert _rel_after_one_scale(out, gt) < 0.03


def test_consistent_inverse_depth_removes_scale_and_shift(clip):
    gt = clip["depth"]
    rng = np.random.default_rng(1)
    inv = 1.0 / gt
    s = np.exp(rng.normal(0, 0.4, len(gt)))[:, None, None]
    t = rng.uniform(0.0, 0.3, len(gt))[:, None, None] * inv.mean()
    pred = inv * s + t
    out = consistent_video_depth(pred, clip["tracks"], clip["visible"], 1.0 - clip["dynamic"],
                                 space="inverse_depth")
    naive = 1.0 / pred
    # Remaining error: one global inverse-depth shift (the gauge), so compare by ranking.
    assert _rel_after_one_scale(out, gt) < 0.5 * _rel_after_one_scale(naive, gt)


def test_zero_weight_tracks_are_ignored(clip):
    gt = clip["depth"]
    scales = np.exp(np.random.default_rng(2).normal(0, 0.3, len(gt)))
    pred = gt * scales[:, None, None]
    static = ~clip["dynamic"]
    base = consistent_video_depth(pred, clip["tracks"][static], clip["visible"][static])
    rng = np.random.default_rng(3)
    junk = rng.uniform(0, 60, (50, len(gt), 2))
    tracks = np.concatenate([clip["tracks"][static], junk])
    visible = np.concatenate([clip["visible"][static], np.ones((50, len(gt)), bool)])
    weight = np.concatenate([np.ones(static.sum()), np.zeros(50)])
    with_junk = consistent_video_depth(pred, tracks, visible, weight)
    np.testing.assert_allclose(with_junk, base, rtol=1e-6)


def test_consistent_depth_errors(clip):
    d = clip["depth"]
    with pytest.raises(ValueError, match="space"):
        consistent_video_depth(d, clip["tracks"], clip["visible"], space="disparity")
    with pytest.raises(ValueError, match=r"tracks must be"):
        consistent_video_depth(d, clip["tracks"][:, :3], clip["visible"])
    with pytest.raises(ValueError, match=r"visible must be"):
        consistent_video_depth(d, clip["tracks"], clip["visible"][:3])
    with pytest.raises(ValueError, match=r"\[T, H, W\]"):
        consistent_video_depth(d[0], clip["tracks"], clip["visible"])
