"""The GPU engine's stream, its host side on the CPU: what the planner costs per sample, what a
plan weighs, what the main process pays to receive one from a DataLoader worker (the plan as
a dict of arrays, as the stream sent it before, against one packed buffer), and how many torch
calls one paint makes (each a kernel launch, or a view, on CUDA).

    PYTHONPATH=python python experiments/stream_host_costs.py --out experiments/results/F.json

Times are CPU seconds (process_time) where the machine is shared: the minimum over repeats is
the least disturbed.
"""

from __future__ import annotations

import argparse
import collections
import json
import time

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from nbf.data.pipeline import AugmentConfig, PipelineConfig
from nbf.data.synth import SynthConfig
from nbf.data.synth_gpu import PackedPlan, SynthPeopleGPU

VIEWS = {"view", "expand", "_unsafe_view", "unsqueeze", "slice", "select", "permute", "squeeze",
         "t", "transpose", "alias", "as_strided", "unbind", "split", "detach", "reshape"}


class _Plans(torch.utils.data.Dataset):
    """The same plan, again and again, as a dict or packed: the transfer alone."""

    def __init__(self, plan, packed: bool, n: int):
        self.plan, self.packed, self.n = plan, packed, n

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return PackedPlan.pack(self.plan) if self.packed else self.plan


def receive_ms(plan, packed: bool, workers: int, n: int) -> dict:
    loader = torch.utils.data.DataLoader(_Plans(plan, packed, n), batch_size=None,
                                         num_workers=workers, prefetch_factor=4)
    it = iter(loader)
    for _ in range(2 * workers * 4):  # the queues the workers filled while the loop started
        next(it)
    c0, t0, k = time.process_time(), time.perf_counter(), 0
    for _ in it:
        k += 1
    return {"main_cpu_ms": 1e3 * (time.process_time() - c0) / k,
            "wall_ms": 1e3 * (time.perf_counter() - t0) / k}


class _Count(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.calls = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        self.calls["views" if name in VIEWS else "compute"] += 1
        return func(*args, **(kwargs or {}))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    cfg = SynthConfig(num_samples=10**7, seed=0, population="train", occluder_prob=0.25,
                      pipeline=PipelineConfig(augment=AugmentConfig()))
    eng = SynthPeopleGPU(cfg, "cpu", compile=False)
    eng.plan(range(a.batch))
    ms = []
    for r in range(a.repeats):
        c0 = time.process_time()
        plan = eng.plan(range((r + 1) * a.batch, (r + 2) * a.batch))
        ms.append(1e3 * (time.process_time() - c0) / a.batch)
    packed = PackedPlan.pack(plan)
    out = {"batch": a.batch, "plan_ms_per_sample_min": min(ms),
           "plan_ms_per_sample_median": float(np.median(ms)),
           "plan_arrays": len(plan), "plan_bytes": int(sum(v.nbytes for v in plan.values())),
           "packed_bytes": int(packed.buffer.numel()), "receive": {}}
    c0 = time.process_time()
    for _ in range(20):
        PackedPlan.pack(plan)
    out["pack_ms"] = 1e3 * (time.process_time() - c0) / 20
    for packed_arm in (False, True, False, True):  # alternating: the box is shared
        r = receive_ms(plan, packed_arm, a.workers, 200)
        for k, v in r.items():
            out["receive"].setdefault(f"{'packed' if packed_arm else 'dict'}_{k}", []).append(v)
    small = eng.plan(range(8))
    eng.paint(small)
    count = _Count()
    with torch.no_grad(), count:
        eng.paint(small)
    out["paint_torch_calls_eager"] = dict(count.calls)
    text = json.dumps(out, indent=1)
    print(text)
    if a.out:
        open(a.out, "w").write(text + "\n")


if __name__ == "__main__":
    main()
