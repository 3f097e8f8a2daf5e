"""The saved-tracks SfM benchmark: option overrides, and a saved synthetic clip
reconstructed from its file with its GT scored."""

import json
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from benchmarks.common import BenchmarkError
from benchmarks.end_to_end import save_tracks
from benchmarks.sfm_saved_tracks import _retry_outcome, apply_overrides, load_saved, main
from sfm.pipeline import PipelineOptions
from sfm.synthetic import make_synthetic_clip
from sfm.tum import write_tum


def test_overrides_set_nested_fields_and_reject_unknown_ones():
    opts = apply_overrides(PipelineOptions(), ["bundle_adjustment.inner_point_iterations=2",
                                               "bundle_adjustment.loss=huber",
                                               "workers=3"])
    assert opts.bundle_adjustment.inner_point_iterations == 2
    assert opts.bundle_adjustment.loss == "huber" and opts.workers == 3
    assert PipelineOptions().bundle_adjustment.inner_point_iterations == 0  # not shared
    for bad in ("bundle_adjustment.nope=1", "nope=1", "workers"):
        with pytest.raises(BenchmarkError):
            apply_overrides(PipelineOptions(), [bad])


@dataclass
class _Clip:
    name: str
    group: str
    gt_tum: Path


def test_a_saved_clip_is_reconstructed_and_scored(tmp_path):
    clip = make_synthetic_clip(3, num_frames=12, num_tracks=150, dynamic_fraction=0.0,
                               image_size=(320, 240))
    gt = tmp_path / "gt.txt"
    write_tum(gt, np.arange(12) / 24.0, clip.world_from_cam)
    # two tracks the SfM relabelled afterwards: saved as the SfM saw them
    moved = np.zeros(150, bool)
    moved[:2] = True
    seg = np.full(150, 0.1)
    result = SimpleNamespace(tracks=clip.tracks.astype(np.float32), visible=clip.visible,
                             dynamic=np.where(moved, 1.0, seg).astype(np.float32),
                             is_dynamic=moved.copy(), moving_after_sfm=moved,
                             segmentation_dynamic=seg, image_size=(320, 240), fps=24.0,
                             info={"feature_tracks": 0})
    saved = tmp_path / "tracks" / "synthetic_default.npz"
    save_tracks(saved, result, _Clip("synthetic", "static", gt))
    loaded = load_saved(saved)
    assert loaded["image_size"] == (320, 240)
    assert not loaded["is_dynamic"].any()
    np.testing.assert_array_equal(loaded["dynamic"], seg)
    assert loaded["feature_tracks"] == 0
    out = tmp_path / "out.json"
    assert main([str(saved.parent), "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    (row,) = report["rows"]
    assert row["status"] == "ok" and row["registered"] == "12/12" and not row["failed"]
    assert row["ate_pct"] < 2.0
    assert row["retry"] == "-"  # a clean run is not tried again
    assert report["totals"]["clips"] == 1 and report["totals"]["failures"] == 0
    assert main([str(tmp_path / "empty")]) == 2  # nothing saved there: one clear error


def test_the_replay_gives_feature_tracks_the_runs_sfm_settings(monkeypatch):
    import sfm
    from benchmarks.sfm_saved_tracks import run_saved

    seen = []

    def fake_reconstruct(*args, options, **kwargs):
        seen.append(options)
        raise sfm.SfmError("stop here")

    monkeypatch.setattr(sfm, "reconstruct", fake_reconstruct)
    saved = dict(tracks=np.zeros((3, 4, 2)), visible=np.ones((3, 4), bool),
                 is_dynamic=np.zeros(3, bool), dynamic=np.zeros(3), image_size=(320, 240),
                 clip="c", group="g", fps=10.0, gt_tum="")
    for added in (0, 7):
        row = run_saved(dict(saved, feature_tracks=added), PipelineOptions())
        assert row["failed"]
    assert seen[0] == PipelineOptions()
    assert not seen[1].refine_principal_point and seen[1].track_rejection.min_sigma_px >= 1.0


def test_the_retry_column_says_whether_a_second_run_was_kept():
    assert _retry_outcome(None) == "-"
    assert _retry_outcome(dict(kept=True, status="ok")) == "kept"
    assert _retry_outcome(dict(kept=False, status="pure_rotation")) == "not kept"
