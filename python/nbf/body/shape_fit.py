"""Fitting a body model's shape and pose to target joints and corresponding vertices.

Used to measure how far a population of people is from the template's shape space (and to give
those people a β label): the population build fits each body at its rest pose, the distance
measurement (experiments/population_distance.py) also at random poses. L-BFGS on (β, pose, translation),
batched over bodies; the template's evaluation regressor plays no part.
"""

from __future__ import annotations

import dataclasses

import torch

from . import constants as C
from .lbs import blend_shapes, forward_kinematics, skin_points
from .model import BodyModel
from .rotations import axis_angle_to_matrix

FIT_STEPS = 100   # L-BFGS iterations
HISTORY = 20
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
              init_betas: torch.Tensor | None = None, steps: int = FIT_STEPS,
              fit_stride: int = 1) -> ShapeFit:
    """Fit β (the first ``num_betas`` components), pose and translation of ``model``.

    Args:
        joints: target 24 SMPL joints [B, 24, 3]
        vertices: target points [B, V', 3], the counterparts of model vertices ``vertex_index``
        vertex_index: model vertex of each target point [V'] int64
        init_pose: axis-angle start pose [B, 72] (root first); default zeros
        init_betas: start β [B, num_betas] (e.g. ``project_betas`` of the rest body); default 0
        fit_stride: fit to every fit_stride-th target point only (the cost of a step is
            proportional to the points posed); the errors returned are over all of them
    The loss is the mean squared joint error plus VERTEX_WEIGHT × the mean squared vertex
    error, per body, summed over bodies; L-BFGS with a strong-Wolfe line search, so the loss
    never rises (translation starts at zero). Start near the answer (init_betas from
    ``project_betas``, init_pose the known pose). Adam was tried first and dropped: from β = 0
    400 steps left 2-4x the error of 1500, and from an exact start its sign-like first steps
    walked 10-45 mm away (lr 0.005).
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
    betas = (torch.zeros(B, num_betas, dtype=dt, device=dev) if init_betas is None
             else init_betas.detach().clone().to(dt)).requires_grad_(True)
    pose = (torch.zeros(B, 72, dtype=dt, device=dev) if init_pose is None
            else init_pose.detach().clone().to(dt)).requires_grad_(True)
    transl = torch.zeros(B, 3, dtype=dt, device=dev, requires_grad=True)
    opt = torch.optim.LBFGS([betas, pose, transl], lr=1.0, max_iter=steps,
                            history_size=HISTORY, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-12, tolerance_change=1e-16)
    sub = vertex_index[::fit_stride]
    sub_targets = vertices[:, ::fit_stride]

    def closure():
        opt.zero_grad()
        j, v = _pose_points(model, betas, pose, transl, sub)
        # summed over bodies: they are independent, and a sum keeps each body's scale
        loss = ((j - joints) ** 2).sum(-1).mean(-1).sum() \
            + VERTEX_WEIGHT * ((v - sub_targets) ** 2).sum(-1).mean(-1).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        out = model(betas=betas, global_orient=pose[:, :3], body_pose=pose[:, 3:], transl=transl)
        v = out.vertices[:, vertex_index]
        return ShapeFit(betas=betas.detach(), global_orient=pose[:, :3].detach(),
                        body_pose=pose[:, 3:].detach(), transl=transl.detach(),
                        joints=out.joints, vertices=out.vertices,
                        joint_error=(out.joints - joints).norm(dim=-1),
                        vertex_error=(v - vertices).norm(dim=-1))


def project_betas(model: BodyModel, vertices: torch.Tensor, vertex_index: torch.Tensor,
                  num_betas: int) -> torch.Tensor:
    """Least-squares β [B, num_betas] (with a free translation) of rest-pose points [B, V', 3],
    the counterparts of model vertices ``vertex_index`` [V']: the closed-form fit when pose
    plays no part (both bodies at the rest pose)."""
    f64 = torch.float64  # measured: float32 lstsq missed exact β by up to 2 units
    dirs = model.shapedirs[vertex_index, :, :num_betas].to(f64)
    n = vertex_index.shape[0]
    shift = torch.eye(3, dtype=f64, device=vertices.device).repeat(n, 1)
    basis = torch.cat([dirs.reshape(n * 3, num_betas), shift], 1)
    target = (vertices.to(f64) - model.v_template[vertex_index].to(f64)).reshape(-1, n * 3)
    return torch.linalg.lstsq(basis, target.T).solution[:num_betas].T.to(vertices.dtype)


def _pose_points(model: BodyModel, betas: torch.Tensor, pose: torch.Tensor,
                 transl: torch.Tensor, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The model's posed joints [B, 24, 3] and its vertices ``index`` [V'] only [B, V', 3]:
    ``BodyModel.forward`` restricted to a vertex subset (the joints' regression is linear in β,
    so it needs no other vertex). Models with pose correctives take the full forward."""
    if model.posedirs is not None:
        out = model(betas=betas, global_orient=pose[:, :3], body_pose=pose[:, 3:], transl=transl)
        return out.joints, out.vertices[:, index]
    L = betas.shape[1]
    dirs = model.shapedirs[..., :L]
    rest_j = (model.J_regressor @ model.v_template)[None] \
        + torch.einsum("jv,vcl,bl->bjc", model.J_regressor, dirs, betas)
    rest_v = model.v_template[index][None] + blend_shapes(betas, dirs[index])
    rot = axis_angle_to_matrix(pose.reshape(-1, C.NUM_JOINTS, 3))
    joints, transforms = forward_kinematics(rot, rest_j, model.parents)
    verts = skin_points(rest_v, model.weights[index], transforms)
    return joints + transl[:, None], verts + transl[:, None]
