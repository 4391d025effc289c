"""A start for the fitter from the detector's metric 3D landmarks: the body model's pose
lifted to them.

BlazePose's world landmarks are metric 3D points of a real-trained model, in a frame with
the camera's axes (x right, y down, z away) and the origin between the hips. ``lift_pose``
optimises the body model's global orientation and 23 joint rotations (6D, Adam) so that its
named joints (``landmarks.JOINT_MAP``), both rooted at the middle of their hips, land on
those points, weighted by the landmarks' visibility, with the fitter's joint-limit prior
and a small pull toward the rest pose; it starts from the body facing the camera and facing
away, and keeps the better. ``solve_translation`` then places the posed body in the crop's
camera: the translation whose projections of the named joints best meet the 2D keypoints,
a linear least-squares problem (u − cx)(Z + tz) = fx (X + tx), and the same in v.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..body import constants as BC
from ..body.rotations import matrix_to_rot6d, rot6d_to_matrix
from ..fit import priors as P
from .landmarks import JOINT_MAP

LIFT_STEPS = 150
LIFT_LR = 0.05
LIMIT_WEIGHT = 1e-2  # m² per rad² beyond the limits: a 10° excess costs as much as ~2 cm
REST_WEIGHT = 1e-4  # m² per ‖R − I‖²_F: breaks ties (twists the points do not fix)
MIN_WEIGHT = 0.2  # the least weight of a landmark the model could not see (still a guess)
_HIPS = (BC.SMPL_JOINT_NAMES.index("left_hip"), BC.SMPL_JOINT_NAMES.index("right_hip"))


@dataclass(frozen=True)
class Lifted:
    """global_orient [B, 3, 3], body_pose [B, 23, 3, 3] (camera axes), residual [B] the
    weighted RMS distance (m) of the named joints to the landmarks' points."""

    global_orient: torch.Tensor
    body_pose: torch.Tensor
    residual: torch.Tensor


def _rx(angle: float, B: int, dtype, device) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    R = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=dtype, device=device)
    return R.expand(B, 3, 3)


def lift_pose(body_model, points: torch.Tensor, weights: torch.Tensor, betas=None,
              steps: int = LIFT_STEPS) -> Lifted:
    """The pose that puts the body model's named joints on ``points``.

    points [B, K, 3]: the named SMPL joints' 3D points (``landmarks.smpl_points3d``, K =
    len(JOINT_MAP)), metres, camera axes; weights [B, K] in [0, 1] (visibility); betas
    [B, L] (default zeros)."""
    dev, dt = body_model.v_template.device, body_model.v_template.dtype
    points, weights = points.to(dev, dt), weights.to(dev, dt).clamp(min=MIN_WEIGHT)
    B = points.shape[0]
    idx = [j for j, _ in JOINT_MAP]
    hips = [idx.index(h) for h in _HIPS]
    target = points - points[:, hips].mean(1, keepdim=True)
    if betas is None:
        betas = torch.zeros(B, body_model.num_betas, device=dev, dtype=dt)
    # two starts: upright facing the camera (Rx(π) of the rest pose's y up, +z facing) and
    # facing away (Rx(π) then turned about y)
    toward = _rx(math.pi, B, dt, dev)
    ry = torch.tensor([[-1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]], dtype=dt, device=dev)
    away = ry @ toward
    go6 = matrix_to_rot6d(torch.cat([toward, away], 0)).clone().requires_grad_(True)
    eye = torch.eye(3, dtype=dt, device=dev).expand(2 * B, BC.NUM_BODY_JOINTS, 3, 3)
    bp6 = matrix_to_rot6d(eye).clone().requires_grad_(True)
    tgt, w, be = (torch.cat([x, x], 0) for x in (target, weights, betas.to(dev, dt)))
    limits = P.angle_limits_radians(dt, dev)
    opt = torch.optim.Adam([go6, bp6], lr=LIFT_LR)

    def loss_of(go6, bp6):
        bp = rot6d_to_matrix(bp6)
        J = body_model(betas=be, global_orient=rot6d_to_matrix(go6), body_pose=bp).joints[:, idx]
        J = J - J[:, hips].mean(1, keepdim=True)
        fit = ((J - tgt).pow(2).sum(-1) * w).sum(-1) / w.sum(-1)
        reg = LIMIT_WEIGHT * P.angle_limit_prior(bp, limits) + \
            REST_WEIGHT * P.rotation_anchor_prior(bp, eye)
        return fit, fit + reg

    with torch.enable_grad():
        for _ in range(steps):
            opt.zero_grad()
            total = loss_of(go6, bp6)[1]
            total.sum().backward()
            opt.step()
    with torch.no_grad():
        fit, total = loss_of(go6, bp6)
        better_away = total[B:] < total[:B]
        pick = lambda x: torch.where(better_away.view(-1, *[1] * (x.dim() - 1)),  # noqa: E731
                                     x[B:], x[:B])
        go, bp = rot6d_to_matrix(pick(go6)), rot6d_to_matrix(pick(bp6))
        return Lifted(go, bp, pick(fit).sqrt())


def solve_translation(joints: torch.Tensor, keypoints: torch.Tensor,
                      intrinsics: torch.Tensor, min_depth: float = 0.5) -> torch.Tensor:
    """The translation t [B, 3] whose pinhole projections of ``joints`` + t best meet the
    keypoints (confidence-weighted least squares, module doc).

    joints [B, 24, 3] posed at zero translation (camera axes); keypoints [B, 24, 3] (u, v,
    confidence) in the pixels of intrinsics [B, 4]; a depth below ``min_depth`` (m) is
    raised to it (the keypoints cannot put a body behind the camera)."""
    dt = torch.float64
    X, Y, Z = joints.to(dt).unbind(-1)
    u, v, c = keypoints.to(dt).unbind(-1)
    fx, fy, cx, cy = intrinsics.to(dt).unbind(-1)
    du, dv = u - cx[:, None], v - cy[:, None]
    zero, one = torch.zeros_like(du), torch.ones_like(du)
    # rows: [fx, 0, −du] t = du Z − fx X ; [0, fy, −dv] t = dv Z − fy Y
    Au = torch.stack([fx[:, None] * one, zero, -du], -1)
    Av = torch.stack([zero, fy[:, None] * one, -dv], -1)
    bu = du * Z - fx[:, None] * X
    bv = dv * Z - fy[:, None] * Y
    sw = c.clamp(min=0).sqrt()[..., None]
    A = torch.cat([Au * sw, Av * sw], 1)
    b = torch.cat([bu * sw[..., 0], bv * sw[..., 0]], 1)
    t = torch.linalg.lstsq(A, b[..., None]).solution[..., 0]
    t = torch.cat([t[:, :2], t[:, 2:].clamp(min=min_depth)], 1)
    return t.to(joints.dtype)
