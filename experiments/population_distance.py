"""How far the template is from the shipped populations: fit and measure.

    python experiments/population_distance.py [--device cpu] [--train-bodies 6] [--poses 2]

For every test body and the first ``--train-bodies`` train bodies, at the rest pose and at
``--poses`` random poses (the synthetic engine's pose sampler, seeded): the template's β (10 and
16 components), pose and translation are fitted (``nbf.body.shape_fit.fit_shape``, L-BFGS, pose
started at the truth) to the body's 24 ground-truth joints and to its vertices that are template
vertices (exact correspondences: the template is a vertex subset of the same Anny mesh). Then
joint error (24 joints, mm), surface error at those correspondences (mm), and the symmetric
chamfer distance between the two posed surfaces (mm; mean of both directions, vertex to the
nearest of dense barycentric samples of the other mesh's faces). A control row fits the template
to itself (bodies of the template with 16 random β): what an exactly reachable body gives.
Writes JSON (machine, torch version, git commit, per-body numbers and summaries) to --out.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from nbf.body import load_template
from nbf.body.population import load_population
from nbf.body.shape_fit import fit_shape, project_betas
from nbf.data.pose_sampler import PoseSampler

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "population_distance.json"
SEED = 0
SAMPLE_GRID = 4  # barycentric samples per face edge for the chamfer distance
FIT_STRIDE = 3  # fit to every 3rd correspondence (errors are reported over all)


def _bary_grid(n: int) -> np.ndarray:
    """[K, 3] barycentric points of a triangle on an n-step grid (corners included)."""
    return np.array([(i / n, j / n, 1 - (i + j) / n) for i in range(n + 1)
                     for j in range(n + 1 - i)])


def _surface_samples(verts: np.ndarray, faces: np.ndarray, grid: np.ndarray) -> np.ndarray:
    return np.einsum("kc,fcd->fkd", grid, verts[faces]).reshape(-1, 3)


def chamfer_mm(va: np.ndarray, fa: np.ndarray, vb: np.ndarray, fb: np.ndarray) -> float:
    """Symmetric chamfer (mm): mean over both directions of the mean distance of one mesh's
    vertices to the other's dense surface samples."""
    from scipy.spatial import cKDTree

    grid = _bary_grid(SAMPLE_GRID)
    da = cKDTree(_surface_samples(vb, fb, grid)).query(va)[0].mean()
    db = cKDTree(_surface_samples(va, fa, grid)).query(vb)[0].mean()
    return float(500.0 * (da + db))


def random_poses(n: int, seed: int) -> torch.Tensor:
    """[n, 72] axis-angle: zero root, body joints from the engine's pose sampler."""
    sampler = PoseSampler()
    rng = np.random.default_rng(seed)
    body = np.stack([sampler.sample(rng)[1] for _ in range(n)])
    return torch.from_numpy(np.concatenate([np.zeros((n, 3), np.float32), body], 1))


def measure(template, target_joints, target_verts, target_faces, anchor, pose, num_betas,
            rest_verts, **fit_args):
    """Per-body metrics of one fit. target_* of B bodies (posed), anchor [4816] their vertex of
    each template vertex, pose [B, 72] the truth and rest_verts [B, V, 3] the rest bodies (the
    fit starts at the true pose and at the closed-form β of the rest body)."""
    index = torch.arange(anchor.shape[0], device=anchor.device)
    init = project_betas(template, rest_verts[:, anchor], index, num_betas)
    fit = fit_shape(template, target_joints, target_verts[:, anchor], index, num_betas,
                    init_pose=pose, init_betas=init, fit_stride=FIT_STRIDE, **fit_args)
    faces_t = template.faces.cpu().numpy()
    rows = []
    for b in range(target_joints.shape[0]):
        je = 1000 * fit.joint_error[b].cpu().numpy()
        rows.append({"joint_mean_mm": float(je.mean()), "joint_max_mm": float(je.max()),
                     "surface_mean_mm": float(1000 * fit.vertex_error[b].mean()),
                     "chamfer_mm": chamfer_mm(target_verts[b].cpu().numpy(), target_faces,
                                              fit.vertices[b].cpu().numpy(), faces_t)})
    return rows


def summarize(rows: list[dict]) -> dict:
    out = {}
    for k in rows[0]:
        v = np.array([r[k] for r in rows])
        out[k] = {"mean": round(float(v.mean()), 2), "max": round(float(v.max()), 2)}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--train-bodies", type=int, default=6)
    p.add_argument("--poses", type=int, default=2, help="random poses besides the rest pose")
    p.add_argument("--betas", type=int, nargs="+", default=[10, 16], help="components fitted")
    p.add_argument("--steps", type=int, default=None, help="L-BFGS iterations (default: fit_shape's)")
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args()
    dev = torch.device(args.device)
    steps = {} if args.steps is None else {"steps": args.steps}
    t0 = time.time()
    template = load_template(num_betas=16).to(dev)
    results = {}
    for name, count in (("test", None), ("train", args.train_bodies)):
        pop = load_population(name).to(dev)
        idx = torch.arange(pop.num_bodies if count is None else min(count, pop.num_bodies),
                           device=dev)
        faces = pop.faces.cpu().numpy()
        for k in range(args.poses + 1):
            pose = (torch.zeros(idx.shape[0], 72) if k == 0
                    else random_poses(idx.shape[0], SEED + 1000 * k)).to(dev)
            with torch.no_grad():
                out = pop(idx, pose[:, :3], pose[:, 3:])
            for nb in args.betas:
                rows = measure(template, out.joints, out.vertices, faces, pop.template_anchor,
                               pose, nb, pop.rest_vertices[idx], **steps)
                key = f"{name}/{'rest' if k == 0 else f'pose{k}'}/betas{nb}"
                results[key] = {"summary": summarize(rows), "bodies": rows}
                print(f"{key:24s} " + "  ".join(f"{m} {s['mean']:6.2f} (max {s['max']:6.2f})"
                                                for m, s in results[key]["summary"].items()))
    # control: the template fitted to bodies of its own 16-component shape space
    g = torch.Generator().manual_seed(SEED)
    betas = torch.randn(8, 16, generator=g).clamp(-2.5, 2.5).to(dev)
    pose = random_poses(8, SEED + 7).to(dev)
    with torch.no_grad():
        own = template(betas=betas, global_orient=pose[:, :3], body_pose=pose[:, 3:])
    anchor = torch.arange(template.num_vertices, device=dev)
    for nb in args.betas:
        rows = measure(template, own.joints, own.vertices, template.faces.cpu().numpy(),
                       anchor, pose, nb, own.v_shaped, **steps)
        key = f"template_self/pose/betas{nb}"
        results[key] = {"summary": summarize(rows), "bodies": rows}
        print(f"{key:24s} " + "  ".join(f"{m} {s['mean']:6.2f} (max {s['max']:6.2f})"
                                        for m, s in results[key]["summary"].items()))
    report = {"benchmark": "population_distance", "device": str(dev),
              "device_name": (_meta.device_name(dev) if dev.type == "cuda"
                              else _meta.cpu_model()),
              "torch": torch.__version__, "python": platform.python_version(),
              "git_commit": _meta.git_commit(), "seconds": round(time.time() - t0, 1),
              "poses": "rest (T-pose) and random poses of nbf.data.PoseSampler (zero root)",
              "fit": "L-BFGS on beta, pose (axis-angle), translation; pose starts at the truth, "
                     "beta at the least-squares projection of the rest body; fitted to every "
                     f"{FIT_STRIDE}rd correspondence, errors over all",
              "steps": args.steps, "train_bodies": args.train_bodies,
              "results": results}
    _meta.write_json(args.out, report, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
