"""Does painting a square over the crop undo a misleading occluder, and does the view margin of
``FitConfig.fill_view`` find it? On the report's crops (as ``advocc_fit_probe.py``), regressions
and losses only (no fits): per setting the init's MPJPE, the regression with the true AdvOcc
patch painted the mean colour (the normalised zero; a ceiling), the best of the 4 x 4 grid's
painted views by MPJPE (another), the view of largest margin L(reg | F_v) − L(reg_v | F_v)
(``NBFPipeline.fill_view``), the largest margins' quantiles, and the start ``fill_view`` would
give at several thresholds (view taken where the largest margin exceeds it, else the init).

    PYTHONPATH=python:. python experiments/fill_view_probe.py --num 32 --cache /tmp/crops48.pt \\
        --out experiments/results/advocc_fit/fill_view_probe_n32_cpu.json
"""

from __future__ import annotations

import argparse
import json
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

THRESHOLDS = (0.0, 0.003, 0.005, 0.008, 0.01, 0.015)


def pose(r):
    return r.global_orient, r.body_pose, r.betas, r.transl


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num", type=int, default=32)
    p.add_argument("--cache", type=Path)
    p.add_argument("--from-eval", type=Path, default=Path("bench/results/eval"))
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    pipe = NBFPipeline.from_pretrained(None, "cpu", FitConfig(cuda_graph=False))
    f = pipe.fitter
    crops = load_crops(pipe, a.num, a.cache, a.from_eval)
    samples = np.load(a.from_eval / "samples.npz")
    res = {}
    for s in ("advocc80", "clean"):
        im, K, gt, idx, *_ = crops[s]
        S = im.shape[-1]
        side = round(FILL_SIDE * S)
        Kf = feature_map_intrinsics(K, stride=OUTPUT_STRIDE)
        err = lambda r: _quick_mpjpe(r.joints_lsp, gt).numpy()  # noqa: E731
        with torch.no_grad():
            reg, _ = pipe.regress(im, K)
            out = dict(init=float(err(reg).mean()))
            if s != "clean":
                row = {int(i): r for r, i in enumerate(samples[f"{s}/index"])}
                corner = torch.as_tensor(samples[f"{s}/corner"][[row[int(i)] for i in idx]])
                m = patch_masks(corner, advocc_grid(s, S)[1], S, S)
                r, _ = pipe.regress(torch.where(m[:, None], torch.zeros_like(im), im), K)
                out["true_patch_painted"] = float(err(r).mean())
            E, M = [], []
            corners = torch.linspace(0, S - side, FILL_GRID).round().long().tolist()
            for y in corners:
                for x in corners:
                    x_ = im.clone()
                    x_[:, :, y:y + side, x:x + side] = 0.0
                    r, fv = pipe.regress(x_, K)
                    E.append(err(r))
                    M.append((f.start_loss(fv, Kf, *pose(reg)) - f.start_loss(fv, Kf, *pose(r))
                              ).numpy())
        E, M = np.stack(E), np.stack(M)  # views x images
        n = np.arange(E.shape[1])
        top, arg = M.max(0), M.argmax(0)
        out["best_view_by_mpjpe"] = float(E.min(0).mean())
        out["largest_margin_view"] = float(E[arg, n].mean())
        out["largest_margin_quantiles"] = np.quantile(top, [0, 0.25, 0.5, 0.75, 1]).tolist()
        out["start_at_threshold"] = {
            str(t): dict(mpjpe=float(np.where(top > t, E[arg, n], err(reg)).mean()),
                         painted=int((top > t).sum())) for t in THRESHOLDS}
        res[s] = dict(summary=out, images=dict(index=idx.tolist(), init=err(reg).tolist(),
                                               view_mpjpe=E.T.tolist(), margin=M.T.tolist()))
        print(s, json.dumps(out, indent=1), flush=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(dict(num=a.num, settings=res), indent=1) + "\n")


if __name__ == "__main__":
    main()
