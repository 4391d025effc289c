"""Linear blend skinning, stateless (the modules in ``model.py`` hold the buffers).

Shapes: B batch, V vertices (or any skinned points), J joints, L shape components.
"""

from __future__ import annotations

from typing import Sequence

import torch


def blend_shapes(betas: torch.Tensor, shapedirs: torch.Tensor) -> torch.Tensor:
    """Shape displacements. betas [B, L'], shapedirs [V, 3, L] with L' ≤ L → [B, V, 3].

    Fewer betas than components uses the leading components (they are PCA-ordered).
    """
    n = betas.shape[-1]
    if n > shapedirs.shape[-1]:
        raise ValueError(
            f"betas has {n} components but the model has {shapedirs.shape[-1]}")
    if torch.compiler.is_compiling():  # a sum over the L components, fused by inductor
        return (betas[:, None, None, :] * shapedirs[..., :n]).sum(-1)
    return torch.einsum("bl,vcl->bvc", betas, shapedirs[..., :n])


def vertices_to_joints(regressor: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """regressor [J, V], vertices [B, V, 3] → [B, J, 3]."""
    return torch.einsum("jv,bvc->bjc", regressor, vertices)


def rigid_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """R [..., 3, 3], t [..., 3] → homogeneous [..., 4, 4]."""
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def parent_index(parents: Sequence[int], device=None) -> torch.Tensor:
    """The parents as an int64 index tensor [J], the root pointing at itself (index 0).

    Modules keep it as a buffer and pass it to :func:`forward_kinematics`, so that posing builds
    no tensor from host data (a host-to-device copy per call, which a CUDA graph cannot hold).
    """
    return torch.as_tensor([max(p, 0) for p in parents], dtype=torch.int64, device=device)


def forward_kinematics(rot_mats: torch.Tensor, rest_joints: torch.Tensor,
                       parents: Sequence[int], parent_idx: torch.Tensor | None = None,
                       transl: torch.Tensor | None = None, plan: torch.Tensor | None = None,
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose the kinematic tree.

    Args:
        rot_mats: local joint rotations (joint 0 is the global orientation) [B, J, 3, 3]
        rest_joints: joint locations of the shaped rest body [B, J, 3]
        parents: parent index of each joint, -1 for the root; parents precede children
        parent_idx: ``parent_index(parents)`` on the device of rest_joints [J] (optional: built
            here when left out, which copies it from the host on every call)
        transl: a global translation [B, 3] (optional), included in both outputs
        plan: ``kinematic_plan(parents)`` on the device (optional): when traced by
            torch.compile, compose the tree a depth level at a time (8 compositions for SMPL's
            24 joints instead of 23), each written out as products and sums that inductor
            fuses (a [B, 4, 4] matmul per joint goes to cuBLAS, one launch each, forward and
            backward). Eager calls keep the per-joint chain: the same products, but fits
            started alike diverge from float32 rounding alone (the renderer's K-nearest
            selection is discontinuous), so eager results stay those of earlier versions
    Returns:
        posed joint locations [B, J, 3] and the skinning transforms [B, J, 4, 4], i.e. the maps
        from rest-pose space to posed space of each joint's rigid part (G_j · G_j,rest⁻¹).
    """
    B, J = rot_mats.shape[:2]
    rel = rest_joints.clone()
    par = parent_index(parents, rest_joints.device) if parent_idx is None else parent_idx
    rel[:, 1:] = rest_joints[:, 1:] - rest_joints[:, par[1:]]
    if plan is not None and torch.compiler.is_compiling():
        world = _levelled_chain(rigid_transform(rot_mats, rel), parents, plan)
    else:
        local = rigid_transform(rot_mats, rel).unbind(1)  # J x (B x 4 x 4)
        # one unbind rather than J selects: its backward is one stack, where J selects would
        # each scatter into a zero [B, J, 4, 4] and then be summed (2J more kernels)
        chain = [local[0]]
        for j in range(1, J):
            chain.append(chain[parents[j]] @ local[j])
        world = torch.stack(chain, dim=1)  # B x J x 4 x 4: joint frames in posed space
    posed_joints = world[..., :3, 3]
    if transl is not None:
        posed_joints = posed_joints + transl[:, None]
    # G_j · G_j,rest⁻¹ with G_j,rest a pure translation by the rest joint: t' = t − R j_rest
    # (traced: as products and sums, since cuBLAS runs this [B·J] batch of 3 × 3 matrix-vector
    # products as a batched gemv of tens of µs, forward and backward)
    if torch.compiler.is_compiling():
        t = posed_joints - (world[..., :3, :3] * rest_joints[..., None, :]).sum(-1)
    else:
        t = posed_joints - (world[..., :3, :3] @ rest_joints[..., None])[..., 0]
    return posed_joints, rigid_transform(world[..., :3, :3], t)


def _depth_levels(parents: Sequence[int]) -> tuple[list, list]:
    """(joints ordered by depth in the tree, then index; the number of joints at each depth).
    Plain Python on a few dozen joints: cheap per call, and folded away when traced."""
    depth = [0] * len(parents)
    for j, p in enumerate(parents):
        if j and p < 0:
            raise ValueError(f"joint {j} is a second root")
        if p >= j:
            raise ValueError(f"joint {j}'s parent {p} does not precede it")
        depth[j] = depth[p] + 1 if j else 0
    order = sorted(range(len(parents)), key=lambda j: (depth[j], j))
    sizes = [depth.count(d) for d in range(max(depth) + 1)]
    return order, sizes


def kinematic_plan(parents: Sequence[int], device=None) -> torch.Tensor:
    """The level-at-a-time schedule of :func:`forward_kinematics` as an int64 tensor [3, J]:
    the joints by depth, each one's parent as a position within the level above, and the
    inverse order. Modules keep it as a buffer, like ``parent_index``."""
    order, sizes = _depth_levels(parents)
    pos = [0] * len(order)
    start = 0
    for n in sizes:  # a joint's position within its own level
        for i, j in enumerate(order[start:start + n]):
            pos[j] = i
        start += n
    parent_pos = [pos[parents[j]] if parents[j] >= 0 else 0 for j in order]
    inverse = [0] * len(order)
    for i, j in enumerate(order):
        inverse[j] = i
    return torch.as_tensor([order, parent_pos, inverse], dtype=torch.int64, device=device)


def _compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a @ b for stacks of small matrices; when traced, as a broadcast product and a sum (see
    ``plan`` in forward_kinematics)."""
    if torch.compiler.is_compiling():
        return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)
    return a @ b


def _levelled_chain(local: torch.Tensor, parents: Sequence[int], plan: torch.Tensor
                    ) -> torch.Tensor:
    """World frames [B, J, 4, 4] from local ones [B, J, 4, 4], a depth level at a time."""
    _, sizes = _depth_levels(parents)
    order, parent_pos, inverse = plan.unbind(0)
    local = local.index_select(1, order)
    levels = [local[:, :1]]
    start = 1
    for n in sizes[1:]:
        up = levels[-1].index_select(1, parent_pos[start:start + n])
        levels.append(_compose(up, local[:, start:start + n]))
        start += n
    return torch.cat(levels, dim=1).index_select(1, inverse)


def skin_points(points: torch.Tensor, weights: torch.Tensor,
                transforms: torch.Tensor) -> torch.Tensor:
    """LBS of rest-pose points.

    points [B, P, 3], weights [P, J], transforms [B, J, 4, 4] → [B, P, 3].
    """
    T = torch.einsum("pj,bjmn->bpmn", weights, transforms)  # B x P x 4 x 4
    # the 3 x 3 products as products and sums: on CUDA, a [B·P] batch of matrix-vector
    # products runs as cuBLAS batched gemv in many launches; this is a few elementwise kernels.
    # Each row is the same three products summed left to right, bitwise the matmul's on the CPU.
    return (T[..., :3, :3] * points[..., None, :]).sum(-1) + T[..., :3, 3]


def pose_features(rot_mats: torch.Tensor) -> torch.Tensor:
    """SMPL's pose-corrective features: (R_j − I) of the non-root joints, flattened.

    rot_mats [B, J, 3, 3] → [B, (J−1)·9].
    """
    eye = torch.eye(3, dtype=rot_mats.dtype, device=rot_mats.device)
    return (rot_mats[:, 1:] - eye).flatten(1)


def lbs(betas: torch.Tensor, rot_mats: torch.Tensor, v_template: torch.Tensor,
        shapedirs: torch.Tensor, J_regressor: torch.Tensor, parents: Sequence[int],
        weights: torch.Tensor, posedirs: torch.Tensor | None = None,
        parent_idx: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The SMPL function.

    Args:
        betas [B, L'], rot_mats [B, J, 3, 3], v_template [V, 3], shapedirs [V, 3, L],
        J_regressor [J, V], weights [V, J], posedirs [(J−1)·9, V·3] or None, parent_idx [J]
        (see :func:`forward_kinematics`)
    Returns:
        dict with v_shaped [B, V, 3], rest_joints [B, J, 3], vertices [B, V, 3],
        joints [B, J, 3] and transforms [B, J, 4, 4] (no global translation applied)
    """
    v_shaped = v_template[None] + blend_shapes(betas, shapedirs)  # B x V x 3
    rest_joints = vertices_to_joints(J_regressor, v_shaped)  # B x J x 3
    v_posed = v_shaped
    if posedirs is not None:
        v_posed = v_shaped + (pose_features(rot_mats) @ posedirs).reshape(v_shaped.shape)
    joints, transforms = forward_kinematics(rot_mats, rest_joints, parents, parent_idx)
    vertices = skin_points(v_posed, weights, transforms)
    return dict(v_shaped=v_shaped, rest_joints=rest_joints, vertices=vertices,
                joints=joints, transforms=transforms)
