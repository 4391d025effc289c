"""The global-context stage: self-attention over the bottleneck's tokens.

A convolutional encoder trained from scratch sees a few tens of pixels around each feature
pixel in practice (its effective receptive field, ``experiments/erf.py``), too little to tell a
left calf from a right one on a person 200–300 px tall: the answer is in the head, the hips
and the other leg. Here every bottleneck cell (stride 32: 10 × 10 cells for a 320-px crop) is
a token; a few pre-norm transformer blocks let each token read every other one, and the result
is added back to the bottleneck, so the decoder upsamples features that already carry the
whole person.

Position: a fixed 2D sinusoidal encoding of each cell's row and column (no learnt table, so
any crop size whose sides are multiples of 32 works, the 128-px training crop included),
added to the tokens before the first block.
"""

from __future__ import annotations

import math
import torch
import torch.nn.functional as F
from torch import nn

# Rows and columns are encoded on this many frequency bands each, log-spaced from 1 to
# 1 / POSITION_BASE cycles per cell (the transformer's 10,000, for grids of at most ~100 cells).
POSITION_BASE = 10_000.0
MLP_RATIO = 4


def sinusoidal_position(h: int, w: int, dim: int, device=None,
                        dtype=torch.float32) -> torch.Tensor:
    """[h·w, dim] position encoding, cells row-major: the first half of the channels encodes
    the row, the second the column, each as (sin, cos) pairs over dim / 4 frequencies."""
    if dim % 4:
        raise ValueError(f"context dim must be a multiple of 4, got {dim}")
    n = dim // 4
    f32 = dict(dtype=torch.float32, device=device)
    freq = POSITION_BASE ** (-torch.arange(n, **f32) / n)  # n
    rows = torch.arange(h, **f32)[:, None] * freq  # h x n
    cols = torch.arange(w, **f32)[:, None] * freq  # w x n
    r = torch.cat([rows.sin(), rows.cos()], 1)[:, None].expand(h, w, 2 * n)
    c = torch.cat([cols.sin(), cols.cos()], 1)[None].expand(h, w, 2 * n)
    return torch.cat([r, c], -1).reshape(h * w, dim).to(dtype)


class Block(nn.Module):
    """Pre-norm transformer block: x + Attn(LN(x)), then x + MLP(LN(x)). x [B, T, d]."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"context dim {dim} is not a multiple of context heads {heads}")
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, MLP_RATIO * dim), nn.GELU(),
                                 nn.Linear(MLP_RATIO * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).reshape(B, T, 3, self.heads, d // self.heads) \
            .permute(2, 0, 3, 1, 4)  # 3 x B x heads x T x d/heads
        a = F.scaled_dot_product_attention(q, k, v)  # flash / memory-efficient kernels on CUDA
        x = x + self.proj(a.transpose(1, 2).reshape(B, T, d))
        return x + self.mlp(self.norm2(x))


class GlobalContext(nn.Module):
    """bottleneck [B, C, h, w] → [B, C, h, w]: bottleneck + Up(Blocks(Down(bottleneck) + pos)).

    Down and Up are 1 × 1 projections C ↔ ``dim``; attention runs at ``dim`` (narrower than
    ResNet-18's 512 channels, which keeps the file within its size)."""

    def __init__(self, channels: int, dim: int = 256, layers: int = 2, heads: int = 8):
        super().__init__()
        if layers < 1:
            raise ValueError(f"context layers must be >= 1, got {layers}")
        self.dim = dim
        self.down = nn.Linear(channels, dim)
        self.blocks = nn.ModuleList(Block(dim, heads) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)
        self.up = nn.Linear(dim, channels)
        sinusoidal_position(1, 1, dim)  # checks dim now, not at the first forward

    def tokens(self, x: torch.Tensor) -> torch.Tensor:
        """bottleneck [B, C, h, w] → the normalised tokens [B, h·w, dim] (cells row-major)."""
        t = x.flatten(2).transpose(1, 2)  # B x hw x C
        # a few hundred values, computed each call (no cache for torch.compile to guard on)
        t = self.down(t) + sinusoidal_position(*x.shape[-2:], self.dim, x.device, t.dtype)
        for block in self.blocks:
            t = block(t)
        return self.norm(t)

    def merge(self, x: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """bottleneck [B, C, h, w] + Up(tokens [B, h·w, dim]) → [B, C, h, w]."""
        return x + self.up(tokens).transpose(1, 2).reshape(x.shape)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.merge(x, self.tokens(x))


def sinusoidal_points(y: torch.Tensor, x: torch.Tensor, dim: int) -> torch.Tensor:
    """[N, dim] position encoding of N points at fractional cell coordinates y, x [N]: the
    encoding of ``sinusoidal_position`` (which it equals at integer cells)."""
    if dim % 4:
        raise ValueError(f"context dim must be a multiple of 4, got {dim}")
    n = dim // 4
    freq = POSITION_BASE ** (-torch.arange(n, dtype=torch.float32, device=y.device) / n)
    r, c = y.float()[:, None] * freq, x.float()[:, None] * freq  # N x n
    return torch.cat([r.sin(), r.cos(), c.sin(), c.cos()], 1)


class DecoderContext(nn.Module):
    """Cross-attention from a decoder stage's pixels to the context tokens.

    x [B, C, H, W], tokens [B, T, dim] (of an h × w cell grid) → x + Out(Attn(Q, K, V)), with
    Q = a 1 × 1 projection of x plus the pixel's position in cell units (the tokens carry their
    cells' encoding from ``GlobalContext``), K, V projections of the tokens, at width C.
    Through it a stride-4 pixel reads every cell directly, rather than through the chain of
    upsampling and convolutions whose skips keep its gradient local. ``Out`` starts at zero
    (``zero_init``): the stage then computes what it did without this module, so a trained
    network can be grown into this architecture and start where it was."""

    def __init__(self, channels: int, dim: int, heads: int = 4, zero_init: bool = True):
        super().__init__()
        if channels % heads or channels % 4:
            raise ValueError(f"decoder width {channels} is not a multiple of 4 and of {heads} "
                             "heads")
        self.heads = heads
        self.q = nn.Conv2d(channels, channels, 1)
        self.pos = nn.Linear(channels, channels, bias=False)
        self.norm = nn.LayerNorm(dim)
        self.kv = nn.Linear(dim, 2 * channels)
        self.out = nn.Conv2d(channels, channels, 1)
        if zero_init:
            nn.init.zeros_(self.out.weight)
            nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, tokens: torch.Tensor, grid) -> torch.Tensor:
        B, C, H, W = x.shape
        h, w = grid
        # pixel centres in the token grid's cell units (a cell's centre at its integer index)
        ys = (torch.arange(H, device=x.device) + 0.5) * (h / H) - 0.5
        xs = (torch.arange(W, device=x.device) + 0.5) * (w / W) - 0.5
        yy, xx = torch.meshgrid(ys, xs, indexing="ij")
        pos = self.pos(sinusoidal_points(yy.flatten(), xx.flatten(), C).to(x.dtype))  # HW x C
        q = self.q(x).flatten(2).transpose(1, 2) + pos  # B x HW x C
        k, v = self.kv(self.norm(tokens)).chunk(2, dim=-1)  # B x T x C each
        # contiguous: the CPU's fused attention kernel takes no strided inputs (its fallback,
        # softmax and matmuls, is 5x slower at stride 4)
        split = lambda t: t.reshape(B, t.shape[1], self.heads, C // self.heads).transpose(1, 2) \
            .contiguous()  # noqa: E731
        a = F.scaled_dot_product_attention(split(q), split(k), split(v))  # B x heads x HW x C/h
        a = a.transpose(2, 3).reshape(B, C, H, W)
        return x + self.out(a)
