"""Training data throughput: the synthetic engine against pre-rendered shards (images/s, 320 px,
augmented: flip / rotation / scale / colour / background fill, occlusion patch p = 0.5).

Labels, each warmed up and timed over ``--repeats`` runs (median, min, max):

* ``engine_render``, ``engine_getitem`` — one process, SynthPeople.render / __getitem__;
* ``shard_getitem`` — one process, ShardDataset.__getitem__ (memory map + crop pipeline):
  images/s per core of the augmentation alone;
* ``shard_write_w{N}`` — write_shards of ``--num`` samples with N workers (one run);
* ``engine_loader_w{N}``, ``shard_loader_w{N}`` — DataLoader, batch 64, N workers, shuffled;
  with ``--device cuda`` pinned memory and every tensor copied to the GPU (synchronized);
* ``shard_loader_uint8_w{N}`` — the same with uint8 HWC images out of the workers
  (``normalize=False``), normalized on the device: 4x fewer bytes through the queues.

* ``gpu_engine_paint_b{B}`` — with ``--device cuda``: the GPU engine (``nbf.data.synth_gpu``)
  painting batches of B labelled crops on the device from plans drawn beforehand
  (synchronized), at the trainer's configuration (population "train", occluders p = 0.25,
  training augmentation, normalized images), its image functions fused by ``torch.compile``
  (the default on CUDA); ``gpu_engine_paint_b{B}_eager`` the same without;
* ``gpu_engine_paint_b{P}`` — paint alone in batches of ``--gpu-paint-size`` P, where P > B,
  and ``…_call_ms`` the median milliseconds the host spends in one paint call;
* ``gpu_engine_stream_w{N}_b{B}`` — the same engine end to end as the trainer reads it:
  batches of B from plans drawn by N DataLoader workers, painted P crops at a time on a side
  stream, every batch waited for;
* ``gpu_engine_stage_ms`` — median milliseconds a batch spends posing, rasterizing, painting
  the people (shading, background, occluders) and cropping.

It writes its own shard set into a temporary folder first (the GPU machine holds none).
``--gpu-engine-only`` times the GPU engine alone.

    PYTHONPATH=python python bench/bench_data.py --device cpu --workers 2 \\
        --out bench/results/data_cpu.json
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import cv2
import torch
from torch.utils.data import DataLoader, RandomSampler

from nbf.body import load_template
from nbf.data import (AugmentConfig, OcclusionConfig, PipelineConfig, ShardDataset, SynthConfig,
                      SynthPeople, write_shards)
from nbf.data.pipeline import normalize_batch

import _meta

BATCH = 64


def _stats(rates, per_run: int) -> dict:
    return {"images_per_s_median": statistics.median(rates), "images_per_s_min": min(rates),
            "images_per_s_max": max(rates), "images_per_run": per_run, "repeats": len(rates)}


def _time(fn, n: int, repeats: int) -> dict:
    """Wall-clock rates, and images per CPU-second of this process (single-threaded: the
    rate of one core, less disturbed than wall time on a shared machine)."""
    rates, cpu_rates = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn(n)
        rates.append(n / (time.perf_counter() - t0))
        cpu_rates.append(n / max(time.process_time() - c0, 1e-9))
    return {**_stats(rates, n), "images_per_cpu_s_median": statistics.median(cpu_rates)}


def _loader_rate(ds, workers: int, device: torch.device, batches: int, repeats: int,
                 normalize_on_device: bool = False) -> dict:
    cuda = device.type == "cuda"
    prefetch = 2
    # Steady state, not the queue: the workers keep workers * prefetch batches in flight, so the
    # warm-up takes those (the queue the workers filled while the loop started) and one more
    # round, and a timed run takes at least two rounds of the workers.
    warm = (prefetch + 1) * max(workers, 1)
    batches = max(batches, 2 * workers)
    total = (warm + repeats * batches) * BATCH
    loader = DataLoader(ds, batch_size=BATCH, num_workers=workers, pin_memory=cuda,
                        sampler=RandomSampler(ds, replacement=True, num_samples=total,
                                              generator=torch.Generator().manual_seed(0)),
                        persistent_workers=workers > 0,
                        prefetch_factor=prefetch if workers > 0 else None)
    it = iter(loader)

    def take(n: int) -> None:
        for _ in range(n):
            batch = next(it)
            moved = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            if normalize_on_device:
                moved["image"] = normalize_batch(moved["image"])
        if cuda:
            torch.cuda.synchronize()

    take(warm)
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        take(batches)
        rates.append(batches * BATCH / (time.perf_counter() - t0))
    del it
    return _stats(rates, batches * BATCH)


def _stage_ms(engine, plans) -> dict:
    """Median milliseconds a batch spends in each stage of ``SynthPeopleGPU.paint``."""
    times = {k: [] for k in ("pose", "rasterize", "people", "crop")}
    for plan in plans:
        ev = [torch.cuda.Event(enable_timing=True) for _ in range(5)]
        ev[0].record()
        p = {k: torch.as_tensor(v).to(engine.device) for k, v in plan.items()}
        body = engine._pose(p)
        ev[1].record()
        frag = engine._rasterize(body["verts"])
        ev[2].record()
        image, labels = engine._paint_people(p, body, frag)
        ev[3].record()
        engine._crop(p, plan, body, image, labels, None)
        ev[4].record()
        torch.cuda.synchronize()
        for i, k in enumerate(times):
            times[k].append(ev[i].elapsed_time(ev[i + 1]))
    return {k: statistics.median(v) for k, v in times.items()}


def _gpu_engine_rates(device: torch.device, workers: int, batch: int, batches: int,
                      repeats: int, paint_size: int) -> dict:
    """The GPU engine's labelled crops per second: paint alone, and the whole stream."""
    from nbf.data.synth_gpu import SynthPeopleGPU, device_batches

    cfg = SynthConfig(num_samples=10**7, seed=0, population="train", occluder_prob=0.25,
                      pipeline=PipelineConfig(augment=AugmentConfig()))
    plans = None
    out = {}
    for compiled in (False, True):  # the eager functions, then the default (compiled on CUDA)
        engine = SynthPeopleGPU(cfg, device, compile=compiled)
        if plans is None:
            plans = [engine.plan(range(i * batch, (i + 1) * batch)) for i in range(batches)]
        for p in plans[:2]:  # warm-up: allocator, kernels, the compile
            engine.paint(p)
        torch.cuda.synchronize()
        rates = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for p in plans:
                engine.paint(p)
            torch.cuda.synchronize()
            rates.append(batches * batch / (time.perf_counter() - t0))
        tag = "" if compiled else "_eager"
        out[f"gpu_engine_paint_b{batch}{tag}"] = _stats(rates, batches * batch)
        out[f"gpu_engine_stage_ms{tag}"] = _stage_ms(engine, plans)
    out["gpu_engine_compiled"] = engine.ops.enabled
    if paint_size > batch:  # the stream's paints: several batches at once
        big = [engine.plan(range(i * paint_size, (i + 1) * paint_size))
               for i in range(max(2, batches * batch // paint_size))]
        for p in big[:2]:
            engine.paint(p)
        rates, host = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for p in big:
                t1 = time.perf_counter()
                engine.paint(p)
                host.append(1e3 * (time.perf_counter() - t1))
            torch.cuda.synchronize()
            rates.append(len(big) * paint_size / (time.perf_counter() - t0))
        out[f"gpu_engine_paint_b{paint_size}"] = _stats(rates, len(big) * paint_size)
        # the host's time in a paint call (its one wait for the device included): near the
        # time per paint when the host, not the device, sets the rate
        out[f"gpu_engine_paint_b{paint_size}_call_ms"] = statistics.median(host)
    steps = (2 + repeats) * 4 * batches
    it = device_batches(engine, ([j * batch + k for k in range(batch)] for j in range(steps)),
                        workers=workers, prefetch=4, paint_size=paint_size)
    rates = []
    for r in range(2 + repeats):
        t0 = time.perf_counter()
        for _ in range(4 * batches):
            b = next(it)
        torch.cuda.synchronize()
        if r >= 2:  # the first rounds fill the workers' queues
            rates.append(4 * batches * batch / (time.perf_counter() - t0))
    assert b["image"].shape == (batch, 3, 320, 320)
    out[f"gpu_engine_stream_w{workers}_b{batch}"] = _stats(rates, 4 * batches * batch)
    out["gpu_engine_stream_paint_size"] = paint_size
    out["gpu_engine_compile_failed"] = dict(engine.ops.failed)  # functions run eagerly
    out["gpu_engine_peak_memory_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--num", type=int, default=1024, help="samples in the temporary shard set")
    p.add_argument("--shard-size", type=int, default=128)
    p.add_argument("--engine-images", type=int, default=30, help="per single-process run")
    p.add_argument("--batches", type=int, default=20, help="batches of 64 per loader run")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--gpu-engine-only", action="store_true")
    p.add_argument("--gpu-batch", type=int, default=256, help="the GPU engine's batch")
    p.add_argument("--gpu-paint-size", type=int, default=512,
                   help="crops a paint of the stream (device_batches' paint_size)")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.zeros(1, device=device)  # context creation outside the timings
    t_start = time.perf_counter()
    cv2.setNumThreads(1)  # inherited by the forked workers: one thread per worker process
    torch.set_num_threads(1)

    results = {}
    if device.type == "cuda":
        results.update(_gpu_engine_rates(device, args.workers, args.gpu_batch,
                                         max(2, args.batches // 2), args.repeats,
                                         args.gpu_paint_size))
    if args.gpu_engine_only:
        _report(args, device, results, t_start)
        return
    body = load_template()
    pipe = PipelineConfig(augment=AugmentConfig(), occlusion=OcclusionConfig(prob=0.5))
    cfg = SynthConfig(num_samples=args.num, seed=0, population="train", pipeline=pipe)
    engine = SynthPeople(cfg, body)
    for i in range(3):
        engine[i]
    counter = iter(range(10, 10**9))
    results["engine_render"] = _time(lambda n: [engine.render(next(counter)) for _ in range(n)],
                                     args.engine_images, args.repeats)
    results["engine_getitem"] = _time(lambda n: [engine[next(counter) % len(engine)]
                                                 for _ in range(n)],
                                      args.engine_images, args.repeats)
    with tempfile.TemporaryDirectory(prefix="nbf_bench_data_") as tmp:
        t0 = time.perf_counter()
        write_shards(tmp, args.num, cfg, body_model=body, shard_size=args.shard_size,
                     workers=args.workers, show_progress=False)
        rate = args.num / (time.perf_counter() - t0)
        results[f"shard_write_w{args.workers}"] = _stats([rate], args.num)
        shards = ShardDataset(tmp)
        for i in range(3):
            shards[i]
        results["shard_getitem"] = _time(
            lambda n: [shards[next(counter) % len(shards)] for _ in range(n)],
            4 * args.engine_images, args.repeats)
        w = args.workers
        results[f"engine_loader_w{w}"] = _loader_rate(engine, w, device, max(2, args.batches // 4),
                                                      args.repeats)
        results[f"shard_loader_w{w}"] = _loader_rate(shards, w, device, args.batches,
                                                     args.repeats)
        raw8 = ShardDataset(tmp, pipeline=PipelineConfig(augment=AugmentConfig(),
                                                         occlusion=OcclusionConfig(prob=0.5),
                                                         normalize=False))
        results[f"shard_loader_uint8_w{w}"] = _loader_rate(raw8, w, device, args.batches,
                                                           args.repeats, normalize_on_device=True)
    _report(args, device, results, t_start)


def _report(args, device, results, t_start) -> None:
    report = {
        "benchmark": "training data path: synthetic engine vs shards vs the GPU engine",
        "crop_size": 320, "batch_size": BATCH, "gpu_engine_batch": args.gpu_batch,
        "augment": "AugmentConfig() + occlusion patch p=0.5 (CPU engine, shards); the "
                   "trainer's configuration (GPU engine)",
        "device": _meta.device_name(device),
        "pinned_memory": device.type == "cuda", "workers": args.workers, "results": results,
        "machine": _meta.machine(),
        "torch": torch.__version__, "git_commit": _meta.git_commit(),
        "wall_s": time.perf_counter() - t_start,
    }
    _meta.write_json(args.out, report)
    for name, r in results.items():
        if not isinstance(r, dict) or "images_per_s_median" not in r:  # memory, stage times
            print(f"{name:24s} {r}")
            continue
        cpu = (f"; {r['images_per_cpu_s_median']:.1f} per CPU-s"
               if "images_per_cpu_s_median" in r else "")
        print(f"{name:24s} {r['images_per_s_median']:8.1f} img/s "
              f"(min {r['images_per_s_min']:.1f}, max {r['images_per_s_max']:.1f}{cpu})")
    print(f"{report['wall_s']:.0f} s; wrote {args.out}")


if __name__ == "__main__":
    main()
