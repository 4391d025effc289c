"""Random scenes for the renderer tests, one family per situation the contract must handle."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

FAMILIES = ("anisotropic", "offscreen", "near", "overlapping", "body", "degenerate")


@dataclass
class Scene:
    means: torch.Tensor  # B x N x 3
    precisions: torch.Tensor  # B x N x 3 x 3
    features: torch.Tensor  # N x D or B x N x D
    intrinsics: torch.Tensor  # B x 4
    image_size: tuple

    def to(self, device=None, dtype=None):
        conv = lambda t: t.to(device=device, dtype=dtype if t.is_floating_point() else t.dtype)  # noqa: E731
        return Scene(conv(self.means), conv(self.precisions), conv(self.features), conv(self.intrinsics), self.image_size)

    def args(self):
        return self.means, self.precisions, self.features, self.intrinsics, self.image_size


def random_rotations(shape, gen, dtype):
    q = torch.randn(*shape, 4, generator=gen, dtype=dtype)
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, -1).reshape(*shape, 3, 3)


def anisotropic_precisions(b, n, gen, dtype, sigma_lo, sigma_hi):
    """R diag(1 / (2 sigma^2)) R^T with per-axis sigmas log-uniform in [sigma_lo, sigma_hi]."""
    u = torch.rand(b, n, 3, generator=gen, dtype=dtype)
    sig = sigma_lo * (sigma_hi / sigma_lo) ** u
    r = random_rotations((b, n), gen, dtype)
    return r @ torch.diag_embed(1.0 / (2 * sig**2)) @ r.transpose(-1, -2)


def make_scene(family: str, b=2, n=64, d=8, h=24, w=28, seed=0, dtype=torch.float64, shared=True) -> Scene:
    gen = torch.Generator().manual_seed(seed)
    f = 40.0
    intr = torch.tensor([[f, f * 1.1, w / 2 - 0.3, h / 2 + 0.2]], dtype=dtype).repeat(b, 1)
    intr[:, :2] *= 1 + 0.05 * torch.rand(b, 2, generator=gen, dtype=dtype)
    if family == "body":
        # 3DNBF-like: isotropic A = 4000 I, a 1.7 m body about 35 m away, f = 1250 at 80 x 80.
        h = w = 40 if h < 40 else h
        intr = torch.tensor([[1250.0, 1250.0, w / 2, h / 2]], dtype=dtype).repeat(b, 1)
        body = torch.randn(b, n, 3, generator=gen, dtype=dtype) * torch.tensor([0.15, 0.4, 0.1], dtype=dtype)
        means = body + torch.tensor([0.0, 0.0, 35.0], dtype=dtype)
        prec = 4000.0 * torch.eye(3, dtype=dtype).expand(b, n, 3, 3).clone()
    else:
        depth = 2.0 + 3.0 * torch.rand(b, n, 1, generator=gen, dtype=dtype)
        spread = {"offscreen": 1.2, "overlapping": 0.08}.get(family, 0.35)
        xy = spread * (torch.rand(b, n, 2, generator=gen, dtype=dtype) * 2 - 1) * depth
        means = torch.cat([xy, depth], -1)
        lo, hi = {"overlapping": (0.05, 0.2), "near": (0.05, 0.5)}.get(family, (0.03, 0.3))
        prec = anisotropic_precisions(b, n, gen, dtype, lo, hi)
        # A non-symmetric part that the contract ignores (A is used as (A + A^T) / 2).
        x = torch.randn(b, n, 3, 3, generator=gen, dtype=dtype)
        prec = prec + 0.3 * (x - x.transpose(-1, -2)) * prec.diagonal(0, -2, -1).mean(-1)[..., None, None]
        if family == "near":
            # Some kernels close to the camera, straddling it or behind it.
            means[:, : n // 3, 2] = torch.linspace(-0.5, 0.8, n // 3, dtype=dtype)
        if family == "degenerate":
            means[:, 0] = math.nan
            prec[:, 1] = -prec[:, 1]  # negative definite
            prec[:, 2, 2, 2] = -1.0  # indefinite
            prec[:, 3] = math.inf
            prec[:, 4] = 0.0  # singular
            means[:, 5] = means[:, 6]  # exact duplicate of another kernel: a depth tie
            prec[:, 5] = prec[:, 6]
    feats = torch.randn(n, d, generator=gen, dtype=dtype) if shared else torch.randn(b, n, d, generator=gen, dtype=dtype)
    return Scene(means, prec, feats, intr, (h, w))
