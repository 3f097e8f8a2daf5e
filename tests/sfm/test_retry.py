from types import SimpleNamespace

import numpy as np
import pytest

from sfm import PipelineOptions, SfmError, reconstruct
from sfm.retry import RetryOptions, needs_retry, relaxed_options, retry_is_better
from sfm.synthetic import make_synthetic_clip


def _outcome(status: str, registered: int, frames: int = 48) -> SimpleNamespace:
    return SimpleNamespace(status=status, registered=np.arange(frames) < registered,
                           num_frames=frames)


def test_which_runs_are_retried_and_which_retries_are_kept():
    opts = RetryOptions()
    assert needs_retry(None, opts)  # no reconstruction at all
    assert needs_retry(_outcome("pure_rotation", 48), opts)
    assert needs_retry(_outcome("ok", 38), opts)  # 79 % registered
    assert not needs_retry(_outcome("ok", 39), opts)  # 81 %
    assert not needs_retry(_outcome("static_camera", 48), opts)  # an answer, not a failure
    assert not needs_retry(_outcome("pure_rotation", 48), RetryOptions(enabled=False))
    assert retry_is_better(_outcome("ok", 39), opts)
    assert not retry_is_better(_outcome("ok", 38), opts)
    assert not retry_is_better(_outcome("pure_rotation", 48), opts)


def test_relaxed_options_change_only_the_view_graph_thresholds():
    opts = PipelineOptions(workers=2)
    relaxed = relaxed_options(opts)
    assert relaxed.view_graph.relative_pose.min_parallax_px == opts.retry.min_parallax_px
    assert relaxed.view_graph.min_covisible_tracks == opts.retry.min_covisible_tracks
    assert relaxed.view_graph_filter.min_inliers == opts.retry.min_inliers
    assert not relaxed.retry.enabled  # one retry, never a chain
    # the caller's options are untouched and everything else is carried over
    assert opts.view_graph.relative_pose.min_parallax_px == 1.5 and opts.retry.enabled
    assert relaxed.workers == 2 and relaxed.view_graph.strides == opts.view_graph.strides
    assert relaxed.view_graph_filter.min_inlier_ratio == opts.view_graph_filter.min_inlier_ratio


def _few_tracks_in_common(seed: int = 0):
    """26 noisy tracks seen in every frame of a 12-frame orbit: fewer in common than the
    view graph's default 30 per pair, more than the retry's 15."""
    clip = make_synthetic_clip(seed, num_frames=12, num_tracks=800, motion="orbit",
                               dynamic_fraction=0.0)
    keep = np.flatnonzero(clip.visible.all(axis=1))[:26]
    assert len(keep) == 26
    xy = clip.tracks[keep] + np.random.default_rng(seed).normal(0, 0.3, (26, 12, 2))
    return clip, xy, clip.visible[keep]


def test_a_clip_with_few_tracks_in_common_is_rescued_by_the_retry():
    clip, xy, visible = _few_tracks_in_common()
    with pytest.raises(SfmError, match="no frame pair"):
        reconstruct(xy, visible, clip.image_size,
                    options=PipelineOptions(retry=RetryOptions(enabled=False)))
    stages = []
    rec = reconstruct(xy, visible, clip.image_size,
                      progress=lambda stage, fraction: stages.append(stage))
    assert rec.status == "ok" and rec.registered.all()
    assert stages[0] == "self_calibration" and stages[-1] == "final_triangulation (retry)"
    assert rec.camera.fx == pytest.approx(clip.K[0, 0], rel=0.05)
    retry = rec.stats["retry"]
    assert retry["kept"] and retry["first"]["status"] == "error"
    assert retry["registered"] == 12 and retry["seconds"] > 0
    assert "second run with relaxed pair thresholds" in rec.message
    assert list(rec.timings_s)[0] == "first_attempt"


def test_a_retry_that_fails_too_leaves_the_first_error():
    clip, xy, visible = _few_tracks_in_common()
    strict = RetryOptions(min_covisible_tracks=30)  # the retry as strict as the first run
    with pytest.raises(SfmError, match="no frame pair"):
        reconstruct(xy, visible, clip.image_size, options=PipelineOptions(retry=strict))
