"""Pure-PyTorch reference of the renderer contract (``docs/renderer.md``).

This mirrors ``csrc/render/render_math.h`` (per ray-kernel maths) and the per-pixel
selection/compositing of ``csrc/render/render_cpu.cpp`` and ``render_cuda.cu``, but is written
for reading, not speed: every pixel is tested against every kernel (no binning), in chunks of
pixels so that B=2, N=858, 80x80 stays within a few hundred MB.

Gradients come from autograd. The selection (which kernels land in which slot) is piecewise
constant, so it is computed without a graph and only the selected slots are re-evaluated with
one; that keeps the graph at (pixels x K) instead of (pixels x N).

Numerics: q is evaluated as r^T A r with r = mu - l d (the point of the ray closest to the
kernel in the A-metric) instead of mu^T A mu - m^2 / s. Both are the same function, but the
second cancels catastrophically in float32 for a kernel 35 m away with A = 4000 I
(mu^T A mu ~ 5e6 against q ~ 1..23); every backend uses the first.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from ._checks import check_moments_args, check_render_args, check_splat_args


class RenderOutput(NamedTuple):
    """Outputs of :func:`nbf_ext.render` and :func:`render_reference` (channel-last, like gsplat's
    ``render_colors``)."""

    features: torch.Tensor  # [B, H, W, D]  sum_m w_m phi[idx_m]
    weights: torch.Tensor  # [B, H, W, K]  w_m per slot, 0 where empty
    indices: torch.Tensor  # [B, H, W, K]  int32 kernel index per slot, -1 where empty

SQRT_E = math.exp(0.5)


def pixel_rays(height: int, width: int, intrinsics: torch.Tensor) -> torch.Tensor:
    """Unit ray directions of the pixel centres (integer coordinates), [B, H*W, 3].

    intrinsics: fx, fy, cx, cy per image [B, 4].
    """
    dev, dt = intrinsics.device, intrinsics.dtype
    rows = torch.arange(height, device=dev, dtype=dt)
    cols = torch.arange(width, device=dev, dtype=dt)
    ii, jj = torch.meshgrid(rows, cols, indexing="ij")  # H x W
    fx, fy, cx, cy = intrinsics.unbind(-1)  # B each
    x = (jj.reshape(1, -1) - cx[:, None]) / fx[:, None]
    y = (ii.reshape(1, -1) - cy[:, None]) / fy[:, None]
    d = torch.stack([x, y, torch.ones_like(x)], dim=-1)  # B x P x 3
    return d / d.norm(dim=-1, keepdim=True)


def symmetrize(precisions: torch.Tensor) -> torch.Tensor:
    return 0.5 * (precisions + precisions.transpose(-1, -2))


def valid_kernels(means: torch.Tensor, a_sym: torch.Tensor) -> torch.Tensor:
    """Finite centre and precision, A_sym positive definite (leading minors > 0, formed in
    float64 whatever the input dtype, as in render_math.h's kernel_valid). [B, N]"""
    finite = torch.isfinite(means).all(-1) & torch.isfinite(a_sym).flatten(-2).all(-1)
    eye = torch.eye(3, dtype=torch.float64, device=a_sym.device)
    a = torch.where(finite[..., None, None], a_sym.double(), eye)
    m1 = a[..., 0, 0]
    m2 = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    m3 = (a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
          - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
          + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0]))
    return finite & (m1 > 0) & (m2 > 0) & (m3 > 0)


def ray_kernel(d: torch.Tensor, mu: torch.Tensor, a: torch.Tensor):
    """s, l, q of rays d [..., 3] against kernels (mu [..., 3], a [..., 3, 3]), broadcasting."""
    ad = (a @ d.unsqueeze(-1)).squeeze(-1)  # ... x 3
    s = (d * ad).sum(-1)
    m = (mu * ad).sum(-1)
    l = m / s
    r = mu - l.unsqueeze(-1) * d
    q = (r * (a @ r.unsqueeze(-1)).squeeze(-1)).sum(-1)
    return s, l, q


def composite(s: torch.Tensor, l: torch.Tensor, q: torch.Tensor, occupied: torch.Tensor, absorptivity: float):
    """Slot weights from the selected slots' s, l, q [..., K]; empty slots weigh 0."""
    peak = torch.where(occupied, torch.exp(-q), torch.zeros_like(q))  # ... x K
    s_safe = torch.where(occupied, s, torch.ones_like(s))
    # D[m, j] = e^{-q_j} (1 + erf((l_m - l_j) sqrt(s_j))) / 2, summed over the occupied j.
    diff = l.unsqueeze(-1) - l.unsqueeze(-2)  # ... x K(m) x K(j)
    diff = torch.where(occupied.unsqueeze(-2) & occupied.unsqueeze(-1), diff, torch.zeros_like(diff))
    dmat = peak.unsqueeze(-2) * 0.5 * (1.0 + torch.erf(diff * s_safe.sqrt().unsqueeze(-2)))
    trans = torch.exp(-absorptivity * dmat.sum(-1))
    return torch.where(occupied, trans * peak * SQRT_E, torch.zeros_like(q))


def _select(d, mu, a, valid, k, cutoff, near):
    """Indices [P, K] (int64, -1 empty) of the K nearest candidates per ray, ties by index."""
    with torch.no_grad():
        s, l, q = ray_kernel(d[:, None, :], mu[None], a[None])  # P x N
        cand = valid[None] & (s > 0) & (q < cutoff) & (l > near)
        key = torch.where(cand, l, torch.full_like(l, math.inf))
        # A stable sort keeps ascending kernel index among equal depths.
        order = torch.sort(key, dim=-1, stable=True).indices[:, :k]
        kk = order.shape[1]
        taken = torch.gather(cand, 1, order)
        idx = torch.where(taken, order, torch.full_like(order, -1))
        if kk < k:
            idx = torch.cat([idx, idx.new_full((idx.shape[0], k - kk), -1)], dim=1)
        return idx


def render_reference(
    means: torch.Tensor,
    precisions: torch.Tensor,
    features: torch.Tensor,
    intrinsics: torch.Tensor,
    image_size,
    max_kernels_per_pixel: int = 10,
    cutoff: float = -math.log(1e-10),
    near: float = 0.0,
    absorptivity: float = 1.0,
    *,
    pixel_chunk: int = 1024,
):
    """Pure-PyTorch ``render``: same arguments and outputs as :func:`nbf_ext.render`."""
    means, precisions, features, intrinsics, (h, w), k, cutoff, near, absorptivity = check_render_args(
        means, precisions, features, intrinsics, image_size, max_kernels_per_pixel, cutoff, near, absorptivity
    )
    b, n = means.shape[:2]
    dim = features.shape[-1]
    feats = features if features.dim() == 3 else features.unsqueeze(0).expand(b, n, dim)
    a_sym = symmetrize(precisions)
    valid = valid_kernels(means, a_sym)
    rays = pixel_rays(h, w, intrinsics)  # B x P x 3

    out_f, out_w, out_i = [], [], []
    for bi in range(b):
        f_rows, w_rows, i_rows = [], [], []
        for p0 in range(0, h * w, pixel_chunk):
            d = rays[bi, p0 : p0 + pixel_chunk]  # P x 3
            if n == 0:
                idx = torch.full((d.shape[0], k), -1, dtype=torch.long, device=d.device)
                # Zeros still connected to the (empty) inputs, so that backward() works as it does
                # for the compiled kernels.
                wts = torch.zeros(idx.shape, dtype=means.dtype, device=means.device) + means.sum() + precisions.sum()
                f = torch.zeros((d.shape[0], dim), dtype=feats.dtype, device=means.device) + feats.sum()
            else:
                idx = _select(d, means[bi], a_sym[bi], valid[bi], k, cutoff, near)
                occ3 = (idx >= 0)[..., None]
                safe = idx.clamp(min=0)
                # Empty slots get a harmless stand-in kernel, so that a non-finite kernel 0
                # cannot leak NaN into gradients through torch.where.
                mu = torch.where(occ3, means[bi][safe], torch.ones_like(means[bi][safe]))
                a = torch.where(occ3[..., None], a_sym[bi][safe], torch.eye(3, dtype=a_sym.dtype, device=a_sym.device))
                s, l, q = ray_kernel(d[:, None, :], mu, a)
                wts = composite(s, l, q, idx >= 0, absorptivity)
                # Empty slots contribute exact zeros even where the clamped row is non-finite.
                phi = torch.where(occ3, feats[bi][safe], torch.zeros_like(feats[bi][safe]))  # P x K x D
                f = (wts[..., None].to(phi.dtype) * phi).sum(1)
            f_rows.append(f)
            w_rows.append(wts)
            i_rows.append(idx)
        out_f.append(torch.cat(f_rows).reshape(h, w, dim))
        out_w.append(torch.cat(w_rows).reshape(h, w, k))
        out_i.append(torch.cat(i_rows).reshape(h, w, k))
    return RenderOutput(
        features=torch.stack(out_f), weights=torch.stack(out_w), indices=torch.stack(out_i).to(torch.int32)
    )


def splat_reference(indices: torch.Tensor, weights: torch.Tensor, image_features: torch.Tensor, num_kernels: int):
    """Pure-PyTorch ``splat``: sums [B, N, D] and weight_sums [B, N]."""
    indices, weights, image_features, num_kernels = check_splat_args(indices, weights, image_features, num_kernels)
    b, h, w, k = indices.shape
    dim = image_features.shape[-1]
    idx = indices.reshape(b, h * w * k).long()
    wts = weights.reshape(b, h * w * k)
    occupied = idx >= 0
    flat = idx.clamp(min=0) + torch.arange(b, device=idx.device)[:, None] * num_kernels
    flat = flat[occupied]
    wsel = wts[occupied]
    pix = image_features.reshape(b, h * w, 1, dim).expand(b, h * w, k, dim).reshape(b, h * w * k, dim)[occupied]
    sums = torch.zeros(b * num_kernels, dim, dtype=image_features.dtype, device=image_features.device)
    sums.index_add_(0, flat, wsel[:, None].to(pix.dtype) * pix)
    wsum = torch.zeros(b * num_kernels, dtype=weights.dtype, device=weights.device)
    wsum.index_add_(0, flat, wsel)
    return sums.reshape(b, num_kernels, dim), wsum.reshape(b, num_kernels)


def feature_moments_reference(indices: torch.Tensor, weights: torch.Tensor, features: torch.Tensor,
                              target: torch.Tensor):
    """Pure-PyTorch ``feature_moments``: the rendered blocks formed outright ([B, H, W, O, D]),
    then their dot with the target and squared norm, each [B, H, W, O]."""
    indices, weights, features, target = check_moments_args(indices, weights, features, target)
    used = (indices >= 0) & (indices < features.shape[0])
    rows = features[torch.where(used, indices, 0).long()]  # B x H x W x K x O x D
    blocks = ((weights * used)[..., None, None] * rows).sum(3)
    return (blocks * target[..., None, :]).sum(-1), (blocks * blocks).sum(-1)
