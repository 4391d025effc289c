"""nbf_ext: Gaussian-volume feature rendering (the renderer of 3D-aware Neural Body Fitting).

Public functions:

* :func:`render` / :func:`render_reference` -- the function of ``RENDERER.md``: B images of N
  Gaussian ellipsoids that emit D-dimensional features, composited front to back along each
  pixel's ray with closed-form (erf) transmittance over the K nearest kernels.
* :func:`splat` / :func:`splat_reference` -- its transpose: per-kernel weighted sums of an
  image feature map, for maximum-likelihood kernel features.

Layering: this package knows nothing about bodies. ``render``/``splat`` validate their inputs,
then call the compiled ops ``torch.ops.nbf.*`` (CPU and CUDA kernels, ``csrc/``) through
``torch.autograd.Function`` wrappers; without the compiled module they fall back to the
pure-PyTorch reference with a warning.
"""

from __future__ import annotations

import math
import os
import warnings
from typing import NamedTuple, Sequence, Tuple

import torch
from torch.autograd.function import once_differentiable

__version__ = "0.1.0"

DEFAULT_CUTOFF = -math.log(1e-10)
MAX_KERNELS_PER_PIXEL = 32
DEFAULT_TILE_SIZE = 16


class RenderOutput(NamedTuple):
    """Outputs of :func:`render` (channel-last, like gsplat's ``render_colors``)."""

    features: torch.Tensor  # [B, H, W, D]  sum_m w_m phi[idx_m]
    weights: torch.Tensor  # [B, H, W, K]  w_m per slot, 0 where empty
    indices: torch.Tensor  # [B, H, W, K]  int32 kernel index per slot, -1 where empty


# --------------------------------------------------------------------------- backend loading


def _load_backend() -> Tuple[bool, str]:
    lib = os.environ.get("NBF_EXT_LIBRARY")
    try:
        if lib:
            torch.ops.load_library(lib)
        else:
            from . import _C  # noqa: F401  (registers torch.ops.nbf.* on import)
        return True, ""
    except (ImportError, OSError) as exc:
        return False, f"{type(exc).__name__}: {exc}"


_HAS_EXT, _EXT_ERROR = _load_backend()
# Asked once: an op returning a bool inside render() would break torch.compile's graph.
_BUILT_WITH_CUDA = _HAS_EXT and bool(torch.ops.nbf.built_with_cuda())
_WARNED = False


def has_extension() -> bool:
    """True when the compiled CPU (and possibly CUDA) kernels are loaded."""
    return _HAS_EXT


def has_cuda_kernels() -> bool:
    """True when the compiled module was built with the CUDA kernels."""
    return _BUILT_WITH_CUDA


def _use_extension(device: torch.device) -> bool:
    global _WARNED
    if not _HAS_EXT or (device.type == "cuda" and not has_cuda_kernels()):
        if not _WARNED:
            why = _EXT_ERROR or f"it was built without kernels for {device.type}"
            warnings.warn(
                f"nbf_ext: the compiled renderer is not available ({why}); using the pure-PyTorch "
                "reference, which is orders of magnitude slower. Reinstall with "
                "`pip install --no-build-isolation .` to build it.",
                RuntimeWarning,
                stacklevel=3,
            )
            _WARNED = True
        return False
    return device.type in ("cpu", "cuda")


# --------------------------------------------------------------------------- input checks


def _shape_error(name: str, want: str, got: torch.Tensor) -> ValueError:
    return ValueError(f"{name} must have shape {want}, got {tuple(got.shape)}")


def _check_tensor(name: str, t, dtypes=(torch.float32, torch.float64)) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in dtypes:
        raise ValueError(f"{name} must have dtype in {[str(d) for d in dtypes]}, got {t.dtype}")
    return t


def _check_render_args(means, precisions, features, intrinsics, image_size, k, cutoff, near):
    means = _check_tensor("means", means)
    precisions = _check_tensor("precisions", precisions)
    features = _check_tensor("features", features)
    intrinsics = _check_tensor("intrinsics", intrinsics)
    if means.dim() != 3 or means.shape[-1] != 3:
        raise _shape_error("means", "(B, N, 3)", means)
    b, n = means.shape[:2]
    if precisions.shape != (b, n, 3, 3):
        raise _shape_error("precisions", f"(B, N, 3, 3) = ({b}, {n}, 3, 3)", precisions)
    if features.dim() == 2:
        if features.shape[0] != n:
            raise _shape_error("features", f"(N, D) with N = {n}", features)
    elif features.dim() == 3:
        if features.shape[:2] != (b, n):
            raise _shape_error("features", f"(B, N, D) with B, N = {b}, {n}", features)
    else:
        raise _shape_error("features", "(N, D) or (B, N, D)", features)
    if features.shape[-1] < 1:
        raise _shape_error("features", "(..., D) with D >= 1", features)
    if intrinsics.shape != (b, 4):
        raise _shape_error("intrinsics", f"(B, 4) = ({b}, 4)", intrinsics)
    for name, t in (("precisions", precisions), ("features", features)):
        if t.dtype != means.dtype:
            raise ValueError(f"{name} must have the dtype of means ({means.dtype}), got {t.dtype}")
    devices = {t.device for t in (means, precisions, features, intrinsics)}
    if len(devices) != 1:
        raise ValueError(
            "means, precisions, features and intrinsics must be on one device, got "
            + ", ".join(f"{nm}={t.device}" for nm, t in zip(("means", "precisions", "features", "intrinsics"), (means, precisions, features, intrinsics)))
        )
    try:
        h, w = (int(v) for v in image_size)
    except (TypeError, ValueError):
        raise ValueError(f"image_size must be a pair (H, W) of ints, got {image_size!r}") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"image_size must be positive, got {(h, w)}")
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= MAX_KERNELS_PER_PIXEL:
        raise ValueError(f"max_kernels_per_pixel must be an int in 1..{MAX_KERNELS_PER_PIXEL}, got {k!r}")
    if not (isinstance(cutoff, (int, float)) and math.isfinite(cutoff) and cutoff > 0):
        raise ValueError(f"cutoff must be a finite number > 0, got {cutoff!r}")
    if not (isinstance(near, (int, float)) and math.isfinite(near)):
        raise ValueError(f"near must be a finite number, got {near!r}")
    # Intrinsics are not checked for finiteness here: that would read device memory back and
    # break CUDA-graph capture. A non-finite ray direction simply meets no kernel.
    return means, precisions, features, intrinsics.to(means.dtype), (h, w), k


def _check_splat_args(indices, weights, image_features, num_kernels):
    indices = _check_tensor("indices", indices, (torch.int32, torch.int64))
    weights = _check_tensor("weights", weights)
    image_features = _check_tensor("image_features", image_features)
    if indices.dim() != 4:
        raise _shape_error("indices", "(B, H, W, K)", indices)
    if weights.shape != indices.shape:
        raise _shape_error("weights", f"{tuple(indices.shape)} (the shape of indices)", weights)
    b, h, w, _ = indices.shape
    if image_features.dim() != 4 or image_features.shape[:3] != (b, h, w):
        raise _shape_error("image_features", f"(B, H, W, D) with B, H, W = {b}, {h}, {w}", image_features)
    if image_features.dtype != weights.dtype:
        raise ValueError(f"image_features must have the dtype of weights ({weights.dtype}), got {image_features.dtype}")
    if isinstance(num_kernels, bool) or not isinstance(num_kernels, int) or num_kernels < 0:
        raise ValueError(f"num_kernels must be an int >= 0, got {num_kernels!r}")
    if len({indices.device, weights.device, image_features.device}) != 1:
        raise ValueError("indices, weights and image_features must be on one device")
    return indices.to(torch.int32), weights, image_features


# --------------------------------------------------------------------------- autograd wrappers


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


# --------------------------------------------------------------------------- public API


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
    """Render Gaussian-ellipsoid kernels' features (RENDERER.md), differentiably.

    Args:
        means: kernel centres in camera coordinates (OpenCV: x right, y down, z forward) [B, N, 3]
        precisions: A of each density exp(-(x-mu)^T A (x-mu)); used as (A + A^T)/2 [B, N, 3, 3]
        features: what each kernel emits, shared [N, D] or per image [B, N, D]
        intrinsics: fx, fy, cx, cy in pixels, pixel centres at integer coordinates [B, 4]
        image_size: (H, W)
        max_kernels_per_pixel: K in 1..32, the nearest K candidates composited per pixel
        cutoff: tau > 0; a kernel counts only where its peak density along the ray exceeds e^-tau
        near: a kernel counts only where its density peaks beyond this depth along the ray
        absorptivity: scale of the optical depth
        tile_size: screen tile edge of the binning (tuning only; the result does not depend on it)
        binning: False tests every kernel at every pixel (for tests; same result, more cost)

    Returns:
        RenderOutput(features [B, H, W, D], weights [B, H, W, K], indices [B, H, W, K] int32).
        Gradients flow to means, precisions (symmetric) and features, from features and weights.
    """
    means, precisions, features, intrinsics, (h, w), k = _check_render_args(
        means, precisions, features, intrinsics, image_size, max_kernels_per_pixel, cutoff, near
    )
    if not isinstance(tile_size, int) or not 1 <= tile_size <= 64:
        raise ValueError(f"tile_size must be an int in 1..64, got {tile_size!r}")
    if not _use_extension(means.device):
        from ._reference import render_reference as _ref

        return _ref(means, precisions, features, intrinsics, (h, w), k, cutoff, near, absorptivity)
    out = _RenderFunction.apply(
        means.contiguous(), precisions.contiguous(), features.contiguous(), intrinsics.contiguous(),
        h, w, k, float(cutoff), float(near), float(absorptivity), tile_size, bool(binning),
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
        num_kernels: N

    Returns:
        sums [B, N, D] = sum over pixels and slots with index n of w * f(pixel), and
        weight_sums [B, N] = sum of those w. Differentiable in weights and image_features.
        Slots with an index outside -1..N-1: the CPU kernels raise ValueError; the CUDA kernels,
        which cannot raise without synchronizing, skip them.
    """
    indices, weights, image_features = _check_splat_args(indices, weights, image_features, num_kernels)
    if not _use_extension(weights.device):
        from ._reference import splat_reference as _ref

        return _ref(indices, weights, image_features, num_kernels)
    return _SplatFunction.apply(indices.contiguous(), weights.contiguous(), image_features.contiguous(), num_kernels)


from ._reference import render_reference, splat_reference  # noqa: E402

if _HAS_EXT:
    from . import _fake  # noqa: E402,F401  (meta kernels for torch.compile / opcheck)

__all__ = [
    "RenderOutput",
    "render",
    "render_reference",
    "splat",
    "splat_reference",
    "has_extension",
    "has_cuda_kernels",
    "DEFAULT_CUTOFF",
]
