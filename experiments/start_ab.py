"""Fitter settings A/B on the report's crops (synth:test, seed 1000, the shipped network, the
AdvOcc@80 positions of ``bench/results/eval/samples.npz``; crops by
``second_start_probe.make_crops``): each arm is a set of ``--fit-option``s run through
``NBFPipeline`` as ``nbf eval`` runs it; per setting the init, each arm's fit and second start
(MPJPE, mm), fit − init per arm and each arm's fit against the first arm's, paired 95 %
bootstrap intervals (``nbf.eval.report.paired_difference``).

    PYTHONPATH=python:. python experiments/start_ab.py --num 32 --cache /tmp/crops48.pt \\
        --arm mirror second_start=mirror --arm fill second_start=fill \\
        --out experiments/results/advocc_fit/fill_ab_n32_cpu.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from nbf.eval.report import paired_difference
from nbf.eval.runner import _quick_mpjpe
from nbf.fit import FitConfig, parse_fit_option
from nbf.fit.pipeline import NBFPipeline

sys.path.insert(0, str(Path(__file__).resolve().parent))
from advocc_fit_probe import load_crops  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num", type=int, default=32)
    p.add_argument("--skip", type=int, default=0, help="leave out the first SKIP of the --num")
    p.add_argument("--settings", nargs="+", default=["advocc80", "clean"])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--cache", type=Path)
    p.add_argument("--from-eval", type=Path, default=Path("bench/results/eval"))
    p.add_argument("--arm", nargs="+", action="append", required=True,
                   metavar="NAME [KEY=VALUE ...]", help="an arm: its name and fit options")
    p.add_argument("--out", type=Path)
    a = p.parse_args(argv)
    torch.set_grad_enabled(True)
    base = NBFPipeline.from_pretrained(None, "cpu", FitConfig(cuda_graph=False))
    arms = {}
    for name, *opts in a.arm:
        cfg = dataclasses.replace(base.config, **dict(parse_fit_option(o) for o in opts))
        arms[name] = NBFPipeline(base.net, base.bank, base.nbv, base.body_model, cfg)
    crops = load_crops(base, a.num, a.cache, a.from_eval)
    res = {}
    for s in a.settings:
        t = time.perf_counter()
        im, K, gt, idx, *_ = (x[a.skip:] for x in crops[s])
        err = {"init": []}
        for name in arms:
            err[name], err[name + "_second"], err[name + "_hypothesis"] = [], [], []
            err[name + "_view"] = []
        for i in range(0, im.shape[0], a.batch):
            sl = slice(i, i + a.batch)
            for name, pipe in arms.items():
                out = pipe(im[sl], K[sl])
                if name == next(iter(arms)):
                    err["init"].append(_quick_mpjpe(out.init.joints_lsp, gt[sl]).numpy())
                err[name].append(_quick_mpjpe(out.fit.joints_lsp, gt[sl]).numpy())
                if out.second is not None:
                    go, bp, be, tr = out.second
                    with torch.no_grad():
                        j = base.body_model(betas=be, global_orient=go[:, None], body_pose=bp,
                                            transl=tr).joints_lsp
                    err[name + "_second"].append(_quick_mpjpe(j, gt[sl]).numpy())
                err[name + "_hypothesis"].append(out.fit.hypothesis.numpy())
                if out.view is not None:
                    err[name + "_view"].append(out.view.numpy())
        err = {k: np.concatenate(v) for k, v in err.items() if v}
        first = next(iter(arms))
        sm = dict(n=int(len(err["init"])), seconds=round(time.perf_counter() - t, 1),
                  means={k: float(v.mean()) for k, v in err.items()
                         if not k.endswith(("_hypothesis", "_view"))})
        for name in arms:
            sm[f"{name}_fit_minus_init"] = paired_difference(err["init"], err[name])
            sm[f"{name}_second_start_kept"] = int((err[name + "_hypothesis"] >= 2).sum())
            if name + "_view" in err:
                sm[f"{name}_painted_views"] = int((err[name + "_view"] >= 0).sum())
            if name != first:
                sm[f"{name}_minus_{first}"] = paired_difference(err[first], err[name])
        res[s] = dict(summary=sm, images=dict(index=idx.tolist(),
                                              **{k: v.tolist() for k, v in err.items()}))
        print(s, json.dumps(sm, indent=1), flush=True)
        if a.out:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps(dict(args={k: str(v) for k, v in vars(a).items()},
                                             settings=res), indent=1) + "\n")


if __name__ == "__main__":
    main()
