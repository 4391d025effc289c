"""A/B of nbf.body.lbs.skin_points' 3 x 3 products on one GPU: the batched matmul (cuBLAS gemv)
against the elementwise form the package uses, on the GPU engine's batches.

    PYTHONPATH=python:. python experiments/ab_skinning.py --device cuda --out OUT.json

Times (1) skin_points alone on the engine's shapes ([256, 6890] points, 24 joints), both
forms, and their largest difference; (2) the GPU engine's paint rate (batch 256, the trainer's
configuration, compiled image functions) with each form, alternating A B A B ... over
--repeats rounds of --batches batches, the same plans in each.
"""

import argparse
import json
import statistics
import time

import torch

import nbf.body.lbs as lbs
import nbf.body.population as population
from nbf.data.synth_gpu import SynthPeopleGPU
from nbf.data import AugmentConfig, PipelineConfig, SynthConfig


def matmul_form(points, weights, transforms):
    T = torch.einsum("pj,bjmn->bpmn", weights, transforms)
    return (T[..., :3, :3] @ points[..., None])[..., 0] + T[..., :3, 3]


def sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize()


def timed(fn, dev, n):
    sync(dev)
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    sync(dev)
    return (time.perf_counter() - t0) / n


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    dev = torch.device(args.device)
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(args.batch, 6890, 3, generator=g).to(dev)
    w = torch.softmax(torch.randn(6890, 24, generator=g) * 3, 1).to(dev)
    T = torch.randn(args.batch, 24, 4, 4, generator=g).to(dev)
    forms = {"matmul": matmul_form, "elementwise": lbs.skin_points}
    out = {"device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
           "torch": torch.__version__,
           "max_abs_diff": float((matmul_form(pts, w, T) - lbs.skin_points(pts, w, T)).abs().max())}
    for name, fn in forms.items():
        fn(pts, w, T)
        out[f"skin_points_ms_{name}"] = 1e3 * timed(lambda: fn(pts, w, T), dev, 20)

    cfg = SynthConfig(num_samples=10**7, seed=0, population="train", occluder_prob=0.25,
                      pipeline=PipelineConfig(augment=AugmentConfig()))  # as bench/bench_data.py
    engine = SynthPeopleGPU(cfg, dev)
    plans = [engine.plan(range(i * args.batch, (i + 1) * args.batch)) for i in range(args.batches)]
    rates = {k: [] for k in forms}
    for r in range(args.repeats + 1):  # the first round warms up (compiles) both
        for name, fn in forms.items():
            population.skin_points = fn
            sync(dev)
            t0 = time.perf_counter()
            for p in plans:
                engine.paint(p)
            sync(dev)
            if r:
                rates[name].append(args.batch * len(plans) / (time.perf_counter() - t0))
    population.skin_points = lbs.skin_points
    for name, v in rates.items():
        out[f"paint_b{args.batch}_{name}"] = {"images_per_s_median": statistics.median(v),
                                              "runs": v}
    json.dump(out, open(args.out, "w"), indent=1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
