"""The lent-GPU training round, run on the CPU with tiny budgets: every part trains, and OUT
holds what the device tool brings back (flat, at most 8 files, each loadable)."""

import json

import pytest

from models.depth import DepthNet, load_depth_model
from models.device_round import HELD_OUT_SEEDS, main, trainer_command, training_seed_ranges
from models.predictor import DatapTracker, load_tracker
from models.segmentation import SegmentationHead, load_segmenter


def test_a_tiny_round_on_the_cpu_writes_loadable_checkpoints(tmp_path):
    out = tmp_path / "out"
    code = main(["--out", str(out), "--work", str(tmp_path / "work"),
                 "--cache", str(tmp_path / "cache"), "--device", "cpu", "--minutes", "0.1",
                 "--clips", "3", "--val-clips", "1", "--workers", "2", "--min-clips", "1",
                 "--depth-set", "val_clips=1", "--depth-set", "batch_size=2",
                 "--tracker-set", "val_clips=1", "--tracker-set", "val_tracks=16",
                 "--segmentation-set", "val_clips=1"])
    assert code == 0
    files = sorted(p.name for p in out.iterdir())
    assert files == ["depth_last.pt", "depth_log.jsonl", "round.json", "round.log",
                     "segmentation_last.pt", "segmentation_log.jsonl", "tracker_last.pt",
                     "tracker_log.jsonl"]
    assert all(p.is_file() for p in out.iterdir()) and len(files) <= 8
    record = json.loads((out / "round.json").read_text())
    for part in ("depth", "tracker", "segmentation"):
        run = record["runs"][part]
        assert run["exit_code"] == 0 and run["weights"] and run["steps"] >= 1
        assert run["seconds"] < 120  # the budget (6 s) plus start-up, not the 10**6 steps
    assert isinstance(load_depth_model(out / "depth_last.pt"), DepthNet)
    assert isinstance(load_tracker(out / "tracker_last.pt"), DatapTracker)
    assert isinstance(load_segmenter(out / "segmentation_last.pt"), SegmentationHead)
    assert len(list((tmp_path / "cache" / "geo_train_256x192").glob("clip_*.npz"))) == 3


def test_trainer_commands_follow_the_time_and_the_cache(tmp_path):
    cmd = trainer_command("tracker", tmp_path, tmp_path / "c", 5.0, "cuda", 1, ["lr=0.1"])
    assert cmd[1:3] == ["-m", "models.train"] and "--init-from" in cmd
    assert "--schedule-by-time" in cmd and cmd[cmd.index("--max-minutes") + 1] == "5.0"
    assert f"cache_dir={tmp_path / 'c' / 'geo_train_256x192'}" in cmd and cmd[-1] == "lr=0.1"
    assert trainer_command("depth", tmp_path, tmp_path, 1.0, "cpu", 1, [])[2] == \
        "models.train_depth"
    seg = trainer_command("segmentation", tmp_path, tmp_path, 1.0, "cuda", 1, [])
    assert seg[2] == "models.train_seg" and "--schedule-by-time" in seg
    with pytest.raises(ValueError, match="unknown part"):
        trainer_command("flow", tmp_path, tmp_path, 1.0, "cpu", 1, [])


def test_the_training_seeds_skip_the_held_out_ones():
    for count in (3, 284, 290, 500, 1500):
        ranges = training_seed_ranges(count)
        seeds = [s for a, b in ranges for s in range(a, b)]
        assert len(seeds) == count == len(set(seeds)) and seeds[0] == 0
        assert not any(lo <= s < hi for s in seeds for lo, hi in HELD_OUT_SEEDS)


def test_every_round_and_gpu_setting_names_a_real_field():
    # the GPU settings never run here (device cpu): a typo would cost a lent machine's time
    from models.device_round import GPU_SETTINGS, ROUND_SETTINGS
    from models.train import TrainConfig
    from models.train_depth import DepthTrainConfig
    from models.train_loop import override_field
    from models.train_seg import SegTrainConfig

    for part, cls in (("depth", DepthTrainConfig), ("tracker", TrainConfig),
                      ("segmentation", SegTrainConfig)):
        cfg = cls()
        for item in ROUND_SETTINGS[part] + GPU_SETTINGS[part]:
            cfg = override_field(cfg, item)
        assert cfg != cls()
