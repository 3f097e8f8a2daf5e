import numpy as np
import pytest

from sfm.geometry import invert_poses, rotation_angle_deg
from sfm.inputs import prepare_tracks
from sfm.synthetic import make_synthetic_clip
from sfm.view_graph import ViewGraphOptions, build_view_graph, select_pairs


def test_select_pairs_strides_and_covisibility():
    vis = np.zeros((100, 10), bool)
    vis[:, :6] = True
    vis[:40, 6:] = True
    pairs = select_pairs(vis, (1, 4), 50)
    assert set(map(tuple, pairs[:, :2])) == {(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (0, 4),
                                               (1, 5)}
    assert (pairs[:, 2] >= 50).all()
    with pytest.raises(ValueError, match="strides"):
        select_pairs(vis, (0,), 1)


def test_build_view_graph_recovers_relative_rotations():
    clip = make_synthetic_clip(0, num_frames=16, num_tracks=300, motion="orbit")
    ts = prepare_tracks(clip.tracks, clip.visible, clip.image_size, 1.0 - clip.dynamic)
    static = ts.visible & (ts.static_weight > 0.5)
    progress = []
    graph = build_view_graph(ts, static, clip.K, ViewGraphOptions(strides=(1, 4)),
                             progress.append)
    assert progress[-1] == 1.0
    assert len(graph.valid_pairs()) == 15 + 12
    R = invert_poses(clip.world_from_cam)[:, :3, :3]
    for p in graph.valid_pairs():
        R_true = R[p.frame2] @ R[p.frame1].T
        assert rotation_angle_deg(p.R.T @ R_true) < 0.05
        assert p.flow_px > 0 and p.num_inliers > 0.9 * len(p.tested_tracks)
