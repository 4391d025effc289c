"""Populations of people to render: bodies that are NOT the template, and the template itself.

``load_population("train" | "test")`` reads a shipped asset (``build_population``: full-resolution
Anny bodies with their own skeletons, perturbed bone lengths and clothing, outside the
template's shape space); ``load_population("template")`` wraps the template body model (β drawn
per sample), for debugging. Both give the synthetic engine the same interface:

* ``sample(rng) -> BodySample``: one person (which body, its β label, its garment lengths);
* ``pose(sample, global_orient, body_pose, transl) -> BodyOutput``: that person posed;
* ``rest(sample) -> (vertices [V, 3], joints [24, 3])``: its rest-pose surface and joints, on
  which the renderer cuts garments and glues patterns;
* ``faces`` [F, 3], ``vertex_parts`` [V] (dominant SMPL joint), ``template_vertex`` [V] (the
  template vertex each vertex stands for: labels exist for every population).

``MeshPopulation.forward(body_index, global_orient, body_pose, transl)`` poses a batch of bodies
by their own joints and weights (``nbf.body.lbs``), all from buffers.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Optional

import numpy as np
import torch
from torch import nn

from . import constants as C
from .lbs import forward_kinematics, kinematic_plan, parent_index, skin_points
from .model import BodyModel, BodyOutput, pose_to_rotmats

ASSET_DIR = os.path.join(os.path.dirname(__file__), "assets")
POPULATION_NAMES = ("train", "test", "template")
BUILD_COMMAND = "python -m nbf.body.build_population"
TEMPLATE_BETAS_STD = 1.0   # β ~ N(0, σ²) clipped, as the engine has always drawn them
TEMPLATE_BETAS_CLIP = 2.5


@dataclasses.dataclass(frozen=True)
class BodySample:
    """One drawn person: ``index`` the body (−1 for the template population), ``betas`` [10]
    the β label (a mesh body's fitted template β; the template's drawn β), ``sleeve`` / ``leg``
    its garment lengths (fractions shoulder → wrist, hip → ankle; None: the renderer draws)."""

    index: int
    betas: np.ndarray
    sleeve: Optional[float] = None
    leg: Optional[float] = None


def population_path(name: str) -> str:
    return os.path.join(ASSET_DIR, f"population_{name}.npz")


def load_population(name: str, template: Optional[BodyModel] = None) -> nn.Module:
    """The population ``name`` ("train", "test" or "template"). ``template``: the body model of
    the "template" population (default: the shipped template)."""
    if name not in POPULATION_NAMES:
        raise ValueError(f"population must be one of {POPULATION_NAMES}, got {name!r}")
    if name == "template":
        if template is None:
            from .template import load_template
            template = load_template()
        return TemplatePopulation(template)
    path = population_path(name)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} is missing; build it with `{BUILD_COMMAND}`")
    with np.load(path) as data:
        return MeshPopulation({k: data[k] for k in data.files}, name=name)


class TemplatePopulation(nn.Module):
    """The body model itself as a population: every sample draws β ~ N(0, σ²) clipped."""

    def __init__(self, model: BodyModel, betas_std: float = TEMPLATE_BETAS_STD,
                 betas_clip: float = TEMPLATE_BETAS_CLIP):
        super().__init__()
        self.model = model
        self.name = "template"
        self.betas_std, self.betas_clip = betas_std, betas_clip
        self.register_buffer("template_vertex", torch.arange(model.num_vertices))
        with torch.no_grad():
            self._rest_joints = model().joints[0].detach().cpu()

    @property
    def faces(self) -> torch.Tensor:
        return self.model.faces

    @property
    def vertex_parts(self) -> torch.Tensor:
        return self.model.vertex_parts

    def sample(self, rng: np.random.Generator) -> BodySample:
        betas = np.clip(rng.normal(0, self.betas_std, self.model.num_betas), -self.betas_clip,
                        self.betas_clip).astype(np.float32)
        return BodySample(index=-1, betas=betas)

    def pose(self, body: BodySample, global_orient: torch.Tensor, body_pose: torch.Tensor,
             transl: Optional[torch.Tensor] = None) -> BodyOutput:
        betas = torch.as_tensor(body.betas, device=self.model.v_template.device)[None]
        return self.model(betas=betas, global_orient=global_orient, body_pose=body_pose,
                          transl=transl)

    def rest(self, body: BodySample) -> tuple[torch.Tensor, torch.Tensor]:
        """The unshaped template's rest surface and joints (patterns and garment cuts are
        placed on it whatever the β, as the engine always did)."""
        return self.model.v_template.detach().cpu(), self._rest_joints


class MeshPopulation(nn.Module):
    """P bodies of one mesh topology (V vertices), each with its own rest mesh and skeleton.

    Buffers: rest_vertices [P, V, 3], rest_joints [P, 24, 3], weights [V, 24], faces [F, 3],
    vertex_parts [V], template_vertex [V], betas_fit [P, 10], garment_sleeve / garment_leg [P],
    h36m_joint_weights [17, 24], landmark_index / landmark_weight [P, 2, K] (nose, head top:
    mean of those vertices), h36m_to_lsp [14].
    """

    def __init__(self, data: dict[str, np.ndarray], name: str = "population"):
        super().__init__()
        self.name = name
        self.metadata = json.loads(str(data["metadata_json"]))
        step = float(self.metadata["offset_step_m"])
        rest = data["mean_vertices"].astype(np.float64) + data["vertex_offsets"] * step
        joints = data["rest_joints"].astype(np.float32)
        parents = np.asarray(data["kintree_table"])[0].astype(np.int64)
        self.parents = tuple(int(p) if i else -1 for i, p in enumerate(parents))
        marks = data["landmark_vertices"].astype(np.int64)
        valid = marks >= 0
        f32 = lambda a: torch.as_tensor(np.asarray(a, np.float32))  # noqa: E731
        i64 = lambda a: torch.as_tensor(np.asarray(a, np.int64))  # noqa: E731
        self.register_buffer("rest_vertices", f32(rest))
        self.register_buffer("rest_joints", f32(joints))
        # forward's parent gather as a device buffer (see lbs.parent_index); not persistent
        self.register_buffer("parent_idx", parent_index(self.parents), persistent=False)
        # traced (the GPU data engine compiles posing), the tree a depth level at a time
        self.register_buffer("kinematic_plan", kinematic_plan(self.parents), persistent=False)
        self.register_buffer("weights", f32(data["weights"]))
        self.register_buffer("faces", i64(data["faces"]))
        self.register_buffer("vertex_parts", self.weights.argmax(1))
        self.register_buffer("template_vertex", i64(data["template_vertex"]))
        self.register_buffer("template_anchor", i64(data["template_anchor"]))
        self.register_buffer("betas_fit", f32(data["betas_fit"]))
        self.register_buffer("garment_sleeve", f32(data["garment_sleeve"]))
        self.register_buffer("garment_leg", f32(data["garment_leg"]))
        self.register_buffer("h36m_joint_weights", f32(data["h36m_joint_weights"]))
        self.register_buffer("landmark_index", i64(np.where(valid, marks, 0)))
        self.register_buffer("landmark_weight", f32(valid / valid.sum(-1, keepdims=True)))
        self.register_buffer("h36m_to_lsp", i64(C.H36M_TO_LSP))
        self.register_buffer("h36m_landmark_rows", i64(
            [C.H36M_JOINT_NAMES.index(n) for n in ("nose", "head_top")]))
        self.fit_error_mm = {k: data[k].astype(np.float64) for k in
                             ("fit_joint_error_mm", "fit_joint_max_error_mm",
                              "fit_surface_error_mm")}

    @property
    def num_bodies(self) -> int:
        return self.rest_vertices.shape[0]

    @property
    def num_vertices(self) -> int:
        return self.rest_vertices.shape[1]

    def sample(self, rng: np.random.Generator) -> BodySample:
        i = int(rng.integers(self.num_bodies))
        return BodySample(index=i, betas=self.betas_fit[i].cpu().numpy(),
                          sleeve=float(self.garment_sleeve[i]), leg=float(self.garment_leg[i]))

    def pose(self, body: BodySample, global_orient: torch.Tensor, body_pose: torch.Tensor,
             transl: Optional[torch.Tensor] = None) -> BodyOutput:
        index = torch.full((global_orient.shape[0],), body.index, dtype=torch.int64,
                           device=self.rest_vertices.device)
        return self(index, global_orient, body_pose, transl)

    def rest(self, body: BodySample) -> tuple[torch.Tensor, torch.Tensor]:
        return (self.rest_vertices[body.index].detach().cpu(),
                self.rest_joints[body.index].detach().cpu())

    def forward(self, body_index: torch.Tensor, global_orient: torch.Tensor,
                body_pose: torch.Tensor, transl: Optional[torch.Tensor] = None) -> BodyOutput:
        """Pose bodies ``body_index`` [B] int64 (on this module's device).

        global_orient: axis-angle [B, 3], 6D [B, 6] or matrix [B, 3, 3]; body_pose: [B, 69],
        [B, 23, 3], 6D or matrices (``pose_to_rotmats``); transl [B, 3] (default zero).
        ``v_shaped`` / ``rest_joints`` of the output are the bodies' rest mesh and joints.
        """
        if body_index.ndim != 1 or body_index.dtype != torch.int64:
            raise ValueError(f"body_index must be [B] int64, got {tuple(body_index.shape)} "
                             f"{body_index.dtype}")
        B = body_index.shape[0]
        rot = torch.cat([pose_to_rotmats(global_orient, 1, "global_orient").expand(B, -1, -1, -1),
                         pose_to_rotmats(body_pose, C.NUM_BODY_JOINTS, "body_pose")
                         .expand(B, -1, -1, -1)], dim=1)  # B x 24 x 3 x 3
        rest_v = self.rest_vertices[body_index]
        rest_j = self.rest_joints[body_index]
        joints, transforms = forward_kinematics(rot, rest_j, self.parents, self.parent_idx,
                                                transl, plan=self.kinematic_plan)
        vertices = skin_points(rest_v, self.weights, transforms)
        marks = (vertices[torch.arange(B, device=vertices.device)[:, None, None],
                          self.landmark_index[body_index]]
                 * self.landmark_weight[body_index][..., None]).sum(2)  # B x 2 x 3
        h36m = torch.einsum("ik,bkc->bic", self.h36m_joint_weights, joints)
        h36m = h36m.index_copy(1, self.h36m_landmark_rows, marks)
        return BodyOutput(vertices=vertices, joints=joints, joints_h36m=h36m,
                          joints_lsp=h36m[:, self.h36m_to_lsp], rot_mats=rot,
                          transforms=transforms, v_shaped=rest_v, rest_joints=rest_j)
