"""A/B of the GPU engine's rasterizer: the compiled z-buffer op (nbf_ext.rasterize_mesh) against
the vectorized PyTorch one (nbf.data.raster.rasterize_batch), on the same posed batches.

    PYTHONPATH=python:. python experiments/raster_op_ab.py --device cuda --batch 64 --rounds 10

Prints JSON: milliseconds per batch of each (median), the paired ratio old / op with a 95 %
interval of its geometric mean (t over log ratios of pairs, order alternated), and how far the
two agree (fraction of equal face ids, max |bary| and |depth| difference over drawn pixels).
"""

import argparse
import json
import math
import statistics
import time
from unittest import mock

import torch

from nbf.data import SynthConfig
from nbf.data import synth_gpu


def _time(fn, device):
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    out = fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return 1e3 * (time.perf_counter() - t0), out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args()
    dev = torch.device(args.device)
    engine = synth_gpu.SynthPeopleGPU(SynthConfig(num_samples=10**6, seed=0, population="train"), dev)
    verts = []
    with torch.no_grad():
        for i in range(args.batches):
            plan = engine.plan(range(i * args.batch, (i + 1) * args.batch))
            p = {k: torch.as_tensor(v).to(dev) for k, v in plan.items()}
            verts.append(engine._pose(p)["verts"])
    op = lambda v: engine._rasterize(v)  # noqa: E731
    old = lambda v: engine._rasterize(v)  # noqa: E731  (run with the op hidden, below)
    hidden = mock.patch.object(synth_gpu.nbf_ext, "has_extension", lambda: False)
    with torch.no_grad():
        for v in verts[:1]:  # warm-up, and the agreement of the two
            a = op(v)
            with hidden:
                b = old(v)
        drawn = a[0] >= 0
        agree = {"face_equal": float((a[0] == b[0]).float().mean()),
                 "bary_max_diff": float((a[1] - b[1]).abs()[drawn].max()) if drawn.any() else 0.0,
                 "depth_max_diff": float((a[2] - b[2]).abs()[drawn].max()) if drawn.any() else 0.0}
        ms_op, ms_old, logs = [], [], []
        for r in range(args.rounds):
            for v in verts:
                if r % 2 == 0:
                    t_op, _ = _time(lambda: op(v), dev)
                    with hidden:
                        t_old, _ = _time(lambda: old(v), dev)
                else:
                    with hidden:
                        t_old, _ = _time(lambda: old(v), dev)
                    t_op, _ = _time(lambda: op(v), dev)
                ms_op.append(t_op)
                ms_old.append(t_old)
                logs.append(math.log(t_old / t_op))
    m, s = statistics.mean(logs), statistics.stdev(logs) / math.sqrt(len(logs))
    print(json.dumps({"device": str(dev), "batch": args.batch, "pairs": len(logs),
                      "op_ms_median": statistics.median(ms_op), "old_ms_median": statistics.median(ms_old),
                      "speedup_geomean": math.exp(m), "speedup_95ci": [math.exp(m - 1.96 * s), math.exp(m + 1.96 * s)],
                      **agree}, indent=1))


if __name__ == "__main__":
    main()
