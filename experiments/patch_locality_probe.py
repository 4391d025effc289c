"""Where does the truth lose to the init's fit under an AdvOcc patch? The robust likelihood's
per-pixel score (higher is better) of the init, the init's fit and the truth on the template,
averaged per image over bands of feature pixels by their distance from the patch (under it,
1-32, 32-64 and over 64 crop pixels away, and all pixels), and on how many images the
truth scores above each. On clean crops the same bands around the AdvOcc run's patch
position are a reference. ``--floor`` lifts the outlier score to at least that value
(``a``-space, [0, 1]): would an occluder that looks like neither body nor background be
absorbed?

    PYTHONPATH=python:. python experiments/patch_locality_probe.py \
        --cache /tmp/ss_adv.pt --setting advocc80 --from-eval RUN [--floor 0.8]

``--cache``: a crop cache of experiments/second_start_probe.py (it holds the truth); RUN: the
nbf eval run whose AdvOcc positions made it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import torch

from nbf.body.rotations import matrix_to_rot6d
from nbf.camera import feature_map_intrinsics
from nbf.fit import FitConfig, parse_fit_option
from nbf.fit.likelihood import ROBUST_TEMPERATURE
from nbf.fit.pipeline import NBFPipeline
from nbf.model.unet import OUTPUT_STRIDE

BANDS = ((0, 0), (1, 32), (32, 64), (64, math.inf), (0, math.inf))  # crop pixels from the patch


def pixel_scores(lk, floor: float, t: float = ROBUST_TEMPERATURE) -> torch.Tensor:
    """The robust likelihood's per-pixel score [B, h, w] (1 − loss is its mean)."""
    fg = lk.mask * lk.s_obj + (1 - lk.mask) * lk.s_bg
    a, c = 0.5 * fg + 0.5, (0.5 * lk.s_bg + 0.5).clamp_min(floor)
    return t * (torch.logsumexp(torch.stack([a, c]) / t, 0) - math.log(2.0))


def patch_distance(corner, size: int, h: int, w: int, stride: int) -> torch.Tensor:
    """Chebyshev distance (crop pixels) of each feature pixel's centre from the patch [h, w]."""
    ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    cx, cy = xs * stride + (stride - 1) / 2, ys * stride + (stride - 1) / 2
    x0, y0 = float(corner[0]), float(corner[1])
    dx = torch.maximum(x0 - cx, cx - (x0 + size - 1))
    dy = torch.maximum(y0 - cy, cy - (y0 + size - 1))
    return torch.maximum(dx, dy).clamp_min(0)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", type=Path, required=True)
    p.add_argument("--setting", default="advocc80")
    p.add_argument("--from-eval", type=Path, required=True)
    p.add_argument("--patch-setting", default="advocc80", help="whose positions give the bands")
    p.add_argument("--floor", type=float, default=0.0)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--fit-option", action="append", default=[], metavar="KEY=VALUE",
                   help="a FitConfig field for every fit (repeatable)")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    from nbf.eval.advocc import advocc_grid
    cfg = dataclasses.replace(FitConfig(cuda_graph=False),
                              **dict(parse_fit_option(o) for o in args.fit_option))
    pipe = NBFPipeline.from_pretrained(None, "cpu", cfg)
    f = pipe.fitter
    im, K, gt, idx, go, bp, be, tr = torch.load(args.cache, weights_only=False)["crops"][
        args.setting]
    smp = np.load(args.from_eval / "samples.npz")
    corners = dict(zip(smp[f"{args.patch_setting}/index"].tolist(),
                       smp[f"{args.patch_setting}/corner"]))
    size = advocc_grid(args.patch_setting, im.shape[-1])[1]
    scores = {k: [] for k in ("init", "fit", "truth")}
    dist = []
    for i in range(0, im.shape[0], args.batch):
        s = slice(i, i + args.batch)
        reg, feats = pipe.regress(im[s], K[s])
        Kf = feature_map_intrinsics(K[s], stride=OUTPUT_STRIDE)
        r = f.fit(feats, Kf, reg.global_orient, reg.body_pose, reg.betas, reg.transl)
        obs, s_bg = f._inputs(feats, Kf, reg.global_orient, reg.body_pose, reg.betas,
                              reg.transl, None)[:2]
        poses = dict(init=(reg.global_orient, reg.body_pose, reg.betas, reg.transl),
                     fit=(r.global_orient, r.body_pose, r.betas, r.transl),
                     truth=(go[s], bp[s], be[s], tr[s]))
        for name, (g_, b_, e_, t_) in poses.items():
            with torch.no_grad():
                _, lk, _ = f.objective(matrix_to_rot6d(g_), matrix_to_rot6d(b_), t_, e_, obs,
                                       s_bg, Kf)
            scores[name].append(pixel_scores(lk, args.floor, cfg.temperature))
        h, w = obs.shape[1:3]
        dist += [patch_distance(corners[int(j)], size, h, w, OUTPUT_STRIDE) for j in idx[s]]
    scores = {k: torch.cat(v) for k, v in scores.items()}
    dist = torch.stack(dist)
    out = []
    for lo, hi in BANDS:
        sel = (dist == 0) if hi == 0 else ((dist >= lo) & (dist < hi))
        m = {k: torch.stack([v[b][sel[b]].mean() for b in range(v.shape[0])])
             for k, v in scores.items()}
        ok = torch.stack([sel[b].any() for b in range(sel.shape[0])])
        row = dict(band=[lo, hi], n=int(ok.sum()),
                   mean={k: float(v[ok].mean()) for k, v in m.items()},
                   truth_above_fit=int((m["truth"] > m["fit"])[ok].sum()),
                   truth_above_init=int((m["truth"] > m["init"])[ok].sum()))
        out.append(row)
        print(f"{lo}-{hi} px from the patch: score init {row['mean']['init']:.4f}, fit "
              f"{row['mean']['fit']:.4f}, truth {row['mean']['truth']:.4f}; truth above the "
              f"fit on {row['truth_above_fit']}, above the init on {row['truth_above_init']} "
              f"of {row['n']}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(dict(args={k: str(v) for k, v in vars(args).items()},
                                            bands=out), indent=1) + "\n")


if __name__ == "__main__":
    main()
