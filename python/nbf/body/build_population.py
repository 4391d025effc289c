"""Build the shipped populations ``assets/population_{train,test}.npz`` from the ``anny`` package.

Run by developers, never at import (runtime does not need anny); same build dependencies as
``build_template`` (whose helpers this module reuses)::

    python -m nbf.body.build_population [--out-dir DIR]

The people of these populations are deliberately NOT the template: synthetic training and test
images must not be drawn from the very shape space the method fits. Per split (train and test
from disjoint seeds, both independent of the template's PCA samples):

1. Adult phenotypes are sampled (gender, age up to old age, muscle, weight, a wider height
   range than the template's, proportions, a race mixture) and Anny gives each body's rest
   mesh at FULL resolution (topology ``anny-noeyes-notongue``, 13,348 vertices; the template
   keeps 4,816 of them) and its own 104 bone heads; the grouped skinning, the SMPL joints and
   the T-pose are build_template's (``collapse_rig``, ``smpl_joints``, ``to_tpose``).
2. Bone lengths are perturbed by a few per cent (a left/right-shared and a per-side part), the
   skeleton and the rest mesh together (``perturb_bones``): proportions, and asymmetry, that
   Anny's phenotype space (hence the template's PCA) cannot express.
3. Clothing: smooth offsets along the vertex normals (``garment_offsets``): a top with a sleeve
   length, trousers / shorts / a skirt-like flare with a leg length, tight (0.5-1 cm) or loose
   (1.2-2.5 cm, with smooth folds), shoes; hems are smooth steps cut at the same rest-pose
   planes the renderer's garment colours use (``nbf.data.appearance.surface_regions``), so the
   sleeve and leg values stored per body let the colours follow the geometry.
4. Ground truth per body: 24 SMPL joints from its own skeleton; H36M-17 and LSP-14 by
   build_template's ``eval_joint_maps`` (kinematic joints plus nose / head-top landmark
   vertices of that body's own mesh).
5. ``template_vertex``: each full-resolution vertex's nearest template vertex along the mesh's
   edges (multi-source Dijkstra on the neutral T-posed Anny mesh: geodesic, so a thigh vertex
   never maps onto the other thigh).
6. β labels: the template's first 10 components fitted in closed form (least squares with a
   free translation, both at the T-pose) to each body's vertices that are template vertices
   (``shape_fit.project_betas``, float64); its joint and surface residuals are stored. The
   pose-free fits (``shape_fit.fit_shape``) are measured by experiments/population_distance.py.
Rest vertices are stored once as a float32 mean plus int16 offsets in OFFSET_STEP units (error
at most OFFSET_STEP / 2). The zip entries carry a fixed date, so two builds are byte-identical.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import sys
import zipfile

import numpy as np
import torch

from . import constants as C
from .build_template import (ANNY_RIG, ANNY_TOPOLOGY, NEUTRAL, anny_rest_shapes, collapse_rig,
                             eval_joint_maps, smpl_joints, to_tpose)

ASSET_DIR = os.path.join(os.path.dirname(__file__), "assets")
ASSET_NAMES = {"train": "population_train.npz", "test": "population_test.npz"}
SEED = 20261217            # independent of the template's seed 0
SPLIT_STREAM = {"train": 1, "test": 2}  # disjoint generators: default_rng([SEED, stream])
NUM_BODIES = {"train": 48, "test": 16}
AGE = (0.55, 1.0)          # Anny's age scale: 2/3 young adult (25 y), 1 old (90 y)
HEIGHT = (0.05, 0.7)       # Anny's height slider; the template sampled 0.1-0.6
RACE_CONCENTRATION = 0.7   # Dirichlet: more often near one group than the template's (1, 1, 1)
BONE_SHARED_STD = 0.03     # relative bone-length change shared by left and right
BONE_SIDE_STD = 0.01       # relative change of each side on its own
BONE_CLIP = 0.08
OFFSET_STEP = 1e-4         # m: int16 unit of the stored rest vertices (0.05 mm worst error)
HEM_WIDTH = 0.01           # m: width of the smooth step at a garment's edge
SMOOTH_ITERS = 6           # neighbour-averaging passes over the offset field
MAX_OFFSET = 0.03          # m
TIGHT = (0.005, 0.010)     # m: garment thickness ranges
LOOSE = (0.012, 0.025)
SHOES = (0.004, 0.010)
FOLD_AMPLITUDE = {False: 0.1, True: 0.35}  # fraction of the thickness (tight, loose)
FOLD_WAVELENGTH = (0.08, 0.25)  # m
NUM_FOLD_WAVES = 4
SKIRT_FLARE = (0.004, 0.01)  # m of extra offset from the hip down to the hem
NECK_DROP = 0.03           # m: the neckline sits this far below the neck joint (as rendered)
SHOE_TOP = 0.03            # m above the ankle joint (as rendered)
FIT_BETAS = 10

_TORSO = ("pelvis", "spine1", "spine2", "spine3", "left_collar", "right_collar", "neck", "head")
_ARM = ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist",
        "right_wrist", "left_hand", "right_hand")
_LEG = ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
        "left_foot", "right_foot")
PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions", "african", "asian",
              "caucasian")


def sample_phenotypes(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    race = rng.dirichlet(np.full(3, RACE_CONCENTRATION), size=n)
    return dict(gender=rng.uniform(0, 1, n), age=rng.uniform(*AGE, n),
                muscle=rng.uniform(0, 1, n), weight=rng.uniform(0, 1, n),
                height=rng.uniform(*HEIGHT, n), proportions=rng.uniform(0, 1, n),
                african=race[:, 0], asian=race[:, 1], caucasian=race[:, 2])


def sample_bone_scales(rng: np.random.Generator, n: int) -> np.ndarray:
    """[n, 24] length factors of the bone ending at each joint (1 for the root)."""
    flip = np.array(C.SMPL_FLIP_PERMUTATION)
    shared = rng.normal(0, BONE_SHARED_STD, (n, C.NUM_JOINTS))
    shared = np.where(flip < np.arange(C.NUM_JOINTS), shared[:, flip], shared)  # left = right
    side = rng.normal(0, BONE_SIDE_STD, (n, C.NUM_JOINTS))
    side[:, flip == np.arange(C.NUM_JOINTS)] = 0.0  # spine, neck, head: no sides
    scale = 1.0 + np.clip(shared + side, -BONE_CLIP, BONE_CLIP)
    scale[:, 0] = 1.0
    return scale


def perturb_bones(verts: np.ndarray, joints: np.ndarray, weights: np.ndarray,
                  scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scale each bone (parent → joint) by scale [24]; verts [V, 3], joints [24, 3].

    The joints move by forward kinematics of the scaled offsets. A vertex moves by the skinning
    blend of its parts' displacements; a part with one child bone also stretches along that
    bone (its displacement goes linearly from its joint's to its child's), so a limb grows
    along its length, not only in the blend zone at the next joint.
    """
    parents = C.SMPL_PARENTS
    new = joints.copy()
    for j in range(1, C.NUM_JOINTS):
        new[j] = new[parents[j]] + scale[j] * (joints[j] - joints[parents[j]])
    moved = new - joints
    children = [[c for c in range(C.NUM_JOINTS) if parents[c] == i] for i in range(C.NUM_JOINTS)]
    disp = np.zeros_like(verts)
    for i in range(C.NUM_JOINTS):
        w = weights[:, i]
        if not w.any():
            continue
        d = np.broadcast_to(moved[i], verts.shape).copy()
        if len(children[i]) == 1:
            c = children[i][0]
            bone = joints[c] - joints[i]
            length = np.linalg.norm(bone)
            u = bone / length
            t = np.clip((verts - joints[i]) @ u, 0.0, length)
            d += (scale[c] - 1.0) * t[:, None] * u
        disp += w[:, None] * d
    return verts + disp, new


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit normals [V, 3] of outward counter-clockwise faces."""
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    n = np.zeros_like(verts)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def neighbour_average(faces: np.ndarray, V: int):
    """Sparse [V, V] row-stochastic matrix averaging each vertex's 1-ring (itself included)."""
    from scipy import sparse

    i = np.concatenate([faces[:, [0, 1, 2, 1, 2, 0]].ravel(), np.arange(V)])
    j = np.concatenate([faces[:, [1, 2, 0, 0, 1, 2]].ravel(), np.arange(V)])
    A = sparse.coo_matrix((np.ones(i.shape[0]), (i, j)), shape=(V, V)).tocsr()
    A.data[:] = 1.0  # duplicate edges count once
    return sparse.diags(1.0 / np.asarray(A.sum(1)).ravel()) @ A


def sample_garments(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Per body: sleeve and leg length (fractions, the renderer's distributions), looseness of
    top and bottom, skirt-like flare, thicknesses (m), fold waves."""
    long_sleeve = rng.uniform(size=n) < 0.5
    sleeve = np.where(long_sleeve, rng.uniform(0.85, 1.0, n), rng.uniform(0.1, 0.45, n))
    long_leg = rng.uniform(size=n) < 0.6
    leg = np.where(long_leg, rng.uniform(0.85, 1.02, n), rng.uniform(0.2, 0.55, n))
    loose = rng.uniform(size=(n, 2)) < 0.5  # (top, bottom)
    skirt = (~long_leg) & loose[:, 1] & (rng.uniform(size=n) < 0.5)
    thick = np.where(loose, rng.uniform(*LOOSE, (n, 2)), rng.uniform(*TIGHT, (n, 2)))
    lam = rng.uniform(*FOLD_WAVELENGTH, (n, 2, NUM_FOLD_WAVES))
    direction = rng.normal(size=(n, 2, NUM_FOLD_WAVES, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    return dict(sleeve=sleeve, leg=leg, loose=loose, skirt=skirt, thickness=thick,
                flare=np.where(skirt, rng.uniform(*SKIRT_FLARE, n), 0.0),
                shoes=rng.uniform(*SHOES, n),
                fold_k=2 * np.pi * direction / lam[..., None],
                fold_phase=rng.uniform(0, 2 * np.pi, (n, 2, NUM_FOLD_WAVES)))


def _step(d: np.ndarray) -> np.ndarray:
    """Smooth 0 → 1 as the signed distance d (m) past a hem goes from −HEM/2 to +HEM/2."""
    t = np.clip(d / HEM_WIDTH + 0.5, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def garment_offsets(verts: np.ndarray, joints: np.ndarray, parts: np.ndarray, avg,
                    g: dict[str, np.ndarray]) -> np.ndarray:
    """Offset along the normal [V] (m) of one body's clothing; g: that body's garment draw.

    Cuts as in ``surface_regions``: sleeve at ``sleeve`` of shoulder → wrist along x, trousers
    at ``leg`` of hip → ankle along y, the waist at spine1, neckline NECK_DROP under the neck.
    """
    name = {n: i for i, n in enumerate(C.SMPL_JOINT_NAMES)}
    J = lambda n: joints[name[n]]  # noqa: E731
    x, y = np.abs(verts[:, 0]), verts[:, 1]
    torso, arm, leg = (np.isin(parts, [name[n] for n in s]) for s in (_TORSO, _ARM, _LEG))
    sh, wr = abs(J("left_shoulder")[0]), abs(J("left_wrist")[0])
    hip, ankle = J("left_hip")[1], J("left_ankle")[1]
    neck, waist = J("neck")[1] - NECK_DROP, J("spine1")[1]
    shoe_top = ankle + SHOE_TOP
    leg_cut = max(hip - g["leg"] * (hip - ankle), shoe_top)
    top = np.where(torso, _step(neck - y), 0.0) + np.where(
        arm, _step(sh + g["sleeve"] * (wr - sh) - x), 0.0)
    bottom = np.where(torso, _step(waist - y), 0.0) + np.where(leg, _step(y - leg_cut), 0.0)
    shoes = np.where(leg, _step(shoe_top - y), 0.0)
    down = np.clip((hip - y) / (hip - ankle), 0.0, 1.0)
    layers = []
    for k, mask in enumerate((top, bottom)):
        waves = np.sin(verts @ g["fold_k"][k].T + g["fold_phase"][k]).mean(1)
        fold = 1.0 + FOLD_AMPLITUDE[bool(g["loose"][k])] * waves * np.sqrt(NUM_FOLD_WAVES)
        thick = g["thickness"][k] * fold + (g["flare"] * down if k == 1 else 0.0)
        layers.append(mask * thick)
    off = np.maximum(np.maximum(layers[0], layers[1]), shoes * g["shoes"])
    for _ in range(SMOOTH_ITERS):
        off = avg @ off
    return np.clip(off, 0.0, MAX_OFFSET)


def geodesic_nearest(verts: np.ndarray, faces: np.ndarray, sources: np.ndarray) -> np.ndarray:
    """[V] index into ``sources`` of the source vertex nearest to each vertex along the mesh's
    edges (multi-source Dijkstra); vertices on a part of the mesh no source reaches take the
    Euclidean nearest."""
    from scipy import sparse
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    e = np.unique(np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    length = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
    V = verts.shape[0]
    graph = sparse.coo_matrix((length, (e[:, 0], e[:, 1])), shape=(V, V)).tocsr()
    dist, _, origin = dijkstra(graph, directed=False, indices=sources, min_only=True,
                               return_predecessors=True)
    lost = ~np.isfinite(dist)
    origin[lost] = sources[cKDTree(verts[sources]).query(verts[lost])[1]]
    return np.searchsorted(sources, origin)  # sources are sorted (template vertex order)


def landmarks(verts: np.ndarray, parts: np.ndarray) -> np.ndarray:
    """Nose and head-top vertex sets of one body [2, K] (−1 padded), by ``eval_joint_maps``."""
    _, Wv = eval_joint_maps(verts, parts)
    rows = [C.H36M_JOINT_NAMES.index(n) for n in ("nose", "head_top")]
    return [np.flatnonzero(Wv[r]) for r in rows]


def fit_betas(rest_verts: np.ndarray, rest_joints: np.ndarray,
              anchor: np.ndarray) -> dict[str, np.ndarray]:
    """The template's β (FIT_BETAS) of each body: the closed-form least-squares fit (with a
    free translation) of the template's rest mesh to the body's rest vertices that are template
    vertices (``shape_fit.project_betas``; both at the T-pose), and its residuals."""
    from .shape_fit import project_betas
    from .template import load_template

    template = load_template(num_betas=FIT_BETAS).double()
    verts = torch.as_tensor(rest_verts[:, anchor], dtype=torch.float64)
    index = torch.arange(anchor.shape[0])
    betas = project_betas(template, verts, index, FIT_BETAS)
    with torch.no_grad():
        out = template(betas=betas)
    shift = (verts - out.vertices).mean(1, keepdim=True)  # the least-squares translation
    joint_err = (out.joints + shift - torch.as_tensor(rest_joints)).norm(dim=-1)
    vert_err = (out.vertices + shift - verts).norm(dim=-1)
    mm = lambda t: np.round(1000 * t.numpy(), 2)  # noqa: E731
    return dict(betas=np.round(betas.numpy(), 4), joint_mean=mm(joint_err.mean(1)),
                joint_max=mm(joint_err.amax(1)), surface_mean=mm(vert_err.mean(1)))


def build_split(model, split: str, neutral: dict) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays and metadata of one population split. neutral: the shared topology arrays."""
    rng = np.random.default_rng([SEED, SPLIT_STREAM[split]])
    n = NUM_BODIES[split]
    pheno = sample_phenotypes(rng, n)
    scales = sample_bone_scales(rng, n)
    garments = sample_garments(rng, n)
    weights, faces, parts = neutral["weights"], neutral["faces"], neutral["parts"]
    verts, heads = anny_rest_shapes(model, pheno)
    joints = smpl_joints(heads, list(model.bone_labels))
    verts, joints = to_tpose(verts, joints, weights)
    avg = neighbour_average(faces, verts.shape[1])
    marks = []
    for b in range(n):
        verts[b], joints[b] = perturb_bones(verts[b], joints[b], weights, scales[b])
        g = {k: v[b] for k, v in garments.items()}
        off = garment_offsets(verts[b], joints[b], parts, avg, g)
        verts[b] = verts[b] + off[:, None] * vertex_normals(verts[b], faces)
    mean = verts.mean(0).astype(np.float32)
    q = np.round((verts - mean) / OFFSET_STEP)
    if np.abs(q).max() >= np.iinfo(np.int16).max:
        raise ValueError("a body is too far from the mean for int16 offsets")
    q = q.astype(np.int16)
    rest = mean + q.astype(np.float64) * OFFSET_STEP  # what the loader reconstructs (float64)
    joints = joints.astype(np.float32)
    for b in range(n):
        marks.append(landmarks(rest[b], parts))
    K = max(len(s) for m in marks for s in m)
    mark_idx = np.full((n, 2, K), -1, np.int16)
    for b, m in enumerate(marks):
        for k, s in enumerate(m):
            mark_idx[b, k, :len(s)] = s
    fit = fit_betas(rest, joints.astype(np.float64), neutral["anchor"])
    arrays = dict(
        mean_vertices=mean, vertex_offsets=q, rest_joints=joints,
        landmark_vertices=mark_idx, betas_fit=fit["betas"].astype(np.float32),
        fit_joint_error_mm=fit["joint_mean"].astype(np.float32),
        fit_joint_max_error_mm=fit["joint_max"].astype(np.float32),
        fit_surface_error_mm=fit["surface_mean"].astype(np.float32),
        phenotypes=np.stack([pheno[k] for k in PHENOTYPES], 1).astype(np.float32),
        bone_scale=scales.astype(np.float32),
        garment_sleeve=garments["sleeve"].astype(np.float32),
        garment_leg=garments["leg"].astype(np.float32),
        garment_thickness=garments["thickness"].astype(np.float32),
        garment_loose=garments["loose"], garment_skirt=garments["skirt"])
    heights = rest[..., 1].max(1) - rest[..., 1].min(1)
    meta = {"split": split, "num_bodies": n, "seed": [SEED, SPLIT_STREAM[split]],
            "height_m": {"min": round(float(heights.min()), 4),
                         "max": round(float(heights.max()), 4)},
            "rest_fit": {"num_betas": FIT_BETAS,
                         "joint_error_mm_mean": round(float(fit["joint_mean"].mean()), 2),
                         "joint_error_mm_max": round(float(fit["joint_max"].max()), 2),
                         "surface_error_mm_mean": round(float(fit["surface_mean"].mean()), 2)}}
    return arrays, meta


def shared_topology(model) -> dict[str, np.ndarray]:
    """Faces, grouped weights, parts, template_vertex and the template anchors, computed on the
    neutral T-posed Anny mesh, checked against the shipped template."""
    from .template import TEMPLATE_PATH

    weights, _ = collapse_rig(model)
    faces = model.get_triangular_faces().numpy().astype(np.int64)
    pheno = {k: np.array([v]) for k, v in
             dict(NEUTRAL, african=1 / 3, asian=1 / 3, caucasian=1 / 3).items()}
    verts, heads = anny_rest_shapes(model, pheno)
    joints = smpl_joints(heads, list(model.bone_labels))
    verts, _ = to_tpose(verts, joints, weights)
    tpl = np.load(TEMPLATE_PATH)
    anchor = tpl["anny_vertex_index"].astype(np.int64)
    err = np.abs(verts[0, anchor] - tpl["v_template"]).max()
    if err > 1e-5:
        raise ValueError(f"the neutral Anny mesh is {err} m off the shipped template: rebuild "
                         "the template first (python -m nbf.body.build_template)")
    return dict(weights=weights, faces=faces, parts=weights.argmax(1), anchor=anchor,
                verts=verts[0], template_vertex=geodesic_nearest(verts[0], faces, anchor))


def save_npz_reproducible(path: str, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez_compressed`` with a fixed entry date, so equal arrays give equal bytes."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(key + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue(), compresslevel=9)


def build(out_dir: str = ASSET_DIR) -> dict:
    """Build both splits; returns their metadata."""
    import warnings

    import anny

    warnings.filterwarnings("ignore", message="Fallback to lbs skinning")
    model = anny.Anny(rig=ANNY_RIG, topology=ANNY_TOPOLOGY)
    neutral = shared_topology(model)
    os.makedirs(out_dir, exist_ok=True)
    metas = {}
    for split in ASSET_NAMES:
        arrays, meta = build_split(model, split, neutral)
        meta.update({
            "name": f"population_{split}",
            "derived_from": "Anny body model (pip package anny), NOT SMPL; no SMPL data used",
            "asset_license": "Anny/MakeHuman assets: CC0 1.0; anny code: Apache-2.0",
            "command": "python -m nbf.body.build_population",
            "versions": {"anny": anny.__version__, "torch": torch.__version__,
                         "numpy": np.__version__, "python": platform.python_version()},
            "anny_topology": ANNY_TOPOLOGY, "anny_rig": ANNY_RIG,
            "num_vertices": int(neutral["weights"].shape[0]),
            "num_faces": int(neutral["faces"].shape[0]),
            "offset_step_m": OFFSET_STEP, "phenotype_names": list(PHENOTYPES),
            "phenotype_ranges": {"age": AGE, "height": HEIGHT,
                                 "race_dirichlet": RACE_CONCENTRATION},
            "bone_scale": {"shared_std": BONE_SHARED_STD, "side_std": BONE_SIDE_STD,
                           "clip": BONE_CLIP},
            "garments": {"tight_m": TIGHT, "loose_m": LOOSE, "shoes_m": SHOES,
                         "skirt_flare_m": SKIRT_FLARE, "max_offset_m": MAX_OFFSET,
                         "hem_width_m": HEM_WIDTH, "smooth_iterations": SMOOTH_ITERS},
            "template_vertex": "nearest template vertex along the edges of the neutral "
                               "T-posed Anny mesh (multi-source Dijkstra)",
            "rest_pose": "T-pose (arms along +-x)",
            "axes": "SMPL: y up, facing +z, subject's left at +x, metres"})
        h36m_wj, _ = eval_joint_maps(neutral["verts"], neutral["parts"])
        arrays.update(
            faces=neutral["faces"].astype(np.int32), weights=neutral["weights"].astype(np.float32),
            template_vertex=neutral["template_vertex"].astype(np.int16),
            template_anchor=neutral["anchor"].astype(np.int16),
            h36m_joint_weights=h36m_wj.astype(np.float32),
            kintree_table=np.stack([np.array(C.SMPL_PARENTS), np.arange(C.NUM_JOINTS)]),
            metadata_json=np.array(json.dumps(meta, sort_keys=True)))
        save_npz_reproducible(os.path.join(out_dir, ASSET_NAMES[split]), arrays)
        metas[split] = meta
    return metas


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out-dir", default=ASSET_DIR, help="output folder (default: the assets)")
    args = p.parse_args(argv)
    metas = build(args.out_dir)
    json.dump({s: {k: m[k] for k in ("num_bodies", "height_m", "rest_fit")}
               for s, m in metas.items()}, sys.stdout, indent=1)
    print(f"\nwrote {', '.join(ASSET_NAMES.values())} in {args.out_dir}")


if __name__ == "__main__":
    main()
