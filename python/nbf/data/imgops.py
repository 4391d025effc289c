"""Batched image operations on tensors that reproduce the OpenCV calls of the CPU engine.

The GPU data engine (:mod:`nbf.data.synth_gpu`) must give the same crops as the CPU engine
(:mod:`nbf.data.synth`, which calls OpenCV). Each function here is the tensor twin of one
OpenCV call, on a batch, on any device, following OpenCV's own arithmetic where it is
fixed-point so that the results agree to the last level where they can:

* :func:`warp_affine` — ``cv2.warpAffine`` (linear or nearest, constant border) as OpenCV ≥
  4.11 computes it (float source points); older versions' fixed point is ≤ 1 level apart.
* :func:`resize_crops` — crop, optional mirror and ``cv2.resize`` (linear) of texture crops;
  OpenCV's 11-bit coefficients, rounding as its vector path does.
* :func:`transform3` — ``cv2.transform`` with a 3 × 3 matrix on uint8 (its 10-bit fixed point).
* :func:`gaussian_blur` — ``cv2.GaussianBlur`` (σ per image, kernel size OpenCV's rule for
  uint8, reflect-101 border) in float; OpenCV's fixed-point blur differs by at most one level.
* :func:`fill_convex` — the pixels of convex polygons (``cv2.fillPoly`` of the occluder
  shapes) from their edges' half-planes, moved out half a pixel as OpenCV's outline; differs
  from OpenCV's scan conversion only on some of the polygons' border pixels.

Images are uint8 [B, H, W, C] (channel-last, BGR as OpenCV reads them) unless said otherwise.
"""

from __future__ import annotations

import numpy as np
import torch

_RESIZE_BITS = 11  # resize's coefficients, as integers summing to 2^11


def invert_affine(m: np.ndarray) -> np.ndarray:
    """The inverse of a [2, 3] affine as ``cv2.warpAffine`` computes it (float64), or of each
    of [..., 2, 3]. [..., 2, 3]"""
    m = np.asarray(m, np.float64)
    shape = m.shape
    m = m.reshape(-1, 6).T.copy()  # 6 x N: the six entries, each over the affines
    d = m[0] * m[4] - m[1] * m[3]
    nonzero = d != 0
    d = np.where(nonzero, 1.0 / np.where(nonzero, d, 1.0), 0.0)
    a11, a22 = m[4] * d, m[0] * d
    m[0], m[1], m[3], m[4] = a11, m[1] * -d, m[3] * -d, a22
    b1 = -m[0] * m[2] - m[1] * m[5]
    b2 = -m[3] * m[2] - m[4] * m[5]
    m[2], m[5] = b1, b2
    return m.T.reshape(shape)


def _source(inv: torch.Tensor, size: int):
    """Source coordinates (x, y) [B, S, S] float64 of every output pixel: inv · (x, y, 1)."""
    r = torch.arange(size, dtype=torch.float64, device=inv.device)
    y, x = r[None, :, None], r[None, None, :]
    sx = inv[:, 0, 0, None, None] * x + inv[:, 0, 1, None, None] * y + inv[:, 0, 2, None, None]
    sy = inv[:, 1, 0, None, None] * x + inv[:, 1, 1, None, None] * y + inv[:, 1, 2, None, None]
    return sx, sy


def _gather(src: torch.Tensor, ix: torch.Tensor, iy: torch.Tensor, border) -> torch.Tensor:
    """src [B, H, W, C] at integer (ix, iy) [B, S, S], ``border`` where outside. [B, S, S, C]"""
    B, H, W, C = src.shape
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    flat = (torch.arange(B, device=src.device)[:, None, None] * H + iy.clamp(0, H - 1)) * W \
        + ix.clamp(0, W - 1)
    out = src.reshape(B * H * W, C)[flat]
    # filled on the device: torch.as_tensor(border, device=...) would copy it from the host,
    # a wait for the stream in eager mode
    return torch.where(inside[..., None], out,
                       torch.full((), border, dtype=src.dtype, device=src.device))


def warp_inside(inv: torch.Tensor, height: int, width: int, size: int) -> torch.Tensor:
    """[B, S, S] bool: the output pixels whose nearest source pixel lies inside a ``height`` ×
    ``width`` source (where a nearest ``warp_affine`` of an all-ones image gives 1)."""
    sx, sy = _source(inv.to(torch.float64), size)
    ix, iy = torch.round(sx), torch.round(sy)
    return (ix >= 0) & (ix < width) & (iy >= 0) & (iy < height)


def warp_affine(src: torch.Tensor, m: np.ndarray | torch.Tensor | None, size: int,
                nearest: bool = False, border: int = 0,
                inv: torch.Tensor | None = None) -> torch.Tensor:
    """``cv2.warpAffine(src, m, (size, size), INTER_LINEAR | INTER_NEAREST,
    BORDER_CONSTANT, border)`` per image, as OpenCV ≥ 4.11 computes it: the source point of
    each output pixel from the inverted affine; nearest rounds it, linear interpolates in
    float32 and rounds. (Older OpenCV works in fixed point, 1/32 px: ≤ 1 level apart.)

    Args:
        src: uint8 (linear or nearest) or any integer dtype (nearest) [B, H, W, C] or [B, H, W].
        m: forward affines (source → output pixels) [B, 2, 3], float64.
        size: output side S.
        inv: their inverses as :func:`invert_affine` gives them [B, 2, 3] float64 (instead
            of ``m``, e.g. computed where the affines are drawn).
    Returns: [B, S, S, C] (or [B, S, S]) of src's dtype.
    """
    squeeze = src.dim() == 3
    if squeeze:
        src = src[..., None]
    if inv is None:
        m = np.asarray(m.cpu() if isinstance(m, torch.Tensor) else m, np.float64)
        inv = torch.from_numpy(invert_affine(m.reshape(-1, 2, 3)))
    sx, sy = _source(inv.to(src.device, torch.float64), size)
    if nearest:
        out = _gather(src, torch.round(sx).long(), torch.round(sy).long(), border)
    else:
        if src.dtype != torch.uint8:
            raise ValueError(f"linear warp needs a uint8 image, got {src.dtype}")
        sx, sy = sx.float(), sy.float()
        fx, fy = torch.floor(sx), torch.floor(sy)
        ax, ay = (sx - fx)[..., None], (sy - fy)[..., None]
        ix, iy = fx.long(), fy.long()
        p = [_gather(src, ix + dx, iy + dy, border).to(torch.float32)
             for dy in (0, 1) for dx in (0, 1)]
        r0 = p[0] + ax * (p[1] - p[0])
        r1 = p[2] + ax * (p[3] - p[2])
        out = torch.round(r0 + ay * (r1 - r0)).clamp(0, 255).to(torch.uint8)
    return out[..., 0] if squeeze else out


def _resize_taps(src_len: torch.Tensor, out_len, length: int | None = None):
    """Per output index: first source tap [B, S] and its two 11-bit coefficients, for a linear
    resize from ``src_len`` [B] (int) pixels to ``out_len`` (cv2.resize's rule): an int, or
    [B] ints with ``length`` ≥ their maximum (indices past a row's own length are unused)."""
    n = out_len if length is None else length
    d = torch.arange(n, dtype=torch.float32, device=src_len.device)
    if isinstance(out_len, torch.Tensor):
        scale = src_len.to(torch.float64)[:, None] / out_len.to(torch.float64)[:, None]
    else:
        scale = (src_len.to(torch.float64) / out_len)[:, None]
    f = ((d[None].double() + 0.5) * scale - 0.5).float()  # OpenCV forms it in float
    s = torch.floor(f)
    f = f - s
    s = s.long()
    low = s < 0
    f, s = torch.where(low, 0.0, f), torch.where(low, 0, s)
    high = s >= (src_len[:, None] - 1)
    f, s = torch.where(high, 0.0, f), torch.where(high, src_len[:, None] - 1, s)
    one = 1 << _RESIZE_BITS
    a1 = torch.round(f * one).long()
    return s, one - a1, a1  # saturate_cast<short>(cvRound(·)) of 1 − f and f


def resize_crops(bank: torch.Tensor, tex: torch.Tensor, y: torch.Tensor, x: torch.Tensor,
                 ch: torch.Tensor, cw: torch.Tensor, flip: torch.Tensor,
                 height, width, length: int | None = None) -> torch.Tensor:
    """``cv2.resize(bank[tex][y:y+ch, x:x+cw] (mirrored where flip), (width, height),
    INTER_LINEAR)`` per image. bank uint8 [T, H, W, 3]; the rest [B] int (flip bool).
    Returns uint8 [B, height, width, 3]. ``height`` and ``width`` may be [B] ints, each row
    its own size, with ``length`` ≥ their maximum: then [B, length, length, 3], row b's image
    in its top-left height[b] × width[b] pixels."""
    sx, ax0, ax1 = _resize_taps(cw, width, length)  # B x width
    sy, by0, by1 = _resize_taps(ch, height, length)  # B x height
    sx1 = torch.minimum(sx + 1, cw[:, None] - 1)
    sy1 = torch.minimum(sy + 1, ch[:, None] - 1)

    def col(c):  # crop column → bank column, mirrored crops read right to left
        return x[:, None] + torch.where(flip[:, None], cw[:, None] - 1 - c, c)

    T, H, W, C = bank.shape
    flat = bank.reshape(T * H * W, C)
    base = tex[:, None, None] * H

    def rows(r):  # B x height x width x C horizontal pass of source rows r [B, height]
        idx = ((base + (y[:, None] + r)[..., None]) * W)
        a = flat[idx + col(sx)[:, None, :]].to(torch.int32)
        b = flat[idx + col(sx1)[:, None, :]].to(torch.int32)
        return a * ax0[:, None, :, None].int() + b * ax1[:, None, :, None].int()

    r0, r1 = rows(sy), rows(sy1)
    # OpenCV's vector path: ((b0 · (r0 >> 4)) >> 16) + ((b1 · (r1 >> 4)) >> 16), then (· + 2) >> 2
    v = ((by0[:, :, None, None].int() * (r0 >> 4)) >> 16) \
        + ((by1[:, :, None, None].int() * (r1 >> 4)) >> 16)
    return ((v + 2) >> 2).clamp(0, 255).to(torch.uint8)


def transform3(img: torch.Tensor, mat: torch.Tensor) -> torch.Tensor:
    """``cv2.transform(img, mat)`` for uint8 [B, H, W, 3] and mat [B, 3, 3] (entries below 32
    in magnitude): OpenCV's uint8 path in 10-bit fixed point, out = (Σ px · round(m · 2^10)
    + 2^9) >> 10, saturated. [B, H, W, 3] uint8"""
    bits = 10
    w = torch.round(mat.to(torch.float32) * (1 << bits)).to(torch.int32)  # B x 3 x 3
    v = img.to(torch.int32)
    out = v[..., 0:1] * w[:, None, None, :, 0] + v[..., 1:2] * w[:, None, None, :, 1] \
        + v[..., 2:3] * w[:, None, None, :, 2]
    return ((out + (1 << (bits - 1))) >> bits).clamp(0, 255).to(torch.uint8)


def gaussian_kernel_size(sigma: float) -> int:
    """OpenCV's kernel size for uint8 images: round(σ · 3 · 2 + 1) | 1."""
    return int(np.rint(sigma * 3 * 2 + 1)) | 1


def gaussian_blur(img: torch.Tensor, sigma: torch.Tensor, max_size: int) -> torch.Tensor:
    """``cv2.GaussianBlur(img, (0, 0), σ)`` per image (σ [B] float64 > 0), separable, reflect-101
    border, in float32 then rounded. Kernels are zero-padded to ``max_size`` (odd, at least the
    largest image's OpenCV size). [B, H, W, C] uint8"""
    B, H, W, C = img.shape
    r = max_size // 2
    k = torch.arange(-r, r + 1, dtype=torch.float64, device=img.device)
    s = sigma.to(img.device, torch.float64)[:, None]
    sizes = torch.round(s[:, 0] * 3 * 2 + 1).long() | 1  # gaussian_kernel_size on the device
    w = torch.exp(-(k[None] ** 2) / (2 * s * s))
    w = torch.where(k[None].abs() <= (sizes[:, None] // 2), w, 0.0)
    w = (w / w.sum(1, keepdim=True)).float()  # B x K
    x = img.permute(0, 3, 1, 2).to(torch.float32).reshape(1, B * C, H, W)
    wk = w.repeat_interleave(C, 0)
    x = torch.nn.functional.pad(x, (r, r, 0, 0), mode="reflect")
    x = torch.nn.functional.conv2d(x, wk[:, None, None, :], groups=B * C)
    x = torch.nn.functional.pad(x, (0, 0, r, r), mode="reflect")
    x = torch.nn.functional.conv2d(x, wk[:, None, :, None], groups=B * C)
    out = torch.round(x.reshape(B, C, H, W)).clamp(0, 255).to(torch.uint8)
    return out.permute(0, 2, 3, 1)


def fill_convex(polys: torch.Tensor, counts: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """[B, H, W] bool: the pixels ``cv2.fillPoly`` sets for convex polygon b, whose ``counts[b]``
    vertices are polys[b, :counts[b]] [B, P, 2] (pixel units, either winding).

    A pixel is set when its centre is inside every edge's half-plane moved out by half a pixel
    along the edge's minor axis (OpenCV draws the outline too, one pixel per step along the
    major axis). Per row the half-planes cut an interval of columns, so the test costs [B, H, P]
    work and one comparison per pixel."""
    B, P, _ = polys.shape
    dev = polys.device
    a = polys.float()
    idx = torch.arange(P, device=dev)[None]
    nxt = torch.where(idx + 1 < counts[:, None], idx + 1, 0)
    b = torch.gather(a, 1, nxt[..., None].expand(-1, -1, 2))
    valid = (idx < counts[:, None])[:, None, :]  # B x 1 x P
    area = ((a[..., 0] * b[..., 1] - b[..., 0] * a[..., 1]) * valid[:, 0]).sum(1)
    sign = torch.where(area >= 0, 1.0, -1.0)[:, None, None]
    ex, ey = (b[..., 0] - a[..., 0])[:, None], (b[..., 1] - a[..., 1])[:, None]  # B x 1 x P
    major = torch.maximum(ex.abs(), ey.abs()).clamp_min(1e-6)
    y = torch.arange(height, device=dev, dtype=torch.float32)[None, :, None]  # 1 x H x 1
    # sign · cross(edge, centre − a) + major / 2 >= 0, written A·x + C(y) >= 0
    A = (-sign * ey).expand(-1, height, -1)
    C = sign * (ex * (y - a[..., 1][:, None]) + ey * a[..., 0][:, None]) + 0.5 * major
    t = -C / torch.where(A == 0, 1.0, A)
    inf = torch.full_like(t, float("inf"))
    lo = torch.where(valid & (A > 0), t, -inf).amax(-1)  # B x H
    hi = torch.where(valid & (A < 0), t, inf).amin(-1)
    flat_ok = (~valid | (A != 0) | (C >= 0)).all(-1) & (counts[:, None] >= 3)
    x = torch.arange(width, device=dev, dtype=torch.float32)[None, None]
    return (x >= lo[..., None]) & (x <= hi[..., None]) & flat_ok[..., None]
