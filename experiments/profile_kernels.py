"""Where the GPU time of one render goes: per-kernel CUDA times from torch.profiler.

    python experiments/profile_kernels.py [--iters 20] [--out table.txt]

Profiles forward+backward (gradients to means) of the W-fit (D=128) and W-scale workloads of
bench_render.py and prints, per workload, the CUDA kernels sorted by total device time (divide
by --iters for one call). A diagnostic for tuning, not a benchmark: the JSON numbers come from
bench_render.py.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
from bench_render import Workload, make_inputs, workloads  # noqa: E402

import nbf_ext  # noqa: E402


def profile(w: Workload, iters: int) -> str:
    x = make_inputs(w, torch.device("cuda"), 0)
    m = x["means"].requires_grad_(True)

    def step():
        out = nbf_ext.render(m, x["precisions"], x["features"], x["intrinsics"], (w.size, w.size), w.k)
        torch.autograd.backward(out.features, x["cot"])
        m.grad = None

    for _ in range(5):
        step()
    torch.cuda.synchronize()
    acts = [torch.profiler.ProfilerActivity.CPU, torch.profiler.ProfilerActivity.CUDA]
    with torch.profiler.profile(activities=acts) as prof:
        for _ in range(iters):
            step()
        torch.cuda.synchronize()
    table = prof.key_averages().table(sort_by="cuda_time_total", row_limit=25, max_name_column_width=60)
    return f"== {w.name} B={w.b} N={w.n} {w.size}x{w.size} K={w.k} D={w.d}, {iters} iterations\n{table}\n"


def bare_step(w: Workload) -> str:
    """One forward+backward and nothing else: for running under Nsight Compute (ncu), whose
    counters would clash with torch.profiler's."""
    x = make_inputs(w, torch.device("cuda"), 0)
    m = x["means"].requires_grad_(True)
    out = nbf_ext.render(m, x["precisions"], x["features"], x["intrinsics"], (w.size, w.size), w.k)
    torch.autograd.backward(out.features, x["cot"])
    torch.cuda.synchronize()
    return f"== {w.name}: one step for ncu\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--out", default=None)
    ap.add_argument("--only", default=None, help="one workload by name (e.g. W-scale)")
    ap.add_argument("--bare", action="store_true", help="one step, no torch.profiler (run under ncu)")
    args = ap.parse_args()
    text = ""
    for w in workloads(torch.device("cuda"), quick=False):
        if w.name not in ((args.only,) if args.only else ("W-fit D=128", "W-scale")):
            continue
        text += bare_step(w) if args.bare else profile(w, args.iters)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text)


if __name__ == "__main__":
    main()
