"""Sim(3) alignment and cloud accuracy / completeness against closed forms."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from metrics.cloud import accuracy_completeness, apply_sim3, nearest_distance, umeyama_sim3


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(30, 3))
    R = Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix()
    dst = apply_sim3(src, 2.5, R, np.array([1.0, -2.0, 3.0]))
    scale, R_est, t_est = umeyama_sim3(src, dst)
    assert scale == pytest.approx(2.5, rel=1e-9)
    np.testing.assert_allclose(R_est, R, atol=1e-9)
    np.testing.assert_allclose(t_est, [1.0, -2.0, 3.0], atol=1e-9)
    # A reflection in the data is not a rotation: the result stays a proper rotation.
    _, R_m, _ = umeyama_sim3(src, src * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(R_m) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="spread"):
        umeyama_sim3(np.ones((5, 3)), src[:5])


def test_accuracy_and_completeness_of_a_shifted_half_plane():
    g = np.stack(np.meshgrid(np.linspace(0, 1, 101), np.linspace(0, 1, 101)), -1).reshape(-1, 2)
    surface = np.column_stack([g, np.zeros(len(g))])
    cloud = surface[surface[:, 0] <= 0.5] + [0.0, 0.0, 0.01]  # half the plane, 1 cm off
    acc, comp = accuracy_completeness(cloud, surface, surface, threshold=0.02)
    assert acc == pytest.approx(0.01, abs=1e-9)
    assert comp == pytest.approx(np.mean(surface[:, 0] <= 0.5 + 0.0173), abs=0.02)
    assert accuracy_completeness(cloud, surface, surface, threshold=0.005)[1] == 0.0
    assert accuracy_completeness(np.zeros((0, 3)), surface, surface, 0.1) == (np.inf, 0.0)
    assert np.isinf(nearest_distance(cloud[:2], np.zeros((0, 3)))).all()
