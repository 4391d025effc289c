"""The left/right mirror of a body mesh's vertices (x → −x in the rest frame).

A horizontal image flip turns the subject's left side into its right: per-pixel vertex labels
(``surface_map``) then have to name the mirror vertex. The shipped template is exactly
mirror-symmetric, so its permutation is an involution; a user's SMPL mesh is only nearly so,
and the nearest mirrored vertex is the best there is.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.spatial import cKDTree

MIRROR = np.array([-1.0, 1.0, 1.0])


def vertex_mirror_permutation(verts: np.ndarray) -> np.ndarray:
    """Mirror vertex of each vertex [V] int64: the vertex nearest to its image under x → −x.
    verts [V, 3] (rest pose, SMPL axes: x to the subject's left)."""
    verts = np.asarray(verts, np.float64)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts must be [V, 3], got {verts.shape}")
    return cKDTree(verts).query(verts * MIRROR)[1].astype(np.int64)


@functools.lru_cache(maxsize=1)
def template_mirror_permutation() -> np.ndarray:
    """``vertex_mirror_permutation`` of the shipped template's rest mesh [V] (computed once;
    treat as read-only)."""
    from .template import load_template

    perm = vertex_mirror_permutation(load_template().v_template.double().cpu().numpy())
    perm.setflags(write=False)
    return perm
