"""The public ops: ``render``, ``splat`` and ``feature_moments``, and the autograd Functions that
call the compiled kernels ``torch.ops.nbf.*`` (``csrc/``). Each public function checks its
inputs (``_checks``), then runs the kernels, or the pure-PyTorch reference (``_reference``) where
the compiled module is missing (``_backend``)."""

from __future__ import annotations

import math
from typing import Sequence, Tuple

import torch
from torch.autograd.function import once_differentiable

from ._backend import use_extension
from ._checks import check_int, check_moments_args, check_render_args, check_splat_args
from ._reference import RenderOutput, feature_moments_reference, render_reference, splat_reference

DEFAULT_CUTOFF = -math.log(1e-10)
DEFAULT_TILE_SIZE = 16


class _RenderFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, precisions, features, intrinsics, h, w, k, cutoff, near, absorptivity, tile_size, binning):
        out_f, out_w, out_i, packed, order = torch.ops.nbf.render_forward(
            means, precisions, features, intrinsics, h, w, k, cutoff, near, absorptivity, tile_size, binning
        )
        # packed / order: the backend's working state, which the backward reuses (empty on the CPU).
        ctx.save_for_backward(means, precisions, features, intrinsics, out_i, out_w, packed, order)
        ctx.absorptivity = absorptivity
        ctx.binning = binning  # the forward ranks its tiles only when binned
        ctx.mark_non_differentiable(out_i)
        # An unused output's cotangent stays None, so its share of the backward is skipped.
        ctx.set_materialize_grads(False)
        return out_f, out_w, out_i

    @staticmethod
    @once_differentiable
    def backward(ctx, g_feat, g_w, _g_idx):
        means, precisions, features, intrinsics, indices, weights, packed, order = ctx.saved_tensors
        need_means, need_prec, need_feat = ctx.needs_input_grad[:3]
        g_means, g_prec, g_features = torch.ops.nbf.render_backward(
            means, precisions, features, intrinsics, indices, weights,
            g_feat.contiguous() if g_feat is not None else None,
            g_w.contiguous() if g_w is not None else None,
            ctx.absorptivity, need_feat, need_means, need_prec, torch.are_deterministic_algorithms_enabled(),
            packed if packed.numel() else None, order if order.numel() and ctx.binning else None,
        )
        return (
            g_means if need_means else None,
            g_prec if need_prec else None,
            g_features if need_feat else None,
            None, None, None, None, None, None, None, None, None,
        )


class _SplatFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, indices, weights, image_features, num_kernels):
        sums, wsum = torch.ops.nbf.splat_forward(indices, weights, image_features, num_kernels)
        ctx.save_for_backward(indices, weights, image_features)
        ctx.num_kernels = num_kernels
        ctx.mark_non_differentiable(indices)
        ctx.set_materialize_grads(False)
        return sums, wsum

    @staticmethod
    @once_differentiable
    def backward(ctx, g_sums, g_wsum):
        # splat is bilinear in (weights, image_features): its VJP is a gather of the per-kernel
        # cotangents back to the slots, done with plain torch ops on any device. Slots outside
        # 0..N-1 took no part in the forward (the CUDA kernels skip them) and get no gradient.
        indices, weights, image_features = ctx.saved_tensors
        if ctx.num_kernels == 0:  # nothing was summed
            g_w = torch.zeros_like(weights) if ctx.needs_input_grad[1] else None
            return None, g_w, torch.zeros_like(image_features) if ctx.needs_input_grad[2] else None, None
        b, h, w, k = indices.shape
        occupied = (indices >= 0) & (indices < ctx.num_kernels)
        flat = torch.where(occupied, indices, 0).long().reshape(b, -1)  # B x HWK
        g_w = torch.zeros_like(weights) if g_wsum is None else torch.gather(g_wsum, 1, flat).reshape(b, h, w, k)
        g_img = None
        if g_sums is not None:
            dim = g_sums.shape[-1]
            rows = torch.gather(g_sums, 1, flat[..., None].expand(-1, -1, dim)).reshape(b, h, w, k, dim)
            rows = rows * occupied[..., None]
            g_w = g_w + (rows * image_features[..., None, :]).sum(-1)
            if ctx.needs_input_grad[2]:
                g_img = (rows * weights[..., None]).sum(3)
        g_w = g_w * occupied
        return None, (g_w if ctx.needs_input_grad[1] else None), g_img, None


class _MomentsFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, indices, weights, features, target):
        dot, sq = torch.ops.nbf.feature_moments_forward(indices, weights, features, target)
        ctx.save_for_backward(indices, weights, features, target)
        ctx.set_materialize_grads(False)
        return dot, sq

    @staticmethod
    @once_differentiable
    def backward(ctx, g_dot, g_sq):
        indices, weights, features, target = ctx.saved_tensors
        g_w = None
        if ctx.needs_input_grad[1]:
            g_w = torch.ops.nbf.feature_moments_backward(
                indices, weights, features, target,
                g_dot.contiguous() if g_dot is not None else None,
                g_sq.contiguous() if g_sq is not None else None)
        return None, g_w, None, None




def render(
    means: torch.Tensor,
    precisions: torch.Tensor,
    features: torch.Tensor,
    intrinsics: torch.Tensor,
    image_size: Sequence[int],
    max_kernels_per_pixel: int = 10,
    cutoff: float = DEFAULT_CUTOFF,
    near: float = 0.0,
    absorptivity: float = 1.0,
    *,
    tile_size: int = DEFAULT_TILE_SIZE,
    binning: bool = True,
) -> RenderOutput:
    """Render Gaussian-ellipsoid kernels' features (docs/renderer.md), differentiably.

    Args:
        means: kernel centres in camera coordinates (OpenCV: x right, y down, z forward) [B, N, 3]
        precisions: A of each density exp(-(x-mu)^T A (x-mu)); used as (A + A^T)/2 [B, N, 3, 3]
        features: what each kernel emits, shared [N, D] or per image [B, N, D]
        intrinsics: fx, fy > 0, cx, cy in pixels, pixel centres at integer coordinates; not
            differentiable [B, 4]
        image_size: (H, W), positive ints
        max_kernels_per_pixel: K in 1..32, the nearest K candidates composited per pixel
        cutoff: tau > 0; a kernel counts only where its peak density along the ray exceeds e^-tau
        near: a kernel counts only where its density peaks beyond this depth along the ray
        absorptivity: scale of the optical depth, >= 0 (0: no occlusion)
        tile_size: screen tile edge of the binning (tuning only; the result does not depend on it)
        binning: False tests every kernel at every pixel (for tests; same result, more cost)

    Returns:
        RenderOutput(features [B, H, W, D], weights [B, H, W, K], indices [B, H, W, K] int32).
        Gradients flow to means, precisions (symmetric) and features, from features and weights.

    Raises:
        ValueError naming the argument, before anything is allocated, for a wrong type, shape,
        dtype or device, an out-of-range value, non-finite or non-positive focal lengths, or
        more than 2^31 - 1 pixel slots (B * H * W * K); see docs/renderer.md section 12.
    """
    means, precisions, features, intrinsics, (h, w), k, cutoff, near, absorptivity = check_render_args(
        means, precisions, features, intrinsics, image_size, max_kernels_per_pixel, cutoff, near, absorptivity
    )
    tile_size = check_int("tile_size", tile_size, 1, 64)
    if not isinstance(binning, bool):
        raise ValueError(f"binning must be a bool, got {binning!r}")
    if not use_extension(means.device):
        return render_reference(means, precisions, features, intrinsics, (h, w), k, cutoff, near, absorptivity)
    out = _RenderFunction.apply(
        means.contiguous(), precisions.contiguous(), features.contiguous(), intrinsics.contiguous(),
        h, w, k, cutoff, near, absorptivity, tile_size, binning,
    )
    return RenderOutput(*out)


def splat(
    indices: torch.Tensor, weights: torch.Tensor, image_features: torch.Tensor, num_kernels: int
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Per-kernel weighted sums of an image feature map (the transpose of render in features).

    Args:
        indices: slot kernel indices from :func:`render`, -1 where empty [B, H, W, K]
        weights: slot weights [B, H, W, K]
        image_features: a feature map, channel-last [B, H, W, D]
        num_kernels: N, an int >= 0

    Returns:
        sums [B, N, D] = sum over pixels and slots with index n of w * f(pixel), and
        weight_sums [B, N] = sum of those w. Differentiable in weights and image_features.
        A negative index is an empty slot. An index >= N: the CPU kernels raise ValueError; the
        CUDA kernels, which cannot raise without synchronizing, skip the slot.
    """
    indices, weights, image_features, num_kernels = check_splat_args(indices, weights, image_features, num_kernels)
    if not use_extension(weights.device):
        return splat_reference(indices, weights, image_features, num_kernels)
    return _SplatFunction.apply(indices.contiguous(), weights.contiguous(), image_features.contiguous(), num_kernels)


def feature_moments(
    indices: torch.Tensor, weights: torch.Tensor, features: torch.Tensor, target: torch.Tensor
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Inner product with a target and squared norm of rendered feature blocks, from the slots.

    With a bank of O feature blocks per kernel, features [N, O, D], rendering block o gives
    Phi_o = sum_s w_s features[idx_s, o] per pixel. Many scores need only <Phi_o, f> and
    |Phi_o|^2 (a cosine similarity, for one); this computes both from the render's slots, so
    the [B, H, W, O * D] image is never formed (docs/renderer.md, "Moments").

    Args:
        indices: slot kernel indices from :func:`render`, -1 where empty [B, H, W, K]
        weights: slot weights [B, H, W, K] (differentiable)
        features: the bank [N, O, D] (held fixed: no gradient)
        target: a feature map, channel-last [B, H, W, D] (held fixed: no gradient)

    Returns:
        (dot, sqnorm), each [B, H, W, O]. Slots with an index outside 0..N-1 take no part (the
        CPU kernels raise ValueError for an index >= N, as splat does).
    """
    indices, weights, features, target = check_moments_args(indices, weights, features, target)
    if not use_extension(weights.device):
        return feature_moments_reference(indices, weights, features, target)
    return _MomentsFunction.apply(indices.contiguous(), weights.contiguous(), features.contiguous(),
                                  target.contiguous())
