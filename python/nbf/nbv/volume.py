"""``NeuralBodyVolume``: Gaussian kernels on a body, posed by linear blend skinning.

Construction (``from_body_model``) is numpy and runs once; ``forward`` is pure torch and
differentiable in betas, pose and translation.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np
import torch
from torch import nn

import nbf_ext

from ..body import constants as BC
from ..body.lbs import (blend_shapes, forward_kinematics, kinematic_plan, parent_index,
                        skin_points)
from ..body.model import BodyModel, pose_to_rotmats
from . import kernels as K
from .limbs import JOINT_TO_LIMB, LIMB_FLIP_PERMUTATION, NUM_LIMBS, limb_directions
from .orientation import OrientationConfig, limb_orientation_labels, limb_orientation_weights

DEFAULT_NUM_KERNELS = 858  # paper and release
RELEASE_PRECISION = 4000.0  # the release's isotropic A = 4000·I (σ ≈ 1.1 cm)
# Kernel shape and render settings, chosen by measurement (the numbers are in
# docs/method.md §2): on synthetic people at the ground-truth pose and the 80 x 80
# feature map, the soft silhouette has to match the mesh's (IoU >= 0.8) and the heaviest slot
# has to be the seen kernel or a 1-ring neighbour in >= 90 % of the silhouette. Round
# spacing-sized kernels (σ = 0.5 × spacing, centred on the surface) overflow the outline by
# about a σ all round, which at 80 x 80 is a feature pixel on each side of a limb a few pixels
# wide (IoU 0.57).
DEFAULT_SPACING_SCALE = 0.38  # σ along the surface = 0.38 × mean 1-ring spacing
DEFAULT_FLATTEN = 2.5  # σ along the normal = σ / 2.5: thin shells, narrow seen edge-on
DEFAULT_INSET = 1.25  # centres 1.25 σ_n inside the surface (kernels.inset_means)
# Renderer cutoff: a kernel is a candidate at a pixel while its peak density on the ray
# exceeds e^-2.5 (8 %). With nbf_ext's default (1e-10, VoGE's), a kernel reaches 6.8 σ
# sideways, so dozens of candidates of negligible density compete for the K = 10 depth-sorted
# slots and push out the ones that matter; a low cutoff also keeps the hard mask
# (indices[..., 0] >= 0) near the soft one.
RENDER_CUTOFF = 2.5


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """The ``nbf_ext.render`` settings that go with a volume's kernels (docs/renderer.md)."""

    cutoff: float = RENDER_CUTOFF
    absorptivity: float = 1.0

    def __post_init__(self):
        if not self.cutoff > 0:
            raise ValueError(f"cutoff must be > 0, got {self.cutoff}")
        if not self.absorptivity > 0:
            raise ValueError(f"absorptivity must be > 0, got {self.absorptivity}")


@dataclasses.dataclass(frozen=True)
class NBVOutput:
    """What ``NeuralBodyVolume.forward`` returns (world frame of the body model, metres).

    means [B, N, 3]; precisions [B, N, 3, 3]; joints [B, 24, 3]; limb_directions [B, 9, 3]
    (unit, in the camera frame when a camera rotation was given); orientation_weights
    [B, N, O] (soft, sum to 1 over O); orientation_labels [B, N] (hard, int64);
    transforms [B, 24, 4, 4] the skinning transforms (translation included).
    """

    means: torch.Tensor
    precisions: torch.Tensor
    joints: torch.Tensor
    limb_directions: torch.Tensor
    orientation_weights: torch.Tensor
    orientation_labels: torch.Tensor
    transforms: torch.Tensor


class NeuralBodyVolume(nn.Module):
    """N Gaussian kernels on a body surface with pose-dependent orientation weights.

    Buffers (N kernels, L shape components): rest_means [N, 3], shapedirs [N, 3, L],
    skin_weights [N, 24], rest_precisions [N, 3, 3], joint_template [24, 3], joint_shapedirs
    [24, 3, L] (exact rest joints as a function of β), joint_regressor [24, N] (fitted, for
    users who move kernels themselves), kernel_vertex [N] (mesh vertex of each kernel),
    kernel_limb [N] (index into ``limbs.LIMB_NAMES``), adjacency [E, 2] (1-ring kernel pairs,
    i < j), flip_permutation [N] (the mirror kernel of each kernel, for left/right flips),
    vertex_kernel [V] (the kernel whose surface cell holds each mesh vertex: per-pixel
    training labels, ``labels.py``).

    ``render_settings`` are the renderer settings that go with these kernels; ``render``
    applies them, so no caller picks a cutoff by hand.
    """

    def __init__(self, arrays: dict[str, np.ndarray], parents, orientation: OrientationConfig,
                 num_betas: int = 10, render_settings: RenderSettings | None = None):
        super().__init__()
        self.parents = tuple(parents)
        self.orientation = orientation
        self.render_settings = render_settings or RenderSettings()
        for name, value in arrays.items():
            t = torch.as_tensor(value)
            self.register_buffer(name, t.float() if t.is_floating_point() else t.long())
        self.num_betas = min(num_betas, self.shapedirs.shape[-1])
        # forward's parent gather as a device buffer (see lbs.parent_index); not persistent
        self.register_buffer("parent_idx", parent_index(self.parents), persistent=False)
        # the tree a depth level at a time (lbs.forward_kinematics: fewer, fusable launches)
        self.register_buffer("fk_plan", kinematic_plan(self.parents), persistent=False)
        # each kernel's few nonzero skinning weights, for the traced forward (sparse_skinning)
        skin_idx, skin_w = sparse_skinning(self.skin_weights)
        self.register_buffer("skin_idx", skin_idx, persistent=False)
        self.register_buffer("skin_w", skin_w, persistent=False)

    @classmethod
    def from_body_model(cls, bm: BodyModel, num_kernels: int = DEFAULT_NUM_KERNELS,
                        precision: str = "spacing", spacing_scale: float = DEFAULT_SPACING_SCALE,
                        flatten: float = DEFAULT_FLATTEN, inset: float | None = None,
                        constant_precision: float = RELEASE_PRECISION,
                        orientation: OrientationConfig | None = None,
                        symmetric: bool | None = None,
                        render_settings: RenderSettings | None = None) -> "NeuralBodyVolume":
        """Place ``num_kernels`` kernels on the rest mesh of ``bm`` (see ``kernels.py``).

        precision: ``"spacing"`` (per-kernel, ``kernels.spacing_precisions`` with
        ``spacing_scale`` and ``flatten`` along the normal) or ``"constant"``
        (``constant_precision``·I for every kernel, the release's choice).
        inset: kernel centres moved inward along the normal by this many σ_n
        (``kernels.inset_means``); None: DEFAULT_INSET for ``"spacing"``, 0 (on the vertices,
        as the release) for ``"constant"``.
        render_settings: the renderer settings ``render`` uses (default ``RenderSettings()``).
        orientation: the bin scheme (default: depth, O = 4).
        symmetric: mirror-symmetric placement (None: if the mesh is, ``kernels.place_kernels``).
        """
        verts = bm.v_template.double().cpu().numpy()
        faces = bm.faces.cpu().numpy()
        idx, partner = K.place_kernels(verts, num_kernels, symmetric)
        cell = K.kernel_cells(verts, faces, idx)
        edges = K.kernel_adjacency(faces, cell, num_kernels)
        means = verts[idx]
        normals = K.outward_normals(verts, faces)[idx]
        if precision == "spacing":
            A = K.spacing_precisions(means, edges, normals, spacing_scale, flatten)
            # the Voronoi cells (hence spacings) of mirror partners differ where the geodesic
            # distances tie; averaging gives mirror kernels mirror shapes
            A = 0.5 * (A + K.MIRROR_MATRIX @ A[partner] @ K.MIRROR_MATRIX)
        elif precision == "constant":
            A = np.broadcast_to(constant_precision * np.eye(3), (num_kernels, 3, 3)).copy()
        else:
            raise ValueError(f"precision must be 'spacing' or 'constant', got {precision!r}")
        if inset is None:
            inset = DEFAULT_INSET if precision == "spacing" else 0.0
        if inset:
            means = K.inset_means(means, normals, A, inset)
        shapedirs = bm.shapedirs.double().cpu().numpy()
        J_reg = bm.J_regressor.double().cpu().numpy()
        joint_template = J_reg @ verts
        joint_shapedirs = np.einsum("jv,vcl->jcl", J_reg, shapedirs)
        weights = bm.weights.double().cpu().numpy()[idx]
        arrays = dict(
            rest_means=means, shapedirs=shapedirs[idx], skin_weights=weights,
            rest_precisions=A, joint_template=joint_template, joint_shapedirs=joint_shapedirs,
            joint_regressor=K.fit_kernel_regressor(means, shapedirs[idx], joint_template,
                                                   joint_shapedirs),
            kernel_vertex=idx, kernel_limb=kernel_limbs(weights, partner),
            adjacency=edges, flip_permutation=partner, vertex_kernel=cell,
        )
        return cls(arrays, bm.parents, orientation or OrientationConfig(), bm.num_betas,
                   render_settings)

    @classmethod
    def from_settings(cls, bm: BodyModel, settings: dict) -> "NeuralBodyVolume":
        """``from_body_model`` with the settings a trained network records (``nbv`` of a
        checkpoint, ``nbf.train.config.NBVSettings`` as a dict): ``num_kernels``,
        ``precision``, ``orientation_scheme`` and ``num_orientations``; the rest default."""
        orientation = OrientationConfig(scheme=settings["orientation_scheme"],
                                        num_bins=settings["num_orientations"])
        return cls.from_body_model(bm, num_kernels=settings["num_kernels"],
                                   precision=settings["precision"], orientation=orientation)

    @property
    def render_cutoff(self) -> float:
        """The renderer cutoff of these kernels (``render_settings.cutoff``)."""
        return self.render_settings.cutoff

    def render(self, out: NBVOutput, features: torch.Tensor, intrinsics: torch.Tensor,
               image_size, max_kernels_per_pixel: int = 10) -> nbf_ext.RenderOutput:
        """Render posed kernels with this volume's settings (``nbf_ext.render``).

        out: ``forward``'s result, means and precisions in the camera frame; features [N, D]
        or [B, N, D]; intrinsics [B, 4] (fx, fy, cx, cy); image_size (H, W).
        """
        st = self.render_settings
        return nbf_ext.render(out.means, out.precisions, features, intrinsics, image_size,
                              max_kernels_per_pixel=max_kernels_per_pixel, cutoff=st.cutoff,
                              absorptivity=st.absorptivity)

    @property
    def num_kernels(self) -> int:
        return self.rest_means.shape[0]

    @property
    def num_orientations(self) -> int:
        return self.orientation.num_bins

    def adjacency_matrix(self) -> torch.Tensor:
        """Dense symmetric boolean 1-ring mask [N, N] (False on the diagonal)."""
        N = self.num_kernels
        m = torch.zeros(N, N, dtype=torch.bool, device=self.adjacency.device)
        m[self.adjacency[:, 0], self.adjacency[:, 1]] = True
        return m | m.T

    def limb_masks(self) -> torch.Tensor:
        """One-hot kernel-to-limb assignment [N, 9] (bool)."""
        return torch.nn.functional.one_hot(self.kernel_limb, NUM_LIMBS).bool()

    def orientation_weights(self, joints: torch.Tensor,
                            camera_rotation: torch.Tensor | None = None) -> torch.Tensor:
        """Per-kernel soft orientation weights [B, N, O] from joints [B, 24, 3].

        Pass ``camera_rotation`` [B, 3, 3] (world → camera) when the joints are in world
        coordinates; leave it out when they already are camera-frame joints.
        """
        w = limb_orientation_weights(limb_directions(joints, camera_rotation), self.orientation)
        return w[:, self.kernel_limb]

    def orientation_labels(self, joints: torch.Tensor,
                           camera_rotation: torch.Tensor | None = None) -> torch.Tensor:
        """Per-kernel hard orientation bins [B, N] (training labels)."""
        lab = limb_orientation_labels(limb_directions(joints, camera_rotation), self.orientation)
        return lab[:, self.kernel_limb]

    def forward(self, betas: torch.Tensor | None = None,
                global_orient: torch.Tensor | None = None,
                body_pose: torch.Tensor | None = None, transl: torch.Tensor | None = None,
                camera_rotation: Optional[torch.Tensor] = None) -> NBVOutput:
        """Pose the kernels. Arguments as ``BodyModel.forward`` (axis-angle or matrices);
        ``camera_rotation`` [B, 3, 3] world → camera for the orientation bins (default: the
        body is already in the camera frame). Capture-safe like ``BodyModel.forward``."""
        B = _batch(betas, global_orient, body_pose, transl, camera_rotation)
        dev, dt = self.rest_means.device, self.rest_means.dtype
        betas = torch.zeros(B, self.num_betas, device=dev, dtype=dt) if betas is None else betas
        go = torch.zeros(B, 3, device=dev, dtype=dt) if global_orient is None else global_orient
        bp = (torch.zeros(B, BC.NUM_BODY_JOINTS * 3, device=dev, dtype=dt)
              if body_pose is None else body_pose)
        rot = torch.cat([pose_to_rotmats(go, 1, "global_orient").expand(B, -1, -1, -1),
                         pose_to_rotmats(bp, BC.NUM_BODY_JOINTS, "body_pose")
                         .expand(B, -1, -1, -1)], dim=1)  # B x 24 x 3 x 3
        betas = betas.expand(B, -1)
        rest_means = self.rest_means[None] + blend_shapes(betas, self.shapedirs)
        rest_joints = self.joint_template[None] + blend_shapes(betas, self.joint_shapedirs)
        joints, T = forward_kinematics(rot, rest_joints, self.parents, self.parent_idx,
                                       plan=self.fk_plan)
        if transl is not None:
            joints = joints + transl[:, None]
            T = T.clone()
            T[..., :3, 3] = T[..., :3, 3] + transl.expand(B, 3)[:, None]
        if torch.compiler.is_compiling():
            # products and sums over each kernel's few joints, which inductor fuses, where the
            # dense blends over all 24 joints are cuBLAS GEMMs (one launch each, both ways)
            means = skin_points_sparse(rest_means, self.skin_idx, self.skin_w, T)
            precisions = posed_precisions_sparse(self.rest_precisions, self.skin_idx,
                                                 self.skin_w, T[..., :3, :3])
        else:
            means = skin_points(rest_means, self.skin_weights, T)
            precisions = posed_precisions(self.rest_precisions, self.skin_weights,
                                          T[..., :3, :3])
        dirs = limb_directions(joints, camera_rotation)
        w = limb_orientation_weights(dirs, self.orientation)[:, self.kernel_limb]
        labels = limb_orientation_labels(dirs, self.orientation)[:, self.kernel_limb]
        return NBVOutput(means=means, precisions=precisions, joints=joints,
                         limb_directions=dirs, orientation_weights=w,
                         orientation_labels=labels, transforms=T)


def kernel_limbs(weights: np.ndarray, partner: np.ndarray) -> np.ndarray:
    """Limb of each kernel [N] from its dominant skinning joint (``limbs.JOINT_TO_LIMB``).

    A mirror pair gets mirrored limbs, decided by its first-picked member (the left or mid-plane
    one), so that left and right counts match exactly even where the skinning is asymmetric.
    """
    limb = np.asarray(JOINT_TO_LIMB)[weights.argmax(1)]
    flip = np.asarray(LIMB_FLIP_PERMUTATION)
    first = np.minimum(np.arange(limb.shape[0]), partner)
    own = first == np.arange(limb.shape[0])
    return np.where(own, limb, flip[limb[first]])


def posed_precisions(rest: torch.Tensor, weights: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """A_k = Σ_i w_ki R_i Ā_k R_iᵀ. rest [N, 3, 3], weights [N, J], R [B, J, 3, 3] → [B, N, 3, 3].

    Written as vec(R Ā Rᵀ) = (R ⊗ R) vec(Ā) so that the skinning blend happens on the 9 × 9
    Kronecker factors ([B, N, 81] in memory) instead of on J posed copies of every precision.
    """
    B, J = R.shape[:2]
    kron = torch.einsum("bjac,bjdf->bjadcf", R, R).reshape(B, J, 9, 9)
    blended = torch.einsum("nj,bjpq->bnpq", weights, kron)  # B x N x 9 x 9
    N = rest.shape[0]
    return (blended @ rest.reshape(N, 9, 1)).reshape(B, N, 3, 3)


def sparse_skinning(weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Skinning weights [N, J] as each row's nonzero entries: joint indices [N, M] (int64) and
    weights [N, M], M the most nonzeros of any row, shorter rows padded with weight 0 (at a
    joint of weight 0). The same blends as the dense weights, term for term."""
    m = max(int((weights != 0).sum(1).max()), 1)
    idx = weights.abs().topk(m, dim=1).indices
    return idx, weights.gather(1, idx)


def skin_points_sparse(points: torch.Tensor, idx: torch.Tensor, w: torch.Tensor,
                       transforms: torch.Tensor) -> torch.Tensor:
    """``skin_points`` with ``sparse_skinning`` weights: points [B, P, 3], idx and w [P, M],
    transforms [B, J, 4, 4] → [B, P, 3]."""
    T = (w[None, :, :, None, None] * transforms[:, idx]).sum(2)  # B x P x 4 x 4
    return (T[..., :3, :3] * points[..., None, :]).sum(-1) + T[..., :3, 3]


def posed_precisions_sparse(rest: torch.Tensor, idx: torch.Tensor, w: torch.Tensor,
                            R: torch.Tensor) -> torch.Tensor:
    """``posed_precisions`` with ``sparse_skinning`` weights: A_k = Σ_m w_km R_m Ā_k R_mᵀ over
    kernel k's joints m. rest [N, 3, 3], idx and w [N, M], R [B, J, 3, 3] → [B, N, 3, 3]."""
    Rg = R[:, idx]  # B x N x M x 3 x 3
    RA = (Rg[..., :, :, None] * rest[None, :, None, None, :, :]).sum(-2)  # R Ā
    RAR = (RA[..., :, None, :] * Rg[..., None, :, :]).sum(-1)  # (R Ā) Rᵀ
    return (w[None, :, :, None, None] * RAR).sum(2)


def _batch(*tensors) -> int:
    sizes = {t.shape[0] for t in tensors if t is not None}
    if len(sizes) > 1:
        sizes.discard(1)
    if len(sizes) > 1:
        raise ValueError(f"inconsistent batch sizes {sorted(sizes)}")
    return sizes.pop() if sizes else 1
