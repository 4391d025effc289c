"""Training throughput of ``nbf train`` (images per second) and the share of time spent
waiting for data, on the synthetic engine rendered on the fly.

Two labels: ``train`` (the real loop: DataLoader workers render people, forward, losses,
backward, optimiser, bank update; logged every ``--segment`` steps, the first segment is the
warm-up and dropped) and ``model_only`` (the same step on one cached batch: the upper bound
when data is free). Median and spread over segments.

    PYTHONPATH=python python bench/bench_train.py --device cuda --out F.json \
        [--batch 64] [--workers 14] [--steps 60] [--segment 10] [--feature-dim 64] [--depth 18]

Prints a short table; writes device name, torch version, git commit and the numbers to --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import torch

from nbf.model import NetConfig
from nbf.train import DataSettings, NBVSettings, OptimSettings, TrainConfig, Trainer
from nbf.train.data import collate

import _meta


def _spread(xs):
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "n": len(xs)}


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def model_only(tr: Trainer, steps: int) -> list:
    """images/s of full training steps on one cached batch (no data loading)."""
    c = tr.config
    batch = tr._to_device(collate([tr.dataset[i] for i in range(c.batch_size)]))
    rates = []
    for i in range(steps + 2):  # two warm-up steps
        _sync(tr.device)
        t0 = time.perf_counter()
        tr.optimizer.zero_grad(set_to_none=True)
        terms = tr.losses(batch)
        terms["total"].backward()
        tr.optimizer.step()
        tr._update_bank(terms)
        _sync(tr.device)
        if i >= 2:
            rates.append(c.batch_size / (time.perf_counter() - t0))
    return rates


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--out", required=True)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 2))
    p.add_argument("--steps", type=int, default=60, help="logged steps of the real loop")
    p.add_argument("--segment", type=int, default=10, help="steps per timed segment")
    p.add_argument("--model-steps", type=int, default=10)
    p.add_argument("--feature-dim", type=int, default=64)
    p.add_argument("--depth", type=int, default=18)
    p.add_argument("--crop", type=int, default=320)
    p.add_argument("--kernels", type=int, default=858)
    args = p.parse_args()
    warnings.filterwarnings("ignore", category=RuntimeWarning)

    cfg = TrainConfig(
        model=NetConfig(backbone_depth=args.depth, feature_dim=args.feature_dim),
        nbv=NBVSettings(num_kernels=args.kernels),
        data=DataSettings(crop_size=args.crop, workers=args.workers),
        optim=OptimSettings(warmup_steps=0), steps=args.steps + args.segment,
        batch_size=args.batch, log_every=args.segment, checkpoint_every=10**9, device=args.device)
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(cfg, tmp, show_progress=False)
        t0 = time.perf_counter()
        tr.run()
        wall = time.perf_counter() - t0
        recs = [json.loads(x) for x in (Path(tmp) / "log.jsonl").read_text().splitlines()][1:]
        peak = torch.cuda.max_memory_allocated(tr.device) if tr.device.type == "cuda" else 0
        mo = model_only(tr, args.model_steps)
    dev = tr.device
    res = {
        "device": _meta.device_name(dev),
        "torch": torch.__version__, "commit": _meta.git_commit(), "config": dataclasses.asdict(cfg),
        "cpu_count": os.cpu_count(), "workers": args.workers,
        "train_images_per_s": _spread([r["images_per_s"] for r in recs]),
        "data_wait_share": _spread([r["data_wait_share"] for r in recs]),
        "model_only_images_per_s": _spread(mo), "peak_memory_bytes": peak,
        "wall_s": wall,
    }
    _meta.write_json(args.out, res)
    print(f"{'label':<12} {'images/s median':>16} {'min':>8} {'max':>8}   data wait")
    t, w = res["train_images_per_s"], res["data_wait_share"]
    print(f"{'train':<12} {t['median']:>16.1f} {t['min']:>8.1f} {t['max']:>8.1f}   {w['median']:.0%}")
    m = res["model_only_images_per_s"]
    print(f"{'model_only':<12} {m['median']:>16.1f} {m['min']:>8.1f} {m['max']:>8.1f}")
    print(f"{res['device']}, torch {res['torch']}, {res['commit'][:12]}, peak {peak / 2**30:.1f} GiB")


if __name__ == "__main__":
    main()
