"""A z-buffer triangle rasterizer in vectorized PyTorch (CPU), for the synthetic engine.

Every (triangle, pixel-centre-in-its-bounding-box) pair becomes one candidate; candidates
inside the triangle are kept, and per pixel the one with the largest interpolated inverse
depth (the nearest surface) wins, via ``scatter_reduce(amax)``. Inverse depth interpolates
linearly in screen space, so the depth test and the perspective-correct barycentrics are exact
for a pinhole camera. Pixel centres sit at integer coordinates (OpenCV's convention), matching
``K @ X`` projections of the ground-truth joints.

The cost is linear in the total bounding-box area, which suits body meshes whose triangles
cover a few pixels each; a single huge triangle costs its full box (fine for tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

_NEAR = 1e-6  # smallest depth kept; anything at or behind the camera is dropped


@dataclass(frozen=True)
class Fragments:
    """Per-pixel rasterization result.

    face: [H, W] int64 index of the visible face, −1 on background.
    bary: [H, W, 3] perspective-correct barycentric weights of that face's vertices.
    depth: [H, W] camera-space depth of the visible surface, +inf on background.
    """

    face: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor

    @property
    def mask(self) -> torch.Tensor:
        return self.face >= 0


def project(verts_cam: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Pinhole projection. verts_cam [V, 3] (camera frame, +z forward), K [3, 3] →
    [V, 3] with (x_px, y_px, z)."""
    z = verts_cam[:, 2:3]
    uv = (verts_cam @ K.T)[:, :2] / z.clamp_min(_NEAR)
    return torch.cat([uv, z], dim=1)


def front_facing(verts_cam: torch.Tensor, faces: torch.Tensor,
                 outward_ccw: bool = True) -> torch.Tensor:
    """[F] bool: faces whose outward normal points towards the camera at the origin."""
    v0, v1, v2 = (verts_cam[faces[:, i]] for i in range(3))
    n = torch.linalg.cross(v1 - v0, v2 - v0)
    facing = (n * v0).sum(-1) < 0
    return facing if outward_ccw else ~facing


def _face_table(tri: torch.Tensor, height: int, width: int):
    """Per face: the barycentric table, its clipped pixel box and its candidate count.

    The screen-space barycentrics are affine in the pixel centre, l_i(x, y) = a_i x + b_i y
    + c_i (edge functions over twice the signed area); the table holds (a0, b0, c0, a1, b1,
    c1, 1/z0, 1/z1, 1/z2) [F, 9]. Gathering it once per candidate is much cheaper than
    gathering the vertices. box [F, 3] = (x0, y0, box width); count [F] = box area (0 for
    faces that are degenerate or off-screen).
    """
    xs, ys, zs = tri[:, :, 0], tri[:, :, 1], tri[:, :, 2]
    x0 = torch.ceil(xs.min(1).values).clamp(0, width - 1).long()
    x1 = torch.floor(xs.max(1).values).clamp(-1, width - 1).long()
    y0 = torch.ceil(ys.min(1).values).clamp(0, height - 1).long()
    y1 = torch.floor(ys.max(1).values).clamp(-1, height - 1).long()
    bw = (x1 - x0 + 1).clamp_min(0)
    bh = (y1 - y0 + 1).clamp_min(0)
    area = (xs[:, 1] - xs[:, 0]) * (ys[:, 2] - ys[:, 0]) - (xs[:, 2] - xs[:, 0]) * (ys[:, 1] - ys[:, 0])
    count = torch.where(area.abs() > 1e-12, bw * bh, torch.zeros_like(bw))
    inv_area = 1.0 / torch.where(count > 0, area, torch.ones_like(area))
    coef = torch.stack([
        (ys[:, 1] - ys[:, 2]) * inv_area, (xs[:, 2] - xs[:, 1]) * inv_area,
        (xs[:, 1] * ys[:, 2] - xs[:, 2] * ys[:, 1]) * inv_area,
        (ys[:, 2] - ys[:, 0]) * inv_area, (xs[:, 0] - xs[:, 2]) * inv_area,
        (xs[:, 2] * ys[:, 0] - xs[:, 0] * ys[:, 2]) * inv_area,
        1.0 / zs[:, 0], 1.0 / zs[:, 1], 1.0 / zs[:, 2]], dim=1)
    return coef, torch.stack([x0, y0, bw.clamp_min(1)], dim=1), count


def _covered(coef: torch.Tensor, box: torch.Tensor, count: torch.Tensor, width: int,
             base: torch.Tensor):
    """All (face, pixel) pairs with the pixel centre inside the face: face t [C], flat pixel
    [C] (``base`` [F] + row · width + column: faces of several images index one buffer) and the
    barycentrics over depth, w_i = l_i / z_i [C, 3]."""
    dev = count.device
    t = torch.repeat_interleave(torch.arange(len(count), device=dev), count)
    start = torch.cumsum(count, 0) - count
    o = torch.arange(len(t), device=dev) - start.index_select(0, t)  # offset inside the box
    b = box.index_select(0, t)
    row = torch.div(o, b[:, 2], rounding_mode="floor")
    px = b[:, 0] + (o - row * b[:, 2])
    py = b[:, 1] + row
    c = coef.index_select(0, t)
    pxf, pyf = px.to(torch.float32), py.to(torch.float32)
    l0 = c[:, 0] * pxf + c[:, 1] * pyf + c[:, 2]
    l1 = c[:, 3] * pxf + c[:, 4] * pyf + c[:, 5]
    l2 = 1.0 - l0 - l1
    keep = torch.nonzero((l0 >= 0) & (l1 >= 0) & (l2 >= 0)).squeeze(1)
    w = torch.stack([l0, l1, l2], dim=1).index_select(0, keep) * c[:, 6:].index_select(0, keep)
    pix = base.index_select(0, t) + py * width + px
    return t.index_select(0, keep), pix.index_select(0, keep), w


def rasterize(verts_px: torch.Tensor, faces: torch.Tensor, height: int, width: int,
              face_mask: torch.Tensor | None = None) -> Fragments:
    """Rasterize triangles with a z-buffer.

    Args:
        verts_px: projected vertices (x_px, y_px, depth) [V, 3].
        faces: vertex indices [F, 3] (int64).
        height, width: output size in pixels.
        face_mask: optional [F] bool, faces to consider (e.g. back-face culling).
    """
    face, bary, depth = rasterize_batch(verts_px[None], faces, height, width,
                                        None if face_mask is None else face_mask[None])
    return Fragments(face[0], bary[0], depth[0])


def rasterize_batch(verts_px: torch.Tensor, faces: torch.Tensor, height: int, width: int,
                    face_mask: torch.Tensor | None = None):
    """:func:`rasterize` of B meshes of one topology at once, on any device: the same
    candidates, depth test and ties per image (images never compete for a pixel).

    Args:
        verts_px: [B, V, 3]; faces [F, 3] int64; face_mask: optional [B, F] bool.
    Returns: face [B, H, W] int64 (−1 background), bary [B, H, W, 3], depth [B, H, W].
    """
    B, dev = verts_px.shape[0], verts_px.device
    F_ = faces.shape[0]
    tri = verts_px.to(torch.float32)[:, faces].reshape(B * F_, 3, 3)  # BF x 3 x 3
    keep = (tri[:, :, 2] > _NEAR).all(dim=1)
    if face_mask is not None:
        keep &= face_mask.reshape(B * F_)
    fids = torch.nonzero(keep).squeeze(1)  # global ids b · F + f
    coef, box, count = _face_table(tri[fids], height, width)
    n = B * height * width
    face_buf = torch.full((n,), -1, dtype=torch.int64, device=dev)
    bary_buf = torch.zeros((n, 3), dtype=torch.float32, device=dev)
    depth_buf = torch.full((n,), float("inf"), dtype=torch.float32, device=dev)
    if int(count.sum()) > 0:
        base = torch.div(fids, F_, rounding_mode="floor") * (height * width)
        t, pix, w = _covered(coef, box, count, width, base)
        iz = w.sum(1)  # inverse depth at the pixel, linear in screen space
        best = torch.zeros(n, dtype=torch.float32, device=dev).scatter_reduce(
            0, pix, iz, reduce="amax", include_self=True)
        win = iz >= best.index_select(0, pix)
        # Ties (shared edges at equal depth): keep the highest face index, deterministically.
        tie = torch.full((n,), -1, dtype=torch.int64, device=dev).scatter_reduce(
            0, pix[win], t[win], reduce="amax", include_self=True)
        win = torch.nonzero(win & (t == tie.index_select(0, pix))).squeeze(1)
        pw, izw = pix.index_select(0, win), iz.index_select(0, win)
        face_buf[pw] = fids.index_select(0, t.index_select(0, win)) % F_
        bary_buf[pw] = w.index_select(0, win) / izw[:, None]
        depth_buf[pw] = 1.0 / izw
    return (face_buf.view(B, height, width), bary_buf.view(B, height, width, 3),
            depth_buf.view(B, height, width))
