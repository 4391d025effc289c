"""Do the mirrored crop's features, where the AdvOcc patch was not chosen against the
network, score the truth better? Per image of a crop cache of
experiments/second_start_probe.py: the likelihood (no priors) of the init, the init's fit,
the mirrored regression and its fit, and the truth on the template, on the crop's feature map
F and, each pose mirrored, on the mirrored crop's map F_m; then on how many images the truth
scores below each, on F, on F_m and on their sum (a two-view objective).

    PYTHONPATH=python:. python experiments/mirror_view_probe.py --cache /tmp/ss_adv.pt \
        --setting advocc80 --out experiments/results/second_start/mirror_view_advocc80_n16_cpu.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from nbf.body.rotations import matrix_to_rot6d
from nbf.camera import feature_map_intrinsics, mirror_pose, mirror_rotations
from nbf.eval.runner import _quick_mpjpe
from nbf.fit import FitConfig
from nbf.fit.pipeline import NBFPipeline
from nbf.model.unet import OUTPUT_STRIDE

NAMES = ("init", "fit", "mirror", "mirror_fit", "truth")


def mirrored(bm, go, bp, be, tr):
    """A pose reflected by diag(−1, 1, 1) about the camera (as NBFPipeline.mirrored_regression
    reflects the mirrored crop's estimate back)."""
    with torch.no_grad():
        root = bm(betas=be, global_orient=go[:, None], body_pose=bp, transl=tr).joints[:, 0]
    flip_x = torch.tensor([-1.0, 1.0, 1.0], dtype=tr.dtype, device=tr.device)
    return mirror_rotations(go), mirror_pose(bp), be, root * flip_x - (root - tr)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", type=Path, required=True)
    p.add_argument("--setting", default="advocc80")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    pipe = NBFPipeline.from_pretrained(None, "cpu", FitConfig(cuda_graph=False))
    f, bm = pipe.fitter, pipe.body_model
    im, K, gt, idx, go, bp, be, tr = torch.load(args.cache, weights_only=False)["crops"][
        args.setting]
    S = im.shape[-1]
    rows = []
    for i in range(0, im.shape[0], args.batch):
        s = slice(i, i + args.batch)
        reg, feats = pipe.regress(im[s], K[s])
        Kf = feature_map_intrinsics(K[s], stride=OUTPUT_STRIDE)
        Km = K[s].clone()
        Km[:, 2] = (S - 1) - K[s][:, 2]
        _, feats_m = pipe.regress(im[s].flip(-1), Km)
        Kfm = feature_map_intrinsics(Km, stride=OUTPUT_STRIDE)
        mir = pipe.mirrored_regression(im[s], K[s])
        fa = f.fit(feats, Kf, reg.global_orient, reg.body_pose, reg.betas, reg.transl)
        fb = f.fit(feats, Kf, mir.global_orient, mir.body_pose, mir.betas, mir.transl)
        maps = [f._inputs(x, k, reg.global_orient, reg.body_pose, reg.betas, reg.transl,
                          None)[:2] + (k,) for x, k in ((feats, Kf), (feats_m, Kfm))]
        poses = dict(init=(reg.global_orient, reg.body_pose, reg.betas, reg.transl),
                     fit=(fa.global_orient, fa.body_pose, fa.betas, fa.transl),
                     mirror=(mir.global_orient, mir.body_pose, mir.betas, mir.transl),
                     mirror_fit=(fb.global_orient, fb.body_pose, fb.betas, fb.transl),
                     truth=(go[s], bp[s], be[s], tr[s]))
        cols = {}
        for name, pose in poses.items():
            with torch.no_grad():
                j = bm(betas=pose[2], global_orient=pose[0][:, None], body_pose=pose[1],
                       transl=pose[3]).joints_lsp
                lks = []
                for (obs, s_bg, k), q in zip(maps, (pose, mirrored(bm, *pose))):
                    _, lk, _ = f.objective(matrix_to_rot6d(q[0]), matrix_to_rot6d(q[1]), q[3],
                                           q[2], obs, s_bg, k)
                    lks.append(lk.loss)
            cols[name] = (_quick_mpjpe(j, gt[s]), *lks)
        for b in range(im[s].shape[0]):
            rows.append({n: [float(v[b]) for v in cols[n]] for n in NAMES})
    a = {n: np.array([r[n] for r in rows]) for n in NAMES}
    summary = {n: dict(mpjpe=float(a[n][:, 0].mean()), lk=float(a[n][:, 1].mean()),
                       lk_mirrored=float(a[n][:, 2].mean())) for n in NAMES}
    t = a["truth"]
    below = {n: dict(on_f=int((t[:, 1] < a[n][:, 1]).sum()),
                     on_mirrored=int((t[:, 2] < a[n][:, 2]).sum()),
                     on_sum=int((t[:, 1] + t[:, 2] < a[n][:, 1] + a[n][:, 2]).sum()))
             for n in NAMES if n != "truth"}
    for n in NAMES:
        x = summary[n]
        print(f"{n}: MPJPE {x['mpjpe']:.1f}, likelihood on F {x['lk']:.4f}, on F_m "
              f"{x['lk_mirrored']:.4f}")
    for n, x in below.items():
        print(f"truth below {n}: on F {x['on_f']}, on F_m {x['on_mirrored']}, on the sum "
              f"{x['on_sum']} of {len(rows)}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(dict(args={k: str(v) for k, v in vars(args).items()},
                                            summary=summary, truth_below=below, rows=rows),
                                       indent=1) + "\n")


if __name__ == "__main__":
    main()
