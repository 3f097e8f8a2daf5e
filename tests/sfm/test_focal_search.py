import numpy as np
import pytest

from sfm import Camera, PipelineOptions, focal_search
from sfm.focal_search import (
    FocalSearchOptions,
    candidate_focals,
    reprojection_errors_sq,
    search_focal,
    select_calibration_subset,
    truncated_scores,
)
from sfm.geometry import poses_from_rt
from sfm.inputs import prepare_tracks
from sfm.pipeline import _reconstruct_subset
from sfm.scene import Reconstruction
from sfm.self_calibration import estimate_focal
from sfm.synthetic import look_at


def test_candidate_focals_span_the_fields_of_view():
    f = candidate_focals(640, 30.0, 100.0, 5, extra_px=(500.0, 1e6, np.nan))
    assert f.shape == (6,) and np.all(np.diff(f) > 0)
    assert f[0] == pytest.approx(320 / np.tan(np.radians(50)))
    assert f[-1] == pytest.approx(320 / np.tan(np.radians(15)))
    assert 500.0 in f
    # log-spaced
    g = candidate_focals(640, 30.0, 100.0, 5)
    assert np.allclose(np.diff(np.log(g)), np.log(g[1] / g[0]))
    with pytest.raises(ValueError, match="min_fov_deg"):
        candidate_focals(640, 100.0, 30.0, 5)
    with pytest.raises(ValueError, match="num"):
        candidate_focals(640, 30.0, 100.0, 1)


def test_select_calibration_subset_covers_keyframes():
    rng = np.random.default_rng(0)
    vis = np.zeros((500, 60), bool)
    start = rng.integers(0, 55, 500)
    for n, s in enumerate(start):
        vis[n, s:s + rng.integers(3, 30)] = True
    frames, tracks = select_calibration_subset(vis, 10, 100, min_per_keyframe=20)
    assert frames.shape == (10,) and frames[0] == 0 and frames[-1] == 59
    assert np.all(np.diff(tracks) > 0) and tracks.size >= 100
    seen = vis[tracks][:, frames]
    assert np.all(seen.sum(axis=1) >= 2)
    possible = vis[vis[:, frames].sum(axis=1) >= 2][:, frames].sum(axis=0)
    assert np.all(seen.sum(axis=0) >= np.minimum(20, possible))
    with pytest.raises(ValueError, match="static_visible"):
        select_calibration_subset(vis[0], 10, 100)


def test_reprojection_errors_and_truncated_scores():
    cam = Camera.centred(100, 100, 100.0)
    cfw = poses_from_rt(np.eye(3)[None].repeat(2, 0), np.array([[0, 0, 0], [-1.0, 0, 0]]))
    points = np.array([[0.0, 0.0, 10.0], [np.nan, np.nan, np.nan]])
    xy = np.zeros((2, 2, 2))
    xy[0, 0] = (49.5, 49.5)
    xy[0, 1] = (49.5 - 10.0 + 3.0, 49.5)  # 3 px off
    rec = Reconstruction(cfw, cam, points, np.array([True, False]), np.zeros(2),
                         np.ones((2, 2), bool), np.ones(2, bool), "ok", "", "given")
    e2 = reprojection_errors_sq(rec, xy, np.ones((2, 2), bool))
    assert e2[:2] == pytest.approx([0.0, 9.0]) and np.isnan(e2[2:]).all()
    s = truncated_scores(np.stack([e2, np.full(4, np.nan), [1.0, 1.0, 1.0, 1.0]]), 2.0)
    # common set: all 4 observations project in at least half of the 2 successful
    # candidates; the first pays c^2 = 4 for its two unprojected ones and its 9 px^2 is
    # truncated to 4; the failed candidate has no score
    assert s[0] == pytest.approx((0.0 + 4.0 + 4.0 + 4.0) / 4) and np.isnan(s[1]) and s[2] == 1.0
    s = truncated_scores(np.stack([e2, [1.0, 1.0, 1.0, 1.0], [1.0, 1.0, np.nan, np.nan]]), 2.0)
    assert s[0] == pytest.approx(2.0) and s[1] == 1.0  # common set: the first two


def _critical_orbit_clip(seed: int = 0, num_frames: int = 40, num_tracks: int = 400,
                         focal_px: float = 480.0):
    """Camera on a 30-degree arc around a point cloud, always looking at its centre: the
    optical axes meet in one point, a critical motion for two-view focal estimation."""
    rng = np.random.default_rng(seed)
    W, H = 640, 360
    s = np.linspace(0, 1, num_frames)
    ang = np.radians(-15 + 30 * s)
    centers = np.stack([10 * np.sin(ang), -0.5 + 0.2 * np.sin(2 * np.pi * s),
                        -10 * np.cos(ang)], axis=-1)
    target = np.zeros_like(centers)
    wfc = np.tile(np.eye(4), (num_frames, 1, 1))
    wfc[:, :3, :3] = look_at(centers, target)
    wfc[:, :3, 3] = centers
    X = rng.uniform([-4, -2, -4], [4, 2, 4], (num_tracks, 3))
    K = np.array([[focal_px, 0, (W - 1) / 2], [0, focal_px, (H - 1) / 2], [0, 0, 1]])
    R = np.swapaxes(wfc[:, :3, :3], 1, 2)
    t = -np.einsum("tij,tj->ti", R, centers)
    xc = np.einsum("tij,nj->nti", R, X) + t[None]
    uv = xc[..., :2] / xc[..., 2:3] * focal_px + K[:2, 2]
    vis = (xc[..., 2] > 0) & (uv[..., 0] > 0) & (uv[..., 0] < W - 1) & (uv[..., 1] > 0) & (
        uv[..., 1] < H - 1)
    xy = uv + rng.normal(0, 0.5, uv.shape)
    return prepare_tracks(xy, vis, (W, H)), K


def test_focal_search_beats_two_view_on_a_critical_orbit():
    ts, K = _critical_orbit_clip()
    static = ts.visible
    two_view = estimate_focal(ts, static)
    assert abs(two_view.focal_px / K[0, 0] - 1) > 0.1  # the old estimator fails here
    opts = PipelineOptions()
    opts.focal_search = FocalSearchOptions(num_candidates=8, num_keyframes=12, max_tracks=250)
    res = search_focal(ts, static, lambda sub, cam, refine: _reconstruct_subset(
        sub, cam, refine, opts), opts.focal_search)
    assert res.scores.shape == res.candidates_px.shape
    assert res.focal_px == pytest.approx(K[0, 0], rel=0.03)


def test_focal_search_gives_up_without_parallax():
    ts, _ = _critical_orbit_clip(num_frames=10, num_tracks=50)

    def fail(sub, cam, refine):
        raise RuntimeError("no reconstruction")

    res = search_focal(ts, ts.visible, fail, FocalSearchOptions(num_candidates=3))
    assert np.isnan(res.focal_px) and res.best_index == -1 and np.isnan(res.scores).all()


def test_midpoints_resolve_the_best_between_grid_points(monkeypatch):
    ts, _ = _critical_orbit_clip(num_frames=10, num_tracks=50)
    grid = candidate_focals(ts.width, 25.0, 115.0, 5)
    f_true = grid[2] ** 0.4 * grid[3] ** 0.6  # a tenth of a grid step from the midpoint
    tried = []

    class _Rec:
        status = "ok"

        def __init__(self, camera):
            self.camera = camera

    def reconstruct(sub, cam, refine):
        tried.append(cam.fx)
        return _Rec(cam)

    def errors(rec, xy, mask):  # squared log distance to the true focal, same everywhere
        return np.full(int(mask.sum()), np.log(rec.camera.fx / f_true) ** 2)

    monkeypatch.setattr(focal_search, "reprojection_errors_sq", errors)
    coarse = search_focal(ts, ts.visible, reconstruct,
                          FocalSearchOptions(num_candidates=5, refine=False,
                                             midpoint_candidates=False))
    assert coarse.focal_px == pytest.approx(grid[3]) and len(tried) == 5
    tried.clear()
    res = search_focal(ts, ts.visible, reconstruct, FocalSearchOptions(
        num_candidates=5, refine=False, midpoint_candidates=True))
    assert len(tried) == 7 and res.candidates_px.size == 7
    assert res.focal_px == pytest.approx(np.sqrt(grid[2] * grid[3]))
    assert np.all(np.diff(res.candidates_px) > 0)
