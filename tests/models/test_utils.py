"""Tests of models.utils: the gather-based sampler, local correlation and embeddings."""

import pytest
import torch
import torch.nn.functional as F

from models.utils import (
    bilinear_sample,
    image_to_feature,
    local_correlation,
    sample_frames,
    sincos_dim,
    sincos_embedding,
)


def _grid_sample_ref(fmap: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """F.grid_sample(align_corners=True) at map-pixel points, for fmap [M, H, W, C]."""
    M, H, W, C = fmap.shape
    norm = torch.stack([2 * xy[..., 0] / (W - 1) - 1, 2 * xy[..., 1] / (H - 1) - 1], -1)
    out = F.grid_sample(fmap.permute(0, 3, 1, 2), norm[:, :, None], align_corners=True,
                        padding_mode="zeros")  # [M, C, P, 1]
    return out[..., 0].permute(0, 2, 1)


def test_bilinear_matches_grid_sample_inside_and_outside():
    gen = torch.Generator().manual_seed(0)
    fmap = torch.randn(3, 6, 9, 5, generator=gen, dtype=torch.float64)
    # points inside, on the border and up to 1.5 px outside the map
    xy = torch.rand(3, 40, 2, generator=gen, dtype=torch.float64) * torch.tensor([11.0, 8.0]) - 1.5
    torch.testing.assert_close(bilinear_sample(fmap, xy), _grid_sample_ref(fmap, xy))


def test_bilinear_integer_points_return_pixels():
    fmap = torch.arange(2 * 4 * 5 * 3, dtype=torch.float32).reshape(2, 4, 5, 3)
    xy = torch.tensor([[[0.0, 0.0], [4.0, 3.0]], [[2.0, 1.0], [3.0, 2.0]]])
    out = bilinear_sample(fmap, xy)
    torch.testing.assert_close(out[0, 1], fmap[0, 3, 4])  # (x=4, y=3) is row 3, column 4
    torch.testing.assert_close(out[1, 0], fmap[1, 1, 2])


def test_bilinear_gradcheck():
    gen = torch.Generator().manual_seed(1)
    fmap = torch.randn(1, 4, 5, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    # keep points off integer coordinates, where floor() makes the function non-smooth
    xy = (torch.tensor([[[0.3, 0.6], [2.7, 1.2], [3.4, 2.55], [-0.4, 1.5]]], dtype=torch.float64)
          .requires_grad_(True))
    assert torch.autograd.gradcheck(bilinear_sample, (fmap, xy))


def test_local_correlation_equals_sampled_dot_products():
    gen = torch.Generator().manual_seed(2)
    fmap = torch.randn(2, 7, 8, 4, generator=gen, dtype=torch.float64)
    xy = torch.rand(2, 5, 2, generator=gen, dtype=torch.float64) * 9 - 1
    feat = torch.randn(2, 5, 4, generator=gen, dtype=torch.float64)
    r = 2
    corr = local_correlation(fmap, xy, feat, r)
    assert corr.shape == (2, 5, (2 * r + 1) ** 2)
    d = torch.arange(-r, r + 1, dtype=torch.float64)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    offs = torch.stack([dx, dy], -1).reshape(-1, 2)  # row-major (dy, dx), stored x then y
    pts = (xy[:, :, None] + offs).reshape(2, -1, 2)
    ref = (bilinear_sample(fmap, pts).reshape(2, 5, -1, 4) * feat[:, :, None]).sum(-1) / 2.0
    torch.testing.assert_close(corr, ref)


def test_sample_frames_picks_the_query_frame():
    fmaps = torch.randn(2, 3, 4, 5, 6)
    t = torch.tensor([[2, 0], [1, 1]])
    xy = torch.tensor([[[1.0, 2.0], [3.0, 0.0]], [[0.0, 0.0], [4.0, 3.0]]])
    out = sample_frames(fmaps, t, xy)
    torch.testing.assert_close(out[0, 0], fmaps[0, 2, 2, 1])
    torch.testing.assert_close(out[1, 1], fmaps[1, 1, 3, 4])


def test_image_to_feature_pixel_centres():
    # feature pixel 0 of a stride-4 map is centred on image x = 1.5
    assert image_to_feature(torch.tensor([1.5, 5.5]), 4).tolist() == [0.0, 1.0]


@pytest.mark.parametrize("include_input", [True, False])
def test_sincos_embedding_shape(include_input):
    x = torch.randn(3, 7, 2)
    out = sincos_embedding(x, 4, 8.0, include_input)
    assert out.shape == (3, 7, sincos_dim(2, 4, include_input))
