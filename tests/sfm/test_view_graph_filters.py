import numpy as np

from sfm.geometry import so3_exp
from sfm.scene import ImagePair, ViewGraph
from sfm.view_graph_filters import (
    filter_pairs_by_inliers,
    filter_pairs_by_rotation_error,
    largest_connected_component,
    track_inlier_ratio,
)


def _pair(i, j, R=None, tested=10, inliers=10):
    return ImagePair(i, j, np.eye(3) if R is None else R, np.zeros(3), tested,
                     np.arange(tested), np.arange(inliers), 2.0, False)


def test_inlier_filter():
    g = ViewGraph(3, [_pair(0, 1, inliers=3), _pair(1, 2, tested=100, inliers=20),
                      _pair(0, 2, inliers=10)])
    assert filter_pairs_by_inliers(g, min_inliers=5, min_inlier_ratio=0.5) == 2
    assert [p.valid for p in g.pairs] == [False, False, True]
    assert "inliers" in g.pairs[0].reason and "ratio" in g.pairs[1].reason


def test_rotation_error_filter():
    R = np.stack([np.eye(3)] * 3)
    g = ViewGraph(3, [_pair(0, 1), _pair(1, 2, R=so3_exp(np.radians([0, 10.0, 0])))])
    assert filter_pairs_by_rotation_error(g, R, 5.0) == 1
    assert g.pairs[1].rotation_error_deg == np.float64(10.0) or abs(
        g.pairs[1].rotation_error_deg - 10) < 1e-9
    assert not g.pairs[1].valid and g.pairs[0].valid


def test_largest_component_and_track_ratio():
    g = ViewGraph(7, [_pair(0, 1), _pair(1, 2), _pair(4, 5)])
    assert largest_connected_component(g).tolist() == [1, 1, 1, 0, 0, 0, 0]
    assert not largest_connected_component(ViewGraph(3)).any()
    g = ViewGraph(3, [_pair(0, 1, tested=4, inliers=2), _pair(1, 2, tested=4, inliers=4)])
    ratio, count = track_inlier_ratio(g, 6)
    assert np.allclose(ratio[:4], [1, 1, 0.5, 0.5]) and np.isnan(ratio[4:]).all()
    assert count.tolist() == [2, 2, 2, 2, 0, 0]
