"""Small tracker configurations and a tiny generated clip shared by the model tests."""

import numpy as np
import pytest

from models.tracker import TrackerConfig


@pytest.fixture(scope="session")
def tiny_config() -> TrackerConfig:
    return TrackerConfig(feature_dim=16, encoder_widths=(8, 12, 16), levels=2, radius=2,
                         hidden_dim=32, heads=2, layers=1, virtual_tracks=4, iterations=2,
                         window=4, window_stride=2)


@pytest.fixture(scope="session")
def tiny_clip() -> dict[str, np.ndarray]:
    import synth
    from models.data import clip_arrays

    clip = synth.generate_clip(synth.train_seed(7), num_frames=10, image_size=(96, 64),
                               num_tracks=64, dynamic_query_fraction=0.3)
    return clip_arrays(clip)
