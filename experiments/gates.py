"""Issue 41's gates for one network file, on the report draw and the selection draw.

On clean test people (``--draws``, default the 500-image report draw of seed 1000 and the
256-image selection draw of seed 7000): the top-1 share of the visible pixels (the best of the
N·O bank rows is the pixel's own row, kernel and orientation bin; ``top1_kernel``, reported
beside it and not gated: the best row's kernel is the pixel's kernel, any bin), the 1-ring share,
the mirror-limb share (limb pixels whose best bank row's kernel lies on the opposite side's
limb) and the regression head's MPJPE / PA-MPJPE, pooled over pixels and images
(``ab_loss_options.score_network``), each against its gate. The AdvOcc@80 gate (MPJPE
≤ 300 mm) is ``nbf eval --protocol advocc80``'s, not this script's.

    PYTHONPATH=python:. python experiments/gates.py --weights FILE \\
        --out experiments/results/gates.json [--device cuda]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from nbf.data.pipeline import PipelineConfig
from nbf.data.synth import SynthConfig, SynthPeople

from ab_loss_options import _commit, score_network

# metric: (bound, "min" = at least / "max" = at most)
GATES = {"ring1": (0.60, "min"), "top1": (0.25, "min"), "mirror_share": (0.10, "max"),
         "mpjpe": (130.0, "max"), "pa_mpjpe": (85.0, "max")}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--draws", default="1000:500,7000:256", help="seed:num, comma-separated")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--workers", type=int, default=4)
    args = p.parse_args()
    device = torch.device(args.device)
    report = {"weights": args.weights, "commit": _commit(), "torch": torch.__version__,
              "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
              "gates": {k: {"bound": b, "kind": kind} for k, (b, kind) in GATES.items()},
              "draws": {}}
    for d in args.draws.split(","):
        seed, num = (int(x) for x in d.split(":"))
        data = SynthPeople(SynthConfig(num_samples=num, seed=seed, population="test",
                                       occluder_prob=0.0, crop_size=320,
                                       pipeline=PipelineConfig(crop_size=320)))
        pooled = score_network(Path(args.weights), data, device, args.workers)["pooled"]
        passed = {k: (pooled[k] >= b if kind == "min" else pooled[k] <= b)
                  for k, (b, kind) in GATES.items()}
        report["draws"][f"seed{seed}_n{num}"] = {**pooled, "passed": passed}
        print(f"seed {seed}, {num} images: " + ", ".join(
            f"{k} {pooled[k]:.3f} ({'pass' if passed[k] else 'FAIL'})" for k in GATES)
              + f", top1_kernel {pooled['top1_kernel']:.3f}", flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
