"""nbf demo's oracle problem (the four demo samples: a random bank rendered at the truth with
noise, the start turned 20° at eight joints and moved (0.08, −0.06, 0.3) m; no flip check)
fitted with each arm's settings, the full schedule. Arms as oracle_ab.py's (FitConfig fields,
``steps=``, ``schedule=``); an arm without either fits the demo's own stages
(``TRANSL_STAGES``, the translation free in both).

    PYTHONPATH=python:experiments:. python experiments/objective/demo_oracle_ab.py \\
        --arm def= --arm da0.02=depth_anchor_weight=0.02 --out experiments/results/objective/demo.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from nbf.data.demo_samples import load_samples
from nbf.inference.demo import _metrics, oracle_problem
from nbf.fit import TRANSL_STAGES, FitConfig, Fitter

from oracle_ab import parse_arm


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arm", action="append", default=[])
    p.add_argument("--out", required=True)
    a = p.parse_args()
    torch.set_num_threads(1)
    samples = load_samples()
    o = oracle_problem(samples)
    gt = torch.from_numpy(np.stack([s["keypoints3d"] for s in samples])).float()
    out = {"arms": {}}
    for text in a.arm:
        name, _, _, opts, _, _ = parse_arm(text)
        cfg = dataclasses.replace(FitConfig(stages=TRANSL_STAGES, flip_check=False,
                                            cuda_graph=False), **opts)
        t0 = time.perf_counter()
        fit = Fitter(o.nbv, o.bank, o.bg, cfg, body_model=o.body).fit(
            o.features, o.Kf, o.global_orient, o.body_pose0, o.betas, o.transl0)
        m = _metrics(o.init_lsp, fit.joints_lsp, gt)
        out["init_mpjpe_mm"] = m["init_mpjpe"]
        out["arms"][name] = {"fit_options": {k: str(v) for k, v in opts.items()},
                             "fit_mpjpe_mm": m["fit_mpjpe"],
                             "mean_mm": float(np.mean(m["fit_mpjpe"])),
                             "seconds": round(time.perf_counter() - t0, 1)}
        print(f"{name:14s} init {np.mean(m['init_mpjpe']):5.1f}  fit "
              f"{[round(v, 1) for v in m['fit_mpjpe']]} mean {np.mean(m['fit_mpjpe']):5.1f}",
              flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
