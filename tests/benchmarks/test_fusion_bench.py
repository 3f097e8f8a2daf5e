"""The fusion benchmark's depth corruption, option parsing, and its score of exact depth
with exact cameras on a small generated clip (accuracy near zero, nearly complete)."""

import numpy as np
import pytest

synth = pytest.importorskip("synth")
from benchmarks.common import BenchmarkError  # noqa: E402
from benchmarks.fusion import consistency_option, corrupt_depth, evaluate  # noqa: E402
from runtime.fusion import FusionOptions  # noqa: E402
from runtime.multiview_depth import ConsistencyOptions  # noqa: E402


@pytest.fixture(scope="module")
def clip():
    seed = synth.eval_seeds(1)[0]  # static, sideways
    clip = synth.generate_clip(seed, num_frames=16, image_size=(128, 96), num_tracks=300)
    clip.meta.setdefault("seed", seed)
    return clip


def test_corrupt_depth_is_one_affine_map_per_frame(clip):
    out = corrupt_depth(clip.depth, seed=3, distort=False)
    for t in range(len(out)):
        A = np.column_stack([clip.depth[t].ravel(), np.ones(clip.depth[t].size)])
        (scale, shift), *_ = np.linalg.lstsq(A, out[t].ravel().astype(np.float64), rcond=None)
        assert 0.5 <= scale <= 2.0
        np.testing.assert_allclose(A @ [scale, shift], out[t].ravel(), rtol=1e-5)
    distorted = corrupt_depth(clip.depth, seed=3, distort=True)
    assert not np.allclose(distorted, out, rtol=1e-3)  # distortion and noise on top


def test_consistency_option_parsing():
    assert consistency_option(None) == FusionOptions.consistency
    assert consistency_option("off") is None
    parsed = consistency_option("0.03,1,avg", "-4,4")
    assert parsed == ConsistencyOptions(offsets=(-4, 4), rel_tol=0.03, min_agreeing=1,
                                        average=True)
    assert consistency_option("0.02,2").average is False
    for bad in ("0.02", "x,2", "0.02,99"):
        with pytest.raises(BenchmarkError):
            consistency_option(bad)


def test_exact_depth_and_cameras_score_near_perfect(clip):
    T = clip.num_frames
    rec = dict(status=np.array("ok"), cam_from_world=np.linalg.inv(clip.world_from_cam),
               registered=np.ones(T, bool), points=clip.points_world[:, 0].astype(np.float64),
               point_inlier=np.ones(len(clip.tracks), bool), K=clip.K)
    row = evaluate(clip, rec, clip.depth.astype(np.float32), FusionOptions())
    assert row["registered"] == T and row["aligned_frames"] == T
    assert row["sfm_point_err_pct"] < 1e-3 and not row["sfm_failed"]
    assert row["acc_pct"] < 0.3  # voxel means of exact points: a fraction of a voxel
    # at 128x96 the two-view voxel count leaves a quarter out (93 % from one view);
    # exact depth passes the multi-view check almost everywhere
    assert row["comp_pct"] > 70.0
    unchecked = evaluate(clip, rec, clip.depth.astype(np.float32),
                         FusionOptions(consistency=None))
    assert row["static_points"] > 0.9 * unchecked["static_points"]
    assert row["comp_pct"] > unchecked["comp_pct"] - 2.0
