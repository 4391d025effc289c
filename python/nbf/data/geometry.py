"""Small numpy rotation helpers (axis-angle ⇄ matrix, Euler XYZ) used by the data code.

Rotation convention, written once: axis-angle vectors are Rodrigues vectors (axis × angle in
radians); matrices act on column vectors; ``euler_xyz_to_matrix(a)`` = Rx(a0) @ Ry(a1) @ Rz(a2).
"""

from __future__ import annotations

import numpy as np
import torch

from nbf.body import rotations


def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rodrigues' formula. ``aa`` [..., 3] → [..., 3, 3] (float64); the maths is
    :func:`nbf.body.rotations.axis_angle_to_matrix`, the one written-down convention."""
    return rotations.axis_angle_to_matrix(torch.as_tensor(np.asarray(aa, dtype=np.float64))).numpy()


def matrix_to_axis_angle(rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`axis_angle_to_matrix` ([..., 3, 3] → [..., 3], float64), through
    :func:`nbf.body.rotations.matrix_to_axis_angle`."""
    return rotations.matrix_to_axis_angle(torch.as_tensor(np.asarray(rot, dtype=np.float64))).numpy()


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
