"""Which fit settings help on the selection draw? Several fitter configurations side by side on
the same crops, the same network and the same AdvOcc positions.

The selection draw (test population, seed 7000; the report's draw is seed 1000) is rendered once
per setting; AdvOcc positions are searched once with the first variant's pipeline (the
regression head decides them, as in the release, so every variant sees the same patch); the
network runs once per variant and batch (a few ms on a GPU); each variant fits from the same
regression init. Per setting and variant: MPJPE / PA-MPJPE / PCKh, and the paired difference of
its MPJPE from the init's (mean, 95 % interval, images where the fit is better).

A variant is a list of ``nbf eval`` arguments (``--fit-option K=V``, ``--fit-steps A,B``,
``--fit-schedule NAME``), so the one chosen runs unchanged in ``nbf eval``. ``--best FILE`` writes
the arguments of the variant with the lowest MPJPE averaged over the settings (ties: the first),
one per line, for a shell to pass on.

    PYTHONPATH=python:. python experiments/fit_sweep.py --num 128 --settings clean advocc80 \
        --out experiments/results/fit_sweep/selection_seed7000.json --best /tmp/best_args.txt
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch

from nbf.cli import build_parser
from nbf.cli.eval import eval_options
from nbf.eval.evaluation import eval_fit_config
from nbf.eval.report import paired_difference
from nbf.eval.runner import EvalConfig, EvalModel, evaluate_setting, setting_metrics, synth_data
from nbf.fit.pipeline import NBFPipeline

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402

# name -> nbf eval arguments. The release first: every other row is read against it. Each
# other row but "default" (the package's defaults) is the release with one change.
RELEASE_ARGS = ["--fit-option", "lr=0.02", "--fit-option", "depth_anchor_weight=0",
                "--fit-option", "flip_check=true", "--fit-option", "second_start=none",
                "--fit-option", "fill_view=false", "--fit-option", "betas_weight=0.001",
                "--fit-option", "bank_depth=false", "--fit-option", "bend_weight=0.001",
                "--fit-option", "flip_regression=false", "--fit-option", "regression_roll=0",
                "--fit-option", "temperature=0.1"]
_CHANGES = {
    "anchor_0.1_0.01": ["--fit-option", "anchor_orient_weight=0.1",
                        "--fit-option", "anchor_pose_weight=0.01"],
    "anchor_1_0.1": ["--fit-option", "anchor_orient_weight=1", "--fit-option",
                     "anchor_pose_weight=0.1"],
    "anchor_10_1": ["--fit-option", "anchor_orient_weight=10", "--fit-option",
                    "anchor_pose_weight=1"],
    "lr_0.005": ["--fit-option", "lr=0.005"],
    "steps_20_40": ["--fit-steps", "20,40"],
    "orient_transl_only": ["--fit-steps", "40,0"],
    "transl_schedule": ["--fit-schedule", "transl"],
    "no_flip_check": ["--fit-option", "flip_check=false"],
    "two_hypotheses": ["--fit-option", "two_hypotheses=true"],
    "temperature_0.05": ["--fit-option", "temperature=0.05"],
    "flip_check_only": ["--fit-steps", "0,0"],
}
VARIANTS = {"release": RELEASE_ARGS, "default": [],
            **{name: RELEASE_ARGS + args for name, args in _CHANGES.items()}}


def variant_config(args: list, device: torch.device):
    """The FitConfig that `nbf eval` builds from the arguments ``args`` on ``device``."""
    return eval_fit_config(eval_options(build_parser().parse_args(["eval", "--out", "-"] + args)),
                           device)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="export_pretrained file (default: shipped)")
    p.add_argument("--num", type=int, default=128)
    p.add_argument("--seed", type=int, default=7000, help="the selection draw (not the report's)")
    p.add_argument("--settings", nargs="+", default=["clean", "advocc80"])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--best", default=None, metavar="FILE",
                   help="write the best variant's nbf eval arguments here, one per line")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    dev = torch.device(a.device)
    base = NBFPipeline.from_pretrained(a.weights, device=dev)
    models = []
    for name in a.variants:  # one network and bank, one fitter per variant
        cfg = variant_config(VARIANTS[name], dev)
        models.append(EvalModel(name, NBFPipeline(base.net, base.bank, base.nbv,
                                                  base.body_model, cfg)))
    data = synth_data("test", a.num, a.seed)
    ecfg = EvalConfig(settings=tuple(a.settings), batch_size=a.batch_size, seed=a.seed,
                      num_workers=a.workers)
    t0 = time.perf_counter()
    table = {}
    for setting in a.settings:
        res = evaluate_setting(models, data, setting, ecfg, range(data.num_samples), dev)
        met = setting_metrics(res["records"], "standard")
        init = met["init"]
        rows = {"init": dict(init["summary"])}
        for k, m in enumerate(models):
            key = "fit" if k == 0 else f"{m.name}:fit"
            r = met[key]
            d = paired_difference(init["mpjpe"], r["mpjpe"])
            rows[m.name] = dict(r["summary"], fit_minus_init_mpjpe_mm=d)
        table[setting] = rows
        print(f"== {setting} ({res['seconds']['methods']:.0f} s fitting)")
        for name, r in rows.items():
            d = r.get("fit_minus_init_mpjpe_mm")
            extra = "" if d is None else \
                f"  fit-init {d['mean']:+6.1f} [{d['low']:+.1f}, {d['high']:+.1f}] " \
                f"better on {d['wins']}/{d['n']}"
            print(f"{name:20s} MPJPE {r['mpjpe']:6.1f}  PA {r['pa_mpjpe']:6.1f}  "
                  f"PCKh {r['pckh']:5.1f}{extra}")
    score = {n: float(np.mean([table[s][n]["mpjpe"] for s in a.settings])) for n in a.variants}
    best = min(a.variants, key=lambda n: score[n])  # min keeps the first of equals
    _meta.write_json(a.out, {
        "population": "test", "seed": a.seed, "num_images": a.num, "settings": a.settings,
        "weights": a.weights or "shipped", "protocol": "standard",
        "variants": {n: shlex.join(VARIANTS[n]) for n in a.variants},
        "mean_mpjpe_over_settings": score, "best": best, "table": table,
        "seconds": round(time.perf_counter() - t0, 1), **_meta.run_info(dev)}, indent=1)
    print(f"best: {best} ({score[best]:.1f} mm averaged over {', '.join(a.settings)}; "
          f"release {score[a.variants[0]]:.1f})")
    if a.best:
        with open(a.best, "w") as f:
            f.write("".join(t + "\n" for t in VARIANTS[best]))


if __name__ == "__main__":
    main()
