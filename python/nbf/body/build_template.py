"""Build the shipped template ``assets/nbf_template.npz`` from the ``anny`` package.

Run by developers, never at import (runtime does not need anny)::

    pip install --no-deps anny==0.6.2 roma safetensors pillow fast-simplification==0.2.0
    python -m nbf.body.build_template [--out PATH]

What it does, in order (every random draw comes from one seeded generator):

1. Anny's full-body model (MakeHuman mesh, topology ``anny-noeyes-notongue``, rig ``anny``)
   gives, for each sampled adult phenotype, the rest vertices and the heads of its 104 bones.
2. Axes go from Anny's (z up, facing −y) to SMPL's (y up, facing +z, subject's left at +x).
3. Anny's bones are grouped onto SMPL's 24 joints (``ANNY_TO_SMPL``); skinning weights are summed
   per group; each SMPL joint sits at the head of its group's first bone (``SMPL_JOINT_SOURCE``).
4. The arms are posed into SMPL's T-pose (upper arm and forearm along ±x) by LBS with the grouped
   weights, so that the zero pose means what it means for SMPL.
5. The neutral T-posed mesh is decimated mirror-symmetrically (its left half by quadric
   decimation, the right half mirrored) and each kept vertex snapped to an original vertex, so
   the template is an exactly symmetric vertex subset of Anny's mesh (``decimate_symmetric``).
6. shapedirs: PCA of the T-posed rest shapes of the samples about the neutral body, scaled so that
   β has unit second moment over the samples; the explained variance is recorded.
7. J_regressor: per joint, weights summing to one over nearby vertices, fitted by constrained
   ridge least squares to the joints of all samples (``fit_regressor``); the H36M-17 evaluation
   joints are posed kinematic joints plus two landmark vertices (``eval_joint_maps``). Fit
   errors on held-out samples are recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np
import torch

from . import constants as C
from .lbs import forward_kinematics, skin_points
from .regress import fit_joint_regressor
from .rotations import axis_angle_to_matrix

ASSET_NAME = "nbf_template.npz"
DEFAULT_OUT = os.path.join(os.path.dirname(__file__), "assets", ASSET_NAME)
ANNY_TOPOLOGY = "anny-noeyes-notongue"
ANNY_RIG = "anny"
SEED = 0
NUM_SAMPLES = 400          # phenotypes for the PCA and the regressor fit
NUM_HELDOUT = 50           # phenotypes for the recorded regressor error
NUM_COMPONENTS = 16        # stored shape components (forward uses the first 10 by default)
TARGET_VERTICES = 5000     # decimation target, about SMPL's density (6890)
REGRESSOR_CANDIDATES = 600  # nearby vertices each joint's regressor may use
MID_PLANE_TOL = 1e-6       # m: Anny's mid-plane vertices have x = 0 exactly
SEAM_WIDTH = 0.01          # m: half-mesh boundary vertices this close to x = 0 join the seam
LANDMARK_PATCH = 0.005      # m: nose / head-top landmarks average the vertices this close
RIDGE_PER_SAMPLE = 5e-6     # ridge weight (m²) per sample; held-out error ~1 mm, Σ|w| ~ 15
ADULT_AGE = (0.55, 0.95)   # Anny's age scale: 1/3 child, 2/3 young adult (25 y), 1 old (90 y)
# Anny's height slider spans about 1.2 m to 2.4 m; this range gives about 1.45 m to 2.05 m adults
ADULT_HEIGHT = (0.1, 0.6)
NEUTRAL = dict(gender=0.5, age=2.0 / 3.0, muscle=0.5, weight=0.5, height=0.35, proportions=0.5)

# Anny (z up, facing −y) → SMPL (y up, facing +z): a rotation of −90° about x.
ANNY_TO_SMPL_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

# Anny bone-name stem → SMPL joint for the (left, right) side; side-less bones use the left value.
ANNY_TO_SMPL = {
    "root": (0, 0), "pelvis": (0, 0), "spine05": (0, 0),
    "spine04": (3, 3), "spine03": (3, 3), "spine02": (6, 6), "spine01": (9, 9),
    "upperleg": (1, 2), "lowerleg": (4, 5), "foot": (7, 8), "toe": (10, 11),
    "neck": (12, 12), "head": (15, 15), "eye": (15, 15),
    "clavicle": (13, 14), "shoulder": (13, 14), "upperarm": (16, 17), "lowerarm": (18, 19),
    "wrist": (20, 21), "metacarpal": (20, 21), "finger": (22, 23),
}

# Where each SMPL joint sits: the mean of these Anny bone heads ("{s}" is L or R).
SMPL_JOINT_SOURCE = {
    0: ["root"], 1: ["upperleg01.L"], 2: ["upperleg01.R"], 3: ["spine04"],
    4: ["lowerleg01.L"], 5: ["lowerleg01.R"], 6: ["spine02"], 7: ["foot.L"], 8: ["foot.R"],
    9: ["spine01"], 10: [f"toe{i}-1.L" for i in range(1, 6)],
    11: [f"toe{i}-1.R" for i in range(1, 6)], 12: ["neck01"], 13: ["clavicle.L"],
    14: ["clavicle.R"], 15: ["head"], 16: ["upperarm01.L"], 17: ["upperarm01.R"],
    18: ["lowerarm01.L"], 19: ["lowerarm01.R"], 20: ["wrist.L"], 21: ["wrist.R"],
    22: [f"finger{i}-1.L" for i in range(2, 6)], 23: [f"finger{i}-1.R" for i in range(2, 6)],
}


def smpl_group(label: str) -> int:
    """SMPL joint that an Anny bone's skinning is merged into."""
    side = label[-1] if label[-2:] in (".L", ".R") else "L"
    stem = label[:-2] if label[-2:] in (".L", ".R") else label
    for key in sorted(ANNY_TO_SMPL, key=len, reverse=True):  # longest stem first
        if stem.startswith(key):
            left, right = ANNY_TO_SMPL[key]
            return left if side == "L" else right
    raise ValueError(f"Anny bone {label!r} has no SMPL group")


def sample_phenotypes(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Adult phenotypes: uniform sliders, age in ADULT_AGE, height in ADULT_HEIGHT, race
    mixture from Dirichlet(1, 1, 1)."""
    race = rng.dirichlet(np.ones(3), size=n)
    return dict(gender=rng.uniform(0, 1, n), age=rng.uniform(*ADULT_AGE, n),
                muscle=rng.uniform(0, 1, n), weight=rng.uniform(0, 1, n),
                height=rng.uniform(*ADULT_HEIGHT, n), proportions=rng.uniform(0, 1, n),
                african=race[:, 0], asian=race[:, 1], caucasian=race[:, 2])


def anny_rest_shapes(model, phenotypes: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Rest vertices [S, V, 3] and bone heads [S, 104, 3] in SMPL axes (float64)."""
    kw = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in phenotypes.items()}
    with torch.no_grad():
        coeffs = model.get_phenotype_blendshape_coefficients(**kw)
        rest = model.get_rest_model(coeffs.to(model.template_vertices.dtype))
    axes = ANNY_TO_SMPL_AXES.T
    return (rest["rest_vertices"].double().numpy() @ axes,
            rest["rest_bone_heads"].double().numpy() @ axes)


def collapse_rig(model) -> tuple[np.ndarray, np.ndarray]:
    """Grouped skinning weights [V, 24] and the bone → SMPL joint map [104]."""
    labels = list(model.bone_labels)
    group = np.array([smpl_group(b) for b in labels])
    dense = model.dense_vertex_bone_weights.double().numpy()  # V x 104
    weights = np.zeros((dense.shape[0], C.NUM_JOINTS))
    np.add.at(weights.T, group, dense.T)
    weights /= weights.sum(1, keepdims=True)
    return weights, group


def smpl_joints(heads: np.ndarray, labels: list[str]) -> np.ndarray:
    """[S, 104, 3] Anny bone heads → [S, 24, 3] SMPL joints."""
    idx = {b: i for i, b in enumerate(labels)}
    return np.stack([heads[:, [idx[b] for b in SMPL_JOINT_SOURCE[j]]].mean(1)
                     for j in range(C.NUM_JOINTS)], axis=1)


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Axis-angle of the smallest rotation taking direction a [S, 3] onto b [S, 3]."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.arctan2(s, (a * b).sum(-1, keepdims=True))
    return axis / np.maximum(s, 1e-12) * angle


def to_tpose(verts: np.ndarray, joints: np.ndarray, weights: np.ndarray):
    """Pose the arms horizontal: shoulder then elbow rotations aligning the upper arm and the
    forearm with ±x. verts [S, V, 3], joints [S, 24, 3] → T-posed verts and joints."""
    S = verts.shape[0]
    aa = np.zeros((S, C.NUM_JOINTS, 3))
    for shoulder, elbow, wrist, sign in ((16, 18, 20, 1.0), (17, 19, 21, -1.0)):
        target = np.tile([sign, 0.0, 0.0], (S, 1))
        aa[:, shoulder] = _align(joints[:, elbow] - joints[:, shoulder], target)
        R = axis_angle_to_matrix(torch.as_tensor(aa[:, shoulder])).numpy()
        forearm = np.einsum("sij,sj->si", R, joints[:, wrist] - joints[:, elbow])
        # the elbow's local rotation acts in the shoulder-rotated frame: conjugate back
        aa[:, elbow] = np.einsum("sji,sj->si", R, _align(forearm, target))
    rot = axis_angle_to_matrix(torch.as_tensor(aa))
    j = torch.as_tensor(joints)
    posed_j, T = forward_kinematics(rot, j, C.SMPL_PARENTS)
    v = skin_points(torch.as_tensor(verts), torch.as_tensor(weights), T)
    return v.numpy(), posed_j.numpy()


def _drop_degenerate(tris: np.ndarray) -> np.ndarray:
    ok = (tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])
    return np.unique(tris[ok], axis=0)


def _boundary_vertices(tris: np.ndarray) -> np.ndarray:
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(e, axis=0, return_counts=True)
    return np.unique(uniq[count == 1])


def decimate_symmetric(verts: np.ndarray, faces: np.ndarray,
                       target: int) -> tuple[np.ndarray, np.ndarray]:
    """Mirror-symmetric decimation of a mirror-symmetric mesh (Anny's is, exactly, with a loop
    of vertices on x = 0 and no face across it).

    The left half is decimated (quadric, fast-simplification), every new vertex snapped to its
    nearest original left/mid-plane vertex and the seam vertices (half-mesh boundary within
    SEAM_WIDTH of x = 0) to their nearest mid-plane vertex; the right half is the mirror image.
    → kept original vertex indices [V'] (sorted) and faces [F', 3] indexing into them.
    """
    import fast_simplification
    from scipy.spatial import cKDTree

    x = verts[:, 0]
    mid = np.abs(x) <= MID_PLANE_TOL
    half = (x > MID_PLANE_TOL) | mid
    mirror = cKDTree(verts).query(verts * np.array([-1.0, 1.0, 1.0]))[1]
    if not np.array_equal(mirror[mirror], np.arange(verts.shape[0])):
        raise ValueError("the mesh is not mirror-symmetric about x = 0")
    half_faces = faces[half[faces].all(1)]
    used = np.unique(half_faces)
    local = np.searchsorted(used, half_faces)
    reduction = 1.0 - 0.5 * target / used.shape[0]
    pts, tris = fast_simplification.simplify(verts[used].astype(np.float32),
                                             local.astype(np.int32), target_reduction=reduction)
    tris = used[cKDTree(verts[used]).query(pts)[1]][tris]  # original vertex indices
    seam = _boundary_vertices(tris)
    seam = seam[np.abs(x[seam]) < SEAM_WIDTH]
    mids = np.flatnonzero(mid)
    snap = np.arange(verts.shape[0])
    snap[seam] = mids[cKDTree(verts[mids]).query(verts[seam])[1]]
    tris = _drop_degenerate(snap[tris])
    mirrored = mirror[tris][:, [0, 2, 1]]  # a reflection flips winding: swap two corners back
    tris = _drop_degenerate(np.concatenate([tris, mirrored]))
    keep = np.unique(tris)
    return keep, np.searchsorted(keep, tris)


def shape_pca(shapes: np.ndarray, neutral: np.ndarray, k: int):
    """PCA about the neutral body. shapes [S, V, 3] → shapedirs [V, 3, k], explained fraction
    of the second moment per component [k]; β = 1 is one RMS unit of that component."""
    S = shapes.shape[0]
    D = (shapes - neutral[None]).reshape(S, -1)
    _, sing, vt = np.linalg.svd(D, full_matrices=False)
    scale = sing[:k] / np.sqrt(S)
    dirs = (vt[:k] * scale[:, None]).reshape(k, -1, 3).transpose(1, 2, 0)
    return dirs, (sing**2 / (sing**2).sum())[:k]


def fit_regressor(verts: np.ndarray, joints: np.ndarray, neutral_verts: np.ndarray,
                  neutral_joints: np.ndarray) -> np.ndarray:
    """J_regressor [24, V] by ``regress.fit_joint_regressor`` (constrained ridge, signed).

    Signed weights are needed: a non-negative (convex) NNLS fit of Anny's joints missed the
    knees by 18 mm on average and 45 mm at worst, the signed one by about 1 mm. The regressor
    is applied to shaped REST vertices only (the pose never sees it), so the sign does no harm.
    verts [S, V, 3], joints [S, 24, 3], neutral_verts [V, 3], neutral_joints [24, 3].
    """
    return fit_joint_regressor(verts, joints, neutral_verts, neutral_joints,
                               REGRESSOR_CANDIDATES, RIDGE_PER_SAMPLE)


def eval_joint_maps(verts: np.ndarray, parts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """H36M-17 joints as h36m = Wj @ joints24 + Wv @ vertices of the POSED body.

    Kinematic joints are exact under pose (a vertex regressor is not); two landmarks come from
    the neutral mesh verts [V, 3]: nose = mean of the head vertices within LANDMARK_PATCH of the
    most forward (+z) one, head_top = the same about the highest one. spine = midpoint of
    pelvis and neck; thorax = SMPL neck.
    → Wj [17, 24], Wv [17, V].
    """
    V = verts.shape[0]
    head = np.flatnonzero(parts == C.SMPL_JOINT_NAMES.index("head"))
    from_joint = {
        "pelvis": {0: 1.0}, "right_hip": {2: 1.0}, "right_knee": {5: 1.0},
        "right_ankle": {8: 1.0}, "left_hip": {1: 1.0}, "left_knee": {4: 1.0},
        "left_ankle": {7: 1.0}, "spine": {0: 0.5, 12: 0.5}, "thorax": {12: 1.0},
        "left_shoulder": {16: 1.0}, "left_elbow": {18: 1.0}, "left_wrist": {20: 1.0},
        "right_shoulder": {17: 1.0}, "right_elbow": {19: 1.0}, "right_wrist": {21: 1.0},
    }
    # mean of a small patch rather than one vertex: the decimation is not mirror-symmetric
    nose = head[verts[head, 2] > verts[head, 2].max() - LANDMARK_PATCH]
    top = head[verts[head, 1] > verts[head, 1].max() - LANDMARK_PATCH]
    from_vertex = {"nose": nose, "head_top": top}
    Wj = np.zeros((len(C.H36M_JOINT_NAMES), C.NUM_JOINTS))
    Wv = np.zeros((len(C.H36M_JOINT_NAMES), V))
    for i, name in enumerate(C.H36M_JOINT_NAMES):
        if name in from_vertex:
            Wv[i, from_vertex[name]] = 1.0 / len(from_vertex[name])
        else:
            for j, w in from_joint[name].items():
                Wj[i, j] = w
    return Wj, Wv


def build(out_path: str = DEFAULT_OUT) -> dict:
    """Run the whole conversion and write the .npz; returns the recorded metadata."""
    import warnings

    import anny

    t0 = time.time()
    warnings.filterwarnings("ignore", message="Fallback to lbs skinning")
    model = anny.Anny(rig=ANNY_RIG, topology=ANNY_TOPOLOGY)
    rng = np.random.default_rng(SEED)
    pheno = sample_phenotypes(rng, NUM_SAMPLES + NUM_HELDOUT)
    for k, v in dict(NEUTRAL, african=1 / 3, asian=1 / 3, caucasian=1 / 3).items():
        pheno[k] = np.concatenate([[v], pheno[k]])  # sample 0 is the neutral body
    verts, heads = anny_rest_shapes(model, pheno)
    weights, group = collapse_rig(model)
    joints = smpl_joints(heads, list(model.bone_labels))
    verts, joints = to_tpose(verts, joints, weights)

    faces_full = model.get_triangular_faces().numpy()
    keep, faces = decimate_symmetric(verts[0], faces_full, TARGET_VERTICES)
    verts, weights = verts[:, keep], weights[keep]
    neutral, train, held = verts[0], verts[1:NUM_SAMPLES + 1], verts[NUM_SAMPLES + 1:]
    shapedirs, explained = shape_pca(train, neutral, NUM_COMPONENTS)
    J_reg = fit_regressor(train, joints[1:NUM_SAMPLES + 1], neutral, joints[0])
    h36m_wj, h36m_wv = eval_joint_maps(neutral, weights.argmax(1))

    held_err = np.linalg.norm(np.einsum("jv,svc->sjc", J_reg, held)
                              - joints[NUM_SAMPLES + 1:], axis=-1)
    # how much shape the PCA keeps: residual of the held-out bodies projected on the basis
    basis = shapedirs.reshape(-1, NUM_COMPONENTS)
    dev = (held - neutral[None]).reshape(held.shape[0], -1)
    resid = dev - (dev @ np.linalg.pinv(basis).T) @ basis.T
    heights = train[..., 1].max(1) - train[..., 1].min(1)
    meta = {
        "name": "nbf_template",
        "derived_from": "Anny body model (pip package anny), NOT SMPL; no SMPL data was used",
        "asset_license": "Anny/MakeHuman assets: CC0 1.0; anny code: Apache-2.0",
        "command": "python -m nbf.body.build_template",
        "versions": {"anny": anny.__version__, "torch": torch.__version__,
                     "numpy": np.__version__, "python": platform.python_version()},
        "anny_topology": ANNY_TOPOLOGY, "anny_rig": ANNY_RIG, "seed": SEED,
        "num_samples": NUM_SAMPLES, "num_heldout": NUM_HELDOUT, "adult_age": ADULT_AGE,
        "neutral_phenotype": NEUTRAL, "rest_pose": "T-pose (arms along +-x)",
        "axes": "SMPL: y up, facing +z, subject's left at +x, metres",
        "num_vertices": int(keep.shape[0]), "num_faces": int(faces.shape[0]),
        "anny_vertex_indices_note": "vertex i is Anny vertex anny_vertex_index[i]",
        "explained_variance": [float(e) for e in explained],
        "explained_variance_10": float(explained[:10].sum()),
        "explained_variance_all": float(explained.sum()),
        "heldout_shape_rms_residual_mm": float(1000 * np.sqrt((resid**2).mean())),
        "regressor": "ridge least squares (lambda %g per sample), rows sum to 1, the %d "
                     "vertices nearest each joint" % (RIDGE_PER_SAMPLE, REGRESSOR_CANDIDATES),
        "regressor_heldout_error_mm": {"mean": float(1000 * held_err.mean()),
                                       "max": float(1000 * held_err.max())},
        "h36m": "kinematic joints (spine = mid pelvis-neck, thorax = neck) and two vertices "
                "(nose: most forward head vertices, head_top: highest head vertices, 5 mm patches)",
        "bone_groups": {b: int(g) for b, g in zip(model.bone_labels, group)},
        "sample_height_m": {"min": float(heights.min()), "max": float(heights.max())},
        "build_seconds": round(time.time() - t0, 1),
    }
    kintree = np.stack([np.array(C.SMPL_PARENTS), np.arange(C.NUM_JOINTS)])
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    np.savez_compressed(
        out_path, v_template=neutral.astype(np.float32), f=faces.astype(np.int32),
        weights=weights.astype(np.float32), shapedirs=shapedirs.astype(np.float32),
        J_regressor=J_reg.astype(np.float32), h36m_joint_weights=h36m_wj.astype(np.float32),
        h36m_vertex_weights=h36m_wv.astype(np.float32),
        kintree_table=kintree.astype(np.int64), joint_names=np.array(C.SMPL_JOINT_NAMES),
        anny_vertex_index=keep.astype(np.int32), metadata_json=np.array(json.dumps(meta)))
    return meta


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=DEFAULT_OUT, help="output .npz (default: the shipped asset)")
    args = p.parse_args(argv)
    meta = build(args.out)
    shown = {k: meta[k] for k in ("num_vertices", "num_faces", "explained_variance_10",
                                  "explained_variance_all", "heldout_shape_rms_residual_mm",
                                  "regressor_heldout_error_mm", "sample_height_m",
                                  "build_seconds")}
    json.dump(shown, sys.stdout, indent=1)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
