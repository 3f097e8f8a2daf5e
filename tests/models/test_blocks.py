"""Tests of models.blocks: attention parity against a naive implementation, encoder shapes."""

import math

import torch

from models.blocks import Attention, Encoder


def _naive_attention(attn: Attention, x, context, key_mask):
    B, Lq, D = x.shape
    h, d = attn.heads, attn.head_dim
    q = attn.q(x).reshape(B, Lq, h, d).transpose(1, 2)
    k, v = attn.kv(context).chunk(2, dim=-1)
    k = k.reshape(B, -1, h, d).transpose(1, 2)
    v = v.reshape(B, -1, h, d).transpose(1, 2)
    logits = q @ k.transpose(-1, -2) / math.sqrt(d)
    if key_mask is not None:
        logits = logits.masked_fill(~key_mask[:, None, None, :], float("-inf"))
    out = torch.softmax(logits, -1) @ v
    return attn.proj(out.transpose(1, 2).reshape(B, Lq, D))


def test_attention_matches_naive_with_mask():
    torch.manual_seed(0)
    attn = Attention(16, 4).double()
    x = torch.randn(3, 5, 16, dtype=torch.float64)
    ctx = torch.randn(3, 7, 16, dtype=torch.float64)
    mask = torch.rand(3, 7) > 0.4
    mask[:, 0] = True
    torch.testing.assert_close(attn(x, ctx, mask), _naive_attention(attn, x, ctx, mask))
    torch.testing.assert_close(attn(x), _naive_attention(attn, x, x, None))


def test_encoder_stride_and_width():
    enc = Encoder(24, (8, 12, 16))
    out = enc(torch.rand(2, 3, 48, 64))
    assert out.shape == (2, 24, 12, 16)
    out = enc(torch.rand(1, 3, 40, 52))  # sizes not divisible by 8
    assert out.shape == (1, 24, 10, 13)
