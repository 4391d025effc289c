"""Building a Neural Body Volume from a body mesh (numpy, run once at construction).

* Kernel placement: mirror-symmetric farthest-point sampling over the rest-mesh vertices (the
  template's decimated mesh is only nearly symmetric, so the right half mirrors the left picks).
* 1-ring adjacency: geodesic Voronoi cells of the kernels on the mesh graph; two kernels are
  neighbours when a mesh edge joins their cells.
* Rest precisions by the spacing rule (see ``spacing_precisions``).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from ..body.regress import fit_joint_regressor


MID_PLANE_TOL = 1e-4  # m: vertices this close to x = 0 count as on the mirror plane
SYMMETRY_TOL = 5e-3  # m: median mirror mismatch below which a mesh counts as symmetric
MIRROR_MATRIX = np.diag([-1.0, 1.0, 1.0])  # x → −x, the left/right mirror of the rest frame


def symmetric_fps(verts: np.ndarray, num: int) -> tuple[np.ndarray, np.ndarray]:
    """Farthest-point sampling over the left half and the mid-plane, each left pick taking with
    it the right vertex nearest to its mirror image (x → −x), so the kernel set is mirror-
    symmetric even when the mesh is only nearly so.

    Deterministic: starts at the highest vertex (largest y) and breaks ties by the lowest index
    (numpy argmax). Returns vertex indices [num] and the position of each pick's mirror partner
    in that array [num] (itself for mid-plane picks).
    """
    V = verts.shape[0]
    if not 0 < num <= V:
        raise ValueError(f"num_kernels must be in 1..{V}, got {num}")
    x = verts[:, 0]
    mid = np.abs(x) <= MID_PLANE_TOL
    candidate = (x > MID_PLANE_TOL) | mid
    right = np.flatnonzero(x < -MID_PLANE_TOL)
    tree = cKDTree(verts[right])
    mirror = np.array([-1.0, 1.0, 1.0])
    dist = np.full(V, np.inf)
    taken = np.zeros(V, dtype=bool)
    chosen: list[int] = []
    partner: list[int] = []
    nxt = int(np.argmax(np.where(candidate, verts[:, 1], -np.inf)))
    while len(chosen) < num:
        last = not mid[nxt] and len(chosen) + 2 > num
        if last and (mid & ~taken).any():
            # one slot left: a mid-plane vertex keeps the set symmetric
            nxt = int(np.argmax(np.where(mid & ~taken, dist, -1.0)))
        picks = [nxt]
        if not mid[nxt] and not last:
            _, near = tree.query(verts[nxt] * mirror, k=min(16, right.shape[0]))
            free = [right[i] for i in np.atleast_1d(near) if not taken[right[i]]]
            if not free:
                raise RuntimeError("no free mirror vertex: the mesh is far from symmetric")
            picks.append(int(free[0]))
        base = len(chosen)
        for p in picks:
            chosen.append(p)
            taken[p] = True
            dist = np.minimum(dist, np.linalg.norm(verts - verts[p], axis=1))
        partner.extend([base + 1, base] if len(picks) == 2 else [base])
        nxt = int(np.argmax(np.where(candidate & ~taken, dist, -1.0)))
    return np.asarray(chosen), np.asarray(partner)


def mirror_asymmetry(verts: np.ndarray) -> float:
    """Median distance (m) from a vertex's mirror image (x → −x) to the nearest vertex."""
    d, _ = cKDTree(verts).query(verts * np.array([-1.0, 1.0, 1.0]))
    return float(np.median(d))


def fps(verts: np.ndarray, num: int) -> np.ndarray:
    """Plain farthest-point sampling from the highest vertex (for meshes that are not
    mirror-symmetric). verts [V, 3] → indices [num]."""
    if not 0 < num <= verts.shape[0]:
        raise ValueError(f"num_kernels must be in 1..{verts.shape[0]}, got {num}")
    chosen = [int(np.argmax(verts[:, 1]))]
    dist = np.linalg.norm(verts - verts[chosen[0]], axis=1)
    while len(chosen) < num:
        chosen.append(int(np.argmax(dist)))
        dist = np.minimum(dist, np.linalg.norm(verts - verts[chosen[-1]], axis=1))
    return np.asarray(chosen)


def place_kernels(verts: np.ndarray, num: int, symmetric: bool | None = None):
    """Kernel vertices [num] and mirror partners [num] (see ``symmetric_fps``). ``symmetric``
    None decides by the mesh: symmetric FPS when mirror images land within SYMMETRY_TOL of a
    vertex (median), plain FPS (every kernel its own partner) otherwise."""
    if symmetric is None:
        symmetric = mirror_asymmetry(verts) < SYMMETRY_TOL
    if symmetric:
        return symmetric_fps(verts, num)
    return fps(verts, num), np.arange(num)


def mesh_graph(verts: np.ndarray, faces: np.ndarray):
    """Sparse symmetric edge-length graph of a triangle mesh."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    w = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
    V = verts.shape[0]
    g = coo_matrix((np.concatenate([w, w]), (np.concatenate([e[:, 0], e[:, 1]]),
                                             np.concatenate([e[:, 1], e[:, 0]]))), shape=(V, V))
    return g.tocsr(), e


def kernel_cells(verts: np.ndarray, faces: np.ndarray, kernel_vertex: np.ndarray) -> np.ndarray:
    """Geodesic Voronoi cell (kernel position in kernel_vertex) of every vertex [V].

    Vertices in mesh components that hold no kernel fall back to the Euclidean nearest kernel.
    """
    g, _ = mesh_graph(verts, faces)
    _, _, sources = dijkstra(g, directed=False, indices=kernel_vertex, min_only=True,
                             return_predecessors=True)
    pos = np.full(verts.shape[0], -1)
    pos[kernel_vertex] = np.arange(kernel_vertex.shape[0])
    cell = np.where(sources >= 0, pos[np.maximum(sources, 0)], -1)
    lost = cell < 0
    if lost.any():
        cell[lost] = cKDTree(verts[kernel_vertex]).query(verts[lost])[1]
    return cell


def kernel_adjacency(faces: np.ndarray, cell: np.ndarray, num: int) -> np.ndarray:
    """1-ring kernel edges [E, 2] (i < j): kernels whose cells share a mesh edge."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    a, b = cell[e[:, 0]], cell[e[:, 1]]
    keep = a != b
    pairs = np.unique(np.sort(np.stack([a[keep], b[keep]], 1), axis=1), axis=0)
    return pairs.astype(np.int64)


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals [V, 3] (outward for counter-clockwise faces)."""
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    n = np.zeros_like(verts)
    for i in range(3):
        np.add.at(n, faces[:, i], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def outward_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``vertex_normals`` turned outward whatever the winding: a closed mesh wound outward
    has a positive signed volume. [V, 3]."""
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    volume = np.einsum("fi,fi->", v0, np.cross(v1, v2))
    return vertex_normals(verts, faces) * (1.0 if volume >= 0 else -1.0)


def spacing_precisions(means: np.ndarray, edges: np.ndarray, normals: np.ndarray,
                       scale: float, flatten: float) -> np.ndarray:
    """Per-kernel rest precisions from the spacing to neighbouring kernels.

    Rule: σ_k = scale · (mean distance from kernel k to its 1-ring neighbours); along the
    surface the kernel is isotropic with that σ, along the normal its σ is divided by
    ``flatten`` (1 = a ball). A = (I + (flatten² − 1) n nᵀ) / (2 σ²) (docs/renderer.md: an isotropic
    kernel of std σ has A = I / (2σ²)). With scale 0.5, two neighbouring densities cross at
    half their spacing at e^(−1/2) of their peak: the surface is covered without holes, the
    way VoGE's mesh converter sizes its Gaussians from the local vertex spacing.
    means [N, 3], edges [E, 2], normals [N, 3] → [N, 3, 3].
    """
    N = means.shape[0]
    length = np.linalg.norm(means[edges[:, 0]] - means[edges[:, 1]], axis=1)
    total = np.bincount(edges.ravel(), weights=np.repeat(length, 2), minlength=N)
    count = np.bincount(edges.ravel(), minlength=N)
    fallback = np.median(length) if length.size else 0.02
    spacing = np.where(count > 0, total / np.maximum(count, 1), fallback)
    sigma = scale * spacing
    nnT = normals[:, :, None] * normals[:, None, :]
    A = np.eye(3)[None] + (flatten**2 - 1.0) * nnT
    return A / (2.0 * sigma[:, None, None] ** 2)


def inset_means(means: np.ndarray, normals: np.ndarray, precisions: np.ndarray,
                inset: float) -> np.ndarray:
    """Kernel centres moved inward along the surface normal by ``inset`` times each kernel's
    standard deviation along that normal (σ_n = (2 nᵀ A n)^(−1/2)).

    A kernel centred on the surface puts half its density outside the body: at the outline
    that half is seen edge-on and widens the volume's silhouette by about a σ all round. Moved
    in by ~σ_n, a flat kernel's outer face lies on the surface instead.
    means [N, 3], normals [N, 3] (outward, unit), precisions [N, 3, 3] → [N, 3].
    """
    curv = np.einsum("ni,nij,nj->n", normals, precisions, normals)
    sigma_n = 1.0 / np.sqrt(2.0 * curv)
    return means - inset * sigma_n[:, None] * normals


def fit_kernel_regressor(means: np.ndarray, means_dirs: np.ndarray, joints: np.ndarray,
                         joints_dirs: np.ndarray, num_candidates: int = 64,
                         ridge_per_sample: float = 1e-6, num_samples: int = 64,
                         seed: int = 0) -> np.ndarray:
    """Joint regressor from kernel positions [24, N] (rows sum to one, local support).

    Fitted on rest bodies with β ~ N(0, I) (shapes are linear in β: means + means_dirs β,
    joints + joints_dirs β) by ``nbf.body.regress.fit_joint_regressor``. means [N, 3],
    means_dirs [N, 3, L], joints [24, 3], joints_dirs [24, 3, L].
    """
    rng = np.random.default_rng(seed)
    L = means_dirs.shape[-1]
    betas = np.concatenate([np.zeros((1, L)), rng.standard_normal((num_samples, L))])
    X = means[None] + np.einsum("ncl,sl->snc", means_dirs, betas)  # S x N x 3
    Y = joints[None] + np.einsum("jcl,sl->sjc", joints_dirs, betas)  # S x 24 x 3
    return fit_joint_regressor(X, Y, means, joints, num_candidates, ridge_per_sample)
