import numpy as np
import pytest

from sfm.geometry import invert_poses, project_points
from sfm.synthetic import MOTIONS, corrupt_tracks, make_synthetic_clip


@pytest.mark.parametrize("motion", MOTIONS)
def test_clip_shapes_and_projection(motion):
    clip = make_synthetic_clip(0, num_frames=10, num_tracks=50, motion=motion)
    assert clip.tracks.shape == (50, 10, 2) and clip.visible.shape == (50, 10)
    cfw = invert_poses(clip.world_from_cam)
    uv, z = project_points(clip.points_world.astype(float), cfw[None, :, :3, :3],
                           cfw[None, :, :3, 3], clip.K)
    vis = clip.visible
    assert np.allclose(uv[vis], clip.tracks[vis], atol=1e-3) and (z[vis] > 0).all()
    assert vis[np.arange(50), clip.query_frame].all()
    with pytest.raises(ValueError, match="motion must be one of"):
        make_synthetic_clip(0, motion="teleport")


def test_corrupt_tracks_counts():
    clip = make_synthetic_clip(0, num_frames=20, num_tracks=400, dynamic_fraction=0.25)
    xy, labels, outlier = corrupt_tracks(clip.tracks, clip.visible, clip.dynamic,
                                         clip.image_size, seed=0)
    assert outlier.sum() == 20
    flipped = clip.dynamic & ~labels
    assert flipped.sum() == round(0.1 * clip.dynamic.sum()) and not (labels & ~clip.dynamic).any()
    inl = clip.visible & ~outlier[:, None]
    assert 0.4 < np.std(xy[inl] - clip.tracks[inl]) < 0.6
    assert (xy[outlier] >= 0).all() and (xy[outlier][..., 0] <= 639).all()
