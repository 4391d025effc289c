"""The GPU engine's host planner (``SynthPeopleGPU.plan``), ms a sample, one tree against another
on the same machine: one process per tree, both warm, plan the same batch in turn (the order
alternating), so each pair of batches sees the same machine; the pairs' ratio new / old is
summarized by its median with a bootstrap interval.

    python experiments/planner_ab.py ab --old /work/main --new . --pairs 30 --out F.json
    PYTHONPATH=python:. python experiments/planner_ab.py time          # this tree alone

A batch is 256 samples at the trainer's configuration (320 px, the default augmentation,
occluders at 0.25), planned after one warm-up batch on one torch thread (as a DataLoader
worker); times are CPU seconds of the planning process (process_time: on a shared machine the
wall clock also counts other processes' time).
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

BATCH = 256


def _planner():
    import torch

    from nbf.data.pipeline import AugmentConfig, PipelineConfig
    from nbf.data.synth import SynthConfig
    from nbf.data.synth_gpu import SynthPeopleGPU, _Planner

    torch.set_num_threads(1)
    cfg = SynthConfig(num_samples=10**7, seed=0, population="train", occluder_prob=0.25,
                      pipeline=PipelineConfig(augment=AugmentConfig()))
    planner = _Planner(SynthPeopleGPU(cfg, "cpu", compile=False))
    planner.plan(range(BATCH), 0)  # warm-up: caches, first calls
    return planner


def _cpu_ms(planner, start: int) -> float:
    c = time.process_time()
    planner.plan(range(start, start + BATCH), 0)
    return 1e3 * (time.process_time() - c) / BATCH


def serve() -> None:
    """Plan the batch starting at each index read from stdin; print its CPU ms a sample."""
    planner = _planner()
    print("ready", flush=True)
    for line in sys.stdin:
        print(f"{_cpu_ms(planner, int(line)):.6f}", flush=True)


def _server(tree: str) -> subprocess.Popen:
    path = f"{tree}/python:{tree}" + (f":{os.environ['PYTHONPATH']}"
                                       if os.environ.get("PYTHONPATH") else "")
    p = subprocess.Popen([sys.executable, os.path.abspath(__file__), "serve"],
                         env=dict(os.environ, PYTHONPATH=path), stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True)
    if p.stdout.readline().strip() != "ready":
        raise RuntimeError(f"the planner of {tree} did not start")
    return p


def ab(old: str, new: str, pairs: int, seed: int = 0) -> dict:
    servers = {"old": _server(old), "new": _server(new)}
    rows = []
    try:
        for k in range(pairs):
            start = 1_000_000 + k * BATCH  # both trees plan the same samples
            pair = {}
            for tag in (("old", "new") if k % 2 == 0 else ("new", "old")):
                s = servers[tag]
                s.stdin.write(f"{start}\n")
                s.stdin.flush()
                pair[tag] = float(s.stdout.readline())
            rows.append(pair)
            print(f"pair {k}: old {pair['old']:.3f} new {pair['new']:.3f} ms a sample (cpu)",
                  flush=True)
    finally:
        for s in servers.values():
            s.stdin.close()
            s.wait()
    ratio = np.array([p["new"] / p["old"] for p in rows])
    rng = np.random.default_rng(seed)
    boot = [float(np.median(rng.choice(ratio, len(ratio)))) for _ in range(2000)]
    return dict(old=old, new=new, batch=BATCH, pairs=rows,
                old_ms_median=statistics.median(p["old"] for p in rows),
                new_ms_median=statistics.median(p["new"] for p in rows),
                ratio_median=float(np.median(ratio)),
                ratio_ci95=[float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))])


def _commit(tree: str):
    """The tree's commit (with "+" if its python/ differs from it), None outside git."""
    try:
        head = subprocess.run(["git", "-C", tree, "rev-parse", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", tree, "diff", "--quiet", "HEAD", "--", "python"],
                               capture_output=True).returncode != 0
        return head + ("+" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("time")
    t.add_argument("--batches", type=int, default=4)
    sub.add_parser("serve")
    a = sub.add_parser("ab")
    a.add_argument("--old", required=True)
    a.add_argument("--new", default=".")
    a.add_argument("--pairs", type=int, default=30)
    a.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.cmd == "serve":
        serve()
        return
    if args.cmd == "time":
        planner = _planner()
        ms = [_cpu_ms(planner, 1_000_000 + k * BATCH) for k in range(args.batches)]
        print(json.dumps(dict(cpu_ms=ms, cpu_ms_median=statistics.median(ms))))
        return
    res = ab(os.path.abspath(args.old), os.path.abspath(args.new), args.pairs)
    res["commits"] = {tag: _commit(tree) for tag, tree in (("old", args.old), ("new", args.new))}
    res["machine"] = dict(cores=os.cpu_count(), load_average_at_end=list(os.getloadavg()))
    print(json.dumps({k: v for k, v in res.items() if k != "pairs"}, indent=1))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
