"""Building blocks of the tracker: attention on scaled_dot_product_attention, MLPs,
transformer blocks and the CNN encoder. Shapes: B batch, L sequence, D width."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["Attention", "Mlp", "SelfBlock", "CrossBlock", "ResidualBlock", "Encoder"]


class Attention(nn.Module):
    """Multi-head attention written on F.scaled_dot_product_attention (exports to ONNX with
    dynamic sequence lengths, unlike nn.MultiheadAttention in the legacy exporter)."""

    def __init__(self, dim: int, heads: int, kv_dim: int | None = None) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.heads = heads
        self.head_dim = dim // heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(kv_dim or dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor | None = None,
                key_mask: Tensor | None = None) -> Tensor:
        """x [B, Lq, D], context [B, Lk, Dk] (default x), key_mask [B, Lk] bool (True = attend)
        -> [B, Lq, D]."""
        context = x if context is None else context
        B, Lq, D = x.shape
        Lk = context.shape[1]
        q = self.q(x).reshape(B, Lq, self.heads, self.head_dim).transpose(1, 2)  # [B, h, Lq, d]
        kv = self.kv(context).reshape(B, Lk, 2, self.heads, self.head_dim)  # [B, Lk, 2, h, d]
        k, v = kv.permute(2, 0, 3, 1, 4).unbind(0)  # each [B, h, Lk, d]
        mask = None if key_mask is None else key_mask.reshape(B, 1, 1, Lk)  # [B, 1, 1, Lk]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # [B, h, Lq, d]
        return self.proj(out.transpose(1, 2).reshape(B, Lq, D))  # [B, Lq, D]


class Mlp(nn.Module):
    """Two-layer GELU MLP: [..., D] -> [..., out]."""

    def __init__(self, dim: int, hidden: int, out: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x: Tensor) -> Tensor:
        """[..., D] -> [..., out]."""
        return self.fc2(F.gelu(self.fc1(x)))


class SelfBlock(nn.Module):
    """Pre-norm self-attention + MLP block: [B, L, D] -> [B, L, D]."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, key_mask: Tensor | None = None) -> Tensor:
        """x [B, L, D], key_mask [B, L] bool -> [B, L, D]."""
        x = x + self.attn(self.norm1(x), key_mask=key_mask)
        return x + self.mlp(self.norm2(x))


class CrossBlock(nn.Module):
    """Pre-norm cross-attention (x attends to context) + MLP: [B, Lq, D] -> [B, Lq, D]."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, context: Tensor, key_mask: Tensor | None = None) -> Tensor:
        """x [B, Lq, D], context [B, Lk, D], key_mask [B, Lk] bool -> [B, Lq, D]."""
        x = x + self.attn(self.norm_q(x), self.norm_kv(context), key_mask=key_mask)
        return x + self.mlp(self.norm2(x))


class ResidualBlock(nn.Module):
    """Two 3x3 convs, instance norm, (strided) shortcut: [M, Ci, H, W] -> [M, Co, H/s, W/s]."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1)
        self.norm1 = nn.InstanceNorm2d(c_out)
        self.norm2 = nn.InstanceNorm2d(c_out)
        self.skip = (nn.Identity() if stride == 1 and c_in == c_out
                     else nn.Conv2d(c_in, c_out, 1, stride=stride))

    def forward(self, x: Tensor) -> Tensor:
        """[M, Ci, H, W] -> [M, Co, H/s, W/s]."""
        y = F.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return F.relu(y + self.skip(x))


class Encoder(nn.Module):
    """CNN feature extractor: frames [M, 3, H, W] in [0, 1] -> features [M, C, H/4, W/4].

    Stem to stride 2, one residual stage at stride 4 and one at stride 8; the stride-8
    map is upsampled and fused with the stride-4 one, so the output (stride 4) sees the
    larger context at stride-4 cost. The tracker pools it into its correlation pyramid.
    """

    stride = 4

    def __init__(self, out_dim: int, widths: tuple[int, int, int] = (32, 48, 64)) -> None:
        super().__init__()
        w2, w4, w8 = widths
        self.stem = nn.Sequential(nn.Conv2d(3, w2, 5, stride=2, padding=2),
                                  nn.InstanceNorm2d(w2), nn.ReLU())
        self.stage4 = nn.Sequential(ResidualBlock(w2, w4, stride=2), ResidualBlock(w4, w4))
        self.stage8 = ResidualBlock(w4, w8, stride=2)
        self.fuse = nn.Sequential(nn.Conv2d(w4 + w8, out_dim, 3, padding=1), nn.ReLU(),
                                  nn.Conv2d(out_dim, out_dim, 1))

    def forward(self, frames: Tensor) -> Tensor:
        """[M, 3, H, W] in [0, 1] -> [M, C, ceil(H/4), ceil(W/4)]."""
        x = self.stem(frames * 2.0 - 1.0)
        f4 = self.stage4(x)  # [M, w4, H/4, W/4]
        f8 = self.stage8(f4)  # [M, w8, H/8, W/8]
        up = F.interpolate(f8, size=f4.shape[-2:], mode="bilinear", align_corners=False)
        return self.fuse(torch.cat([f4, up], dim=1))  # [M, C, H/4, W/4]
