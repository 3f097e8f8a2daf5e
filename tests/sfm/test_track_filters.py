import numpy as np
import pytest

from sfm.track_filters import TrackSelectionOptions, select_tracks


def test_select_tracks_caps_and_covers_frames():
    rng = np.random.default_rng(0)
    usable = rng.random((500, 20)) < 0.5
    usable[:, 19] = False
    usable[:30, 19] = True  # frame 19 seen by only a few short tracks
    ratio = np.ones(500)
    ratio[400:] = 0.1  # rejected by the two-view checks
    sel = select_tracks(usable, ratio, TrackSelectionOptions(max_tracks=100,
                                                             min_tracks_per_frame=25))
    assert not sel[400:].any()
    assert usable[sel, 19].sum() >= 25
    assert 100 <= sel.sum() <= 130
    with pytest.raises(ValueError, match="pair_inlier_ratio"):
        select_tracks(usable, ratio[:5])


def test_select_tracks_caps_observations():
    usable = np.ones((300, 50), bool)
    sel = select_tracks(usable, np.ones(300), TrackSelectionOptions(
        max_tracks=200, max_observations=2000, min_tracks_per_frame=10))
    assert sel.sum() == 40  # 40 tracks x 50 frames fill the 2,000-observation budget
