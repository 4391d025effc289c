"""Paired per-image comparison of two network files' feature metrics on one clean test draw.

Both files are scored by ``ab_loss_options.score_network`` on the same images; the output is
each file's pooled shares and the per-image paired difference (B − A, bootstrap 95 % interval)
of top-1, top-1 kernel, 1-ring and mirror share. Used for the bank re-estimation A/B
(``experiments/bank_refit.py``: B is A with a re-estimated bank).

    PYTHONPATH=python:. python experiments/bank_refit_ab.py A.pt B.pt --seed 7000 --num 256 \\
        --out experiments/results/bank_refit/ab_seed7000.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from nbf.data.pipeline import PipelineConfig
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.eval.report import paired_difference

from ab_loss_options import _commit, score_network


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--seed", type=int, default=7000)
    p.add_argument("--num", type=int, default=256)
    p.add_argument("--out", required=True)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--workers", type=int, default=2)
    args = p.parse_args()
    device = torch.device(args.device)
    data = SynthPeople(SynthConfig(num_samples=args.num, seed=args.seed, population="test",
                                   occluder_prob=0.0, crop_size=320,
                                   pipeline=PipelineConfig(crop_size=320)))
    sa, sb = (score_network(Path(w), data, device, args.workers) for w in (args.a, args.b))
    keys = ("top1", "top1_kernel", "ring1", "mirror_share")
    report = {"a": args.a, "b": args.b, "draw": {"population": "test", "seed": args.seed,
                                                 "num": args.num, "clean": True},
              "commit": _commit(), "torch": torch.__version__,
              "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
              "pooled_a": {k: sa["pooled"][k] for k in keys},
              "pooled_b": {k: sb["pooled"][k] for k in keys},
              # paired_difference(a, b): mean of b − a; its "wins" count the images where B is lower
              "paired_b_minus_a": {k: paired_difference(sa["per_image"][k], sb["per_image"][k])
                                   for k in keys}}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")
    for k in keys:
        d = report["paired_b_minus_a"][k]
        print(f"{k}: A {sa['pooled'][k]:.4f}  B {sb['pooled'][k]:.4f}  paired B-A {d}")


if __name__ == "__main__":
    main()
