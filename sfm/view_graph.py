"""View graph construction: which frame pairs to verify, and their relative poses.

For video, pairs are consecutive frames plus strided longer baselines (frame i with
i + s for s in `strides`), not all T^2 pairs.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from sfm.parallel import parallel_map
from sfm.relative_pose import RelativePoseOptions, estimate_relative_pose
from sfm.scene import ImagePair, TrackSet, ViewGraph

__all__ = ["ViewGraphOptions", "select_pairs", "build_view_graph"]

logger = logging.getLogger(__name__)


@dataclass
class ViewGraphOptions:
    """Pair selection and two-view verification."""

    #: frame offsets of the verified pairs (1 = consecutive frames)
    strides: tuple[int, ...] = (1, 2, 4, 8, 16, 32)
    #: pairs need at least this many co-visible static tracks
    min_covisible_tracks: int = 30
    #: at most this many correspondences per pair go to the robust estimator (evenly sampled)
    max_points_per_pair: int = 300
    relative_pose: RelativePoseOptions = field(default_factory=RelativePoseOptions)


def select_pairs(
    static_visible: np.ndarray, strides: tuple[int, ...], min_covisible: int
) -> np.ndarray:
    """Frame pairs (i, i + s) for s in strides that share at least min_covisible tracks.

    Args:
        static_visible: [N, T] bool, visible static observations.
        strides: positive frame offsets.
        min_covisible: minimum number of tracks visible in both frames.
    Returns:
        [P, 3] int64 rows (frame1, frame2, num_covisible), frame1 < frame2.
    """
    if static_visible.ndim != 2:
        raise ValueError(f"static_visible: expected [N, T], got {list(static_visible.shape)}")
    if any(s < 1 for s in strides):
        raise ValueError(f"strides must be positive, got {strides}")
    T = static_visible.shape[1]
    rows = []
    S = static_visible.astype(np.int32)
    for s in sorted(set(strides)):
        if s >= T:
            continue
        counts = np.einsum("nt,nt->t", S[:, :-s], S[:, s:])
        i = np.flatnonzero(counts >= min_covisible)
        rows.append(np.stack([i, i + s, counts[i]], axis=1))
    if not rows:
        return np.zeros((0, 3), np.int64)
    return np.concatenate(rows).astype(np.int64)


def build_view_graph(
    tracks: TrackSet,
    static_visible: np.ndarray,
    K: np.ndarray,
    options: ViewGraphOptions | None = None,
    progress: Callable[[float], None] | None = None,
    workers: int = 1,
) -> ViewGraph:
    """Verify the selected pairs with a robust essential matrix and record their geometry.

    Args:
        tracks: the clip's tracks.
        static_visible: [N, T] bool observations usable for geometry (static, visible).
        K: [3, 3] current intrinsics.
        options: pair selection and relative-pose options.
        progress: called with the fraction of pairs done, in [0, 1].
        workers: pairs verified in this many forked processes (sfm.parallel; same graph).
    Returns:
        A ViewGraph whose pairs are all the selected pairs; those without a valid two-view
        model are marked invalid with a reason.
    """
    opts = options or ViewGraphOptions()
    candidates = select_pairs(static_visible, opts.strides, opts.min_covisible_tracks)
    graph = ViewGraph(num_frames=tracks.num_frames)
    pair_tracks = []
    for i, j, _ in candidates:
        idx = np.flatnonzero(static_visible[:, i] & static_visible[:, j])
        if idx.size > opts.max_points_per_pair:
            idx = idx[np.linspace(0, idx.size - 1, opts.max_points_per_pair).astype(np.int64)]
        pair_tracks.append(idx)

    def verify(k: int):
        i, j, _ = candidates[k]
        idx = pair_tracks[k]
        return estimate_relative_pose(tracks.xy[idx, i], tracks.xy[idx, j], K,
                                      opts.relative_pose)

    poses = parallel_map(verify, range(len(candidates)), workers, chunksize=16)
    for k, ((i, j, count), idx, pose) in enumerate(zip(candidates, pair_tracks, poses,
                                                       strict=True)):
        flow = float(np.median(np.linalg.norm(tracks.xy[idx, j] - tracks.xy[idx, i], axis=1)))
        if pose is None:
            graph.pairs.append(ImagePair(int(i), int(j), np.eye(3), np.zeros(3), int(count), idx,
                                         np.zeros(0, np.int64), float("nan"), False, flow,
                                         valid=False, reason="no two-view model"))
        else:
            graph.pairs.append(ImagePair(int(i), int(j), pose.R, pose.t, int(count), idx,
                                         idx[pose.inliers], pose.parallax_px, pose.rotation_only,
                                         flow, pose.R_rotation))
        if progress is not None and (k % 50 == 0 or k == len(candidates) - 1):
            progress((k + 1) / max(len(candidates), 1))
    logger.info("view graph: %d pairs verified of %d candidates", len(graph.valid_pairs()),
                len(candidates))
    return graph
