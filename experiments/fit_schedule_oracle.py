"""The release's fitting schedule against TRANSL_STAGES, on the demo's oracle features.

The release fits the global orientation and translation for 40 steps, then the global
orientation and body pose for 80 with the translation frozen; ``TRANSL_STAGES`` keeps the
translation free in the second stage too. This runs both from the same start on the shipped
demo samples (test-population people) with ``nbf demo``'s oracle features (a random bank
rendered at the truth, with noise; the occluder's pixels clutter) and the oracle mode's start
(the truth with eight joints turned by 20° and the translation moved by (0.08, −0.06, 0.3) m),
no flip check, the full 40 + 80 steps. Reported per sample: MPJPE, PA-MPJPE (both rooted,
blind to depth) and the depth error of the body's centre (the mean of the 14 joints; the
demo's people stand 27 to 38 m from a long-lens camera, so 0.3 m is about 1 %).

    PYTHONPATH=python:. python experiments/fit_schedule_oracle.py --out experiments/results/fit_schedule_oracle_cpu.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from nbf.data.demo_samples import load_samples
from nbf.inference.demo import _metrics, oracle_problem
from nbf.fit import RELEASE_STAGES, TRANSL_STAGES, FitConfig, Fitter

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402

SCHEDULES = {"release (transl frozen in stage 2)": RELEASE_STAGES,
             "TRANSL_STAGES (transl free in both)": TRANSL_STAGES}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    a = p.parse_args()
    samples = load_samples()
    o = oracle_problem(samples)
    gt = torch.from_numpy(np.stack([s["keypoints3d"] for s in samples])).float()
    centre = gt.mean(1)[:, 2]
    rows = {}
    for name, stages in SCHEDULES.items():
        cfg = FitConfig(stages=stages, flip_check=False, cuda_graph=False)
        fitter = Fitter(o.nbv, o.bank, o.bg, cfg, body_model=o.body)
        t0 = time.perf_counter()
        fit = fitter.fit(o.features, o.Kf, o.global_orient, o.body_pose0, o.betas, o.transl0)
        m = _metrics(o.init_lsp, fit.joints_lsp, gt)
        depth = (fit.joints_lsp.mean(1)[:, 2] - centre).abs()
        rows[name] = dict(mpjpe_mm=[round(v, 1) for v in m["fit_mpjpe"]],
                          pa_mpjpe_mm=[round(v, 1) for v in m["fit_pa_mpjpe"]],
                          depth_error_m=[round(float(v), 3) for v in depth],
                          seconds=round(time.perf_counter() - t0, 1))
    init = dict(mpjpe_mm=[round(v, 1) for v in m["init_mpjpe"]],
                depth_error_m=[round(float(v), 3)
                               for v in (o.init_lsp.mean(1)[:, 2] - centre).abs()],
                distance_m=[round(float(v), 2) for v in centre])
    result = dict(what=__doc__.splitlines()[0], provenance=samples[0]["provenance"],
                  num_samples=len(samples), init=init, schedules=rows, device="cpu",
                  torch=torch.__version__, commit=_meta.git_commit())
    _meta.write_json(a.out, result, indent=1)
    print(f"init: MPJPE {init['mpjpe_mm']} mm, depth error {init['depth_error_m']} m")
    for name, r in rows.items():
        print(f"{name}: MPJPE {r['mpjpe_mm']} mm, PA-MPJPE {r['pa_mpjpe_mm']} mm, "
              f"depth error {r['depth_error_m']} m ({r['seconds']} s)")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
