"""Scene fusion: per-frame alignment onto SfM points, masks from tracks, fusion inputs I/O."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree

import synth
from runtime.depth_correction import CorrectionOptions
from runtime.fusion import FusionOptions, backproject
from runtime.multiview_depth import ConsistencyOptions
from runtime.photometric_depth import PhotometricOptions
from runtime.results import Result
from runtime.scene_fusion import (
    FUSION_INPUTS_FILE,
    FusionInputs,
    FusionInputsMissing,
    align_frame_depths,
    aligned_sigma,
    depth_agreement,
    dynamic_masks,
    fuse_inputs,
    inputs_depth_agreement,
    load_fusion_inputs,
    mask_radius_for,
    save_fusion_inputs,
    static_fusion_frames,
)


@pytest.fixture(scope="module")
def clip():
    return synth.generate_clip(1_000_000_002, num_frames=8, image_size=(128, 96),
                               num_tracks=400, difficulty="many_movers", photometric=False)


def _affine(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth with a known scale and shift per frame, and those (scale, shift) [T, 2]."""
    T = len(depth)
    ab = np.column_stack([np.linspace(0.5, 2.0, T), np.linspace(-0.3, 0.4, T)])
    return (depth - ab[:, 1, None, None]) / ab[:, 0, None, None], ab


def _inputs(clip, depth: np.ndarray) -> FusionInputs:
    static = ~clip.dynamic
    points = np.where(static[:, None], clip.points_world[:, 0], np.nan)
    return FusionInputs(frames=clip.frames, depth=depth, K=clip.K,
                        world_from_cam=clip.world_from_cam,
                        registered=np.ones(clip.num_frames, bool),
                        tracks=clip.tracks.astype(np.float64), visible=clip.visible,
                        is_dynamic=clip.dynamic, sfm_points=points, point_ok=static,
                        image_size=clip.image_size,
                        mask_radius_px=mask_radius_for(clip.visible, clip.image_size))


def test_alignment_undoes_a_per_frame_scale_and_shift(clip):
    rel, ab = _affine(clip.depth)
    inputs = _inputs(clip, rel)
    cam_from_world = np.linalg.inv(clip.world_from_cam)
    cam_from_world[2] = np.nan  # an unregistered frame stays unaligned
    aligned, fit = align_frame_depths(rel, inputs.tracks, clip.visible, inputs.sfm_points,
                                      inputs.point_ok, cam_from_world)
    assert np.isnan(aligned[2]).all() and np.isnan(fit[2]).all()
    good = [t for t in range(clip.num_frames) if t != 2]
    median = float(np.median(clip.depth))
    np.testing.assert_allclose(fit[good, 0], ab[good, 0], rtol=0.02)
    np.testing.assert_allclose(fit[good, 1], ab[good, 1], atol=0.01 * median)
    err = np.abs(aligned[good] - clip.depth[good]) / clip.depth[good]
    assert np.nanmedian(err) < 0.01
    assert np.all(fit[good, 4] < 0.01)  # held-out error of an exact affine depth


def test_the_held_out_error_measures_a_distorted_depth(clip):
    rel, _ = _affine(clip.depth)
    h, w = rel.shape[1:]
    bend = 1 + 0.1 * np.sin(np.linspace(0, 3 * np.pi, w))[None, None, :]  # +-10 % in x
    inputs = _inputs(clip, rel * bend)
    cam_from_world = np.linalg.inv(clip.world_from_cam)
    args = (inputs.depth, inputs.tracks, clip.visible, inputs.sfm_points, inputs.point_ok,
            cam_from_world)
    plain, fit_plain = align_frame_depths(*args)
    fixed, fit_fixed = align_frame_depths(*args, correction=CorrectionOptions())
    assert np.all(fit_plain[:, 4] > 0.02) and np.isnan(fit_plain[:, 3]).all()
    assert np.all(fit_fixed[:, 3] < fit_plain[:, 4])
    def err(a):
        return np.nanmedian(np.abs(a / clip.depth - 1)[~clip.masks])
    assert err(fixed) < 0.6 * err(plain)


def test_a_depth_map_that_disagrees_with_the_points_is_not_aligned(clip):
    rel, _ = _affine(clip.depth)
    rng = np.random.default_rng(3)
    rel[4] = rng.permutation(rel[4].ravel()).reshape(rel[4].shape)  # no relation to the scene
    inputs = _inputs(clip, rel)
    cam_from_world = np.linalg.inv(clip.world_from_cam)
    args = (rel, inputs.tracks, clip.visible, inputs.sfm_points, inputs.point_ok,
            cam_from_world)
    kept, fit_kept = align_frame_depths(*args)  # no gate: frame 4 gets a (bad) fit
    gated, fit = align_frame_depths(*args, max_rel_residual=0.2)
    assert np.isfinite(fit_kept[4, [0, 1, 2, 4]]).all() and np.isfinite(kept[4]).any()
    assert np.isnan(gated[4]).all() and np.isnan(fit[4]).all()
    others = [t for t in range(clip.num_frames) if t != 4]
    np.testing.assert_array_equal(fit[others], fit_kept[others])
    with pytest.raises(ValueError, match="max_align_residual"):
        FusionOptions(max_align_residual=-0.1)


def test_masks_from_tracks_cover_the_movers(clip):
    radius = mask_radius_for(clip.visible, clip.image_size)
    assert 2 < radius < 40
    masks = dynamic_masks(clip.tracks, clip.visible, clip.dynamic, clip.image_size, radius)
    assert masks.shape == clip.masks.shape
    inter = (masks & clip.masks).sum()
    assert inter / clip.masks.sum() > 0.5  # most mover pixels found
    assert (masks & ~clip.masks).sum() < 0.05 * (~clip.masks).sum()  # little static lost


def test_fused_scene_lies_on_the_true_surfaces(clip):
    rel, _ = _affine(clip.depth)
    cloud, aligned, fit = fuse_inputs(_inputs(clip, rel),
                                      FusionOptions(dynamic_stride_px=1, voxel_frac=0.01))
    median = float(np.median(clip.depth))
    surface = np.concatenate([backproject(clip.depth[t], clip.K, clip.world_from_cam[t],
                                          ~clip.masks[t])[0] for t in range(clip.num_frames)])
    assert len(cloud.static_points) > 1000
    assert np.median(cKDTree(surface).query(cloud.static_points)[0]) < 0.01 * median
    assert len(cloud.dynamic_points) > 0
    for t in np.unique(cloud.dynamic_frame)[:3]:
        mover = backproject(clip.depth[t], clip.K, clip.world_from_cam[t], clip.masks[t])[0]
        d = cKDTree(mover).query(cloud.dynamic_points[cloud.dynamic_frame == t])[0]
        assert np.median(d) < 0.02 * median
    static_only, _, _ = fuse_inputs(_inputs(clip, rel),
                                    FusionOptions(dynamic=False, voxel_frac=0.03))
    assert len(static_only.dynamic_points) == 0 and len(static_only.static_points) > 300


def test_static_frames_are_evenly_spaced_among_the_usable_ones():
    usable = np.ones(10, bool)
    usable[[0, 5]] = False
    np.testing.assert_array_equal(static_fusion_frames(usable, 3), [1, 6, 9])
    assert static_fusion_frames(usable, 0) is None  # 0: every frame
    assert static_fusion_frames(usable, 8) is None  # no more usable frames than that
    with pytest.raises(ValueError, match="max_static_frames"):
        FusionOptions(max_static_frames=-1)


def test_a_static_cloud_from_fewer_frames_keeps_every_frames_dynamic_points(clip):
    rel, _ = _affine(clip.depth)
    # neighbours near enough for 8 frames, in the sweep and (among the 4 chosen) the check
    options = FusionOptions(dynamic_stride_px=1, voxel_frac=0.01, max_static_frames=4,
                            photometric=PhotometricOptions(offsets=(-2, -1, 1, 2)),
                            consistency=ConsistencyOptions(offsets=(-2, -1, 1, 2)))
    reported = []
    cloud, aligned, _ = fuse_inputs(_inputs(clip, rel), options, progress=reported.append)
    full, aligned_full, _ = fuse_inputs(_inputs(clip, rel), replace(options,
                                                                   max_static_frames=0))
    chosen = static_fusion_frames(np.ones(clip.num_frames, bool), 4)
    np.testing.assert_array_equal(chosen, [0, 2, 5, 7])
    others = np.setdiff1d(np.arange(clip.num_frames), chosen)
    # the chosen frames refined as in the full run; the others keep their aligned depth
    np.testing.assert_array_equal(aligned[chosen], aligned_full[chosen])
    assert not np.array_equal(aligned[others], aligned_full[others], equal_nan=True)
    plain, _ = align_frame_depths(rel, _inputs(clip, rel).tracks, clip.visible,
                                  _inputs(clip, rel).sfm_points, ~clip.dynamic,
                                  np.linalg.inv(clip.world_from_cam), options.max_align_residual,
                                  options.correction)
    np.testing.assert_allclose(aligned[others], plain[others], rtol=1e-6)
    median = float(np.median(clip.depth))
    surface = np.concatenate([backproject(clip.depth[t], clip.K, clip.world_from_cam[t],
                                          ~clip.masks[t])[0] for t in range(clip.num_frames)])
    assert 0.3 * len(full.static_points) < len(cloud.static_points) < len(full.static_points)
    assert np.median(cKDTree(surface).query(cloud.static_points)[0]) < 0.01 * median
    np.testing.assert_array_equal(np.unique(cloud.dynamic_frame),
                                  np.unique(full.dynamic_frame))
    assert sum(reported) == clip.num_frames * 3  # the photometric, static and dynamic passes


def _result(clip, rel: np.ndarray) -> Result:
    scale = 2.0  # input pixels = 2 x work pixels
    tracks = (clip.tracks + 0.5) * scale - 0.5
    T, N = clip.num_frames, clip.tracks.shape[0]
    points = np.where(~clip.dynamic[:, None], clip.points_world[:, 0], np.nan)
    return Result(image_size=(2 * clip.width, 2 * clip.height), fps=24.0,
                  world_from_cam=clip.world_from_cam, registered=np.ones(T, bool),
                  intrinsics=(1.0, 1.0, 1.0, 1.0), status="ok", message="",
                  tracks=tracks, visible=clip.visible, dynamic=clip.dynamic.astype(np.float32),
                  is_dynamic=clip.dynamic, query_frame=np.zeros(N, np.int64),
                  points=np.zeros((0, 3)), colors=np.zeros((0, 3)),
                  frame_index=np.zeros(0, np.int32), sfm_points=points,
                  work_frames=clip.frames, work_K=clip.K, depth_maps=rel,
                  aligned_depth=clip.depth)


def test_fusion_inputs_round_trip(clip, tmp_path):
    rel, _ = _affine(clip.depth)
    save_fusion_inputs(_result(clip, rel), tmp_path)
    back = load_fusion_inputs(tmp_path)
    np.testing.assert_allclose(back.tracks, clip.tracks, atol=1e-4)  # back in work pixels
    np.testing.assert_allclose(back.depth, rel, rtol=2e-3)  # float16
    np.testing.assert_array_equal(back.frames, clip.frames)
    assert back.image_size == (2 * clip.width, 2 * clip.height)
    assert back.work_size == clip.image_size
    np.testing.assert_array_equal(back.point_ok, ~clip.dynamic)
    depth0 = np.load(tmp_path / "depth" / "000000.npy")
    np.testing.assert_allclose(depth0, clip.depth[0])
    assert len(list((tmp_path / "depth").glob("*.npy"))) == clip.num_frames


def test_missing_or_broken_inputs_give_clear_errors(tmp_path):
    with pytest.raises(FusionInputsMissing, match="--save-depth"):
        load_fusion_inputs(tmp_path)
    np.savez(tmp_path / FUSION_INPUTS_FILE, frames=np.zeros((2, 4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="missing"):
        load_fusion_inputs(tmp_path)


def test_the_aligned_depths_uncertainty_grows_away_from_the_points():
    depth = np.full((48, 64), 2.0)
    xy = np.array([[x, y] for y in range(2, 48, 4) for x in range(2, 20, 4)], np.float64)
    fit = np.array([1.0, 0.0, len(xy), 0.01, 0.08])  # corrected / plain held-out errors
    sigma = aligned_sigma(depth, xy, np.full(len(xy), 2.0), fit, CorrectionOptions())
    assert sigma[24, 10] == pytest.approx(0.01, abs=0.005)  # among the points
    assert sigma[24, 62] == pytest.approx(0.08, abs=0.005)  # far from every point
    plain = aligned_sigma(depth, xy, np.full(len(xy), 2.0), fit, None)
    np.testing.assert_array_equal(plain, 0.08)


def test_depth_agreement_is_the_log_depth_correlation(clip):
    rel, _ = _affine(clip.depth)
    inputs = _inputs(clip, np.exp(2.0 * np.log(clip.depth) + 1.0))  # same order, other scale
    cam_from_world = np.linalg.inv(clip.world_from_cam)
    np.testing.assert_allclose(inputs_depth_agreement(inputs), 1.0, atol=0.02)
    args = (inputs.tracks, clip.visible, inputs.sfm_points, inputs.point_ok, cam_from_world)
    np.testing.assert_allclose(depth_agreement(1.0 / clip.depth, *args), -1.0, atol=0.02)
    affine = depth_agreement(rel, *args)  # a shift bends the log: still clearly positive
    assert np.all(affine > 0.8)
    few = inputs.point_ok & (np.arange(len(inputs.point_ok)) < 20)  # under 8 points a frame
    assert np.isnan(depth_agreement(clip.depth, inputs.tracks, clip.visible,
                                    inputs.sfm_points, few, cam_from_world)).any()
