"""Rotation conversions, stateless and batched over any leading shape.

Conventions, stated once for the whole package:

* Rotation matrices act on column vectors: x' = R x.
* Axis-angle is a 3-vector r = θ·u (u unit axis, θ in radians), mapped by Rodrigues' formula.
* **6D** is the first two COLUMNS of R, concatenated column after column:
  ``r6 = [R00, R10, R20, R01, R11, R21]`` (Zhou et al., CVPR 2019). Back to R by Gram–Schmidt:
  c0 = normalize(a), c1 = normalize(b − (c0·b) c0), c2 = c0 × c1.
  (Note: PARE/SPIN code reshapes to (3, 2), which interleaves columns; this package does not.)
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Below this angle (radians) Rodrigues' sin(θ)/θ and (1 − cos θ)/θ² are evaluated by their Taylor
# series: in float32 the direct forms lose all digits near 0 and their gradient is NaN at 0.
_SMALL_ANGLE = 1e-4


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula. axis_angle [..., 3] → rotation matrices [..., 3, 3].

    Differentiable everywhere, including at the zero rotation.
    """
    if axis_angle.shape[-1] != 3:
        raise ValueError(f"axis_angle must end in 3, got shape {tuple(axis_angle.shape)}")
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)  # ... x 1
    small = theta2 < _SMALL_ANGLE**2
    # a safe θ keeps sqrt and its gradient finite in the branch that torch.where discards
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(safe2)
    sin_over = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    cos_over = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / safe2)
    K = skew(axis_angle)  # ... x 3 x 3
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return eye + sin_over[..., None] * K + cos_over[..., None] * (K @ K)


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrix: skew(v) @ w == v × w. v [..., 3] → [..., 3, 3]."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*v.shape[:-1], 3, 3)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`axis_angle_to_matrix` for angles in [0, π). R [..., 3, 3] → [..., 3].

    Uses the quaternion route, which is stable near 0 (unlike acos of the trace).
    """
    return quaternion_to_axis_angle(matrix_to_quaternion(R))


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """R [..., 3, 3] → unit quaternion (w, x, y, z) [..., 4] with w ≥ 0."""
    m = R.reshape(*R.shape[:-2], 9)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m.unbind(-1)
    # four candidate forms; pick per element the one with the largest (best-conditioned) pivot
    q_abs = torch.sqrt(torch.clamp(torch.stack([
        1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22,
    ], dim=-1), min=1e-12))
    cands = torch.stack([
        torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
        torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
        torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
        torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
    ], dim=-2) / (2.0 * q_abs[..., None])
    best = q_abs.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = F.normalize(q, dim=-1)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) [..., 4] → axis-angle [..., 3]."""
    xyz = q[..., 1:]
    s = xyz.norm(dim=-1, keepdim=True)
    half = torch.atan2(s, q[..., :1])
    small = s < _SMALL_ANGLE
    # θ/sin(θ/2) → 2 as θ → 0
    scale = torch.where(small, 2.0 + half**2 / 3.0, 2.0 * half / torch.where(small, 1.0, s))
    return xyz * scale


def rot6d_to_matrix(r6: torch.Tensor) -> torch.Tensor:
    """6D (first two columns, column-major; see module doc) [..., 6] → [..., 3, 3]."""
    if r6.shape[-1] != 6:
        raise ValueError(f"6D rotations must end in 6, got shape {tuple(r6.shape)}")
    a, b = r6[..., :3], r6[..., 3:]
    c0 = F.normalize(a, dim=-1)
    c1 = F.normalize(b - (c0 * b).sum(-1, keepdim=True) * c0, dim=-1)
    c2 = torch.cross(c0, c1, dim=-1)
    return torch.stack([c0, c1, c2], dim=-1)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] → 6D [..., 6]: column 0 then column 1 (see module doc)."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)
