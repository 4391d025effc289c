"""Mesh rasterization with a z-buffer, forward only: :func:`rasterize_mesh` runs the compiled op
``torch.ops.nbf.rasterize_mesh`` (csrc/raster/), :func:`rasterize_mesh_reference` is the same
function in pure PyTorch, and every backend gives the same bits.

Pixel centres sit at integer coordinates. Screen-space barycentrics l_i are affine in the pixel
centre; a centre is inside a face when all three are >= 0, and inverse depth sum_i l_i / z_i,
linear in screen space, decides which face is seen (the largest; ties: the highest face index).
Faces with a vertex at depth <= 1e-6, and degenerate faces (|twice the area| <= 1e-12 px^2),
are not drawn.
"""

from __future__ import annotations

import weakref
from typing import Optional, Tuple

import torch

from ._backend import use_extension
from ._checks import as_int, check_tensor, shape_error

_NEAR = 1e-6
_MAX_SIDE = 2**24 - 1  # pixel coordinates stay exact in float32
# Identity and version of the last CUDA faces tensors found in range (reading them waits for the GPU).
_VALID_FACES: list = []


def _check_face_values(faces: torch.Tensor, num_verts: int) -> None:
    if torch.compiler.is_compiling() or faces.device.type == "meta" or faces.numel() == 0:
        return
    on_cuda = faces.device.type == "cuda"
    if on_cuda and torch.cuda.is_current_stream_capturing():
        return
    version = None if faces.is_inference() or not on_cuda else faces._version
    if version is not None and any(ref() is faces and v == version for ref, v in _VALID_FACES):
        return
    lo, hi = torch.stack([faces.min(), faces.max()]).tolist()  # one transfer
    if lo < 0 or hi >= num_verts:
        raise ValueError(f"faces must hold vertex indices in 0..{num_verts - 1}, got {lo}..{hi}")
    if version is not None:
        _VALID_FACES.insert(0, (weakref.ref(faces), version))
        del _VALID_FACES[8:]


def check_raster_args(verts_px, faces, height, width, face_mask):
    verts_px = check_tensor("verts_px", verts_px)
    faces = check_tensor("faces", faces, (torch.int32, torch.int64))
    if verts_px.dim() != 3 or verts_px.shape[-1] != 3:
        raise shape_error("verts_px", "(B, V, 3)", verts_px)
    if faces.dim() != 2 or faces.shape[-1] != 3:
        raise shape_error("faces", "(F, 3)", faces)
    if faces.shape[0] >= 2**31:
        raise shape_error("faces", "(F, 3) with F < 2^31", faces)
    for name, v in (("height", height), ("width", width)):
        i = as_int(v)
        if i is None or not 1 <= i <= _MAX_SIDE:
            raise ValueError(f"{name} must be an int in 1..{_MAX_SIDE}, got {v!r}")
    b, f = verts_px.shape[0], faces.shape[0]
    if faces.device != verts_px.device:
        raise ValueError(f"faces must be on the device of verts_px ({verts_px.device}), got {faces.device}")
    if face_mask is not None:
        face_mask = check_tensor("face_mask", face_mask, (torch.bool,))
        if face_mask.shape != (b, f):
            raise shape_error("face_mask", f"(B, F) = ({b}, {f})", face_mask)
        if face_mask.device != verts_px.device:
            raise ValueError(f"face_mask must be on the device of verts_px ({verts_px.device}), got {face_mask.device}")
        face_mask = face_mask.contiguous()
    _check_face_values(faces, verts_px.shape[1])
    return (verts_px.to(torch.float32).contiguous(), faces.to(torch.int64).contiguous(), as_int(height),
            as_int(width), face_mask)


def rasterize_mesh_reference(verts_px: torch.Tensor, faces: torch.Tensor, height: int, width: int,
                             face_mask: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, ...]:
    """Pure-PyTorch :func:`rasterize_mesh`, mirroring csrc/raster/raster_math.h operation for
    operation: every (face, pixel centre in its clipped box) pair is a candidate, and one
    ``scatter_reduce(amax)`` over the 64-bit keys (inverse-depth bits, face id + 1) picks each
    pixel's winner. Memory grows with the total box area."""
    verts_px, faces, h, w, face_mask = check_raster_args(verts_px, faces, height, width, face_mask)
    b, nf, dev = verts_px.shape[0], faces.shape[0], verts_px.device
    tri = verts_px[:, faces]  # B x F x 3 (vertex) x 3 (x, y, z)
    xs, ys, zs = tri[..., 0], tri[..., 1], tri[..., 2]
    x0 = torch.ceil(xs.amin(-1)).clamp(0, w - 1).long()
    y0 = torch.ceil(ys.amin(-1)).clamp(0, h - 1).long()
    bw = (torch.floor(xs.amax(-1)).clamp(-1, w - 1).long() - x0 + 1).clamp_min(0)
    bh = (torch.floor(ys.amax(-1)).clamp(-1, h - 1).long() - y0 + 1).clamp_min(0)
    d = lambda a, i, j: a[..., i] - a[..., j]  # noqa: E731
    area = d(xs, 1, 0) * d(ys, 2, 0) - d(xs, 2, 0) * d(ys, 1, 0)
    drawn = (zs > _NEAR).all(-1) & (area.abs() > 1e-12)
    if face_mask is not None:
        drawn &= face_mask
    count = torch.where(drawn, bw * bh, 0).reshape(-1)
    inv = 1.0 / torch.where(drawn, area, 1.0)
    cross = lambda i, j: xs[..., i] * ys[..., j] - xs[..., j] * ys[..., i]  # noqa: E731
    table = torch.stack([d(ys, 1, 2) * inv, d(xs, 2, 1) * inv, cross(1, 2) * inv,
                         d(ys, 2, 0) * inv, d(xs, 0, 2) * inv, cross(2, 0) * inv,
                         1.0 / zs[..., 0], 1.0 / zs[..., 1], 1.0 / zs[..., 2]], -1).reshape(b * nf, 9)
    # Candidates: face g = b * F + f, offset o inside its box, row-major.
    g = torch.repeat_interleave(torch.arange(b * nf, device=dev), count)
    o = torch.arange(len(g), device=dev) - (torch.cumsum(count, 0) - count)[g]
    box_w = bw.reshape(-1).clamp_min(1)[g]
    px = x0.reshape(-1)[g] + o % box_w
    py = y0.reshape(-1)[g] + torch.div(o, box_w, rounding_mode="floor")
    t = table[g]
    x, y = px.float(), py.float()
    l0 = t[:, 0] * x + t[:, 1] * y + t[:, 2]
    l1 = t[:, 3] * x + t[:, 4] * y + t[:, 5]
    l2 = 1.0 - l0 - l1
    inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
    wts = torch.stack([l0, l1, l2], -1)[inside] * t[inside, 6:]
    iz = wts[:, 0] + wts[:, 1] + wts[:, 2]
    g, px, py = g[inside], px[inside], py[inside]
    pix = torch.div(g, nf, rounding_mode="floor") * (h * w) + py * w + px
    key = (torch.where(iz > 0, iz, 0.0).view(torch.int32).long() << 32) | (g % nf + 1)
    best = torch.zeros(b * h * w, dtype=torch.int64, device=dev).scatter_reduce(0, pix, key, "amax")
    win = torch.nonzero(key == best[pix]).squeeze(1)  # one per drawn pixel: keys there are distinct
    pw, izw = pix[win], iz[win]
    face = torch.full((b * h * w,), -1, dtype=torch.int64, device=dev)
    bary = torch.zeros((b * h * w, 3), dtype=torch.float32, device=dev)
    depth = torch.full((b * h * w,), float("inf"), dtype=torch.float32, device=dev)
    face[pw] = g[win] % nf
    bary[pw] = wts[win] / izw[:, None]
    depth[pw] = 1.0 / izw
    return face.view(b, h, w), bary.view(b, h, w, 3), depth.view(b, h, w)


def rasterize_mesh(verts_px: torch.Tensor, faces: torch.Tensor, height: int, width: int,
                   face_mask: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, ...]:
    """Rasterize B meshes of one topology with a z-buffer (no gradients).

    Args:
        verts_px: [B, V, 3] projected vertices (x_px, y_px, depth), float32 or float64 (drawn
            in float32).
        faces: [F, 3] int32 or int64 vertex indices in 0..V-1.
        height, width: image size in pixels.
        face_mask: optional [B, F] bool, the faces to draw (e.g. front-facing ones).
    Returns: face [B, H, W] int64 (-1 on background), bary [B, H, W, 3] float32 (perspective-
    correct barycentrics of the seen face; 0 on background), depth [B, H, W] float32 (+inf on
    background).
    """
    if not use_extension(verts_px.device if isinstance(verts_px, torch.Tensor) else torch.device("cpu")):
        return rasterize_mesh_reference(verts_px, faces, height, width, face_mask)
    verts_px, faces, h, w, face_mask = check_raster_args(verts_px, faces, height, width, face_mask)
    return tuple(torch.ops.nbf.rasterize_mesh(verts_px.detach(), faces, h, w, face_mask))
