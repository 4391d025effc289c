"""The GPU engine's stream (``device_batches``, what the trainer reads) at several worker counts,
one engine (compiled once) in one process: labelled crops per second, and the planner's ms a
sample in this process for reference.

    PYTHONPATH=python:. python experiments/stream_workers.py --workers 6 10 15 --out F.json

The trainer's configuration (320 px crops, the default augmentation, occluders at 0.25), as
``bench/bench_data.py``'s ``gpu_engine_stream``: batches of 256, 512 crops a paint, prefetch 4;
per worker count two warm-up rounds (the workers' queues fill), then ``--repeats`` timed rounds
of ``--batches`` batches, every batch waited for.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import cv2
import torch

from nbf.data.pipeline import AugmentConfig, PipelineConfig
from nbf.data.synth import SynthConfig
from nbf.data.synth_gpu import SynthPeopleGPU, device_batches


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[6, 10, 15])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--batches", type=int, default=40, help="batches a timed round")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--paint-size", type=int, default=512)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    cfg = SynthConfig(num_samples=10**7, seed=0, population="train", occluder_prob=0.25,
                      pipeline=PipelineConfig(augment=AugmentConfig()))
    engine = SynthPeopleGPU(cfg, device)
    engine.plan(range(a.batch))  # warm-up
    t = time.process_time()
    plans = [engine.plan(range(k * a.paint_size, (k + 1) * a.paint_size)) for k in (1, 2, 3)]
    plan_ms = 1e3 * (time.process_time() - t) / (3 * a.paint_size)
    for p in plans:  # the compile, outside the timings
        engine.paint(p)
    if device.type == "cuda":
        torch.cuda.synchronize()
    res = dict(device=torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
               torch=torch.__version__, cores=os.cpu_count(), batch=a.batch,
               paint_size=a.paint_size, planner_cpu_ms_a_sample_main_process=plan_ms,
               streams={})
    print(f"planner {plan_ms:.3f} ms a sample (CPU time, this process)", flush=True)
    start = 0
    for w in a.workers:
        steps = (2 + a.repeats) * a.batches
        it = device_batches(engine, ([start + j * a.batch + k for k in range(a.batch)]
                                     for j in range(steps)),
                            workers=w, prefetch=4, paint_size=a.paint_size)
        start += steps * a.batch
        rates = []
        for r in range(2 + a.repeats):
            t0 = time.perf_counter()
            for _ in range(a.batches):
                b = next(it)
            if device.type == "cuda":
                torch.cuda.synchronize()
            if r >= 2:
                rates.append(a.batches * a.batch / (time.perf_counter() - t0))
        for _ in it:  # the rest, so the workers end
            pass
        assert b["image"].shape[0] == a.batch
        res["streams"][f"w{w}"] = dict(
            images_per_s_median=statistics.median(rates), images_per_s_min=min(rates),
            images_per_s_max=max(rates), load_average=list(os.getloadavg()))
        print(f"workers {w}: {statistics.median(rates):.0f} crops/s "
              f"({min(rates):.0f}-{max(rates):.0f})", flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
