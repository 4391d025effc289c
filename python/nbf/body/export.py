"""Writing posed meshes with trimesh (.obj, .ply, or any format trimesh knows by extension)."""

from __future__ import annotations

import os

import numpy as np
import torch


def _np(a) -> np.ndarray:
    return a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)


def body_mesh(vertices, faces, vertex_colors=None):
    """A ``trimesh.Trimesh`` from vertices [V, 3] and faces [F, 3] (tensors or arrays);
    vertex_colors [V, 3] or [V, 4] in 0–255 (optional)."""
    import trimesh

    return trimesh.Trimesh(_np(vertices), _np(faces), vertex_colors=vertex_colors, process=False)


def export_mesh(path: str | os.PathLike, vertices, faces, vertex_colors=None) -> None:
    """Write one posed body (e.g. ``out.vertices[0]``, ``bm.faces``) to ``path``; the
    extension picks the format."""
    body_mesh(vertices, faces, vertex_colors).export(str(path))
