"""Consistent video depth: per-frame relative depths made consistent through static tracks.

Pure numpy. The per-frame predictions of a monocular network have one unknown scale (depth
or log-depth outputs) or scale and shift (inverse-depth outputs) per frame, which flicker
over a video. `consistent_video_depth`:

1. samples every frame's depth at the static tracks visible in it (bilinear, OpenCV pixel
   centres: pixel (row i, column j) at (x, y) = (j, i));
2. aligns each frame to its neighbours within ``window`` frames, jointly: one correction per
   frame (a scale, or a scale and a shift), fitted by robust iteratively reweighted least
   squares over all (track, frame, neighbour frame) pairs, so corrections chain through the
   whole video and are averaged where several neighbours see the same tracks; the gauge is
   fixed by the mean correction being the identity (mean scale 1, mean shift 0);
3. smooths: the aligned per-track log-depths are averaged over neighbouring frames
   (Gaussian, ``smooth_sigma_frames``) and each frame gets a robust planar log-depth
   correction (a x + b y + c in normalised pixel coordinates) towards those smoothed values,
   which removes low-frequency flicker that a single scale cannot.

Convention: ``space="depth"`` (inputs are depth up to scale, larger = farther: the built-in
network) aligns log-depths by shifts, i.e. depths by scales. ``space="inverse_depth"``
(inputs are inverse depth up to scale and shift, larger = nearer: MiDaS-style outputs)
aligns by scale and shift in inverse depth; the output is then converted to depth
(1 / max(inverse, floor)). In both cases the output is depth [T, H, W], larger = farther,
with one scale for the whole video. Static tracks change z-depth slightly between
neighbouring frames as the camera moves; the window keeps that small and symmetric.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SPACES", "align_scale_shift", "sample_bilinear", "consistent_video_depth"]

SPACES = ("depth", "inverse_depth")


def _robust_weights(residual: np.ndarray, c: float = 2.5) -> np.ndarray:
    """Cauchy weights of residuals scaled by their MAD (1 where the MAD is zero)."""
    mad = 1.4826 * np.median(np.abs(residual - np.median(residual)))
    if not np.isfinite(mad) or mad <= 1e-12:
        return np.ones_like(residual)
    u = residual / (c * mad)
    return 1.0 / (1.0 + u * u)


def align_scale_shift(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None,
                      robust: bool = True, iterations: int = 10) -> tuple[float, float]:
    """(scale, shift) minimising sum w (scale * src + shift - dst)^2 over finite pairs.

    src, dst: [...] same shape; weights: same shape >= 0 (default 1). robust: iteratively
    reweighted (Cauchy weights on MAD-scaled residuals), so outliers barely move the fit.
    Raises ValueError with fewer than two usable pairs or a constant src.
    """
    src = np.asarray(src, np.float64).ravel()
    dst = np.asarray(dst, np.float64).ravel()
    if src.shape != dst.shape:
        raise ValueError(f"src {src.shape} and dst {dst.shape} must have the same size")
    w0 = np.ones_like(src) if weights is None else np.asarray(weights, np.float64).ravel()
    if w0.shape != src.shape:
        raise ValueError(f"weights {w0.shape} must match src {src.shape}")
    ok = np.isfinite(src) & np.isfinite(dst) & np.isfinite(w0) & (w0 > 0)
    src, dst, w0 = src[ok], dst[ok], w0[ok]
    if src.size < 2 or np.ptp(src) <= 0:
        raise ValueError("need at least two pairs with distinct src values to fit scale and shift")
    w = w0.copy()
    scale, shift = 1.0, 0.0
    for _ in range(iterations if robust else 1):
        sw = w.sum()
        ms, md = (w * src).sum() / sw, (w * dst).sum() / sw
        var = (w * (src - ms) ** 2).sum()
        if var <= 0:
            break
        scale = float((w * (src - ms) * (dst - md)).sum() / var)
        shift = float(md - scale * ms)
        if not robust:
            break
        w = w0 * _robust_weights(scale * src + shift - dst)
    return scale, shift


def sample_bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """image [H, W], xy [..., 2] pixels (x, y; pixel centres at integers) -> [...] values;
    NaN outside [0, W-1] x [0, H-1]."""
    H, W = image.shape
    x, y = xy[..., 0], xy[..., 1]
    inside = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1) & np.isfinite(x) & np.isfinite(y)
    xc, yc = np.where(inside, x, 0.0), np.where(inside, y, 0.0)
    x0 = np.clip(np.floor(xc).astype(int), 0, max(W - 2, 0))
    y0 = np.clip(np.floor(yc).astype(int), 0, max(H - 2, 0))
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = xc - x0, yc - y0
    v = (image[y0, x0] * (1 - fx) * (1 - fy) + image[y0, x1] * fx * (1 - fy)
         + image[y1, x0] * (1 - fx) * fy + image[y1, x1] * fx * fy)
    return np.where(inside, v, np.nan)


def _solve_corrections(values: np.ndarray, weight: np.ndarray, window: int, with_scale: bool,
                       iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """values [N, T] per-track samples (NaN = missing), weight [N] -> per-frame (scale [T],
    shift [T]) making scale_t * v_t + shift_t agree across frames within `window` (robust
    IRLS, gauge mean scale 1 / mean shift 0)."""
    N, T = values.shape
    rows_i, rows_j, rows_n = [], [], []
    for d in range(1, window + 1):
        for t in range(T - d):
            ok = np.isfinite(values[:, t]) & np.isfinite(values[:, t + d]) & (weight > 0)
            n = np.flatnonzero(ok)
            rows_i.append(np.full(n.size, t))
            rows_j.append(np.full(n.size, t + d))
            rows_n.append(n)
    if not rows_n or sum(r.size for r in rows_n) == 0:
        return np.ones(T), np.zeros(T)
    ti, tj, n = (np.concatenate(r) for r in (rows_i, rows_j, rows_n))
    vi, vj = values[n, ti], values[n, tj]
    dist = (tj - ti).astype(np.float64)
    w0 = weight[n] * np.exp(-0.5 * ((dist - 1) / max(window, 1)) ** 2)
    # Unknowns: [scale_0..scale_T-1, shift_0..shift_T-1] (scales only when with_scale).
    P = 2 * T if with_scale else T
    if with_scale:  # residual = s_i v_i + b_i - s_j v_j - b_j
        idx = np.stack([ti, T + ti, tj, T + tj], 1)
        coef = np.stack([vi, np.ones_like(vi), -vj, -np.ones_like(vj)], 1)
    else:  # residual = (v_i + b_i) - (v_j + b_j)
        idx = np.stack([ti, tj], 1)
        coef = np.stack([np.ones_like(vi), -np.ones_like(vj)], 1)
    const = np.zeros(len(vi)) if with_scale else vi - vj
    # Gauge: mean scale 1 (with_scale), mean shift 0.
    C = np.zeros((2 if with_scale else 1, P))
    c = np.zeros(C.shape[0])
    C[0, P - T:] = 1.0 / T
    if with_scale:
        C[1, :T] = 1.0 / T
        c[1] = 1.0
    x = np.concatenate([np.ones(T), np.zeros(T)]) if with_scale else np.zeros(T)
    w = w0.copy()
    reg = 1e-6 * (w0.sum() / P + 1e-12)
    for it in range(iterations):
        H = np.zeros((P, P))
        g = np.zeros(P)
        K = idx.shape[1]
        for a in range(K):
            np.add.at(g, idx[:, a], -w * coef[:, a] * const)
            for b in range(K):
                np.add.at(H, (idx[:, a], idx[:, b]), w * coef[:, a] * coef[:, b])
        H += reg * np.eye(P)
        g += reg * (np.concatenate([np.ones(T), np.zeros(T)]) if with_scale else np.zeros(T))
        kkt = np.block([[H, C.T], [C, np.zeros((C.shape[0], C.shape[0]))]])
        sol = np.linalg.lstsq(kkt, np.concatenate([g, c]), rcond=None)[0]
        x = sol[:P]
        residual = (coef * x[idx]).sum(1) + const
        if it + 1 < iterations:
            w = w0 * _robust_weights(residual)
    if with_scale:
        return x[:T], x[T:]
    return np.ones(T), x


def _plane_fit(xn: np.ndarray, yn: np.ndarray, r: np.ndarray, iterations: int = 5) -> np.ndarray:
    """Robust least-squares plane r ~ a x + b y + c; returns (a, b, c) (zeros if too few)."""
    if r.size < 6:
        return np.zeros(3)
    A = np.stack([xn, yn, np.ones_like(xn)], 1)
    w = np.ones_like(r)
    p = np.zeros(3)
    for _ in range(iterations):
        sw = np.sqrt(w)
        p = np.linalg.lstsq(A * sw[:, None], r * sw, rcond=None)[0]
        w = _robust_weights(A @ p - r)
    return p


def consistent_video_depth(depths: np.ndarray, tracks: np.ndarray, visible: np.ndarray,
                           static_weight: np.ndarray | None = None, space: str = "depth",
                           window: int = 2, iterations: int = 6,
                           smooth_sigma_frames: float = 1.0, plane_correction: bool = True,
                           min_inverse: float | None = None) -> np.ndarray:
    """Make per-frame relative depths consistent over a video (see the module docstring).

    depths: [T, H, W] per-frame predictions in `space` ("depth": depth up to scale, > 0;
        "inverse_depth": inverse depth up to scale and shift).
    tracks: [N, T, 2] pixels (x, y) at the depth maps' resolution; visible: [N, T] bool.
    static_weight: [N] in [0, 1] (1 = static; e.g. 1 - dynamic probability); None: all 1.
    window: neighbours each side a frame is aligned to. iterations: IRLS rounds.
    smooth_sigma_frames: temporal Gaussian of the per-track smoothing (0: none).
    plane_correction: apply the per-frame planar log-depth correction (step 3).
    min_inverse: floor of the aligned inverse depth before inversion (inverse_depth only;
        default 1e-3 x its 99th percentile).
    Returns depth [T, H, W] float32, larger = farther, one scale for the whole video.
    """
    if space not in SPACES:
        raise ValueError(f"space must be one of {SPACES}, got {space!r}")
    depths = np.asarray(depths, np.float64)
    if depths.ndim != 3:
        raise ValueError(f"depths must be [T, H, W], got {depths.shape}")
    T, H, W = depths.shape
    if tracks.ndim != 3 or tracks.shape[1:] != (T, 2):
        raise ValueError(f"tracks must be [N, {T}, 2], got {tracks.shape}")
    N = tracks.shape[0]
    if visible.shape != (N, T):
        raise ValueError(f"visible must be [{N}, {T}], got {visible.shape}")
    weight = np.ones(N) if static_weight is None else np.clip(
        np.asarray(static_weight, np.float64), 0.0, 1.0)
    if weight.shape != (N,):
        raise ValueError(f"static_weight must be [{N}], got {weight.shape}")
    if space == "depth":
        work = np.log(np.maximum(depths, 1e-12))
    else:
        work = depths
    samples = np.full((N, T), np.nan)
    for t in range(T):
        samples[:, t] = sample_bilinear(work[t], tracks[:, t])
    samples[~visible.astype(bool)] = np.nan
    scale, shift = _solve_corrections(samples, weight, window, space == "inverse_depth",
                                      iterations)
    aligned = work * scale[:, None, None] + shift[:, None, None]
    if space == "depth":
        log_depth = aligned
    else:
        floor = (1e-3 * np.nanpercentile(aligned, 99)) if min_inverse is None else min_inverse
        log_depth = -np.log(np.maximum(aligned, max(floor, 1e-12)))
    if plane_correction and smooth_sigma_frames > 0:
        log_depth = _smooth(log_depth, tracks, visible.astype(bool), weight, smooth_sigma_frames)
    return np.exp(log_depth).astype(np.float32)


def _smooth(log_depth: np.ndarray, tracks: np.ndarray, visible: np.ndarray, weight: np.ndarray,
            sigma: float) -> np.ndarray:
    """Step 3: per-track temporal Gaussian smoothing, then per-frame robust plane corrections."""
    T, H, W = log_depth.shape
    N = tracks.shape[0]
    samples = np.full((N, T), np.nan)
    for t in range(T):
        samples[:, t] = sample_bilinear(log_depth[t], tracks[:, t])
    samples[~visible] = np.nan
    radius = int(np.ceil(2 * sigma))
    offsets = np.arange(-radius, radius + 1)
    kernel = np.exp(-0.5 * (offsets / sigma) ** 2)
    out = log_depth.copy()
    for t in range(T):
        num, den = np.zeros(N), np.zeros(N)
        for o, k in zip(offsets, kernel, strict=True):
            s = t + o
            if 0 <= s < T:
                v = samples[:, s]
                ok = np.isfinite(v)
                num[ok] += k * v[ok]
                den[ok] += k
        use = np.isfinite(samples[:, t]) & (den > 0) & (weight > 0.5)
        if use.sum() < 6:
            continue
        target = num[use] / den[use]
        r = target - samples[use, t]
        xn = tracks[use, t, 0] / max(W - 1, 1) - 0.5
        yn = tracks[use, t, 1] / max(H - 1, 1) - 0.5
        a, b, c = _plane_fit(xn, yn, r)
        gx = np.arange(W) / max(W - 1, 1) - 0.5
        gy = np.arange(H) / max(H - 1, 1) - 0.5
        out[t] += a * gx[None, :] + b * gy[:, None] + c
    return out
