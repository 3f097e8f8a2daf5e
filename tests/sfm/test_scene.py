import numpy as np

from sfm.scene import Camera, ImagePair, TrackSet, ViewGraph


def test_camera_centred_and_with_focal():
    cam = Camera.centred(640, 480, 500.0)
    assert (cam.cx, cam.cy) == (319.5, 239.5)
    assert np.allclose(cam.K, [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])
    cam2 = Camera(640, 480, 500.0, 550.0, 300.0, 200.0).with_focal(600.0)
    assert cam2.fx == 600.0 and np.isclose(cam2.fy, 660.0) and cam2.cx == 300.0
    assert set(cam.to_dict()) == {"width", "height", "fx", "fy", "cx", "cy", "k1"}


def test_observations_flatten_visible_points():
    xy = np.arange(2 * 3 * 2, dtype=float).reshape(2, 3, 2)
    vis = np.array([[True, False, True], [False, True, True]])
    ts = TrackSet(xy, vis, np.full((2, 3), 0.5), 10, 10)
    obs = ts.observations()
    assert len(obs) == 4
    assert np.array_equal(obs.track, [0, 0, 1, 1]) and np.array_equal(obs.frame, [0, 2, 1, 2])
    assert np.allclose(obs.xy[1], xy[0, 2])
    assert len(obs.subset(obs.frame == 2)) == 2
    assert len(ts.observations(np.zeros((2, 3), bool))) == 0


def test_view_graph_valid_edges():
    def pair(i, j, valid):
        return ImagePair(i, j, np.eye(3), np.zeros(3), 10, np.arange(10), np.arange(5), 1.0,
                         False, valid=valid)

    g = ViewGraph(4, [pair(0, 1, True), pair(1, 2, False), pair(2, 3, True)])
    assert np.array_equal(g.edges(), [[0, 1], [2, 3]])
    assert g.pairs[0].num_inliers == 5 and g.pairs[0].inlier_ratio == 0.5
