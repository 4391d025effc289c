"""Where the GPU data engine's paint spends its time: ms per stage (CUDA events) and the top
kernels by device time (torch.profiler), for batches of the trainer's configuration.

    PYTHONPATH=python python experiments/profile_engine.py --device cuda --batch 256 --out F.txt
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch.profiler import ProfilerActivity, profile

from nbf.data.pipeline import AugmentConfig, PipelineConfig
from nbf.data.synth import SynthConfig
from nbf.data.synth_gpu import SynthPeopleGPU


def stages(engine, plan):
    dev = engine.device
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    t = [time.perf_counter()]
    p = {k: torch.as_tensor(v).to(dev) for k, v in plan.items()}
    body = engine._pose(p)
    sync(); t.append(time.perf_counter())
    frag = engine._rasterize(body["verts"])
    sync(); t.append(time.perf_counter())
    image, labels = engine._paint_people(p, body, frag)
    sync(); t.append(time.perf_counter())
    engine._crop(p, plan, body, image, labels, None)
    sync(); t.append(time.perf_counter())
    return [1e3 * (b - a) for a, b in zip(t, t[1:])]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--batches", type=int, default=6)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    cfg = SynthConfig(num_samples=10**7, seed=0, population="train", occluder_prob=0.25,
                      pipeline=PipelineConfig(augment=AugmentConfig()))
    eng = SynthPeopleGPU(cfg, a.device)
    eng.plan(range(a.batch))  # warm-up: first calls and caches, outside the timings
    # the planner in this process, on torch's default threads and on one (a DataLoader
    # worker's): the batch-level rotations are torch ops on a few thousand elements
    threads = torch.get_num_threads()
    plan_ms = {}
    for n in (threads, 1):
        torch.set_num_threads(n)
        t0 = time.perf_counter()
        plans = [eng.plan(range(i * a.batch, (i + 1) * a.batch)) for i in range(a.batches)]
        plan_ms[n] = 1e3 * (time.perf_counter() - t0) / (a.batches * a.batch)
    torch.set_num_threads(threads)
    for p in plans[:2]:
        eng.paint(p)
    rows = [stages(eng, p) for p in plans]
    lines = [f"device {eng.device} batch {a.batch}; plan {plan_ms[threads]:.3f} ms a sample "
             f"(one process, {threads} torch threads), {plan_ms[1]:.3f} on one thread",
             "stage ms (median): " + ", ".join(
                 f"{k} {statistics.median(r[i] for r in rows):.2f}"
                 for i, k in enumerate(("pose", "rasterize", "people", "crop")))]
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if eng.device.type == "cuda" else [])
    with profile(activities=acts) as prof:
        for p in plans[:3]:
            eng.paint(p)
        if eng.device.type == "cuda":
            torch.cuda.synchronize()
    key = "self_cuda_time_total" if eng.device.type == "cuda" else "self_cpu_time_total"
    lines.append(prof.key_averages().table(sort_by=key, row_limit=40))
    text = "\n".join(lines)
    print(text)
    if a.out:
        open(a.out, "w").write(text)


if __name__ == "__main__":
    main()
