"""nbf_ext: Gaussian-volume feature rendering (the renderer of 3D-aware Neural Body Fitting).

Public functions:

* :func:`render` / :func:`render_reference` -- the function of ``docs/renderer.md``: B images of N
  Gaussian ellipsoids that emit D-dimensional features, composited front to back along each
  pixel's ray with closed-form (erf) transmittance over the K nearest kernels.
* :func:`splat` / :func:`splat_reference` -- its transpose: per-kernel weighted sums of an
  image feature map, for maximum-likelihood kernel features.
* :func:`feature_moments` / :func:`feature_moments_reference` -- <Phi, f> and |Phi|^2 of
  rendered feature blocks Phi against a target map, from the render's slots.

Layering: this package knows nothing about bodies. ``render``/``splat`` validate their inputs,
then call the compiled ops ``torch.ops.nbf.*`` (CPU and CUDA kernels, ``csrc/``) through
``torch.autograd.Function`` wrappers; without the compiled module they fall back to the
pure-PyTorch reference with a warning.
"""

from __future__ import annotations

import math
import numbers
import operator
import os
import warnings
import weakref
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

# Slot positions (B * H * W * K) and kernel rows (B * N) are int32 in the CUDA kernel-major sort,
# and kernel indices are int32 in every backend's output.
MAX_INT32 = 2**31 - 1
# The CUDA kernels launch one block per 16 x 16 tile with the rows of tiles on the grid's y axis,
# which holds at most 65535 blocks. Held on every device, so that a call that works on one works
# on all (up to the CUDA kernels' batch limit of 65535 images).
MAX_IMAGE_SIDE = 65535 * 16
# Identity and version of the last CUDA intrinsics found valid (see _check_intrinsics_values).
_VALID_INTRINSICS: list = []
_VALID_INTRINSICS_KEPT = 8


def _shape_error(name: str, want: str, got: torch.Tensor) -> ValueError:
    return ValueError(f"{name} must have shape {want}, got {tuple(got.shape)}")


def _check_tensor(name: str, t, dtypes=(torch.float32, torch.float64)) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in dtypes:
        raise ValueError(f"{name} must have dtype in {[str(d) for d in dtypes]}, got {t.dtype}")
    return t


def _as_int(v):
    """v as an int if it is a Python or NumPy integer (or a one-element integer tensor), else
    None: a bool, or a float such as 8.0 or 8.5, is refused rather than truncated."""
    if isinstance(v, bool):
        return None
    try:
        return operator.index(v)
    except TypeError:
        return None


def _check_int(name: str, v, lo: int, hi: int) -> int:
    i = _as_int(v)
    if i is None or not lo <= i <= hi:
        raise ValueError(f"{name} must be an int in {lo}..{hi}, got {v!r}")
    return i


def _check_real(name: str, v, lo: float = -math.inf, strict: bool = False) -> float:
    """v as a finite float >= lo (> lo if strict); a bool, a string or a tensor is refused."""
    ok = isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
    if not (ok and (v > lo if strict else v >= lo)):
        bound = "" if lo == -math.inf else f" {'>' if strict else '>='} {lo:g}"
        raise ValueError(f"{name} must be a finite number{bound}, got {v!r}")
    return float(v)


def _check_image_size(image_size, b: int, k: int) -> Tuple[int, int]:
    try:
        h, w = (_as_int(v) for v in image_size)
    except (TypeError, ValueError):
        h = w = None
    if h is None or w is None:
        raise ValueError(f"image_size must be a pair (H, W) of ints, got {image_size!r}")
    if h <= 0 or w <= 0:
        raise ValueError(f"image_size must be positive, got {(h, w)}")
    if max(h, w) > MAX_IMAGE_SIDE:
        raise ValueError(f"image_size must have sides of at most {MAX_IMAGE_SIDE} pixels, got {(h, w)}")
    # Refused before anything is allocated, instead of failing in the allocator or overflowing
    # the kernels' int32 slot positions.
    if b * h * w * k > MAX_INT32:
        raise ValueError(
            f"image_size {(h, w)} with B = {b} and K = {k} gives {b * h * w * k} pixel slots, more than "
            f"the {MAX_INT32} the kernels can index; render fewer or smaller images or a smaller K"
        )
    return h, w


def _check_intrinsics_values(intrinsics: torch.Tensor) -> None:
    """fx, fy finite and > 0, cx, cy finite.

    Reading a CUDA tensor's values waits for the GPU, and cannot happen while a CUDA graph is
    captured or torch.compile traces. So those cases skip the check, and a CUDA tensor found
    valid is not read again while it is unchanged (same object, same version counter): a
    fitting loop that renders with one intrinsics tensor waits once, not at every step.
    """
    if torch.compiler.is_compiling() or intrinsics.device.type == "meta" or intrinsics.numel() == 0:
        return
    on_cuda = intrinsics.device.type == "cuda"
    if on_cuda and torch.cuda.is_current_stream_capturing():
        return
    version = None  # inference tensors keep no version counter: those are read every time
    if on_cuda and not intrinsics.is_inference():
        version = intrinsics._version
        if any(ref() is intrinsics and v == version for ref, v in _VALID_INTRINSICS):
            return
    with torch.no_grad():
        focal, centre = intrinsics[:, :2], intrinsics[:, 2:]
        bad_focal = ~(torch.isfinite(focal) & (focal > 0)).all(-1)  # B
        bad_centre = ~torch.isfinite(centre).all(-1)  # B
        bad = torch.stack([bad_focal, bad_centre]).any(-1).tolist()  # one transfer
    if bad[0]:
        row = int(bad_focal.nonzero()[0, 0])
        raise ValueError(f"intrinsics must have finite fx, fy > 0, got {intrinsics[row].tolist()} in image {row}")
    if bad[1]:
        row = int(bad_centre.nonzero()[0, 0])
        raise ValueError(f"intrinsics must have finite cx, cy, got {intrinsics[row].tolist()} in image {row}")
    if version is not None:
        _VALID_INTRINSICS.insert(0, (weakref.ref(intrinsics), version))
        del _VALID_INTRINSICS[_VALID_INTRINSICS_KEPT:]


def _check_render_args(means, precisions, features, intrinsics, image_size, k, cutoff, near, absorptivity=1.0):
    means = _check_tensor("means", means)
    precisions = _check_tensor("precisions", precisions)
    features = _check_tensor("features", features)
    intrinsics = _check_tensor("intrinsics", intrinsics)
    if means.dim() != 3 or means.shape[-1] != 3:
        raise _shape_error("means", "(B, N, 3)", means)
    b, n = means.shape[:2]
    if b * n > MAX_INT32:
        raise _shape_error("means", f"(B, N, 3) with B * N <= {MAX_INT32}", means)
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
    named = {"means": means, "precisions": precisions, "features": features, "intrinsics": intrinsics}
    if len({t.device for t in named.values()}) != 1:
        raise ValueError(
            "means, precisions, features and intrinsics must be on one device, got "
            + ", ".join(f"{nm}={t.device}" for nm, t in named.items())
        )
    if intrinsics.requires_grad and torch.is_grad_enabled():
        # The kernels give no gradient to the camera: say so rather than leave .grad empty.
        raise ValueError("intrinsics must not require grad (render is not differentiable in it); pass .detach()")
    k = _check_int("max_kernels_per_pixel", k, 1, MAX_KERNELS_PER_PIXEL)
    h, w = _check_image_size(image_size, b, k)
    cutoff = _check_real("cutoff", cutoff, 0.0, strict=True)
    near = _check_real("near", near)
    absorptivity = _check_real("absorptivity", absorptivity, 0.0)
    _check_intrinsics_values(intrinsics)
    return means, precisions, features, intrinsics.to(means.dtype), (h, w), k, cutoff, near, absorptivity


def _check_slot_args(indices, weights):
    """A render's slots as splat and feature_moments take them: indices [B, H, W, K] int32 or
    int64, weights of the same shape, K in 1..32."""
    indices = _check_tensor("indices", indices, (torch.int32, torch.int64))
    weights = _check_tensor("weights", weights)
    if indices.dim() != 4:
        raise _shape_error("indices", "(B, H, W, K)", indices)
    if weights.shape != indices.shape:
        raise _shape_error("weights", f"{tuple(indices.shape)} (the shape of indices)", weights)
    if not 1 <= indices.shape[-1] <= MAX_KERNELS_PER_PIXEL:
        raise _shape_error("indices", f"(B, H, W, K) with K in 1..{MAX_KERNELS_PER_PIXEL}", indices)
    return indices, weights


def _check_splat_args(indices, weights, image_features, num_kernels):
    indices, weights = _check_slot_args(indices, weights)
    image_features = _check_tensor("image_features", image_features)
    b, h, w, _ = indices.shape
    if image_features.dim() != 4 or image_features.shape[:3] != (b, h, w):
        raise _shape_error("image_features", f"(B, H, W, D) with B, H, W = {b}, {h}, {w}", image_features)
    if image_features.dtype != weights.dtype:
        raise ValueError(f"image_features must have the dtype of weights ({weights.dtype}), got {image_features.dtype}")
    # The sums [B, N, D] are allocated from num_kernels: bound it by what int32 indices address.
    num_kernels = _check_int("num_kernels", num_kernels, 0, MAX_INT32 // max(b, 1))
    if len({indices.device, weights.device, image_features.device}) != 1:
        raise ValueError("indices, weights and image_features must be on one device")
    return indices.to(torch.int32), weights, image_features, num_kernels


def _check_moments_args(indices, weights, features, target):
    indices, weights = _check_slot_args(indices, weights)
    features = _check_tensor("features", features)
    target = _check_tensor("target", target)
    b, h, w, _ = indices.shape
    if features.dim() != 3:
        raise _shape_error("features", "(N, O, D)", features)
    d = features.shape[-1]
    if target.dim() != 4 or target.shape != (b, h, w, d):
        raise _shape_error("target", f"(B, H, W, D) = ({b}, {h}, {w}, {d})", target)
    for name, t in (("features", features), ("target", target)):
        if t.dtype != weights.dtype:
            raise ValueError(f"{name} must have the dtype of weights ({weights.dtype}), got {t.dtype}")
    if len({indices.device, weights.device, features.device, target.device}) != 1:
        raise ValueError("indices, weights, features and target must be on one device")
    if torch.is_grad_enabled() and (features.requires_grad or target.requires_grad):
        # the kernels differentiate the weights only: say so rather than leave .grad empty
        raise ValueError("feature_moments is differentiable in weights only: pass features and target .detach()ed")
    return indices.to(torch.int32), weights, features, target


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
    means, precisions, features, intrinsics, (h, w), k, cutoff, near, absorptivity = _check_render_args(
        means, precisions, features, intrinsics, image_size, max_kernels_per_pixel, cutoff, near, absorptivity
    )
    tile_size = _check_int("tile_size", tile_size, 1, 64)
    if not isinstance(binning, bool):
        raise ValueError(f"binning must be a bool, got {binning!r}")
    if not _use_extension(means.device):
        from ._reference import render_reference as _ref

        return _ref(means, precisions, features, intrinsics, (h, w), k, cutoff, near, absorptivity)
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
    indices, weights, image_features, num_kernels = _check_splat_args(indices, weights, image_features, num_kernels)
    if not _use_extension(weights.device):
        from ._reference import splat_reference as _ref

        return _ref(indices, weights, image_features, num_kernels)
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
    indices, weights, features, target = _check_moments_args(indices, weights, features, target)
    if not _use_extension(weights.device):
        from ._reference import feature_moments_reference as _ref

        return _ref(indices, weights, features, target)
    return _MomentsFunction.apply(indices.contiguous(), weights.contiguous(), features.contiguous(),
                                  target.contiguous())


from ._reference import feature_moments_reference, render_reference, splat_reference  # noqa: E402

if _HAS_EXT:
    from . import _fake  # noqa: E402,F401  (meta kernels for torch.compile / opcheck)

__all__ = [
    "RenderOutput",
    "render",
    "render_reference",
    "splat",
    "splat_reference",
    "feature_moments",
    "feature_moments_reference",
    "has_extension",
    "has_cuda_kernels",
    "DEFAULT_CUTOFF",
]
