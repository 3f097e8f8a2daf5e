"""The committed checkpoint loads and reproduces its recorded reference numbers."""

import json

import pytest

from models.predictor import DEFAULT_CHECKPOINT, load_tracker
from models.release import expected_path, reference_scores

pytestmark = pytest.mark.skipif(not DEFAULT_CHECKPOINT.exists(), reason="no committed checkpoint")


def test_checkpoint_reproduces_expected_numbers():
    expected = json.loads(expected_path(DEFAULT_CHECKPOINT).read_text())["scores"]
    got = reference_scores(load_tracker(DEFAULT_CHECKPOINT))
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, abs=2e-3, nan_ok=True), key
