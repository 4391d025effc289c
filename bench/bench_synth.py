"""Throughput of the synthetic people engine on CPU (images per second at 320 x 320).

Three labels: ``render`` (SynthPeople.render: pose, LBS, z-buffer, shading, labels),
``getitem`` (render + crop pipeline + normalization, what a training loop consumes) and
``dataloader_w{N}`` (DataLoader, batch 16, N worker processes). Each is warmed up, then
timed over ``--repeats`` runs of ``--images`` images; median and spread are reported.

    PYTHONPATH=python python bench/bench_synth.py [--images 100] [--repeats 5] [--workers 2]

Writes bench/results/synth_cpu.json (machine, torch version, git commit, load average).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from nbf.body import load_template
from nbf.data import SynthConfig, SynthPeople

import _meta

OUT = Path(__file__).resolve().parent / "results" / "synth_cpu.json"


def _time(fn, n: int, repeats: int) -> dict:
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(n)
        rates.append(n / (time.perf_counter() - t0))
    return {"images_per_s_median": statistics.median(rates), "images_per_s_min": min(rates),
            "images_per_s_max": max(rates), "images_per_run": n, "repeats": repeats}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--images", type=int, default=100)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args()

    body = load_template()
    cfg = SynthConfig(num_samples=100000, seed=0)
    ds = SynthPeople(cfg, body)
    for i in range(5):  # warm-up: allocator, texture bank, first-call overheads
        ds[i]
    results = {}
    counter = iter(range(10, 10**9))
    results["render"] = _time(lambda n: [ds.render(next(counter)) for _ in range(n)],
                              args.images, args.repeats)
    results["getitem"] = _time(lambda n: [ds[next(counter)] for _ in range(n)],
                               args.images, args.repeats)
    if args.workers > 0:
        loader = torch.utils.data.DataLoader(ds, batch_size=16, num_workers=args.workers,
                                             shuffle=True, persistent_workers=True,
                                             generator=torch.Generator().manual_seed(0))
        it = iter(loader)
        next(it)  # start the workers

        def run(n: int) -> None:
            for _ in range(max(1, n // 16)):
                next(it)

        results[f"dataloader_w{args.workers}"] = _time(run, 16 * max(1, args.images // 16),
                                                       args.repeats)
    report = {
        "benchmark": "synthetic people engine, CPU", "crop_size": cfg.crop_size,
        "results": results,
        "machine": _meta.machine(),
        "torch": torch.__version__, "torch_threads": torch.get_num_threads(),
        "git_commit": _meta.git_commit(),
        "mesh": {"vertices": int(body.num_vertices), "faces": int(body.faces.shape[0])},
        "note": "single-process labels run torch single-threaded inside render (see "
                "nbf.data.synth.single_threaded); the machine may be shared, see load average",
    }
    _meta.write_json(args.out, report)
    for name, r in results.items():
        print(f"{name:16s} {r['images_per_s_median']:7.1f} img/s "
              f"(min {r['images_per_s_min']:.1f}, max {r['images_per_s_max']:.1f})")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
