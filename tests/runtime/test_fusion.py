import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

import synth
from runtime.fusion import (
    FusionOptions,
    _id_sums,  # the grouping behind fuse_static_points
    _pack_keys,
    align_depth_scale_shift,
    backproject,
    clean_cloud,
    depth_edges,
    dynamic_points,
    fuse_static,
    fuse_static_points,
    read_ply,
    write_ply,
)


@pytest.fixture(scope="module")
def clip():
    return synth.generate_clip(1_000_000_006, num_frames=10, image_size=(128, 96),
                               num_tracks=0, difficulty="few_movers", photometric=False)


def _gt_surface(clip, static: bool) -> np.ndarray:
    """Dense GT points of every frame (static part, or movers only)."""
    pts = []
    for i in range(clip.num_frames):
        mask = ~clip.masks[i] if static else clip.masks[i]
        pts.append(backproject(clip.depth[i], clip.K, clip.world_from_cam[i], mask)[0])
    return np.concatenate(pts)


def test_scale_shift_recovered_despite_outliers():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.2, 1.0, 500)
    target = 3.0 * depth + 0.5 + rng.normal(0, 0.002, 500)
    target[:50] += rng.uniform(1, 5, 50)  # 10 % gross outliers
    scale, shift, inlier = align_depth_scale_shift(depth, target)
    assert scale == pytest.approx(3.0, rel=1e-2) and shift == pytest.approx(0.5, abs=1e-2)
    assert not inlier[:50].any() and inlier[50:].mean() > 0.99
    with pytest.raises(ValueError, match="at least 3"):
        align_depth_scale_shift(np.array([1.0, np.nan]), np.array([1.0, 2.0]))


def test_backproject_inverts_projection(clip):
    world, pixels = backproject(clip.depth[3], clip.K, clip.world_from_cam[3], stride_px=7)
    cam_from_world = np.linalg.inv(clip.world_from_cam[3])
    cam = world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    proj = cam @ clip.K.T
    np.testing.assert_allclose(proj[:, :2] / proj[:, 2:], pixels, atol=1e-6)


@pytest.mark.parametrize("chunk_frames", [0, 4])
def test_fused_static_cloud_lies_on_the_true_surface(clip, chunk_frames):
    static = ~clip.masks
    points, colors = fuse_static(clip.frames, clip.depth, static, clip.K, clip.world_from_cam,
                                 FusionOptions(chunk_frames=chunk_frames))
    median_depth = float(np.median(clip.depth))
    points, colors = clean_cloud(points, colors, 0.005 * median_depth)
    assert len(points) > 2000 and colors.shape == points.shape
    assert colors.min() >= 0 and colors.max() <= 1
    distance, _ = cKDTree(_gt_surface(clip, static=True)).query(points)
    assert np.median(distance) < 0.01 * median_depth


def test_frames_without_usable_depth_are_skipped_not_fatal(clip):
    """Open3D's voxel grid raises on a frame that touches no block: such frames (all
    zero, all NaN, all masked, unposed) are skipped, and a chunk of only such frames adds
    nothing."""
    depth = clip.depth.astype(np.float32).copy()
    depth[0] = 0.0
    depth[1] = np.nan
    static = ~clip.masks
    static[2] = False
    poses = clip.world_from_cam.copy()
    poses[3] = np.nan
    points, _ = fuse_static(clip.frames, depth, static, clip.K, poses,
                            FusionOptions(chunk_frames=4))  # the first chunk fuses nothing
    distance, _ = cKDTree(_gt_surface(clip, static=True)).query(points)
    assert len(points) > 2000 and np.median(distance) < 0.01 * float(np.median(clip.depth))
    empty, colors = fuse_static(clip.frames[:4], depth[:4], static[:4], clip.K, poses[:4])
    assert empty.shape == (0, 3) and colors.shape == (0, 3)


def test_dynamic_points_lie_on_their_frames_movers(clip):
    pts, cols, frame = dynamic_points(clip.frames, clip.depth, clip.masks, clip.K,
                                      clip.world_from_cam, FusionOptions(dynamic_stride_px=1))
    assert len(pts) > 0 and len(pts) == len(cols) == len(frame)
    for i in np.unique(frame):
        mover = backproject(clip.depth[i], clip.K, clip.world_from_cam[i], clip.masks[i])[0]
        distance, _ = cKDTree(mover).query(pts[frame == i])
        assert distance.max() < 1e-6  # exactly the frame's mover pixels
    # A mover point of one frame is not on the mover of a much later frame: it moved.
    first, last = frame.min(), frame.max()
    later = backproject(clip.depth[last], clip.K, clip.world_from_cam[last], clip.masks[last])[0]
    assert np.median(cKDTree(later).query(pts[frame == first])[0]) > 1e-3


def test_ply_round_trip_keeps_frame_index(tmp_path):
    pts = np.random.default_rng(1).normal(size=(20, 3))
    cols = np.full((20, 3), 0.5)
    write_ply(tmp_path / "d.ply", pts, cols, np.arange(20))
    back = read_ply(tmp_path / "d.ply")
    np.testing.assert_allclose(back["positions"], pts, atol=1e-6)
    np.testing.assert_array_equal(back["frame_index"], np.arange(20))
    write_ply(tmp_path / "s.ply", pts, cols)
    assert "frame_index" not in read_ply(tmp_path / "s.ply")
    np.testing.assert_allclose(read_ply(tmp_path / "s.ply")["colors"], cols, atol=1 / 255)
    write_ply(tmp_path / "e.ply", np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    empty = read_ply(tmp_path / "e.ply")  # a scene without movers: a valid empty file
    assert empty["positions"].shape == (0, 3) and empty["frame_index"].shape == (0,)
    import open3d as o3d

    assert len(o3d.io.read_point_cloud(str(tmp_path / "d.ply")).points) == 20  # viewers
    with pytest.raises(ValueError, match="colours"):
        write_ply(tmp_path / "x.ply", pts, cols[:3])


def test_depth_edges_mark_both_sides_of_a_jump_only():
    depth = np.ones((6, 8))
    depth[:, 4:] = 2.0
    depth[0, 0] = np.nan
    edges = depth_edges(depth, 0.1)
    assert edges[:, 3].all() and edges[:, 4].all()
    assert not edges[:, [2, 6]].any() and not edges[0, 0]  # NaN pixel itself is not kept
    assert edges[1, 0] and edges[0, 1]  # next to a hole
    ramp = np.tile(np.linspace(1, 1.2, 8), (6, 1))  # a slanted plane: 3 % per pixel
    assert not depth_edges(ramp, 0.1).any() and depth_edges(ramp, 0.01).any()


def test_voxel_fusion_lies_on_the_surface_and_needs_two_views(clip):
    static = ~clip.masks
    median_depth = float(np.median(clip.depth))
    points, colors = fuse_static_points(clip.frames, clip.depth, static, clip.K,
                                        clip.world_from_cam, FusionOptions(min_views=2))
    assert len(points) > 2000 and colors.shape == points.shape
    assert colors.min() >= 0 and colors.max() <= 1
    distance, _ = cKDTree(_gt_surface(clip, static=True)).query(points)
    assert np.median(distance) < 0.005 * median_depth  # voxel means of exact depth
    # a stray surface in one frame only (frame 3 pushed 30 % back) leaves no voxels
    stray = clip.depth.copy()
    stray[3] *= 1.3
    far, _ = cKDTree(_gt_surface(clip, static=True)).query(
        fuse_static_points(clip.frames, stray, static, clip.K, clip.world_from_cam,
                           FusionOptions(min_views=2))[0])
    assert np.mean(far > 0.05 * median_depth) < 0.01
    one_view, _ = fuse_static_points(clip.frames, stray, static, clip.K, clip.world_from_cam,
                                     FusionOptions(min_views=1))
    assert len(one_view) > len(points)
    # folding the per-frame rows every 3 frames changes nothing but memory
    chunked, _ = fuse_static_points(clip.frames, clip.depth, static, clip.K,
                                    clip.world_from_cam, FusionOptions(chunk_frames=3))
    np.testing.assert_allclose(np.sort(chunked, axis=0), np.sort(points, axis=0), atol=1e-9)
    nothing = fuse_static_points(clip.frames[:1], clip.depth[:1], static[:1], clip.K,
                                 clip.world_from_cam[:1], FusionOptions(min_views=2))[0]
    assert len(nothing) == 0
    # frames read and summed in two forked workers: the same cloud, in the same order
    reported = []
    forked, forked_colors = fuse_static_points(clip.frames, clip.depth, static, clip.K,
                                               clip.world_from_cam, FusionOptions(min_views=2),
                                               progress=reported.append, workers=2)
    np.testing.assert_array_equal(forked, points)
    np.testing.assert_array_equal(forked_colors, colors)
    assert sum(reported) == clip.num_frames


def test_fusion_options_are_checked():
    with pytest.raises(ValueError, match="static_method"):
        FusionOptions(static_method="mesh")
    with pytest.raises(ValueError, match="min_views"):
        FusionOptions(min_views=0)
    with pytest.raises(ValueError, match="voxel_frac"):
        FusionOptions(voxel_frac=0)
    with pytest.raises(ValueError, match="edge_rel"):
        FusionOptions(edge_rel=-1)
    with pytest.raises(ValueError, match="chunk_frames"):
        FusionOptions(chunk_frames=-1)


def test_voxel_ids_pack_in_range_keys_and_sum_rows_per_key():
    rng = np.random.default_rng(3)
    keys = rng.integers(-5, 5, size=(2000, 3))
    values = rng.normal(size=(2000, 2))
    ids, packable = _pack_keys(keys)
    assert packable.all() and (ids >= 0).all()
    assert len(np.unique(ids)) == len(np.unique(keys, axis=0))  # one id per key
    unique, sums = _id_sums(ids, values)
    assert np.all(np.diff(unique) > 0)
    for row in (0, 17, len(unique) - 1):
        np.testing.assert_allclose(sums[row], values[ids == unique[row]].sum(axis=0))
    far = keys.copy()
    far[0] = (1 << 30, 0, 0)  # beyond the packed range: flagged
    assert _pack_keys(far)[1].tolist() == [False] + [True] * 1999


def test_the_voxel_tables_split_by_key_give_the_single_tables_cloud(clip, monkeypatch):
    import runtime.fusion as fusion

    static = ~clip.masks
    depth = clip.depth.copy()
    depth[2] *= 1.05  # frames that disagree a little: voxels with 1, 2 and more views
    depth[5, :, :20] *= 1e9  # strays a million voxels away: left out, not an error
    options = FusionOptions(min_views=2, chunk_frames=3, max_depth_frac=1e12)
    split = fuse_static_points(clip.frames, depth, static, clip.K, clip.world_from_cam,
                               options)
    monkeypatch.setattr(fusion, "_VOXEL_PARTS", 1)
    single = fuse_static_points(clip.frames, depth, static, clip.K, clip.world_from_cam,
                                options)
    for a, b in zip(split, single, strict=True):
        np.testing.assert_array_equal(a, b)
    assert len(split[0]) > 2000


def test_open3d_imported_without_ml_and_visualization_which_still_load_on_request():
    # a fresh interpreter: this process may have imported open3d already
    code = ("import sys\n"
            "from runtime.fusion import _open3d\n"
            "o3d = _open3d()\n"
            "for sub in ('ml', 'visualization'):\n"
            "    assert 'open3d.' + sub not in sys.modules and not hasattr(o3d, sub), sub\n"
            "assert 'dash' not in sys.modules\n"
            "assert o3d.t.geometry.PointCloud is not None\n"
            "assert len(o3d.geometry.PointCloud().voxel_down_sample(0.1).points) == 0\n"
            "import open3d.ml\n"
            "assert hasattr(open3d.ml, 'datasets')\n"
            "import open3d.visualization\n"
            "assert hasattr(open3d.visualization, 'draw_plotly')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parents[2], timeout=120)
    assert done.returncode == 0, done.stderr
