"""Scale-invariant feature tracks: OpenCV SIFT keypoints matched across nearby frames and
chained into tracks, to add to the point tracker's.

Why: LK follows a fixed-size patch, so on forward motion the near field, whose patches
grow by 10-30 % a frame (KITTI at 10 fps), is lost after a frame or two, and the focal
length is left unobserved by the short tracks (docs/benchmarks.md, KITTI 06). SIFT
matches across that scale change, as COLMAP's front end does. Each frame's keypoints are
matched to those of the previous `max_gap` frames (Lowe's ratio test), each frame pair's
matches are verified by a fundamental matrix (USAC MAGSAC++), and the verified matches
are chained into tracks by connected components (scipy). A track holding two keypoints
of one frame (a chain through a wrong match) keeps neither there.

Streaming: `FeatureTracker.add` takes one frame at a time and keeps the keypoints and
descriptors of the last max_gap frames only, plus the positions and matches of all.
The pipeline adds them only where its tracker's tracks are short (`min_short_fraction`):
on the generated clips, whose LK tracks are long, they made the poses worse as often as
better, in 1.4x the time.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

__all__ = ["FeatureTrackOptions", "FeatureTracker", "chain_matches"]


@dataclass(frozen=True)
class FeatureTrackOptions:
    """How keypoints are found, matched and verified."""

    max_features: int = 2000  # SIFT keypoints per frame (the strongest)
    max_gap: int = 3  # each frame is matched to this many frames before it
    ratio: float = 0.8  # Lowe's ratio test on the two nearest descriptors
    ransac_px: float = 1.0  # the fundamental matrix's inlier threshold, detection pixels
    min_matches: int = 20  # a frame pair with fewer ratio-test matches adds none
    max_long_side: int = 1280  # frames are detected at most this large (SIFT's cost)
    max_tracks: int = 20_000  # the longest tracks kept (memory: [N, T, 2] on a long clip)
    #: `runtime.pipeline` adds feature tracks only when at least this fraction of the
    #: tracker's tracks are seen on two frames or fewer (0: always). Measured on the
    #: default LK tracks: KITTI 06 0.56; the 20 generated and 14 other real clips 0.01-0.32
    #: (docs/benchmarks.md, thirty-second session)
    min_short_fraction: float = 0.45

    def __post_init__(self) -> None:
        if self.max_tracks < 1:
            raise ValueError(f"max_tracks must be positive, got {self.max_tracks}")
        if self.max_features < 8 or self.max_gap < 1 or self.min_matches < 8:
            raise ValueError("max_features and min_matches must be at least 8, max_gap at "
                             f"least 1: got {self.max_features}, {self.min_matches}, "
                             f"{self.max_gap}")
        if not 0 <= self.min_short_fraction <= 1:
            raise ValueError(f"min_short_fraction must be in [0, 1], got "
                             f"{self.min_short_fraction}")
        if not 0 < self.ratio < 1 or not self.ransac_px > 0 or self.max_long_side < 64:
            raise ValueError(f"ratio must be in (0, 1), ransac_px positive, max_long_side at "
                             f"least 64: got {self.ratio}, {self.ransac_px}, "
                             f"{self.max_long_side}")


class FeatureTracker:
    """Feature tracks of a clip, one frame at a time (`add`), then `tracks`."""

    def __init__(self, options: FeatureTrackOptions | None = None) -> None:
        self.options = options or FeatureTrackOptions()
        self._sift = cv2.SIFT_create(nfeatures=self.options.max_features)
        self._matcher = cv2.BFMatcher(cv2.NORM_L2)
        self._recent: deque[tuple[int, np.ndarray, np.ndarray]] = deque(
            maxlen=self.options.max_gap)  # (node offset, keypoints [K, 2], descriptors)
        self._xy: list[np.ndarray] = []  # per frame: keypoints [K, 2], input pixels
        self._edges: list[np.ndarray] = []  # [E, 2] node pairs of verified matches
        self._num_nodes = 0

    def add(self, gray: np.ndarray) -> None:
        """The next frame, [H, W] uint8 grey at input resolution."""
        h, w = gray.shape
        scale = min(1.0, self.options.max_long_side / max(w, h))
        small = gray if scale == 1.0 else cv2.resize(
            gray, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
        keypoints, desc = self._sift.detectAndCompute(small, None)
        pts = np.array([k.pt for k in keypoints], np.float64).reshape(-1, 2)
        offset = self._num_nodes
        for prev_offset, prev_pts, prev_desc in self._recent:
            i, j = self._verified_matches(prev_pts, prev_desc, pts, desc)
            if i.size:
                self._edges.append(np.column_stack([prev_offset + i, offset + j]))
        # detection pixels -> input pixels (OpenCV pixel centres)
        self._xy.append((pts + 0.5) / scale - 0.5)
        self._num_nodes += len(pts)
        if desc is not None and len(pts):
            self._recent.append((offset, pts, desc))

    def _verified_matches(self, p1: np.ndarray, d1: np.ndarray, p2: np.ndarray,
                          d2: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Indices (i [M], j [M]) of keypoints p1 [K1, 2] matched to p2 [K2, 2] that pass
        the ratio test and the pair's fundamental matrix."""
        none = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        opts = self.options
        if d2 is None or len(p1) < opts.min_matches or len(p2) < opts.min_matches:
            return none
        pairs = [m for m in self._matcher.knnMatch(d1, d2, k=2) if len(m) == 2]
        good = [a for a, b in pairs if a.distance < opts.ratio * b.distance]
        if len(good) < opts.min_matches:
            return none
        i = np.array([m.queryIdx for m in good], np.int64)
        j = np.array([m.trainIdx for m in good], np.int64)
        try:
            F, inlier = cv2.findFundamentalMat(p1[i], p2[j], cv2.USAC_MAGSAC,
                                               opts.ransac_px, 0.999, 2000)
        except cv2.error:  # USAC asserts when it finds no model (degenerate point sets)
            return none
        if F is None or inlier is None:
            return none
        keep = inlier.reshape(-1).astype(bool)
        return i[keep], j[keep]

    def tracks(self) -> tuple[np.ndarray, np.ndarray]:
        """(tracks [N, T, 2] float32 input pixels, x then y; visible [N, T] bool) of the
        frames added so far; tracks seen on fewer than two frames are left out."""
        frame_of = np.repeat(np.arange(len(self._xy)), [len(p) for p in self._xy])
        xy = np.concatenate(self._xy) if self._xy else np.zeros((0, 2))
        edges = np.concatenate(self._edges) if self._edges else np.zeros((0, 2), np.int64)
        return chain_matches(xy, frame_of, edges, len(self._xy), self.options.max_tracks)


def chain_matches(xy: np.ndarray, frame_of: np.ndarray, edges: np.ndarray,
                  num_frames: int, max_tracks: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Tracks from matched keypoints: xy [K, 2] pixels and frame_of [K] of every keypoint,
    edges [E, 2] keypoint pairs matched. Returns (tracks [N, T, 2] float32, visible
    [N, T]): one track per connected component seen on two frames or more, the longest
    max_tracks of them when given (ties: the earlier component); a frame where a component
    holds two keypoints is not visible in it. Memory O(K + N T): the (component, frame)
    counts are kept per keypoint, not as a [components, T] table (a 1,000-frame clip has
    about a million components)."""
    K = len(xy)
    if K == 0 or len(edges) == 0:
        return np.zeros((0, num_frames, 2), np.float32), np.zeros((0, num_frames), bool)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(K, K))
    _, label = connected_components(graph, directed=False)
    key = label.astype(np.int64) * num_frames + frame_of
    _, inverse, count = np.unique(key, return_inverse=True, return_counts=True)
    alone = count[inverse.reshape(-1)] == 1  # the only keypoint of its component there
    seen = np.bincount(label[alone], minlength=label.max() + 1)  # frames per component
    kept = np.flatnonzero(seen >= 2)
    if max_tracks is not None and len(kept) > max_tracks:
        kept = np.sort(kept[np.argsort(-seen[kept], kind="stable")[:max_tracks]])
    row = np.full(label.max() + 1, -1, np.int64)  # component -> track row
    row[kept] = np.arange(len(kept))
    mine = alone & (row[label] >= 0)
    tracks = np.zeros((len(kept), num_frames, 2), np.float32)
    visible = np.zeros((len(kept), num_frames), bool)
    tracks[row[label[mine]], frame_of[mine]] = xy[mine]
    visible[row[label[mine]], frame_of[mine]] = True
    return tracks, visible
