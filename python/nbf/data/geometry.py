"""Small numpy rotation helpers (axis-angle ⇄ matrix, Euler XYZ) used by the data code.

Rotation convention, written once: axis-angle vectors are Rodrigues vectors (axis × angle in
radians); matrices act on column vectors; ``euler_xyz_to_matrix(a)`` = Rx(a0) @ Ry(a1) @ Rz(a2).
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-8


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rodrigues' formula. ``aa`` [..., 3] → [..., 3, 3]."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    axis = aa / np.maximum(theta, _EPS)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(aa.shape[:-1] + (3, 3))
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    eye = np.broadcast_to(np.eye(3), k.shape)
    return eye + s * k + (1.0 - c) * (k @ k)


def matrix_to_axis_angle(rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`axis_angle_to_matrix` ([..., 3, 3] → [..., 3]), stable near 0 and π."""
    rot = np.asarray(rot, dtype=np.float64)
    cos = np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
                    rot[..., 1, 0] - rot[..., 0, 1]], axis=-1)
    sin = np.sin(theta)
    small = sin > 1e-4
    out = np.where(small[..., None], vee * (theta / np.maximum(2.0 * sin, _EPS))[..., None],
                   0.5 * vee)
    # Near π the skew part vanishes: read the axis from the symmetric part instead.
    near_pi = (~small) & (cos < 0.0)
    if np.any(near_pi):
        r = rot[near_pi]
        diag = np.diagonal(r, axis1=-2, axis2=-1)
        k = np.argmax(diag, axis=-1)
        # At θ = π, (R + I) / 2 = a aᵀ: its row k (k the largest diagonal entry) ∝ a.
        axis = (r[np.arange(len(k)), k] + np.eye(3)[k]) / 2.0
        axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), _EPS)
        out[near_pi] = axis * theta[near_pi][..., None]
    return out


def rot_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([o, z, z, z, c, -s, z, s, c], -1).reshape(np.shape(a) + (3, 3))


def rot_y(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, z, s, z, o, z, -s, z, c], -1).reshape(np.shape(a) + (3, 3))


def rot_z(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(np.shape(a) + (3, 3))


def euler_xyz_to_matrix(angles: np.ndarray) -> np.ndarray:
    """``angles`` [..., 3] radians → Rx(a0) @ Ry(a1) @ Rz(a2) [..., 3, 3]."""
    angles = np.asarray(angles, dtype=np.float64)
    return rot_x(angles[..., 0]) @ rot_y(angles[..., 1]) @ rot_z(angles[..., 2])


def euler_xyz_to_axis_angle(angles: np.ndarray) -> np.ndarray:
    return matrix_to_axis_angle(euler_xyz_to_matrix(angles))
