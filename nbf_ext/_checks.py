"""Input checks of the public ops: each raises a one-line ``ValueError`` naming the argument, before
anything is allocated or any kernel runs (docs/renderer.md, section 12)."""

from __future__ import annotations

import math
import numbers
import operator
import weakref
from typing import Tuple

import torch

MAX_KERNELS_PER_PIXEL = 32
# Slot positions (B * H * W * K) and kernel rows (B * N) are int32 in the CUDA kernel-major sort,
# and kernel indices are int32 in every backend's output.
MAX_INT32 = 2**31 - 1
# The CUDA kernels launch one block per 16 x 16 tile with the rows of tiles on the grid's y axis,
# which holds at most 65535 blocks. Held on every device, so that a call that works on one works
# on all (up to the CUDA kernels' batch limit of 65535 images).
MAX_IMAGE_SIDE = 65535 * 16
# Identity and version of the last CUDA intrinsics found valid (see check_intrinsics_values).
_VALID_INTRINSICS: list = []
_VALID_INTRINSICS_KEPT = 8


def shape_error(name: str, want: str, got: torch.Tensor) -> ValueError:
    return ValueError(f"{name} must have shape {want}, got {tuple(got.shape)}")


def check_tensor(name: str, t, dtypes=(torch.float32, torch.float64)) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype not in dtypes:
        raise ValueError(f"{name} must have dtype in {[str(d) for d in dtypes]}, got {t.dtype}")
    return t


def as_int(v):
    """v as an int if it is a Python or NumPy integer (or a one-element integer tensor), else
    None: a bool, or a float such as 8.0 or 8.5, is refused rather than truncated."""
    if isinstance(v, bool):
        return None
    try:
        return operator.index(v)
    except TypeError:
        return None


def check_int(name: str, v, lo: int, hi: int) -> int:
    i = as_int(v)
    if i is None or not lo <= i <= hi:
        raise ValueError(f"{name} must be an int in {lo}..{hi}, got {v!r}")
    return i


def check_real(name: str, v, lo: float = -math.inf, strict: bool = False) -> float:
    """v as a finite float >= lo (> lo if strict); a bool, a string or a tensor is refused."""
    ok = isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
    if not (ok and (v > lo if strict else v >= lo)):
        bound = "" if lo == -math.inf else f" {'>' if strict else '>='} {lo:g}"
        raise ValueError(f"{name} must be a finite number{bound}, got {v!r}")
    return float(v)


def check_image_size(image_size, b: int, k: int) -> Tuple[int, int]:
    try:
        h, w = (as_int(v) for v in image_size)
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


def check_intrinsics_values(intrinsics: torch.Tensor) -> None:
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


def check_render_args(means, precisions, features, intrinsics, image_size, k, cutoff, near, absorptivity=1.0):
    means = check_tensor("means", means)
    precisions = check_tensor("precisions", precisions)
    features = check_tensor("features", features)
    intrinsics = check_tensor("intrinsics", intrinsics)
    if means.dim() != 3 or means.shape[-1] != 3:
        raise shape_error("means", "(B, N, 3)", means)
    b, n = means.shape[:2]
    if b * n > MAX_INT32:
        raise shape_error("means", f"(B, N, 3) with B * N <= {MAX_INT32}", means)
    if precisions.shape != (b, n, 3, 3):
        raise shape_error("precisions", f"(B, N, 3, 3) = ({b}, {n}, 3, 3)", precisions)
    if features.dim() == 2:
        if features.shape[0] != n:
            raise shape_error("features", f"(N, D) with N = {n}", features)
    elif features.dim() == 3:
        if features.shape[:2] != (b, n):
            raise shape_error("features", f"(B, N, D) with B, N = {b}, {n}", features)
    else:
        raise shape_error("features", "(N, D) or (B, N, D)", features)
    if features.shape[-1] < 1:
        raise shape_error("features", "(..., D) with D >= 1", features)
    if intrinsics.shape != (b, 4):
        raise shape_error("intrinsics", f"(B, 4) = ({b}, 4)", intrinsics)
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
    k = check_int("max_kernels_per_pixel", k, 1, MAX_KERNELS_PER_PIXEL)
    h, w = check_image_size(image_size, b, k)
    cutoff = check_real("cutoff", cutoff, 0.0, strict=True)
    near = check_real("near", near)
    absorptivity = check_real("absorptivity", absorptivity, 0.0)
    check_intrinsics_values(intrinsics)
    return means, precisions, features, intrinsics.to(means.dtype), (h, w), k, cutoff, near, absorptivity


def check_slot_args(indices, weights):
    """A render's slots as splat and feature_moments take them: indices [B, H, W, K] int32 or
    int64, weights of the same shape, K in 1..32."""
    indices = check_tensor("indices", indices, (torch.int32, torch.int64))
    weights = check_tensor("weights", weights)
    if indices.dim() != 4:
        raise shape_error("indices", "(B, H, W, K)", indices)
    if weights.shape != indices.shape:
        raise shape_error("weights", f"{tuple(indices.shape)} (the shape of indices)", weights)
    if not 1 <= indices.shape[-1] <= MAX_KERNELS_PER_PIXEL:
        raise shape_error("indices", f"(B, H, W, K) with K in 1..{MAX_KERNELS_PER_PIXEL}", indices)
    return indices, weights


def check_splat_args(indices, weights, image_features, num_kernels):
    indices, weights = check_slot_args(indices, weights)
    image_features = check_tensor("image_features", image_features)
    b, h, w, _ = indices.shape
    if image_features.dim() != 4 or image_features.shape[:3] != (b, h, w):
        raise shape_error("image_features", f"(B, H, W, D) with B, H, W = {b}, {h}, {w}", image_features)
    if image_features.dtype != weights.dtype:
        raise ValueError(f"image_features must have the dtype of weights ({weights.dtype}), got {image_features.dtype}")
    # The sums [B, N, D] are allocated from num_kernels: bound it by what int32 indices address.
    num_kernels = check_int("num_kernels", num_kernels, 0, MAX_INT32 // max(b, 1))
    if len({indices.device, weights.device, image_features.device}) != 1:
        raise ValueError("indices, weights and image_features must be on one device")
    return indices.to(torch.int32), weights, image_features, num_kernels


def check_moments_args(indices, weights, features, target):
    indices, weights = check_slot_args(indices, weights)
    features = check_tensor("features", features)
    target = check_tensor("target", target)
    b, h, w, _ = indices.shape
    if features.dim() != 3:
        raise shape_error("features", "(N, O, D)", features)
    d = features.shape[-1]
    if target.dim() != 4 or target.shape != (b, h, w, d):
        raise shape_error("target", f"(B, H, W, D) = ({b}, {h}, {w}, {d})", target)
    for name, t in (("features", features), ("target", target)):
        if t.dtype != weights.dtype:
            raise ValueError(f"{name} must have the dtype of weights ({weights.dtype}), got {t.dtype}")
    if len({indices.device, weights.device, features.device, target.device}) != 1:
        raise ValueError("indices, weights, features and target must be on one device")
    if torch.is_grad_enabled() and (features.requires_grad or target.requires_grad):
        # the kernels differentiate the weights only: say so rather than leave .grad empty
        raise ValueError("feature_moments is differentiable in weights only: pass features and target .detach()ed")
    return indices.to(torch.int32), weights, features, target
