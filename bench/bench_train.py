"""Training throughput of ``nbf train`` (images per second) and the share of time spent
waiting for data, on the synthetic engine rendered on the fly.

Two labels: ``train`` (the real loop: DataLoader workers render people, forward, losses,
backward, optimiser, bank update; logged every ``--segment`` steps, the first segment is the
warm-up and dropped) and ``model_only`` (the trainer's step — forward, losses, backward,
clipping, optimiser, schedule, bank update — on one batch already on the device: the upper
bound when data is free; ``--warmup`` steps first, which include a compile, then
``--model-steps`` steps timed in segments of ``--segment``). Median and spread over segments.

    PYTHONPATH=python python bench/bench_train.py --device cuda --out F.json \
        [--batch 64] [--workers 14] [--steps 60] [--segment 10] [--feature-dim 64] [--depth 18]

``--config FILE`` takes the network, NBV, losses, optimiser, ``amp`` and ``compile`` from a
training configuration (``--batch`` still sets the batch); ``--step-only`` times the step
alone (no DataLoader, no workers: the batch is made of 16 rendered samples repeated), e.g.

    PYTHONPATH=python python bench/bench_train.py --device cuda --step-only --batch 256 \
        --config python/nbf/model/assets/nbf_net_context_train.toml --out F.json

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
from torch.utils.data import Dataset

from nbf.model import NetConfig
from nbf.train import DataSettings, NBVSettings, OptimSettings, TrainConfig, Trainer
from nbf.train.config import load_config
from nbf.train.data import build_dataset, collate

import _meta


def _spread(xs):
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "n": len(xs)}


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class Repeated(Dataset):
    """The first ``n`` samples of a dataset, rendered once, repeated: a batch without an engine."""

    def __init__(self, base, n: int):
        self.samples = [base[i] for i in range(n)]

    def __len__(self):
        return 10**9

    def __getitem__(self, i):
        return self.samples[i % len(self.samples)]


def train_step(tr: Trainer, batch) -> None:
    """One optimiser step of ``Trainer.run`` (one micro-batch), without the data loading."""
    tr.optimizer.zero_grad(set_to_none=True)
    terms = tr.losses(batch)
    terms["total"].backward()
    tr._update_bank(terms)
    if tr.config.optim.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(tr.net.parameters(), tr.config.optim.grad_clip)
    tr.optimizer.step()
    tr.scheduler.step()


def model_only(tr: Trainer, steps: int, segment: int = 10, warmup: int = 2,
               profile: str | None = None) -> dict:
    """images/s of the trainer's step on one batch already on the device (no data loading):
    ``warmup`` untimed steps (the first compiles), then ``steps`` in timed segments; with
    ``profile`` a file, then the profiler's table of 3 more steps there (top 40 kernels)."""
    c = tr.config
    batch = tr._to_device(collate([tr.dataset[i] for i in range(c.batch_size)]))
    tr.net.train()
    _sync(tr.device)
    t0 = time.perf_counter()
    train_step(tr, batch)
    _sync(tr.device)
    first = time.perf_counter() - t0
    for _ in range(warmup - 1):
        train_step(tr, batch)
    if tr.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(tr.device)
    rates = []
    for _ in range(max(1, steps // segment)):
        _sync(tr.device)
        t0 = time.perf_counter()
        for _ in range(segment):
            train_step(tr, batch)
        _sync(tr.device)
        rates.append(segment * c.batch_size / (time.perf_counter() - t0))
    peak = torch.cuda.max_memory_allocated(tr.device) if tr.device.type == "cuda" else 0
    if profile:
        from torch.profiler import ProfilerActivity, profile as prof

        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if tr.device.type == "cuda" else [])
        with prof(activities=acts) as p:
            for _ in range(3):
                train_step(tr, batch)
            _sync(tr.device)
        key = "self_cuda_time_total" if tr.device.type == "cuda" else "self_cpu_time_total"
        Path(profile).write_text(p.key_averages().table(sort_by=key, row_limit=40))
    return {"rates": rates, "first_step_s": first, "peak_memory_bytes": peak,
            "compiled": tr._compiled is not None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--out", required=True)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 2))
    p.add_argument("--steps", type=int, default=60, help="logged steps of the real loop")
    p.add_argument("--segment", type=int, default=10, help="steps per timed segment")
    p.add_argument("--model-steps", type=int, default=30)
    p.add_argument("--feature-dim", type=int, default=64)
    p.add_argument("--depth", type=int, default=18)
    p.add_argument("--crop", type=int, default=320)
    p.add_argument("--kernels", type=int, default=858)
    p.add_argument("--config", default=None, help="a training config: network, NBV, losses, "
                   "optimiser, amp and compile from it")
    p.add_argument("--step-only", action="store_true",
                   help="time the step alone on a device batch (no DataLoader)")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps before model_only")
    p.add_argument("--compile", choices=("config", "on", "off"), default="config")
    p.add_argument("--profile", default=None, help="write torch.profiler's table of 3 steps "
                   "of model_only to this file")
    args = p.parse_args()
    warnings.filterwarnings("ignore", category=RuntimeWarning)

    if args.config:
        base = load_config(args.config)
        cfg = dataclasses.replace(
            base, data=dataclasses.replace(base.data, crop_size=args.crop, workers=args.workers),
            steps=args.steps + args.segment, batch_size=args.batch, log_every=args.segment,
            checkpoint_every=10**9, device=args.device, time_budget_s=0.0, init=None)
    else:
        cfg = TrainConfig(
            model=NetConfig(backbone_depth=args.depth, feature_dim=args.feature_dim),
            nbv=NBVSettings(num_kernels=args.kernels),
            data=DataSettings(crop_size=args.crop, workers=args.workers),
            optim=OptimSettings(warmup_steps=0), steps=args.steps + args.segment,
            batch_size=args.batch, log_every=args.segment, checkpoint_every=10**9,
            device=args.device)
    if args.compile != "config":
        cfg = dataclasses.replace(cfg, compile=args.compile == "on")
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        if args.step_only:
            data = Repeated(build_dataset(cfg.data), min(16, args.batch))
            tr = Trainer(cfg, tmp, dataset=data, show_progress=False)
        else:
            tr = Trainer(cfg, tmp, show_progress=False)
            t0 = time.perf_counter()
            tr.run()
            res["wall_s"] = time.perf_counter() - t0
            recs = [json.loads(x) for x in (Path(tmp) / "log.jsonl").read_text().splitlines()][1:]
            res["train_images_per_s"] = _spread([r["images_per_s"] for r in recs])
            res["data_wait_share"] = _spread([r["data_wait_share"] for r in recs])
            res["peak_memory_bytes"] = (torch.cuda.max_memory_allocated(tr.device)
                                        if tr.device.type == "cuda" else 0)
        mo = model_only(tr, args.model_steps, args.segment, args.warmup, args.profile)
    dev = tr.device
    params = sum(q.numel() for q in tr.net.parameters())
    res = {
        "device": _meta.device_name(dev),
        "torch": torch.__version__, "commit": _meta.git_commit(), "config": dataclasses.asdict(cfg),
        "cpu_count": os.cpu_count(), "workers": args.workers, "parameters": params,
        **res,
        "model_only_images_per_s": _spread(mo["rates"]),
        "model_only_first_step_s": mo["first_step_s"], "compiled": mo["compiled"],
        "model_only_peak_memory_bytes": mo["peak_memory_bytes"],
    }
    _meta.write_json(args.out, res)
    print(f"{'label':<12} {'images/s median':>16} {'min':>8} {'max':>8}   data wait")
    if "train_images_per_s" in res:
        t, w = res["train_images_per_s"], res["data_wait_share"]
        print(f"{'train':<12} {t['median']:>16.1f} {t['min']:>8.1f} {t['max']:>8.1f}   "
              f"{w['median']:.0%}")
    m = res["model_only_images_per_s"]
    print(f"{'model_only':<12} {m['median']:>16.1f} {m['min']:>8.1f} {m['max']:>8.1f}   "
          f"(first step {mo['first_step_s']:.1f} s, compiled {mo['compiled']})")
    print(f"{res['device']}, torch {res['torch']}, {res['commit'][:12]}, batch {cfg.batch_size}, "
          f"{params / 1e6:.1f} M parameters, peak {mo['peak_memory_bytes'] / 2**30:.1f} GiB")


if __name__ == "__main__":
    main()
