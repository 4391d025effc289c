"""Does the fitter's loss rank the truth below the regression's init, and which term decides?
The truth probe's draw (``truth_probe.py``: clean test people, seed 7000, the truth on the
template) without the fits: per image the likelihood and each prior at the truth and at the
init, and the count of images where the truth scores below the init with all terms, and with
each term left out.

    PYTHONPATH=python:. python experiments/truth_rank_probe.py --num 64 \\
        --out experiments/results/advocc_fit/truth_rank_seed7000_n64_cpu.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from nbf.body.rotations import matrix_to_rot6d
from nbf.camera import feature_map_intrinsics, intrinsics_from_matrix
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.fit import FitConfig
from nbf.fit import priors as P
from nbf.fit.likelihood import background_score
from nbf.fit.pipeline import NBFPipeline
from nbf.model.unet import OUTPUT_STRIDE

sys.path.insert(0, str(Path(__file__).resolve().parent))
from truth_probe import truth_on_template  # noqa: E402


def terms(fit, go, bp, be, tr, obs, s_bg, Kf):
    """Each weighted term of the total loss [B] (no anchor: a start has none)."""
    c = fit.config
    with torch.no_grad():
        _, lk, _ = fit.objective(matrix_to_rot6d(go), matrix_to_rot6d(bp), tr, be, obs, s_bg, Kf)
        aa = P.pose_axis_angle(bp)
        return dict(likelihood=lk.loss,
                    angle_limits=c.angle_limit_weight * P.angle_limit_prior(bp, fit.limits),
                    bend=c.bend_weight * P.bend_prior(aa),
                    betas=c.betas_weight * P.betas_prior(be))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num", type=int, default=64)
    p.add_argument("--seed", type=int, default=7000)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    pipe = NBFPipeline.from_pretrained(None, "cpu", FitConfig(cuda_graph=False))
    fit = pipe.fitter
    data = SynthPeople(SynthConfig(num_samples=a.num, seed=a.seed, population="test",
                                   occluder_prob=0.0))
    rows = {"truth": [], "init": []}
    for b in DataLoader(data, batch_size=a.batch):
        K = intrinsics_from_matrix(b["K"].float())
        reg, feats = pipe.regress(b["image"].float(), K)
        Kf = feature_map_intrinsics(K, stride=OUTPUT_STRIDE)
        obs = feats.permute(0, 2, 3, 1).float()
        s_bg = background_score(fit.background, obs)
        rows["truth"].append(terms(fit, *truth_on_template(fit.body_model, b), obs, s_bg, Kf))
        rows["init"].append(terms(fit, reg.global_orient, reg.body_pose, reg.betas, reg.transl,
                                  obs, s_bg, Kf))
    t = {r: {k: torch.cat([x[k] for x in v]) for k in v[0]} for r, v in rows.items()}
    total = {r: sum(v.values()) for r, v in t.items()}
    out = dict(num=a.num, seed=a.seed,
               means={r: {k: float(x.mean()) for k, x in v.items()} for r, v in t.items()},
               truth_below_init=int((total["truth"] < total["init"]).sum()))
    for k in t["truth"]:
        out[f"truth_below_init_without_{k}"] = int(
            (total["truth"] - t["truth"][k] < total["init"] - t["init"][k]).sum())
    print(json.dumps(out, indent=1))
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(dict(summary=out, images={
            f"{r}_{k}": x.tolist() for r, v in t.items() for k, x in v.items()}), indent=1) + "\n")


if __name__ == "__main__":
    main()
