"""nbf demo's network mode (the shipped network on the four demo samples, as ``nbf demo``
runs it: the CPU's half schedule unless ``--steps-scale``) with each arm's fit settings; the
mean init and fit MPJPE (mm) per arm. Arms as oracle_ab.py's (FitConfig fields, ``steps=``,
``schedule=``); ``def=`` is the defaults.

    PYTHONPATH=python:experiments:. python experiments/objective/demo_network_ab.py \\
        --arm def= --arm da0.02=depth_anchor_weight=0.02 --out experiments/results/objective/demo_net.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from nbf.data.demo_samples import load_samples
from nbf.inference.demo import DEMO_STEPS_SCALE, _intrinsics, _metrics
from nbf.fit import FitConfig
from nbf.inference.images import Crop, load_pipeline, run_crops

from oracle_ab import parse_arm


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arm", action="append", default=[])
    p.add_argument("--steps-scale", type=float, default=DEMO_STEPS_SCALE)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    torch.set_num_threads(1)
    samples = load_samples()
    crops = [Crop(s["image"], _intrinsics(s["K"]), np.eye(3)[:2], None, f"sample_{n}", "demo")
             for n, s in enumerate(samples)]
    gt = torch.from_numpy(np.stack([s["keypoints3d"] for s in samples])).float()
    out = {"steps_scale": a.steps_scale, "arms": {}}
    for text in a.arm:
        name, _, _, opts, _, _ = parse_arm(text)
        cfg = dataclasses.replace(FitConfig(cuda_graph=False), **opts)
        pipe = load_pipeline(None, "cpu", a.steps_scale, config=cfg)
        res = run_crops(pipe, crops)
        m = _metrics(res.init.joints_lsp.cpu(), res.fit.joints_lsp.cpu(), gt)
        out["arms"][name] = {"fit_options": {k: str(v) for k, v in opts.items()},
                             **m}
        print(f"{name:14s} init {[round(v, 1) for v in m['init_mpjpe']]} mean "
              f"{np.mean(m['init_mpjpe']):.1f}  fit {[round(v, 1) for v in m['fit_mpjpe']]} "
              f"mean {np.mean(m['fit_mpjpe']):.1f}", flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
