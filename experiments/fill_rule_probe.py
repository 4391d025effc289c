"""What tells a painted view worth taking (AdvOcc) from one that is not (clean)? Per crop of the
report's crops (as ``fill_view_probe.py``; regressions and losses only, no fits) and per square
v of ``NBFPipeline.fill_view``'s grid: the margin L(reg | F_v) − L(reg_v | F_v), the crop's
loss L(reg | F), L(reg | F_v), the view's own loss L(reg_v | F_v), the view's regression on the
crop's features L(reg_v | F), how much of the crop regression's projected vertices and joints
the square covers (and of the view regression's), the regression's change between crop and view
(root-relative joints, mm, no truth), the view's MPJPE and, for AdvOcc, how much of the true
patch the square covers. Per crop: the crop regression's distance to its mirrored regression
and, for the view of largest margin, the view's to its own mirrored regression. Writes an npz
for ``fill_rule_stats.py``.

    PYTHONPATH=python:. python experiments/fill_rule_probe.py --num 64 \\
        --cache /tmp/cpuab/crops128.pt --out /tmp/fill_rule_probe_0_63.npz
    PYTHONPATH=python:. python experiments/fill_rule_probe.py --num 128 --skip 64 \\
        --cache /tmp/cpuab/crops128.pt --out /tmp/fill_rule_probe_64_127.npz
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from nbf.camera import feature_map_intrinsics
from nbf.eval.advocc import advocc_grid, patch_masks
from nbf.eval.runner import _quick_mpjpe
from nbf.fit import FitConfig
from nbf.fit.pipeline import FILL_GRID, FILL_SIDE, NBFPipeline
from nbf.model.unet import OUTPUT_STRIDE

sys.path.insert(0, str(Path(__file__).resolve().parent))
from advocc_fit_probe import load_crops  # noqa: E402


def pose(r):
    return r.global_orient, r.body_pose, r.betas, r.transl


def rooted(j):
    return j - j.mean(1, keepdim=True)


def joint_distance(a, b):
    """Mean distance of root-relative (centroid) joints [B, J, 3] (mm)."""
    return (rooted(a) - rooted(b)).norm(dim=-1).mean(1) * 1000


def inside(points, K, y, x, side):
    """Fraction of camera-frame points [B, N, 3] whose projection with crop cameras K [B, 4]
    falls in the square [x, x + side) × [y, y + side)."""
    u = K[:, None, 0] * points[..., 0] / points[..., 2] + K[:, None, 2]
    v = K[:, None, 1] * points[..., 1] / points[..., 2] + K[:, None, 3]
    return ((u >= x) & (u < x + side) & (v >= y) & (v < y + side)).float().mean(1)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num", type=int, default=128)
    p.add_argument("--skip", type=int, default=0, help="leave out the first SKIP of the --num")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--cache", type=Path)
    p.add_argument("--from-eval", type=Path, default=Path("bench/results/eval"))
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    pipe = NBFPipeline.from_pretrained(None, "cpu", FitConfig(cuda_graph=False))
    f, bm = pipe.fitter, pipe.body_model
    crops = load_crops(pipe, a.num, a.cache, a.from_eval)
    samples = np.load(a.from_eval / "samples.npz")
    out = {}
    for s in ("clean", "advocc80"):
        im_all, K_all, gt_all, idx, *_ = (x[a.skip:] for x in crops[s])
        S = im_all.shape[-1]
        side = round(FILL_SIDE * S)
        corners = torch.linspace(0, S - side, FILL_GRID).round().long().tolist()
        squares = [(y, x) for y in corners for x in corners]
        if s != "clean":
            row = {int(i): r for r, i in enumerate(samples[f"{s}/index"])}
            corner = torch.as_tensor(samples[f"{s}/corner"][[row[int(i)] for i in idx]])
            true_mask = patch_masks(corner, advocc_grid(s, S)[1], S, S)
        cols = {}
        for i in range(0, im_all.shape[0], a.batch):
            sl = slice(i, i + a.batch)
            im, K, gt = im_all[sl], K_all[sl], gt_all[sl]
            Kf = feature_map_intrinsics(K, stride=OUTPUT_STRIDE)
            rec = {}
            with torch.no_grad():
                reg, F = pipe.regress(im, K)
                verts = bm(betas=reg.betas, global_orient=reg.global_orient[:, None],
                           body_pose=reg.body_pose, transl=reg.transl).vertices
                m = pipe.mirrored_regression(im, K)
                rec["init_mpjpe"] = _quick_mpjpe(reg.joints_lsp, gt)
                rec["crop_loss"] = f.start_loss(F, Kf, *pose(reg))
                rec["crop_mirror_mm"] = joint_distance(reg.joints_lsp, m.joints_lsp)
                rec["mirror_mpjpe"] = _quick_mpjpe(m.joints_lsp, gt)
                per = {k: [] for k in ("reg_Fv", "own_Fv", "regv_F", "cover_verts",
                                       "cover_joints", "cover_verts_v", "change_mm",
                                       "view_mpjpe", "patch_cover", "regv_mirror_Fv")}
                regs = []
                for y, x in squares:
                    painted = im.clone()
                    painted[:, :, y:y + side, x:x + side] = 0.0
                    r, Fv = pipe.regress(painted, K)
                    regs.append((painted, r, Fv))
                    vv = bm(betas=r.betas, global_orient=r.global_orient[:, None],
                            body_pose=r.body_pose, transl=r.transl).vertices
                    per["reg_Fv"].append(f.start_loss(Fv, Kf, *pose(reg)))
                    per["own_Fv"].append(f.start_loss(Fv, Kf, *pose(r)))
                    per["regv_F"].append(f.start_loss(F, Kf, *pose(r)))
                    per["regv_mirror_Fv"].append(f.start_loss(Fv, Kf, *pose(m)))
                    per["cover_verts"].append(inside(verts, K, y, x, side))
                    per["cover_joints"].append(inside(reg.joints_lsp, K, y, x, side))
                    per["cover_verts_v"].append(inside(vv, K, y, x, side))
                    per["change_mm"].append(joint_distance(reg.joints_lsp, r.joints_lsp))
                    per["view_mpjpe"].append(_quick_mpjpe(r.joints_lsp, gt))
                    if s != "clean":
                        per["patch_cover"].append(
                            true_mask[sl, y:y + side, x:x + side].flatten(1).float().sum(1)
                            / true_mask[sl].flatten(1).float().sum(1))
                for k, v in per.items():
                    if v:
                        rec[k] = torch.stack(v, 1)  # B x views
                margin = rec["reg_Fv"] - rec["own_Fv"]
                top = margin.argmax(1)
                # the top view's mirrored regression against its own regression
                painted = torch.stack([regs[int(t)][0][b] for b, t in enumerate(top)])
                rt = [regs[int(t)][1] for t in top]
                jt = torch.stack([r.joints_lsp[b] for b, r in enumerate(rt)])
                mt = pipe.mirrored_regression(painted, K)
                rec["top_view_mirror_mm"] = joint_distance(jt, mt.joints_lsp)
                rec["top_view_mirror_mpjpe"] = _quick_mpjpe(mt.joints_lsp, gt)
                Fv_top = torch.stack([regs[int(t)][2][b] for b, t in enumerate(top)])
                rec["top_view_mirror_own_Fv"] = f.start_loss(Fv_top, Kf, *pose(mt))
            for k, v in rec.items():
                cols.setdefault(k, []).append(v.numpy())
            print(s, i, flush=True)
        for k, v in cols.items():
            out[f"{s}/{k}"] = np.concatenate(v)
        out[f"{s}/index"] = idx.numpy()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(a.out, **out)


if __name__ == "__main__":
    main()
