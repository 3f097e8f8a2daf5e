"""Tracking a long video one window at a time, with bounded memory and new queries
wherever coverage is lost.

`track_stream` reads frames from any iterable, encodes each frame once, and keeps only
the current window's features and grey frames. Windows of S frames start every
`window_stride` frames (`runtime.windows.window_starts`); a window starts from the
previous window's estimates (overlap) and seeds its new frames with LK flow when the
model was trained that way. Queries: a grid (`runtime.queries`) on the first frame, then,
after each window, one query in every textured cell of the window's last frame that no
live track covers. A track dies after `dead_after` frames in a row predicted not visible
(or outside the image); dead tracks leave the windows, so cost stays proportional to the
live tracks. Tracks are only followed forward in time (no backward pass: a stream cannot
go back), so frames before a track's query frame are not visible.

Shapes: T frames, N tracks, (w, h) model input size, C feature channels.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from .gain import GainCompensation, apply_gain
from .lk_refine import RefineOptions, gate_px, refine_step
from .queries import QueryGrid, sample_queries
from .windows import TrackerBackend, lk_seed, model_to_image, window_starts

__all__ = ["StreamOptions", "StreamTracks", "track_stream"]


@dataclass(frozen=True)
class StreamOptions:
    """How queries are placed and tracks retired."""

    num_tracks: int = 768  # about this many grid cells, so about this many live tracks
    resample: bool = True  # add queries where coverage is lost (else only on frame 0)
    max_live_factor: float = 1.5  # never more than this x num_tracks live tracks
    dead_after: int = 8  # frames in a row not visible before a track is retired
    visibility_threshold: float = 0.5
    #: rescale the frames LK sees to the previous frame's brightness (`runtime.gain`)
    gain_compensation: bool = True

    def __post_init__(self) -> None:
        if self.num_tracks < 1:
            raise ValueError(f"num_tracks must be positive, got {self.num_tracks}")
        if self.dead_after < 1:
            raise ValueError(f"dead_after must be positive, got {self.dead_after}")


@dataclass
class StreamTracks:
    """What `track_stream` found, in input-image pixels (T frames, N tracks)."""

    tracks: np.ndarray  # [N, T, 2] float32 pixels, x then y
    visible: np.ndarray  # [N, T] bool
    visibility: np.ndarray  # [N, T] float32 probability (0 before the query frame)
    dynamic: np.ndarray  # [N] float32 tracker's probability that the point moves
    query_frame: np.ndarray  # [N] int64


class _TrackStore:
    """Growing per-track arrays: coords [T, cap, 2] and vis [T, cap] in model pixels."""

    def __init__(self, num_frames: int, feature_dim: int, capacity: int = 1024) -> None:
        self.T, self.n = num_frames, 0
        self.coords = np.zeros((num_frames, capacity, 2), np.float32)
        self.refined = np.zeros((num_frames, capacity, 2), np.float32)  # input px, if refined
        self.vis = np.zeros((num_frames, capacity), np.float32)
        self.query_t = np.zeros(capacity, np.int64)
        self.query_xy = np.zeros((capacity, 2), np.float32)
        self.query_feat = np.zeros((capacity, feature_dim), np.float32)
        self.dyn_sum = np.zeros(capacity, np.float32)
        self.dyn_cnt = np.zeros(capacity, np.float32)
        self.alive = np.zeros(capacity, bool)

    def _grow(self, need: int) -> None:
        cap = self.alive.size
        if need <= cap:
            return
        new = max(need, 2 * cap)
        for name in ("query_t", "query_xy", "query_feat", "dyn_sum", "dyn_cnt", "alive"):
            old = getattr(self, name)
            grown = np.zeros((new,) + old.shape[1:], old.dtype)
            grown[:cap] = old
            setattr(self, name, grown)
        for name in ("coords", "refined", "vis"):
            old = getattr(self, name)
            grown = np.zeros((self.T, new) + old.shape[2:], old.dtype)
            grown[:, :cap] = old
            setattr(self, name, grown)

    def add(self, t: int, xy: np.ndarray, feat: np.ndarray) -> np.ndarray:
        """Start tracks at frame t, positions xy [K, 2], features feat [K, C]; their indices."""
        k = len(xy)
        self._grow(self.n + k)
        idx = np.arange(self.n, self.n + k)
        self.query_t[idx], self.query_xy[idx], self.query_feat[idx] = t, xy, feat
        self.coords[:, idx] = xy[None]
        self.vis[t, idx] = 1.0
        self.alive[idx] = True
        self.n += k
        return idx


def _to_model_frame(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """[H, W, 3] uint8 RGB resized to size (w, h) with area averaging."""
    if (frame.shape[1], frame.shape[0]) == size:
        return np.ascontiguousarray(frame)
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA)


def track_stream(frames: Iterable[np.ndarray], num_frames: int, backend: TrackerBackend, *,
                 options: StreamOptions | None = None,
                 on_frame: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
                 refine: RefineOptions | None = None) -> StreamTracks:
    """Track a video given as an iterable of num_frames [H, W, 3] uint8 RGB frames.

    backend: the tracker (ONNX sessions in the product, torch in tests and benchmarks).
    on_frame(t, frame, model_frame) is called once per frame as it is read (the input frame
    and its [h, w, 3] resize to the model's input size), e.g. to run depth or keep
    thumbnails. refine: sharpen the positions by LK on the input frames
    (`runtime.lk_refine`), each frame as soon as no later window can change it (two input
    frames held at a time beyond the window's). Returns `StreamTracks` in input-image pixels.
    """
    options = options or StreamOptions()
    S, stride = int(backend.window), int(backend.window_stride)
    size = tuple(int(v) for v in backend.input_size)  # (w, h)
    use_lk = getattr(backend, "window_init", "copy") == "lk"
    grid = QueryGrid.for_tracks(size, options.num_tracks)
    max_live = int(options.max_live_factor * options.num_tracks)
    it = iter(frames)
    input_size: tuple[int, int] | None = None
    fmaps: dict[int, np.ndarray] = {}  # frame -> [C, h', w'] (the current window only)
    gray: dict[int, np.ndarray] = {}
    gray_in: dict[int, np.ndarray] = {}  # input-size grey frames, for refine
    store: _TrackStore | None = None
    gain = GainCompensation() if options.gain_compensation else None
    read = done = 0
    refined_upto = 0  # frames [0, refined_upto) hold final refined positions
    starts = window_starts(num_frames, S, stride)
    for k, start in enumerate(starts):
        end = min(start + S, num_frames)
        new_frames, new_gains = [], []
        while read < end:
            frame = next(it, None)
            if frame is None:
                raise ValueError(f"the frame source ended after {read} of {num_frames} frames")
            if input_size is None:
                input_size = (frame.shape[1], frame.shape[0])
            elif (frame.shape[1], frame.shape[0]) != input_size:
                raise ValueError(f"frame {read} is {frame.shape[1]}x{frame.shape[0]}, "
                                 f"the first was {input_size[0]}x{input_size[1]}")
            small = _to_model_frame(frame, size)
            if on_frame is not None:
                on_frame(read, frame, small)
            grey = cv2.cvtColor(small, cv2.COLOR_RGB2GRAY)
            factor = gain.update(grey) if gain is not None else 1.0
            gray[read] = apply_gain(grey, factor)
            if refine is not None:
                gray_in[read] = apply_gain(
                    cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2GRAY), factor)
            new_frames.append(small)
            new_gains.append(factor)
            read += 1
        if new_frames:
            x = np.stack(new_frames).astype(np.float32).transpose(0, 3, 1, 2) / 255.0
            if use_lk:  # the classical backend's "features" are its grey frames
                x *= np.asarray(new_gains, np.float32)[:, None, None, None]
            for t, f in zip(range(read - len(new_frames), read), backend.encode(x), strict=True):
                fmaps[t] = f
        for t in [t for t in fmaps if t < start]:
            del fmaps[t], gray[t]
        if store is None:
            store = _TrackStore(num_frames, next(iter(fmaps.values())).shape[0],
                                capacity=max(grid.shape[0] * grid.shape[1], 16))
        # Queries on the last frame whose estimates are final (the first frame at first).
        q = 0 if done == 0 else max(done - 1, start)
        if done == 0 or options.resample:
            live = np.flatnonzero(store.alive[:store.n])
            live = live[store.vis[q, live] > options.visibility_threshold]
            room = max_live - int(store.alive[:store.n].sum())
            xy = sample_queries(gray[q], grid, store.coords[q, live])[:max(room, 0)]
            if len(xy):
                feat = backend.query_features(fmaps[q][None], np.zeros(len(xy), np.int64), xy)
                store.add(q, xy, feat)
        act = np.flatnonzero(store.alive[:store.n] & (store.query_t[:store.n] < end))
        if act.size:
            _window_step(backend, store, fmaps, gray, act, start, end, done, use_lk, size,
                         options)
        done = end
        if refine is not None:  # frames no later window covers are final: refine them
            final = starts[k + 1] if k + 1 < len(starts) else num_frames
            _refine_frames(store, gray_in, refined_upto, final, input_size, size, options,
                           refine)
            refined_upto = max(refined_upto, final)
            for t in [t for t in gray_in if t < refined_upto - 1]:
                del gray_in[t]
    if store is None or input_size is None:
        raise ValueError("no frames to track")
    n = store.n
    tracks = model_to_image(store.coords[:, :n], input_size, size).transpose(1, 0, 2)
    if refine is not None:  # (frames before a query keep its position, as without)
        after = np.arange(num_frames)[None] >= store.query_t[:n, None]  # [N, T]
        tracks = np.where(after[..., None], store.refined[:, :n].transpose(1, 0, 2), tracks)
    visibility = store.vis[:, :n].T.copy()  # [N, T]
    visible = visibility > options.visibility_threshold
    visible[np.arange(n), store.query_t[:n]] = True
    w, h = input_size  # a point outside the image is not visible, whatever the model says
    visible &= ((tracks[..., 0] >= -0.5) & (tracks[..., 0] <= w - 0.5)
                & (tracks[..., 1] >= -0.5) & (tracks[..., 1] <= h - 0.5))
    dynamic = 1 / (1 + np.exp(-store.dyn_sum[:n] / np.maximum(store.dyn_cnt[:n], 1)))
    return StreamTracks(tracks=np.ascontiguousarray(tracks, np.float32), visible=visible,
                        visibility=visibility.astype(np.float32),
                        dynamic=dynamic.astype(np.float32), query_frame=store.query_t[:n].copy())


def _window_step(backend: TrackerBackend, store: _TrackStore, fmaps: dict, gray: dict,
                 act: np.ndarray, start: int, end: int, done: int, use_lk: bool,
                 size: tuple[int, int], options: StreamOptions) -> None:
    """One window [start, end) for the active tracks act: LK seeds, the backend's step,
    estimates and visibility written into the store, dead tracks retired."""
    q_rel = store.query_t[act] - start  # [n]; negative for tracks from earlier windows
    coords = store.coords[start:end, act]  # [S, n, 2] copies
    # As in training: visibility input 1 except on frames a previous window estimated.
    vis = np.ones(coords.shape[:2], np.float32)  # [S, n]
    if done > start:
        vis[:done - start] = np.where(np.arange(start, done)[:, None] >= store.query_t[act],
                                      store.vis[start:done, act], 1.0)
        coords[done - start:] = coords[done - start - 1]  # new frames: the last estimate
    elif start > 0:  # windows without overlap continue from the frame before
        old = store.query_t[act] < start
        coords[:, old] = store.coords[start - 1, act[old]]
    if use_lk and end > done:
        lk_seed([gray[t] for t in range(start, end)], coords, q_rel, done - start, end - start)
    dyn = 1 / (1 + np.exp(-store.dyn_sum[act] / np.maximum(store.dyn_cnt[act], 1)))
    c, v_logit, d_logit = backend.step(
        np.stack([fmaps[t] for t in range(start, end)]), store.query_feat[act],
        store.query_xy[act], q_rel, coords, vis,
        dyn.astype(np.float32))
    started = np.arange(end - start)[:, None] >= q_rel[None]  # [S, n]
    store.coords[start:end, act] = np.where(started[..., None], c, coords)
    store.vis[start:end, act] = np.where(started, 1 / (1 + np.exp(-v_logit)), 0)
    store.dyn_sum[act] += d_logit
    store.dyn_cnt[act] += 1
    _retire(store, act, end, size, options)


def _refine_frames(store: _TrackStore, gray_in: dict[int, np.ndarray], first: int, end: int,
                   input_size: tuple[int, int], size: tuple[int, int],
                   options: StreamOptions, refine: RefineOptions) -> None:
    """store.refined for frames first..end-1 (input px): the network's positions, moved by
    `refine_step` from the previous frame where a track is visible on both."""
    n = store.n
    gate = gate_px(refine, input_size, size)
    thr = options.visibility_threshold
    prev_net = model_to_image(store.coords[first - 1, :n], input_size, size) if first else None
    for t in range(first, end):
        net = model_to_image(store.coords[t, :n], input_size, size)
        if t == 0:
            store.refined[t, :n] = net
        else:
            follow = ((store.query_t[:n] < t) & (store.vis[t, :n] > thr)
                      & (store.vis[t - 1, :n] > thr))
            store.refined[t, :n] = refine_step(gray_in[t - 1], gray_in[t],
                                               store.refined[t - 1, :n], prev_net, net, follow,
                                               gate, refine)
        prev_net = net


def _retire(store: _TrackStore, act: np.ndarray, end: int, size: tuple[int, int],
            options: StreamOptions) -> None:
    """Mark tracks of act dead when invisible for the last dead_after frames before end, or
    outside the image on frame end - 1; their later frames stay not visible."""
    k = min(options.dead_after, end)
    recent = store.vis[end - k:end, act] > options.visibility_threshold  # [k, n]
    old_enough = store.query_t[act] <= end - k
    xy = store.coords[end - 1, act]
    outside = ((xy[:, 0] < -0.5) | (xy[:, 0] > size[0] - 0.5)
               | (xy[:, 1] < -0.5) | (xy[:, 1] > size[1] - 0.5))
    dead = (old_enough & ~recent.any(0)) | outside
    store.alive[act[dead]] = False
