"""Does the training loss pull on the decoder attention? A paired CPU probe, then its ERF.

From the shipped network grown into ``NetConfig.decoder_context`` (``grow_decoder_context.py``:
the attention's output projections at zero, so it is the shipped network), train ONLY the
decoder attention (``unet.attend.*``; every other parameter frozen, BatchNorm running
statistics frozen too) with ``configs/erf_probe_cpu_attend.toml``'s data, losses and steps,
at ``--lr``; the control arm runs the same batches with lr 0 (the network stays the shipped
one; the bank moves alike in both). Per-step total losses are paired (same seed, same images),
and the trained arm's ERF is measured with ``erf.py``'s method afterwards
(``erf.py --only new_trained --new-weights OUT/attend_only.pt``).

    PYTHONPATH=python:. python experiments/erf_attend_probe.py --grown runs/grown.pt \
        --out /tmp/attend_probe [--lr 1e-3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from nbf.train.checkpoint import export_pretrained
from nbf.train.config import load_config
from nbf.train.trainer import Trainer


def arm(config, out: Path, lr: float) -> list:
    t = Trainer(config, out, show_progress=False)
    for name, p in t.net.named_parameters():
        p.requires_grad_(name.startswith("unet.attend."))
    for m in t.net.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = 0.0  # running statistics stay the shipped network's
    params = [p for p in t.net.parameters() if p.requires_grad]
    t.optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    t.scheduler = torch.optim.lr_scheduler.LambdaLR(t.optimizer, lambda s: 1.0)
    try:
        t.run()
    finally:
        t.close()
    return [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines() if x.strip()]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--grown", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--config", default="experiments/configs/erf_probe_cpu_attend.toml")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--result", default="experiments/results/erf_attend_probe_cpu.json")
    args = p.parse_args()
    cfg = dataclasses.replace(load_config(args.config), init=args.grown, steps=args.steps,
                              log_every=1, checkpoint_every=args.steps)
    out = Path(args.out)
    logs = {}
    for name, lr in (("attend_only", args.lr), ("control", 0.0)):
        logs[name] = arm(cfg, out / name, lr)
        if name == "attend_only":
            export_pretrained(out / name / "last.ckpt", out / "attend_only.pt")
    a = np.array([r["total"] for r in logs["attend_only"]])
    c = np.array([r["total"] for r in logs["control"]])
    d = a - c
    half = len(d) // 2
    rng = np.random.default_rng(0)
    late = d[half:]
    boot = [rng.choice(late, len(late)).mean() for _ in range(5000)]
    blob = torch.load(out / "attend_only.pt", weights_only=True)["net"]
    rms = {k: float(v.float().pow(2).mean().sqrt()) for k, v in blob.items()
           if k.startswith("unet.attend.") and k.endswith("out.weight")}
    rec = {"lr": args.lr, "steps": args.steps, "batch_size": cfg.batch_size,
           "total_attend_only": a.tolist(), "total_control": c.tolist(),
           "late_half_mean_diff": float(late.mean()),
           "late_half_mean_diff_ci95": [float(np.percentile(boot, 2.5)),
                                        float(np.percentile(boot, 97.5))],
           "out_weight_rms": rms}
    Path(args.result).write_text(json.dumps(rec, indent=1) + "\n")
    print(f"total loss, attend-only − control, steps {half + 1}–{len(d)}: {late.mean():+.3f} "
          f"(95 % bootstrap {rec['late_half_mean_diff_ci95'][0]:+.3f} … "
          f"{rec['late_half_mean_diff_ci95'][1]:+.3f}); out rms {rms}")


if __name__ == "__main__":
    main()
