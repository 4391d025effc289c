"""The GPU engine's host planner (``SynthPeopleGPU.plan``), ms a sample, one tree against another
on the same machine: rounds alternate between the two trees (a fresh process each), and the
paired per-round ratio new / old is summarized with a bootstrap interval.

    python experiments/planner_ab.py ab --old /work/main --new . --rounds 8 --out F.json
    PYTHONPATH=python:. python experiments/planner_ab.py time          # this tree alone

A round plans ``--batches`` batches of 256 samples at the trainer's configuration (320 px, the
default augmentation, occluders at 0.25) after one warm-up batch, on one torch thread (as a
DataLoader worker), and reports CPU seconds (process_time: on a shared machine the wall clock
also counts other processes' time) and wall seconds per sample.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np


def time_planner(batches: int, batch: int, start: int) -> dict:
    import torch

    from nbf.data.pipeline import AugmentConfig, PipelineConfig
    from nbf.data.synth import SynthConfig
    from nbf.data.synth_gpu import SynthPeopleGPU, _Planner

    torch.set_num_threads(1)
    cfg = SynthConfig(num_samples=10**7, seed=0, population="train", occluder_prob=0.25,
                      pipeline=PipelineConfig(augment=AugmentConfig()))
    planner = _Planner(SynthPeopleGPU(cfg, "cpu", compile=False))
    planner.plan(range(start, start + batch), 0)  # warm-up: caches, first calls
    cpu, wall = [], []
    for j in range(batches):
        lo = start + (j + 1) * batch
        t, c = time.perf_counter(), time.process_time()
        planner.plan(range(lo, lo + batch), 0)
        cpu.append(1e3 * (time.process_time() - c) / batch)
        wall.append(1e3 * (time.perf_counter() - t) / batch)
    return dict(cpu_ms=cpu, wall_ms=wall, cpu_ms_median=statistics.median(cpu),
                wall_ms_median=statistics.median(wall))


def _round(tree: str, batches: int, start: int) -> dict:
    path = f"{tree}/python:{tree}" + (f":{os.environ['PYTHONPATH']}"
                                       if os.environ.get("PYTHONPATH") else "")
    env = dict(os.environ, PYTHONPATH=path)
    out = subprocess.run([sys.executable, __file__, "time", "--batches", str(batches),
                          "--start", str(start)], env=env, capture_output=True, text=True,
                         check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def ab(old: str, new: str, rounds: int, batches: int, seed: int = 0) -> dict:
    rows = []
    for r in range(rounds):
        start = 100_000 * (r + 1)  # both trees plan the same samples in a round
        pair = {}
        for tag, tree in ((("old", old), ("new", new)) if r % 2 == 0
                          else (("new", new), ("old", old))):
            pair[tag] = _round(tree, batches, start)["cpu_ms_median"]
        rows.append(pair)
        print(f"round {r}: old {pair['old']:.3f} new {pair['new']:.3f} ms a sample "
              f"(cpu)", flush=True)
    ratio = np.array([p["new"] / p["old"] for p in rows])
    rng = np.random.default_rng(seed)
    boot = [float(np.median(rng.choice(ratio, len(ratio)))) for _ in range(2000)]
    return dict(old=old, new=new, rounds=rows,
                old_ms_median=statistics.median(p["old"] for p in rows),
                new_ms_median=statistics.median(p["new"] for p in rows),
                ratio_median=float(np.median(ratio)),
                ratio_ci95=[float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("time")
    t.add_argument("--batches", type=int, default=4)
    t.add_argument("--batch", type=int, default=256)
    t.add_argument("--start", type=int, default=100_000)
    a = sub.add_parser("ab")
    a.add_argument("--old", required=True)
    a.add_argument("--new", default=".")
    a.add_argument("--rounds", type=int, default=8)
    a.add_argument("--batches", type=int, default=4)
    a.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.cmd == "time":
        print(json.dumps(time_planner(args.batches, args.batch, args.start)))
        return
    res = ab(os.path.abspath(args.old), os.path.abspath(args.new), args.rounds, args.batches)
    res["machine"] = dict(cores=os.cpu_count(), load_average_at_end=list(os.getloadavg()))
    print(json.dumps({k: v for k, v in res.items() if k != "rounds"}, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
