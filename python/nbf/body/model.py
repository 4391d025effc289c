"""``BodyModel``: an SMPL-layout body model as a module holding its arrays in buffers.

The maths is in ``lbs.py`` and ``rotations.py``; this module only parses pose arguments, holds
constants and packages the output.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Optional

import numpy as np
import torch
from torch import nn

from . import constants as C
from .io import load_model_dict
from .lbs import lbs, parent_index, skin_points
from .rotations import axis_angle_to_matrix, rot6d_to_matrix


@dataclasses.dataclass(frozen=True)
class BodyOutput:
    """What ``BodyModel.forward`` returns; all in the model's world frame (metres).

    vertices [B, V, 3]; joints [B, 24, 3] (the posed kinematic joints); joints_h36m [B, 17, 3] and
    joints_lsp [B, 14, 3] regressed from the posed vertices (None when the model has no
    evaluation regressor); rot_mats [B, 24, 3, 3] local rotations; transforms [B, 24, 4, 4] the
    skinning transforms with the translation included (rest space → world; apply with
    ``nbf.body.lbs.skin_points``); v_shaped [B, V, 3] and rest_joints [B, 24, 3] of the shaped
    rest body.
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    joints_h36m: Optional[torch.Tensor]
    joints_lsp: Optional[torch.Tensor]
    rot_mats: torch.Tensor
    transforms: torch.Tensor
    v_shaped: torch.Tensor
    rest_joints: torch.Tensor


def pose_to_rotmats(pose: torch.Tensor, num_joints: int, name: str) -> torch.Tensor:
    """Joint rotations of n = num_joints joints → matrices [B, n, 3, 3], from

    * rotation matrices [B, n, 3, 3] (or [B, 3, 3] for n = 1): trailing dims (3, 3), ndim ≥ 3;
    * axis-angle [B, n·3] or [B, n, 3];
    * 6D [B, n·6] or [B, n, 6] (``rotations`` module: first two columns, column-major).
    The sizes never collide: 3n, 6n and 9n numbers per sample."""
    B = pose.shape[0]
    if pose.ndim >= 3 and pose.shape[-2:] == (3, 3) and pose.numel() == B * num_joints * 9:
        return pose.reshape(B, num_joints, 3, 3)
    if pose.numel() == B * num_joints * 3:
        return axis_angle_to_matrix(pose.reshape(B, num_joints, 3))
    if pose.numel() == B * num_joints * 6:
        return rot6d_to_matrix(pose.reshape(B, num_joints, 6))
    raise ValueError(
        f"{name} must be axis-angle ({B}, {num_joints * 3}), 6D ({B}, {num_joints * 6}) or "
        f"rotation matrices ({B}, {num_joints}, 3, 3), got shape {tuple(pose.shape)}")


class BodyModel(nn.Module):
    """SMPL-layout body model (SMPL's file format and maths; any mesh and shape space).

    Buffers: v_template [V, 3], faces [F, 3] (int64), shapedirs [V, 3, L], J_regressor [24, V],
    weights [V, 24], posedirs [207, V·3] (optional), and the H36M-17 evaluation joints as
    ``h36m = h36m_joint_weights [17, 24] @ joints + h36m_vertex_weights [17, V] @ vertices`` of the
    posed body (optional; from a file's ``J_regressor_h36m``, the usual vertex regressor, or from
    the template's ``h36m_joint_weights`` / ``h36m_vertex_weights``).
    ``vertex_parts`` [V] is the SMPL joint (index into ``constants.SMPL_JOINT_NAMES``) with the
    largest skinning weight at each vertex — a per-vertex body-part label.
    """

    def __init__(self, data: dict[str, Any], num_betas: int = 10, name: str = "model"):
        super().__init__()
        parents = np.asarray(data["kintree_table"])[0].astype(np.int64)
        parents[0] = -1  # SMPL files store 2**32 − 1 for the root's parent
        if parents.shape[0] != C.NUM_JOINTS:
            raise ValueError(f"{name}: expected {C.NUM_JOINTS} joints, got {parents.shape[0]}")
        self.parents = tuple(int(p) for p in parents)
        self.name = name
        f32 = lambda key: torch.as_tensor(np.asarray(data[key], dtype=np.float32))  # noqa: E731
        shapedirs = f32("shapedirs")
        self.num_betas = min(num_betas, shapedirs.shape[-1])
        self.register_buffer("v_template", f32("v_template"))
        self.register_buffer("faces", torch.as_tensor(np.asarray(data["f"], dtype=np.int64)))
        self.register_buffer("shapedirs", shapedirs)
        self.register_buffer("J_regressor", f32("J_regressor"))
        self.register_buffer("weights", f32("weights"))
        posedirs = data.get("posedirs")
        if posedirs is not None:
            # [V, 3, 207] → [207, V·3] so that pose_features @ posedirs is [B, V·3]
            pd = torch.as_tensor(np.asarray(posedirs, dtype=np.float32))
            posedirs = pd.reshape(-1, pd.shape[-1]).T.contiguous()
        self.register_buffer("posedirs", posedirs)
        wj, wv = _eval_joint_weights(data, self.v_template.shape[0])
        self.register_buffer("h36m_joint_weights", wj)
        self.register_buffer("h36m_vertex_weights", wv)
        self.register_buffer("vertex_parts", self.weights.argmax(dim=1))
        # index tensors of forward, kept on the model's device so that posing builds no tensor
        # from host data (non-persistent: derived from the layout, not part of a checkpoint)
        self.register_buffer("parent_idx", parent_index(self.parents), persistent=False)
        self.register_buffer("lsp_idx", torch.as_tensor(C.H36M_TO_LSP, dtype=torch.int64),
                             persistent=False)
        self.metadata = _read_metadata(data)

    @classmethod
    def from_file(cls, path: str | os.PathLike, num_betas: int = 10,
                  h36m_regressor: str | os.PathLike | None = None) -> "BodyModel":
        """Load an SMPL-layout .pkl (chumpy not needed) or .npz file.

        ``h36m_regressor``: optional .npy file of the 17 × V Human3.6M joint regressor (e.g. the
        standard one for SMPL); it overrides ``J_regressor_h36m`` stored in the file.
        """
        data = load_model_dict(path)
        if h36m_regressor is not None:
            data["J_regressor_h36m"] = np.load(h36m_regressor)
            data.pop("h36m_joint_weights", None)
            data.pop("h36m_vertex_weights", None)
        return cls(data, num_betas=num_betas, name=os.path.basename(str(path)))

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_shape_components(self) -> int:
        return self.shapedirs.shape[-1]

    def forward(self, betas: torch.Tensor | None = None,
                global_orient: torch.Tensor | None = None,
                body_pose: torch.Tensor | None = None,
                transl: torch.Tensor | None = None) -> BodyOutput:
        """Pose and shape the body. Capture-safe: no host-device copy, no value read back, so a
        step that calls it can be captured in a CUDA graph (inputs on the model's device).

        Args:
            betas: shape coefficients [B, L'] (L' ≤ L; default zeros of num_betas)
            global_orient: root rotation, axis-angle [B, 3], 6D [B, 6] or matrix [B, 3, 3]
                (default identity)
            body_pose: 23 joint rotations, axis-angle [B, 69] / [B, 23, 3], 6D [B, 138] /
                [B, 23, 6] or matrices [B, 23, 3, 3] (see ``pose_to_rotmats``)
            transl: world translation [B, 3] (default zero)
        """
        B = _batch_size(betas, global_orient, body_pose, transl)
        dev, dt = self.v_template.device, self.v_template.dtype
        if betas is None:
            betas = torch.zeros(B, self.num_betas, device=dev, dtype=dt)
        if global_orient is None:
            global_orient = torch.zeros(B, 3, device=dev, dtype=dt)
        if body_pose is None:
            body_pose = torch.zeros(B, C.NUM_BODY_JOINTS * 3, device=dev, dtype=dt)
        rot_mats = torch.cat([
            pose_to_rotmats(global_orient, 1, "global_orient").expand(B, -1, -1, -1),
            pose_to_rotmats(body_pose, C.NUM_BODY_JOINTS, "body_pose").expand(B, -1, -1, -1),
        ], dim=1)
        out = lbs(betas.expand(B, -1), rot_mats, self.v_template, self.shapedirs,
                  self.J_regressor, self.parents, self.weights, self.posedirs, self.parent_idx)
        vertices, joints, transforms = out["vertices"], out["joints"], out["transforms"]
        if transl is not None:
            vertices = vertices + transl[:, None]
            joints = joints + transl[:, None]
            transforms = transforms + _translation_only(transl.expand(B, 3), transforms)
        h36m = lsp = None
        if self.h36m_vertex_weights is not None:
            h36m = torch.einsum("jv,bvc->bjc", self.h36m_vertex_weights, vertices)
            if self.h36m_joint_weights is not None:
                h36m = h36m + torch.einsum("ik,bkc->bic", self.h36m_joint_weights, joints)
            lsp = h36m[:, self.lsp_idx]
        return BodyOutput(vertices=vertices, joints=joints, joints_h36m=h36m, joints_lsp=lsp,
                          rot_mats=rot_mats, transforms=transforms,
                          v_shaped=out["v_shaped"], rest_joints=out["rest_joints"])

    def skin(self, points: torch.Tensor, weights: torch.Tensor, output: BodyOutput) -> torch.Tensor:
        """Move rest-space points [B, P, 3] with skinning weights [P, 24] like the mesh."""
        return skin_points(points, weights, output.transforms)


def _eval_joint_weights(data: dict[str, Any], V: int):
    """(h36m_joint_weights [17, 24] or None, h36m_vertex_weights [17, V] or None)."""
    n = len(C.H36M_JOINT_NAMES)
    wv = data.get("h36m_vertex_weights", data.get("J_regressor_h36m"))
    wj = data.get("h36m_joint_weights")
    if wv is None:
        if wj is not None:
            raise ValueError("h36m_joint_weights given without h36m_vertex_weights")
        return None, None
    if hasattr(wv, "toarray"):
        wv = wv.toarray()
    if tuple(np.shape(wv)) != (n, V):
        raise ValueError(f"H36M vertex regressor has shape {np.shape(wv)}, expected ({n}, {V})")
    if wj is not None and tuple(np.shape(wj)) != (n, C.NUM_JOINTS):
        raise ValueError(f"h36m_joint_weights has shape {np.shape(wj)}, expected ({n}, 24)")
    as_t = lambda a: None if a is None else torch.as_tensor(np.asarray(a, np.float32))  # noqa: E731
    return as_t(wj), as_t(wv)


def _translation_only(transl: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """[B, 3] → [B, J, 4, 4] zeros except the translation column."""
    pad = torch.zeros_like(transforms)
    pad[..., :3, 3] = transl[:, None]
    return pad


def _batch_size(*tensors: torch.Tensor | None) -> int:
    sizes = {t.shape[0] for t in tensors if t is not None}
    if len(sizes) > 1:
        sizes.discard(1)  # a batch of one broadcasts
    if len(sizes) > 1:
        raise ValueError(f"inconsistent batch sizes {sorted(sizes)}")
    return sizes.pop() if sizes else 1


def _read_metadata(data: dict[str, Any]) -> dict[str, Any]:
    meta = data.get("metadata_json")
    if meta is None:
        return {}
    return json.loads(str(np.asarray(meta)))
