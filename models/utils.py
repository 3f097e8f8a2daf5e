"""Shared tensor ops of the tracker: gather-based bilinear sampling, local correlation,
sinusoidal embeddings and the image-to-feature-map coordinate map.

Coordinate convention (everywhere in ``models/``)
- Image pixels follow OpenCV: x right, y down, the centre of pixel (row i, column j) is at
  (x, y) = (j, i). Points are stored x then y.
- A feature map of stride s is sampled in its own pixel units with the same convention;
  feature pixel j covers image pixels s*j .. s*j + s - 1, so its centre is at image
  x = s*j + (s - 1) / 2, i.e. ``x_feat = (x_img - (s - 1) / 2) / s`` (`image_to_feature`).
  Average-pooling by 2 keeps this rule with s doubled.
- Bilinear sampling at a feature-map point equals
  ``F.grid_sample(align_corners=True, padding_mode="zeros")`` at the normalised point
  ``(2 x / (W - 1) - 1, 2 y / (H - 1) - 1)``: values are interpolated between pixel
  centres and are zero outside the map (each out-of-range corner contributes zero).

The samplers use only floor, gather (``index_select``) and arithmetic, so they export to
ONNX with dynamic point counts and run fast in onnxruntime (its CPU GridSample is slow).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["image_to_feature", "gather_patches", "bilinear_sample", "sample_frames",
           "local_correlation", "sincos_embedding", "sincos_dim"]


def image_to_feature(xy: Tensor, stride: int) -> Tensor:
    """Image pixel coordinates [..., 2] to the pixel coordinates of a stride-`stride` map."""
    return (xy - (stride - 1) / 2.0) / stride


def gather_patches(fmap: Tensor, xy: Tensor, size: int) -> tuple[Tensor, Tensor, Tensor]:
    """Integer-grid patches around points (clamped to the border; see `inside`).

    fmap: [M, H, W, C] feature maps (channels last); xy: [M, P, 2] float points in map pixels.
    Returns patches [M, P, size*size, C] whose top-left corner is floor(xy) - (size//2 - 1)
    (row-major: index = dy * size + dx), `inside` [M, P, size*size] (1.0 where the grid point
    lies in the map, 0.0 where the clamped value must count as zero) and the fractional part
    of xy [M, P, 2].
    """
    M, H, W, C = fmap.shape
    P = xy.shape[1]
    base = torch.floor(xy)  # [M, P, 2]
    frac = xy - base  # [M, P, 2]
    offs = torch.arange(size, device=xy.device, dtype=xy.dtype) - (size // 2 - 1)  # [size]
    gx = base[..., 0:1] + offs  # [M, P, size] column of each patch column
    gy = base[..., 1:2] + offs  # [M, P, size] row of each patch row
    inside = ((gy >= 0) & (gy <= H - 1)).unsqueeze(-1) & ((gx >= 0) & (gx <= W - 1)).unsqueeze(-2)
    inside = inside.reshape(M, P, size * size).to(fmap.dtype)  # [M, P, size*size]
    ix = gx.clamp(0, W - 1).long().unsqueeze(-2)  # [M, P, 1, size]
    iy = gy.clamp(0, H - 1).long().unsqueeze(-1)  # [M, P, size, 1]
    m = torch.arange(M, device=xy.device).view(M, 1, 1, 1)  # [M, 1, 1, 1]
    flat = ((m * H + iy) * W + ix).reshape(-1)  # [M * P * size * size]
    values = fmap.reshape(M * H * W, C).index_select(0, flat)  # [M*P*size*size, C]
    return values.reshape(M, P, size * size, C), inside, frac  # [M, P, size*size, C]


def _bilinear_combine(grid: Tensor, frac: Tensor) -> Tensor:
    """Bilinear weights of frac [M, P, 2] applied to grid [M, P, s, s, *] -> [M, P, s-1, s-1, *]."""
    shape = (frac.shape[0], frac.shape[1]) + (1,) * (grid.dim() - 2)
    fx = frac[..., 0].reshape(shape)
    fy = frac[..., 1].reshape(shape)
    top = grid[:, :, :-1, :-1] * (1 - fx) + grid[:, :, :-1, 1:] * fx
    bottom = grid[:, :, 1:, :-1] * (1 - fx) + grid[:, :, 1:, 1:] * fx
    return top * (1 - fy) + bottom * fy


def bilinear_sample(fmap: Tensor, xy: Tensor) -> Tensor:
    """Bilinear samples [M, P, C] of fmap [M, H, W, C] at xy [M, P, 2] (map pixels, x then y).

    Matches ``F.grid_sample(align_corners=True, padding_mode="zeros")``; see the module
    docstring. Differentiable in fmap and xy.
    """
    M, P = xy.shape[:2]
    C = fmap.shape[-1]
    values, inside, frac = gather_patches(fmap, xy, 2)  # [M, P, 4, C], [M, P, 4]
    grid = (values * inside.unsqueeze(-1)).reshape(M, P, 2, 2, C)  # [M, P, 2 (dy), 2 (dx), C]
    return _bilinear_combine(grid, frac).reshape(M, P, C)


def sample_frames(fmaps: Tensor, t: Tensor, xy: Tensor) -> Tensor:
    """Features [B, N, C] of fmaps [B, T, H, W, C] at per-point frames t [B, N] (int) and
    map-pixel positions xy [B, N, 2]."""
    B, T, H, W, C = fmaps.shape
    N = t.shape[1]
    b = torch.arange(B, device=t.device).view(B, 1)  # [B, 1]
    flat_t = (b * T + t).reshape(-1)  # [B * N] frame index into the B*T maps
    maps = fmaps.reshape(B * T, H, W, C).index_select(0, flat_t)  # [B*N, H, W, C]
    return bilinear_sample(maps, xy.reshape(B * N, 1, 2)).reshape(B, N, C)  # [B, N, C]


def local_correlation(fmap: Tensor, xy: Tensor, feat: Tensor, radius: int) -> Tensor:
    """Dot products of feat with fmap bilinearly sampled on a (2r+1)^2 grid around xy.

    fmap: [M, H, W, C]; xy: [M, P, 2] map pixels; feat: [M, P, C].
    Returns [M, P, (2r+1)^2] (row-major offsets dy, dx in -r..r), scaled by 1/sqrt(C).
    Because interpolation is linear, the dot products are taken on the (2r+2)^2 integer grid
    and then interpolated with the weights all offsets share (4x fewer gathers); zero
    padding is applied to the dot products (C x fewer multiplications).
    """
    M, P, C = feat.shape
    size = 2 * radius + 2
    shifted = xy - float(radius - (size // 2 - 1))  # patch corner at floor(xy) - radius
    patches, inside, frac = gather_patches(fmap, shifted, size)  # [M, P, size*size, C]
    dots = torch.matmul(patches, feat.unsqueeze(-1)).squeeze(-1)  # [M, P, size*size]
    dots = dots * (inside / math.sqrt(C))
    grid = dots.reshape(M, P, size, size)  # [M, P, size (dy), size (dx)]
    return _bilinear_combine(grid, frac).reshape(M, P, (size - 1) ** 2)


def sincos_dim(in_dim: int, num_freqs: int, include_input: bool = True) -> int:
    """Width of `sincos_embedding` for in_dim inputs."""
    return in_dim * (2 * num_freqs + (1 if include_input else 0))


def sincos_embedding(x: Tensor, num_freqs: int, scale: float, include_input: bool = True) -> Tensor:
    """Sinusoidal embedding [..., sincos_dim(D, F)] of x [..., D] with angular frequencies
    pi * 2^k / scale (k < F), so the slowest period is 2 * scale in x's units."""
    freqs = math.pi * (2.0 ** torch.arange(num_freqs, device=x.device, dtype=x.dtype)) / scale
    ang = x.unsqueeze(-1) * freqs  # [..., D, F]
    parts = [torch.sin(ang), torch.cos(ang)]
    if include_input:
        parts.append((x / scale).unsqueeze(-1))
    out = torch.cat(parts, dim=-1)  # [..., D, 2F(+1)]
    return out.flatten(-2)  # [..., D * (2F(+1))]
