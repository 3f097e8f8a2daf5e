import numpy as np
import pytest

from sfm.track_filters import (
    NeighbourVoteOptions,
    TrackSelectionOptions,
    neighbour_vote,
    select_tracks,
)


def test_select_tracks_caps_and_covers_frames():
    rng = np.random.default_rng(0)
    usable = rng.random((500, 20)) < 0.5
    usable[:, 19] = False
    usable[:30, 19] = True  # frame 19 seen by only a few short tracks
    ratio = np.ones(500)
    ratio[400:] = 0.1  # rejected by the two-view checks
    sel = select_tracks(usable, ratio, TrackSelectionOptions(max_tracks=100,
                                                             min_tracks_per_frame=25,
                                                             reference_frames=0))
    assert not sel[400:].any()
    assert usable[sel, 19].sum() >= 25
    assert 100 <= sel.sum() <= 130
    with pytest.raises(ValueError, match="pair_inlier_ratio"):
        select_tracks(usable, ratio[:5])


def test_select_tracks_caps_observations():
    usable = np.ones((300, 50), bool)
    fixed = TrackSelectionOptions(max_tracks=200, max_observations=2000,
                                  min_tracks_per_frame=10, reference_frames=0)
    sel = select_tracks(usable, np.ones(300), fixed)
    assert sel.sum() == 40  # 40 tracks x 50 frames fill the 2,000-observation budget
    # caps that hold from 100 frames on: a 50-frame clip may use twice as much
    scaled = TrackSelectionOptions(max_tracks=200, max_observations=2000,
                                   min_tracks_per_frame=10, reference_frames=100)
    assert select_tracks(usable, np.ones(300), scaled).sum() == 80
    assert select_tracks(np.ones((300, 100), bool), np.ones(300), scaled).sum() == 20
    assert select_tracks(np.ones((300, 200), bool), np.ones(300), scaled).sum() == 10


def test_noise_sigma_closed_form():
    from sfm.track_filters import noise_sigma_px

    rng = np.random.default_rng(0)
    e = np.linalg.norm(rng.normal(0, 0.7, (200_000, 2)), axis=1)
    assert noise_sigma_px(np.r_[e, np.inf]) == pytest.approx(0.7, rel=0.01)
    assert np.isnan(noise_sigma_px(np.array([np.inf])))


def _fitted_track_errors(rng, lengths: np.ndarray, sigma: float):
    """(track [M], error_px [M]) for linearised BA-fitted tracks: each track's 2L noise
    components, N(0, sigma^2), with their projection on a random 3-dim subspace (its
    point's Jacobian) removed, so the squared errors sum to sigma^2 chi-square(2L - 3)."""
    errors = []
    for L in lengths:
        noise = rng.normal(0, sigma, 2 * L)
        J = rng.normal(size=(2 * L, 3))
        residual = noise - J @ np.linalg.lstsq(J, noise, rcond=None)[0]
        errors.append(np.linalg.norm(residual.reshape(L, 2), axis=1))
    return np.repeat(np.arange(len(lengths)), lengths), np.concatenate(errors)


def test_track_noise_sigma_counts_what_the_fit_absorbs():
    from scipy.stats import chi2

    from sfm.track_filters import noise_sigma_px, track_noise_sigma_px

    rng = np.random.default_rng(3)
    lengths = rng.choice([2, 3, 4, 8, 20], 5_000, p=[0.4, 0.2, 0.2, 0.1, 0.1])
    track, e = _fitted_track_errors(rng, lengths, 0.8)
    sq = np.bincount(track, e * e)
    assert track_noise_sigma_px(sq, 2 * lengths - 3) == pytest.approx(0.8, rel=0.02)
    # the per-observation estimate sees only (2L - 3) / 2L of the noise: far too low here
    assert noise_sigma_px(e) < 0.7
    # one track: the sigma that puts its chi-square value at the median
    assert track_noise_sigma_px(np.array([5.0]), np.array([3])) == pytest.approx(
        np.sqrt(5.0 / chi2.median(3)))
    assert np.isnan(track_noise_sigma_px(np.array([]), np.array([])))


def test_fitted_noise_sigma_leaves_out_single_views_and_non_finite_errors():
    from sfm.track_filters import fitted_noise_sigma_px, track_noise_sigma_px

    rng = np.random.default_rng(5)
    lengths = rng.integers(2, 9, 400)
    track, e = _fitted_track_errors(rng, lengths, 0.6)
    sq = np.bincount(track, e * e)
    expected = track_noise_sigma_px(sq, 2 * lengths - 3)
    # a one-view track (id 400, zero error after triangulation) and an infinite error
    # (a point behind a camera) change nothing
    track2 = np.r_[track, 400, 0]
    e2 = np.r_[e, 0.0, np.inf]
    assert fitted_noise_sigma_px(track2, e2, 401) == pytest.approx(expected)
    with pytest.raises(ValueError, match="one shape"):
        fitted_noise_sigma_px(track2[:-1], e2, 401)


def test_short_tracks_do_not_get_the_long_ones_rejected():
    from sfm.track_filters import inconsistent_tracks

    rng = np.random.default_rng(4)
    lengths = np.where(np.arange(3000) < 2400, 2, 15)  # mostly 2-view tracks, as on KITTI
    track, e = _fitted_track_errors(rng, lengths, 1.0)
    rejected, sigma = inconsistent_tracks(track, e, len(lengths))
    assert sigma == pytest.approx(1.0, rel=0.05)
    # at p < 1e-3 about none of the 600 long tracks; the per-observation sigma (0.66 px
    # here) rejected well over a hundred of them
    assert rejected[2400:].sum() <= 2


def test_inconsistent_tracks_rejects_inflated_errors():
    from sfm.track_filters import TrackRejectionOptions, inconsistent_tracks

    rng = np.random.default_rng(1)
    N, L = 200, 40
    track = np.repeat(np.arange(N), L)
    scale = np.where(np.arange(N) < 10, 2.0, 1.0)  # ten tracks with twice the noise
    e = np.linalg.norm(rng.normal(0, 0.5, (N * L, 2)), axis=1) * scale[track]
    rejected, sigma = inconsistent_tracks(track, e, N + 1)
    assert sigma == pytest.approx(0.5, rel=0.05)
    assert rejected[:10].all()
    assert rejected[10:].sum() <= 2 and not rejected[N]
    fixed, s = inconsistent_tracks(track, e, N + 1, TrackRejectionOptions(), sigma_px=5.0)
    assert s == 5.0 and not fixed.any()
    with pytest.raises(ValueError, match="one shape"):
        inconsistent_tracks(track[:-1], e, N)


def test_rejection_is_capped_to_the_worst_tracks():
    from sfm.track_filters import TrackRejectionOptions, inconsistent_tracks

    rng = np.random.default_rng(2)
    N, L = 100, 30
    track = np.repeat(np.arange(N), L)
    # heavy tails: half the tracks with 2-4.5x the noise, inflation rising with the index
    scale = np.where(np.arange(N) >= 50, 2.0 + 2.5 * (np.arange(N) - 50) / 49, 1.0)
    e = np.linalg.norm(rng.normal(0, 0.5, (N * L, 2)), axis=1) * scale[track]
    full, _ = inconsistent_tracks(track, e, N, TrackRejectionOptions(max_reject_fraction=1.0))
    assert full.sum() > 30
    capped, _ = inconsistent_tracks(track, e, N, TrackRejectionOptions(max_reject_fraction=0.2))
    assert capped.sum() == 20 and not (capped & ~full).any()
    assert capped[80:].sum() >= 15  # the most inflated (a random pick: about 8)


def test_noiseless_tracks_are_kept():
    from sfm.track_filters import inconsistent_tracks

    track = np.repeat(np.arange(50), 10)
    e = np.random.default_rng(2).random(500) * 1e-6  # round-off level residuals
    rejected, sigma = inconsistent_tracks(track, e, 50)
    assert sigma == 0.1 and not rejected.any()


def _panning_scene_with_a_mover(seed: int = 0):
    """Background tracks flowing 2 px a frame to the left, a mover blob flowing (+3, +1) px;
    (tracks [N, T, 2], visible [N, T], on_mover [N])."""
    rng = np.random.default_rng(seed)
    T = 12
    bg = rng.uniform([0, 0], [640, 480], (600, 2))
    mover = rng.uniform([250, 180], [350, 260], (120, 2))
    steps = np.arange(T)[None, :, None]
    tracks = np.concatenate([bg[:, None] + steps * np.array([-2.0, 0.0]),
                             mover[:, None] + steps * np.array([3.0, 1.0])])
    tracks += rng.normal(0, 0.2, tracks.shape)
    on_mover = np.r_[np.zeros(len(bg), bool), np.ones(len(mover), bool)]
    return tracks, np.ones(tracks.shape[:2], bool), on_mover


def test_neighbour_vote_finds_static_labels_on_a_mover():
    tracks, visible, on_mover = _panning_scene_with_a_mover()
    static = ~on_mover
    missed = np.flatnonzero(on_mover)[::10]  # 12 mover tracks the segmentation missed
    static[missed] = True
    flip = neighbour_vote(tracks, visible, static, NeighbourVoteOptions(enabled=True))
    assert flip[missed].all()
    assert not flip[~on_mover].any()  # background next to the mover stays static


def test_neighbour_vote_leaves_a_correctly_labelled_scene_alone():
    tracks, visible, on_mover = _panning_scene_with_a_mover(1)
    flip = neighbour_vote(tracks, visible, ~on_mover, NeighbourVoteOptions(enabled=True))
    assert not flip.any()
    # a mover labelled static as a whole is the segmentation's call, not the vote's
    flip = neighbour_vote(tracks, visible, np.ones(len(tracks), bool),
                          NeighbourVoteOptions(enabled=True))
    assert not flip.any()
