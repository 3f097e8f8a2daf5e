import numpy as np

from sfm.geometry import invert_poses
from sfm.inputs import prepare_tracks
from sfm.synthetic import make_synthetic_clip
from sfm.triangulation import (
    TriangulationOptions,
    reprojection_errors,
    triangulate_dlt,
    triangulate_tracks,
    triangulation_angles_deg,
)


def _setup(seed=0):
    clip = make_synthetic_clip(seed, num_frames=12, num_tracks=150, motion="sideways",
                               dynamic_fraction=0.0)
    cfw = invert_poses(clip.world_from_cam)
    ts = prepare_tracks(clip.tracks.astype(np.float64), clip.visible, clip.image_size)
    return clip, cfw[:, :3, :3], cfw[:, :3, 3], ts


def test_noiseless_triangulation_is_exact():
    clip, R, t, ts = _setup()
    obs = ts.observations()
    X_gt = clip.points_world[:, 0].astype(np.float64)
    X = triangulate_dlt(R, t, clip.K, obs, ts.num_tracks)
    seen = np.bincount(obs.track, minlength=ts.num_tracks) >= 2
    # float32 tracks limit the precision
    rel = np.abs(X[seen] - X_gt[seen]) / np.linalg.norm(X_gt[seen], axis=1)[:, None]
    assert np.nanmax(rel) < 1e-4
    res = triangulate_tracks(R, t, clip.K, obs, ts.num_tracks)
    ok = res.valid
    assert ok.mean() > 0.8
    assert np.abs(res.points[ok] - X_gt[ok]).max() < 1e-3
    assert np.median(res.error_px[res.obs_inlier]) < 1e-3


def test_outlier_observations_dropped_and_angle_check():
    clip, R, t, ts = _setup(1)
    obs = ts.observations()
    bad = np.zeros(len(obs), bool)
    bad[::7] = True
    obs.xy[bad, 1] += 25.0  # gross errors across the (horizontal) epipolar lines
    res = triangulate_tracks(R, t, clip.K, obs, ts.num_tracks)
    long = np.bincount(obs.track, minlength=ts.num_tracks)[obs.track] >= 4
    assert not res.obs_inlier[bad & long].any()
    assert res.obs_inlier[~bad & long].mean() > 0.9
    strict = triangulate_tracks(R, t, clip.K, obs, ts.num_tracks,
                                TriangulationOptions(min_tri_angle_deg=179.0))
    assert not strict.valid.any()


def test_angles_and_errors_known_answer():
    R = np.stack([np.eye(3), np.eye(3)])
    t = np.array([[0.0, 0, 0], [-2.0, 0, 0]])  # second centre at x = 2
    from sfm.scene import Observations

    K = np.eye(3)
    obs = Observations(np.array([0, 0]), np.array([0, 1]), np.array([[0.0, 0.0], [-1.0, 0.0]]),
                       np.ones(2))
    X = np.array([[0.0, 0.0, 2.0]])
    assert np.allclose(triangulation_angles_deg(R, t, obs, X), 45.0)
    err, z = reprojection_errors(R, t, K, obs, X)
    assert np.allclose(err, 0) and np.allclose(z, 2)
    X_behind = -X
    err, _ = reprojection_errors(R, t, K, obs, X_behind)
    assert np.isinf(err).all()
