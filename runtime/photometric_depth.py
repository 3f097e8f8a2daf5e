"""Aligned video depth refined by multi-view photometric consistency with the SfM cameras.

A monocular network gets the layout of a frame right and its depths wrong by 5-20 % in
places; the SfM has put every registered camera in one frame of reference. So each
pixel's depth is searched in a narrow band around its aligned depth (a local plane sweep:
the whole depth map scaled by one factor per hypothesis, so the network's slant within a
matching window is kept): for every hypothesis the frame is warped into a few neighbour
frames and compared by zero-mean normalised cross-correlation over a small window; the
best factor (with a parabola through its neighbours for sub-step precision) is blended
with the aligned depth where the match is confident, each weighted by its uncertainty
(see `refine_depth_photometric`). Where the precise matches find the aligned depth clearly
worse than themselves, their ratio to it is first spread over the surfaces they lie on
(`propagated_correction`: the network's errors are smooth); elsewhere the aligned depth
stays. Dynamic pixels are left alone (the neighbours see the mover elsewhere).

Hand-written on OpenCV's remap and box filter rather than an MVS library: the ones on
PyPI (COLMAP's patch-match via pycolmap) need CUDA, and Open3D has no stereo.

Conventions: pixels x right / y down, pixel centres on integers, OpenCV camera axes,
world_from_cam camera-to-world, depth = z-depth.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from sfm.parallel import parallel_map

from .depth_correction import CorrectionOptions, correction_field, sample_nearest

MIN_ERROR_POINTS = 8  # matched SfM points a frame needs to measure its match error

__all__ = ["PhotometricOptions", "refine_depth_photometric", "neighbour_frames",
           "plane_sweep_frame", "measured_prior_sigma", "posed_depth_frames", "pixel_rays",
           "propagated_correction"]

MIN_CHECK_PIXELS = 50  # high-parallax matches a frame needs to measure its prior's error


@dataclass(frozen=True)
class PhotometricOptions:
    """Settings of the local plane sweep."""

    offsets: tuple[int, ...] = (-24, -12, 12, 24)  # neighbour frames, relative to the frame
    #   (twice the parallax of -12, -6, 6, 12: on the generated clips the sweep's error is
    #   the parallax's, 0.16 px of matching error a pixel)
    search_rel: float = 0.6  # coarse hypotheses span depth x exp(+-search_rel)
    num_hypotheses: int = 25  # coarse steps over that band (13: median error 4.2 % vs 3.7 %)
    num_fine: int = 5  # then this many around each pixel's best, one coarse step each way
    window_px: int = 7  # ZNCC window side
    best_of: int = 2  # mean of the best this many neighbours' costs (occlusions)
    max_cost: float = 0.3  # 1 - ZNCC above this: no confident match, keep the aligned depth
    min_std: float = 0.5  # grey-level std (0-255) a window needs to be matched at all
    min_parallax: float = 1.0  # px a pixel moves in its best_of-th view per unit of log
    #   depth; below it there is no match at all (forward motion near the focus of
    #   expansion, far background); above it the parallax sets the match's uncertainty
    match_px: float = 0.3  # matching error in px, where a frame's SfM points cannot tell
    coarse_scale: float = 0.5  # the coarse search on frames resized by this (1: full size)
    prior_check_parallax: float = 4.0  # matches with at least this parallax measure the
    #   prior's error over the whole frame (`measured_prior_sigma`); 0: trust prior_sigma
    propagate_sigma: float = 0.02  # where those matches find the prior clearly worse than
    #   themselves (or no prior_sigma is given), their log ratio to it, spread by an
    #   edge-aware normalised convolution (`depth_correction.correction_field`) with a
    #   Gaussian of this fraction of the image's long side, corrects the prior before the
    #   blend, unmatched pixels included; 0: off (8 generated clips, built-in depth:
    #   accuracy 1.20 -> 1.06 %, completeness 61.7 -> 62.8 %; a GT-like depth unchanged;
    #   0.05 helps a room, hurts a few-mover clip; docs/benchmarks.md, twentieth session)
    propagate_step_px: int = 4  # the matches sampled on a grid of this step
    propagate_prior: float = 1.0  # weight of "no correction", in samples at the peak

    def __post_init__(self) -> None:
        if not self.offsets or 0 in self.offsets:
            raise ValueError(f"offsets must be non-empty and non-zero, got {self.offsets}")
        if (min(self.num_hypotheses, self.num_fine, self.window_px) < 3
                or self.window_px % 2 == 0):
            raise ValueError("num_hypotheses and num_fine must be >= 3 and window_px odd and "
                             f">= 3, got {self.num_hypotheses}, {self.num_fine} and "
                             f"{self.window_px}")
        if not (self.search_rel > 0 and self.max_cost > 0 and self.best_of >= 1):
            raise ValueError("search_rel and max_cost must be positive, best_of >= 1")
        if self.best_of > len(self.offsets):  # the cost would be inf everywhere
            raise ValueError(f"best_of ({self.best_of}) cannot exceed the number of "
                             f"neighbour frames ({len(self.offsets)})")
        if self.prior_check_parallax < 0:
            raise ValueError(f"prior_check_parallax must be >= 0, got "
                             f"{self.prior_check_parallax}")
        if self.propagate_sigma < 0 or self.propagate_step_px < 1 or not (
                self.propagate_prior > 0):
            raise ValueError("propagate_sigma must be >= 0, propagate_step_px >= 1 and "
                             "propagate_prior > 0")
        if not 0 < self.coarse_scale <= 1:
            raise ValueError(f"coarse_scale must be in (0, 1], got {self.coarse_scale}")


def neighbour_frames(t: int, usable: np.ndarray, offsets: tuple[int, ...]) -> list[int]:
    """Frames t + offset that exist and are usable (usable [T] bool)."""
    T = len(usable)
    return [t + o for o in offsets if 0 <= t + o < T and usable[t + o]]


def posed_depth_frames(depths: np.ndarray, world_from_cam: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Frames with a registered camera and some depth (depths [T, h, w], NaN: none;
    world_from_cam [T, 4, 4], NaN: not registered): usable [T] bool and cam_from_world
    [T, 4, 4] (NaN rows where not usable)."""
    T = len(depths)
    usable = (np.all(np.isfinite(world_from_cam.reshape(T, -1)), axis=1)
              & np.array([np.isfinite(d).any() for d in depths]))
    cam_from_world = np.full_like(world_from_cam, np.nan)
    cam_from_world[usable] = np.linalg.inv(world_from_cam[usable])
    return usable, cam_from_world


def pixel_rays(K: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Camera rays K^-1 (x, y, 1) of every pixel of an image of size (w, h): [3, h w]."""
    w, h = size
    ys, xs = np.mgrid[0:h, 0:w]
    return np.linalg.solve(K, np.stack([xs.ravel(), ys.ravel(), np.ones(h * w)]))


def _box_mean(image: np.ndarray, window: int) -> np.ndarray:
    return cv2.boxFilter(image, cv2.CV_32F, (window, window), normalize=True,
                         borderType=cv2.BORDER_REFLECT)


def _zncc_cost(gray: np.ndarray, mu_r: np.ndarray, var_r: np.ndarray,
               views: list[tuple[np.ndarray, np.ndarray, np.ndarray]], depth: np.ndarray,
               options: PhotometricOptions) -> np.ndarray:
    """1 - ZNCC [h, w] of the frame against its neighbours warped through depth [h, w];
    mean of the best `best_of` views, inf where fewer see the whole window."""
    h, w = depth.shape
    win = options.window_px
    d = depth.ravel().astype(np.float32, copy=False)
    window = np.ones((win, win), np.uint8)
    # the best_of smallest costs, kept sorted by insertion (np.sort over the view axis
    # took a quarter of the sweep's time)
    best = [np.full((h, w), np.inf, np.float32) for _ in range(options.best_of)]
    # in-place numpy throughout: the sweep is bound by passes over [h, w] arrays, and
    # temporaries doubled them
    for n_gray, krr, kt in views:
        q = krr * d  # [3, hw]: K (R_rel ray d + t_rel)
        q += kt
        u, v = q[0], q[1]
        with np.errstate(divide="ignore", invalid="ignore"):
            u /= q[2]
            v /= q[2]
        ok = q[2] > 0
        ok &= u >= 0
        ok &= u <= w - 1
        ok &= v >= 0
        ok &= v <= h - 1
        outside = ~ok
        np.copyto(u, -1, where=outside)
        np.copyto(v, -1, where=outside)
        # no NaN borders: OpenCV's box filter keeps running sums that NaN would poison
        warped = cv2.remap(n_gray, u.reshape(h, w), v.reshape(h, w), cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        # the whole window warps inside the neighbour: a min filter of the mask
        inside = cv2.erode(ok.reshape(h, w).view(np.uint8), window,
                           borderType=cv2.BORDER_REFLECT).view(bool)
        mu_w = _box_mean(warped, win)
        product = warped * warped
        var_w = _box_mean(product, win)
        np.multiply(gray, warped, out=product)
        zncc = _box_mean(product, win)
        var_w -= mu_w * mu_w
        np.maximum(var_w, 0.0, out=var_w)
        mu_w *= mu_r
        zncc -= mu_w  # the covariance
        var_w *= var_r
        var_w += 1e-6
        np.sqrt(var_w, out=var_w)
        zncc /= var_w
        c = np.subtract(1.0, zncc, out=zncc)
        np.copyto(c, np.inf, where=~inside)
        for j in range(options.best_of):
            best[j], c = np.minimum(best[j], c), np.maximum(best[j], c)
    return sum(best) / options.best_of


def _parallax(views: list[tuple[np.ndarray, np.ndarray, np.ndarray]], depth: np.ndarray,
              options: PhotometricOptions) -> np.ndarray:
    """Pixels of image motion per unit of log depth [h, w] around depth [h, w], in the
    view ranked best_of-th by that motion (the cost averages the best_of views)."""
    h, w = depth.shape
    d = depth.ravel()
    eps = 0.05
    motion = []
    for _, krr, kt in views:
        ends = []
        for f in (np.exp(-eps), np.exp(eps)):
            q = krr * (d * f) + kt
            with np.errstate(divide="ignore", invalid="ignore"):
                ends.append(q[:2] / q[2])
        step = np.linalg.norm(ends[1] - ends[0], axis=0) / (2 * eps)
        motion.append(np.where(np.isfinite(step), step, 0.0).reshape(h, w))
    ranked = np.sort(np.stack(motion), axis=0)[::-1]
    return ranked[min(options.best_of, len(motion)) - 1]


def _sweep(cost_of, depth: np.ndarray, log_factors: np.ndarray, centre: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel, the best of depth x exp(centre + log_factors[k]): (best log factor,
    its cost, parabola offset in steps, whether the best is inside the band) [h, w]."""
    costs = np.stack([cost_of(depth * np.exp(centre + lf)) for lf in log_factors])
    best = np.argmin(costs, axis=0)
    rows, cols = np.indices(depth.shape)
    c0 = costs[best, rows, cols]
    inner = (best > 0) & (best < len(log_factors) - 1)
    cm = costs[np.clip(best - 1, 0, None), rows, cols]
    cp = costs[np.clip(best + 1, None, len(log_factors) - 1), rows, cols]
    with np.errstate(divide="ignore", invalid="ignore"):  # inf - inf where nothing matched
        denom = cm - 2 * c0 + cp
        offset = np.where(inner & np.isfinite(denom) & (denom > 0), 0.5 * (cm - cp) / denom,
                          0.0)
    return centre + log_factors[best], c0, np.clip(offset, -0.5, 0.5), inner


def plane_sweep_frame(gray: np.ndarray, depth: np.ndarray, K: np.ndarray,
                      cam_from_world: np.ndarray, neighbours: list[tuple[np.ndarray,
                                                                        np.ndarray]],
                      options: PhotometricOptions
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best depth per pixel of one frame, its cost and its parallax, coarse to fine (the
    coarse search on frames resized by options.coarse_scale, the fine one at full size).

    gray [h, w] float32 grey levels; depth [h, w] aligned depth (NaN: none); K [3, 3];
    cam_from_world [4, 4] of this frame; neighbours: (gray [h, w] float32,
    cam_from_world [4, 4]) of each neighbour frame. Returns the refined depth [h, w] (NaN
    where depth is NaN), the matching cost [h, w] (1 - ZNCC at the best depth, mean of
    the best `best_of` neighbours; inf where nothing could be matched, the texture is too
    weak, the parallax too small or the best depth lies at the edge of the search band)
    and the parallax [h, w] (px of image motion per unit of log depth, see `_parallax`).
    """
    h, w = depth.shape
    base = np.where(np.isfinite(depth), depth, 1.0)
    cost_of, views, var_r = _cost_function(gray, K, cam_from_world, neighbours, options)
    parallax = _parallax(views, base, options)
    coarse = np.linspace(-options.search_rel, options.search_rel, options.num_hypotheses)
    step = coarse[1] - coarse[0]
    if options.coarse_scale < 1.0:
        # the coarse search on smaller frames (a quarter of the pixels at 0.5), its best
        # factor brought back to full size for the fine search
        size = (max(round(w * options.coarse_scale), 8), max(round(h * options.coarse_scale), 8))
        small = [(_resized(n_gray, size), n_cam) for n_gray, n_cam in neighbours]
        small_cost, _, _ = _cost_function(_resized(gray, size), _scaled_K(K, (w, h), size),
                                          cam_from_world, small, options)
        small_f, _, _, small_inner = _sweep(small_cost, _resized(base, size), coarse,
                                            np.zeros(size[::-1]))
        log_f = cv2.resize(small_f.astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        inner = cv2.resize(small_inner.view(np.uint8), (w, h),
                           interpolation=cv2.INTER_NEAREST).view(bool)
    else:
        log_f, _, _, inner = _sweep(cost_of, base, coarse, np.zeros((h, w)))
    fine = np.linspace(-step, step, options.num_fine)
    log_f, c0, offset, _ = _sweep(cost_of, base, fine, log_f)
    log_f = log_f + offset * (fine[1] - fine[0])
    refined = np.where(np.isfinite(depth), base * np.exp(log_f), np.nan)
    c0 = np.where(inner & (var_r >= options.min_std ** 2) & (parallax >= options.min_parallax),
                  c0, np.inf)
    return refined.astype(np.float32), c0.astype(np.float32), parallax.astype(np.float32)


def _cost_function(gray: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                   neighbours: list[tuple[np.ndarray, np.ndarray]], options: PhotometricOptions
                   ) -> tuple[Callable[[np.ndarray], np.ndarray],
                              list[tuple[np.ndarray, np.ndarray, np.ndarray]], np.ndarray]:
    """The matching cost of depth [h, w] at gray's size (see `_zncc_cost`), the neighbours'
    views (grey, K R_rel rays [3, hw], K t_rel [3, 1]) and the frame's grey variance
    [h, w] over the window."""
    h, w = gray.shape
    rays = pixel_rays(K, (w, h))  # [3, hw]
    world_from_cam = np.linalg.inv(cam_from_world)
    views = []
    for n_gray, n_cam_from_world in neighbours:
        rel = n_cam_from_world @ world_from_cam
        # float32: the warps need ~1e-3 px, and the sweep is arithmetic-bound
        views.append((n_gray, (K @ rel[:3, :3] @ rays).astype(np.float32),
                      (K @ rel[:3, 3])[:, None].astype(np.float32)))
    mu_r = _box_mean(gray, options.window_px)
    var_r = np.maximum(_box_mean(gray * gray, options.window_px) - mu_r ** 2, 0.0)

    def cost_of(d: np.ndarray) -> np.ndarray:
        return _zncc_cost(gray, mu_r, var_r, views, d, options)

    return cost_of, views, var_r


def _resized(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    return cv2.resize(image.astype(np.float32, copy=False), size, interpolation=cv2.INTER_AREA)


def _scaled_K(K: np.ndarray, size: tuple[int, int], new_size: tuple[int, int]) -> np.ndarray:
    """K [3, 3] of an image of size (w, h) resized to new_size (pixel centres on integers)."""
    sx, sy = new_size[0] / size[0], new_size[1] / size[1]
    scale = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
    return scale @ K


def _match_px(refined: np.ndarray, take: np.ndarray, parallax: np.ndarray,
              xy: np.ndarray, z: np.ndarray, default: float) -> float:
    """A frame's matching error in pixels: the median of |log(z / matched depth)| x
    parallax at the SfM points xy [M, 2] (z [M]) that fall on matched pixels (take [h, w]);
    `default` when fewer than MIN_ERROR_POINTS do."""
    matched = sample_nearest(np.where(take, refined, np.nan), xy)
    with np.errstate(invalid="ignore", divide="ignore"):
        px = np.abs(np.log(z / matched)) * sample_nearest(parallax, xy)
    px = px[np.isfinite(px)]
    return float(np.median(px)) if len(px) >= MIN_ERROR_POINTS else default


def measured_prior_sigma(log_prior: np.ndarray, log_match: np.ndarray,
                         match_sigma: np.ndarray) -> float:
    """The prior's error (log depth) over a frame, measured where the sweep is precise:
    log_prior, log_match [M] the two log depths and match_sigma [M] the match's own error
    at those pixels. The median absolute deviation of their difference holds both errors,
    so the match's share is taken out. NaN with fewer than MIN_CHECK_PIXELS, and where the
    difference is not clearly (twice in variance) more than the match's own error: then it
    cannot tell the prior's error from zero. A median of absolute errors, not a standard
    deviation: the prior's and the match's other sigmas are such medians too, and the
    blend weighs them against each other."""
    if len(log_prior) < MIN_CHECK_PIXELS:
        return float("nan")
    diff = log_prior - log_match
    spread = float(np.median(np.abs(diff - np.median(diff))))
    own = float(np.median(match_sigma ** 2))
    if not spread ** 2 > 2 * own:
        return float("nan")
    return float(np.sqrt(spread ** 2 - own))


class _GreyWindow:
    """Grey float32 frames converted on first use and dropped once the sweep has passed
    them: a whole clip's would be 0.7 GB at 1,000 frames of 480x360."""

    def __init__(self, frames: np.ndarray, reach: int) -> None:
        self.frames, self.reach, self.cache = frames, reach, {}

    def at(self, n: int, t: int) -> np.ndarray:
        """Grey frame n [h, w] while the sweep is at frame t (frames before t - reach go)."""
        for old in [k for k in self.cache if k < t - self.reach]:
            del self.cache[old]
        if n not in self.cache:
            self.cache[n] = cv2.cvtColor(self.frames[n], cv2.COLOR_RGB2GRAY).astype(np.float32)
        return self.cache[n]


def propagated_correction(depth: np.ndarray, correction: np.ndarray, reliable: np.ndarray,
                          options: PhotometricOptions) -> np.ndarray:
    """The log-depth correction [h, w] of depth [h, w] known at the reliable [h, w] pixels
    (correction [h, w], read there only), spread over the frame (0 where none is near).

    A network's depth errors are mostly smooth (a wall's slant, an object's offset), so the
    matches on a surface's textured parts also say how far off its untextured parts are;
    the edge-aware bins keep a foreground's correction off the background behind it."""
    h, w = depth.shape
    on_grid = np.zeros_like(reliable)
    step = options.propagate_step_px
    on_grid[step // 2::step, step // 2::step] = True
    ys, xs = np.nonzero(reliable & on_grid)
    if len(xs) < MIN_CHECK_PIXELS:
        return np.zeros((h, w))
    field, _ = correction_field(depth, np.column_stack([xs, ys]).astype(np.float64),
                                correction[ys, xs],
                                options.propagate_sigma * max(h, w),
                                CorrectionOptions.depth_sigma, options.propagate_prior)
    return field


def refine_depth_photometric(frames: np.ndarray, depths: np.ndarray, K: np.ndarray,
                             world_from_cam: np.ndarray, dynamic_masks: np.ndarray,
                             options: PhotometricOptions | None = None,
                             points: list[tuple[np.ndarray, np.ndarray]] | None = None,
                             prior_sigma: Callable[[int], np.ndarray] | None = None,
                             progress: Callable[[int], None] | None = None,
                             in_place: bool = False, workers: int = 1,
                             only: np.ndarray | None = None
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Aligned depths [T, h, w] refined where neighbour frames confirm them.

    frames [T, h, w, 3] uint8 RGB; depths [T, h, w] aligned depth (NaN: none; such frames
    are neither refined nor used as neighbours); K [3, 3]; world_from_cam [T, 4, 4] (NaN:
    not registered); dynamic_masks [T, h, w] bool (left alone).
    points: per frame the static SfM points (xy [M, 2], z [M]); they calibrate the match:
    its error in pixels is the median of |log(z / match)| x parallax there (options.match_px
    without them). prior_sigma(t): the aligned depth's uncertainty [h, w] in log depth.
    With it each matched pixel takes the inverse-variance mean of the two log depths, the
    match's sigma being its pixel error over the pixel's parallax (an accurate prior is
    kept, a poor one replaced where the parallax allows); without it matched pixels are
    replaced. With options.propagate_sigma, a prior the matches measured clearly worse than
    themselves (or any prior, without prior_sigma) is first corrected on their surfaces,
    unmatched pixels included (`propagated_correction`).
    in_place: write the result into depths (a float32 array; a frame's refinement reads
    only its own depth, so the result is the same) instead of a copy of it.
    workers: frames swept in this many forked processes (`sfm.parallel`; same result).
    only: [T] bool, the frames to refine (None: all); the others keep their depth but
    still serve as neighbours.
    Returns the depths [T, h, w] float32 and the mean weight the matched depth got over
    each frame's matched pixels (0 where none) [T].
    """
    options = options or PhotometricOptions()
    T = len(depths)
    if frames.shape[:3] != depths.shape or dynamic_masks.shape != depths.shape:
        raise ValueError(f"frames {frames.shape}, depths {depths.shape} and masks "
                         f"{dynamic_masks.shape} must agree in [T, h, w]")
    if in_place and depths.dtype != np.float32:
        raise ValueError(f"in_place needs float32 depths, got {depths.dtype}")
    usable, cam_from_world = posed_depth_frames(depths, world_from_cam)
    out = depths if in_place else np.array(depths, np.float32, copy=True)
    reach = max(abs(o) for o in options.offsets)
    gray = _GreyWindow(frames, reach)

    def refine(t: int) -> tuple[np.ndarray | None, float]:
        """Frame t's blended depth [h, w] (None: unchanged) and its match weight."""
        near = neighbour_frames(t, usable, options.offsets) if usable[t] else []
        if len(near) < options.best_of:
            return None, 0.0
        refined, cost, parallax = plane_sweep_frame(
            gray.at(t, t), depths[t], K, cam_from_world[t],
            [(gray.at(n, t), cam_from_world[n]) for n in near], options)
        take = (cost <= options.max_cost) & ~dynamic_masks[t] & np.isfinite(depths[t])
        if not take.any():
            return None, 0.0
        match_px = options.match_px
        if points is not None and len(points[t][1]):
            match_px = _match_px(refined, take, parallax, *points[t], default=options.match_px)
        w_match = np.ones(int(take.sum()))
        prior_worse = prior_sigma is None  # than the matches, as they measured it
        if prior_sigma is not None:
            sigma_p = prior_sigma(t)[take]
            sigma_m = match_px / np.maximum(parallax[take], 1e-6)
            if options.prior_check_parallax > 0:
                # the prior's sigma comes from its SfM points, which sit on the corners
                # the correction was fitted to; between them a network's depth is off by
                # 3x more (eval clip 0: 6.4 % measured, 2.1 % estimated), and the blend
                # then keeps it
                check = parallax[take] >= options.prior_check_parallax
                measured = measured_prior_sigma(np.log(depths[t][take][check]),
                                                np.log(refined[take][check]),
                                                sigma_m[check])
                if np.isfinite(measured):
                    sigma_p = np.maximum(sigma_p, measured)
                    prior_worse = True
            w_match = sigma_p ** 2 / (sigma_p ** 2 + sigma_m ** 2 + 1e-12)
        blended = np.array(depths[t], np.float32, copy=True)
        if options.propagate_sigma > 0 and prior_worse:
            # a prior the matches found clearly worse than themselves is corrected by them
            # everywhere on their surfaces before the blend (`propagated_correction`)
            ratio = np.zeros(take.shape)
            ratio[take] = np.log(refined[take] / blended[take])
            reliable = take & (parallax >= options.prior_check_parallax)
            static = ~dynamic_masks[t] & np.isfinite(blended)
            field = propagated_correction(depths[t], ratio, reliable, options)
            blended[static] *= np.exp(field[static]).astype(np.float32)
        blended[take] = np.exp((1 - w_match) * np.log(blended[take].astype(np.float64))
                               + w_match * np.log(refined[take]))
        return blended, float(np.mean(w_match))

    weight = np.zeros(T)
    todo = np.arange(T) if only is None else np.flatnonzero(only)
    if progress is not None and T > len(todo):
        progress(T - len(todo))
    # runs of 4 frames per worker: neighbours' greys mostly converted once, progress often
    for t, (blended, w_t) in zip(todo, parallel_map(refine, list(todo), workers, 4),
                                 strict=True):
        if blended is not None:
            out[t] = blended
            weight[t] = w_t
        if progress is not None:
            progress(1)
    return out, weight
