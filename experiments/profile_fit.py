"""Where a fit's GPU time goes: the kernels of one whole ``Fitter.fit`` call, by total time.

    python experiments/profile_fit.py --batch 32 --compile --out experiments/results/logs/profile_fit.json

The scene is bench_fit's (858 kernels, O = 4, D = 64, 80 x 80 maps, oracle features). After a
warm-up call (compilation, graph capture), one call runs under ``torch.profiler`` with CUDA
activity; the kernels launched by the graph replays are traced like any other. Written: the
call's wall time, the summed kernel time (their ratio says whether the GPU is busy or waits
on the host), and the kernels by total time, each with its share of the summed time and the
part of the step it belongs to (a guess from its name: render, sort, likelihood, NBV, Adam).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from nbf.fit import FitConfig, Fitter

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402
from bench_fit import scene, sync  # noqa: E402

# name fragments -> part of the step (first match wins; inductor names its fused kernels after
# the operations they hold)
# (cuBLAS names carry "tilesize": the matrix products are matched before the tile binning)
PARTS = (("gemm", "matmul"), ("gemv", "matmul"), ("bmm", "matmul"), ("sm90", "matmul"),
         ("render_backward", "render"), ("render_forward", "render"), ("render", "render"),
         ("rank_tiles", "sort"), ("sort", "sort"), ("radix", "sort"), ("scan", "sort"),
         ("memcpy", "copy"), ("memset", "copy"), ("copy", "copy"),
         ("triton", "fused (inductor)"))


def part_of(name: str) -> str:
    low = name.lower()
    for frag, part in PARTS:
        if frag in low:
            return part
    return "other"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--compile", action="store_true", help="FitConfig(compile=True)")
    ap.add_argument("--two-hypotheses", action="store_true")
    ap.add_argument("--top", type=int, default=40)
    ap.add_argument("--device", default="cuda",
                    help="cpu: the operators by self time instead of kernels (a smoke test)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    device = torch.device(args.device)
    cuda = device.type == "cuda"
    nbv, bank, bg, feats, K, init = scene(args.batch, device, 858, 64)
    cfg = FitConfig(compile=args.compile, two_hypotheses=args.two_hypotheses)
    fitter = Fitter(nbv, bank, bg, cfg)
    t0 = time.perf_counter()
    fitter.fit(feats, K, **init)  # compiles (with --compile) and captures the graph
    sync(device)
    warm_s = time.perf_counter() - t0
    fitter.fit(feats, K, **init)
    sync(device)
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=acts) as prof:
        t0 = time.perf_counter()
        fitter.fit(feats, K, **init)
        sync(device)
        wall = time.perf_counter() - t0
    kernels = defaultdict(lambda: [0.0, 0])
    for ev in prof.events():
        if cuda and ev.device_type == torch.autograd.DeviceType.CUDA:
            us = ev.time_range.elapsed_us()  # a kernel's (or copy's) own duration
        elif not cuda and ev.device_type == torch.autograd.DeviceType.CPU:
            us = ev.self_cpu_time_total
        else:
            continue
        k = kernels[ev.name]
        k[0] += us
        k[1] += 1
    total_us = sum(v[0] for v in kernels.values())
    rows = sorted(kernels.items(), key=lambda kv: -kv[1][0])
    by_part = defaultdict(float)
    for name, (us, _) in rows:
        by_part[part_of(name)] += us
    steps = cfg.num_steps
    result = {
        "meta": _meta.run_info(device), "batch": args.batch, "steps": steps,
        "compile": args.compile, "two_hypotheses": args.two_hypotheses,
        "warm_up_call_s": warm_s, "wall_s": wall, "images_per_s": args.batch / wall,
        "kernel_time_s": total_us * 1e-6, "gpu_busy_share": total_us * 1e-6 / wall,
        "kernel_launches": sum(v[1] for v in kernels.values()),
        "per_step_ms_by_part": {p: us * 1e-3 / steps for p, us in
                                sorted(by_part.items(), key=lambda kv: -kv[1])},
        "kernels": [{"name": n[:160], "part": part_of(n), "total_ms": us * 1e-3, "calls": c,
                     "share": us / max(total_us, 1e-9)} for n, (us, c) in rows[:args.top]],
    }
    _meta.write_json(args.out, result, indent=1)
    print(f"wall {wall * 1e3:.1f} ms ({args.batch / wall:.1f} images/s), kernels "
          f"{total_us * 1e-3:.1f} ms ({result['gpu_busy_share']:.0%} busy), "
          f"{result['kernel_launches']} launches")
    for p, ms in result["per_step_ms_by_part"].items():
        print(f"  {p:18s} {ms:7.3f} ms/step")
    for k in result["kernels"][:25]:
        print(f"  {k['share']:6.1%} {k['total_ms']:8.2f} ms {k['calls']:6d}x  {k['part']:10s} "
              f"{k['name'][:90]}")
    print("wrote", args.out)


if __name__ == "__main__":
    sys.exit(main())
