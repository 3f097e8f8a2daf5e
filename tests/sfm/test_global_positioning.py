import numpy as np
import pytest
from conftest import umeyama

from sfm.geometry import invert_poses
from sfm.global_positioning import GlobalPositioningOptions, global_positioning
from sfm.inputs import prepare_tracks
from sfm.synthetic import make_synthetic_clip


@pytest.mark.parametrize("motion", ["orbit", "sideways", "forward"])
def test_exact_rotations_give_exact_centres(motion):
    clip = make_synthetic_clip(1, num_frames=24, num_tracks=200, motion=motion)
    cfw = invert_poses(clip.world_from_cam)
    R = cfw[:, :3, :3]
    ts = prepare_tracks(clip.tracks, clip.visible, clip.image_size, 1.0 - clip.dynamic)
    obs = ts.observations(ts.static_weight > 0.5)
    res = global_positioning(R, clip.K, obs, ts.num_tracks, root=0)
    assert np.allclose(res.t[0], 0)
    c_est = -np.einsum("tji,tj->ti", R, res.t)
    c_gt = clip.world_from_cam[:, :3, 3]
    s, Ra, ta = umeyama(c_est, c_gt)
    extent = np.linalg.norm(c_gt.max(0) - c_gt.min(0))
    assert np.abs((s * (Ra @ c_est.T)).T + ta - c_gt).max() / extent < 1e-4
    assert np.median(res.error_px[np.isfinite(res.error_px)]) < 1e-2


def test_root_needs_a_rotation():
    R = np.full((3, 3, 3), np.nan)
    clip = make_synthetic_clip(0, num_frames=3, num_tracks=60)
    ts = prepare_tracks(clip.tracks, clip.visible, clip.image_size)
    with pytest.raises(ValueError, match="root frame"):
        global_positioning(R, clip.K, ts.observations(), ts.num_tracks, root=0)


def test_resect_translations_recovers_known_translations():
    from sfm.geometry import so3_exp
    from sfm.global_positioning import resect_translations

    rng = np.random.default_rng(0)
    R = so3_exp(rng.normal(0, 0.1, (3, 3)))
    t_true = rng.normal(0, 0.5, (3, 3))
    X = rng.uniform([-2, -2, 6], [2, 2, 12], (40, 3))
    frame = np.repeat(np.arange(3), 40)
    Xo = np.tile(X, (3, 1))
    xc = np.einsum("mij,mj->mi", R[frame], Xo) + t_true[frame]
    m = xc[:, :2] / xc[:, 2:]
    m[5] += 0.2  # one outlier observation
    t = resect_translations(R, m, frame, Xo, 4)
    assert np.allclose(t[1:3], t_true[1:], atol=1e-8)
    assert np.allclose(t[0], t_true[0], atol=2e-3)  # the outlier is down-weighted, not out
    assert np.isnan(t[3]).all()  # no observations


def test_keeps_the_best_iterate_where_reweighting_walks_into_the_collapse():
    """Generated rotation-heavy clip, static tracks only, rotations 0.2 deg off: the first
    iterate is right (0.8 px median error) and the reweighting used to walk from it into the
    collapsed solution (points on their cameras, 10 px median error)."""
    from scipy.spatial.transform import Rotation

    import synth
    from sfm.global_positioning import truncated_mean_sq
    from sfm.inputs import static_mask
    from sfm.pipeline import _check_positioning
    from sfm.synthetic import corrupt_tracks

    clip = synth.generate_clip(1_000_000_003, render=False, num_tracks=512, num_frames=60)
    xy, labels, _ = corrupt_tracks(clip.tracks, clip.visible, clip.dynamic, clip.image_size,
                                   seed=3, mislabel_fraction=0.0)
    ts = prepare_tracks(xy, clip.visible, clip.image_size, 1.0 - labels)
    obs = ts.observations(static_mask(ts, 0.5))
    noise = np.random.default_rng(0).normal(0, np.radians(0.2), (clip.num_frames, 3))
    R = Rotation.from_rotvec(noise).as_matrix() @ invert_poses(clip.world_from_cam)[:, :3, :3]
    res = global_positioning(R, clip.K, obs, ts.num_tracks, root=0)
    _check_positioning(R, res.t, res.points, obs)  # raises when collapsed
    assert np.median(res.error_px[np.isfinite(res.error_px)]) < 1.0
    first = global_positioning(R, clip.K, obs, ts.num_tracks, root=0,
                               options=GlobalPositioningOptions(num_iterations=1))
    assert truncated_mean_sq(res.error_px, 4.0) <= truncated_mean_sq(first.error_px, 4.0) + 1e-9


def test_truncated_mean_sq_closed_form():
    from sfm.global_positioning import truncated_mean_sq

    e = np.array([1.0, 3.0, np.inf, 0.0])
    assert truncated_mean_sq(e, 2.0) == (1 + 4 + 4 + 0) / 4
    assert truncated_mean_sq(e, 2.0, np.array([1.0, 0.0, 0.0, 1.0])) == 0.5
