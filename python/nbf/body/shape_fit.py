"""Fitting a body model's shape and pose to target joints and corresponding vertices.

Used to measure how far a population of people is from the template's shape space (and to give
those people a β label): the population build fits each body at its rest pose, the benchmark
``bench/population_distance.py`` also at random poses. Plain Adam on (β, pose, translation),
batched over bodies; the template's evaluation regressor plays no part.
"""

from __future__ import annotations

import dataclasses

import torch

from . import constants as C
from .model import BodyModel

FIT_STEPS = 400
FIT_LR = 0.02
VERTEX_WEIGHT = 1.0  # weight of the mean squared vertex error against the joints' one


@dataclasses.dataclass(frozen=True)
class ShapeFit:
    """Result of :func:`fit_shape`, B bodies: betas [B, L], global_orient [B, 3], body_pose
    [B, 69] (axis-angle), transl [B, 3]; joints [B, 24, 3] and vertices [B, V, 3] of the fitted
    model; joint_error [B, 24] and vertex_error [B, V'] (m) at the targets."""

    betas: torch.Tensor
    global_orient: torch.Tensor
    body_pose: torch.Tensor
    transl: torch.Tensor
    joints: torch.Tensor
    vertices: torch.Tensor
    joint_error: torch.Tensor
    vertex_error: torch.Tensor


def fit_shape(model: BodyModel, joints: torch.Tensor, vertices: torch.Tensor,
              vertex_index: torch.Tensor, num_betas: int, init_pose: torch.Tensor | None = None,
              steps: int = FIT_STEPS, lr: float = FIT_LR) -> ShapeFit:
    """Fit β (the first ``num_betas`` components), pose and translation of ``model``.

    Args:
        joints: target 24 SMPL joints [B, 24, 3]
        vertices: target points [B, V', 3], the counterparts of model vertices ``vertex_index``
        vertex_index: model vertex of each target point [V'] int64
        init_pose: axis-angle start pose [B, 72] (root first); default zeros
    The loss is the mean squared joint error plus VERTEX_WEIGHT × the mean squared vertex
    error; Adam with a cosine-decayed step size (β starts at zero, translation at zero).
    """
    if joints.ndim != 3 or joints.shape[1:] != (C.NUM_JOINTS, 3):
        raise ValueError(f"joints must be [B, 24, 3], got {tuple(joints.shape)}")
    if vertices.ndim != 3 or vertices.shape[0] != joints.shape[0] \
            or vertices.shape[1] != vertex_index.shape[0]:
        raise ValueError(f"vertices must be [B, {vertex_index.shape[0]}, 3], "
                         f"got {tuple(vertices.shape)}")
    if not 0 < num_betas <= model.num_shape_components:
        raise ValueError(f"num_betas must be in 1..{model.num_shape_components}, got {num_betas}")
    B, dt, dev = joints.shape[0], joints.dtype, joints.device
    betas = torch.zeros(B, num_betas, dtype=dt, device=dev, requires_grad=True)
    pose = (torch.zeros(B, 72, dtype=dt, device=dev) if init_pose is None
            else init_pose.detach().clone().to(dt)).requires_grad_(True)
    transl = torch.zeros(B, 3, dtype=dt, device=dev, requires_grad=True)
    opt = torch.optim.Adam([betas, pose, transl], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)

    def evaluate():
        out = model(betas=betas, global_orient=pose[:, :3], body_pose=pose[:, 3:], transl=transl)
        return out, out.vertices[:, vertex_index]

    for _ in range(steps):
        opt.zero_grad()
        out, v = evaluate()
        loss = ((out.joints - joints) ** 2).sum(-1).mean() \
            + VERTEX_WEIGHT * ((v - vertices) ** 2).sum(-1).mean()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        out, v = evaluate()
        return ShapeFit(betas=betas.detach(), global_orient=pose[:, :3].detach(),
                        body_pose=pose[:, 3:].detach(), transl=transl.detach(),
                        joints=out.joints, vertices=out.vertices,
                        joint_error=(out.joints - joints).norm(dim=-1),
                        vertex_error=(v - vertices).norm(dim=-1))
