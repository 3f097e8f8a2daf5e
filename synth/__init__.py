"""Procedural dynamic scenes with exact ground truth (numpy + OpenCV only, no torch)."""

from .clip import Clip, read_clip, write_clip
from .generate import (
    DIFFICULTIES,
    EVAL_SEED_BASE,
    ClipOptions,
    eval_seeds,
    generate_clip,
    is_eval_seed,
    sample_scene,
    train_seed,
)
from .trajectories import TRAJECTORY_KINDS

__all__ = ["Clip", "ClipOptions", "DIFFICULTIES", "EVAL_SEED_BASE", "TRAJECTORY_KINDS",
           "eval_seeds", "generate_clip", "is_eval_seed", "read_clip", "sample_scene",
           "train_seed", "write_clip"]
