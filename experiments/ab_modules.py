"""A/B of two builds of the compiled module on the same GPU, interleaved.

    python experiments/ab_modules.py --module main=.prebuilt/main/_C.so --module new=.prebuilt/new/_C.so \
        --rounds 2 --only "W-fit D=128,W-scale,W-dense" --out ab.json

Each round runs bench/bench_render.py once per module, in turn, each in its own process (two
builds register the same torch.ops.nbf names, so they cannot share one), loading the module
through NBF_EXT_LIBRARY; the Python package is this checkout's for both. The JSON holds every
run and, per workload and pass, each module's median over its runs' medians and the ratio to
the first module's. A table is printed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile

BENCH_RENDER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "bench", "bench_render.py")
PASSES = ("forward", "forward_backward", "graph_forward", "graph_forward_backward")


def run_once(name, lib, args, tmp, r):
    out = os.path.join(tmp, f"{name}_{r}.json")
    env = dict(os.environ, NBF_EXT_LIBRARY=os.path.abspath(lib))
    cmd = [sys.executable, BENCH_RENDER, "--device", args.device, "--no-reference",
           "--repeats", str(args.repeats), "--out", out]
    if args.only:
        cmd += ["--only", args.only]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"{name} round {r} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    with open(out) as fh:
        return json.load(fh)


def summarize(runs, names):
    table = {}
    for name in names:
        for report in runs[name]:
            for w in report["workloads"]:
                for label in PASSES:
                    if label in w["extension"]:
                        table.setdefault((w["name"], label), {}).setdefault(name, []).append(
                            w["extension"][label]["median_ms"])
    rows = []
    for (wl, label), per in table.items():
        row = {"workload": wl, "pass": label}
        base = statistics.median(per[names[0]]) if names[0] in per else None
        for name in names:
            if name in per:
                med = statistics.median(per[name])
                row[name] = {"median_ms": med, "runs_ms": per[name]}
                if base:
                    row[name]["ratio_to_" + names[0]] = med / base
        rows.append(row)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--module", action="append", required=True, help="NAME=path/to/_C.so (the first is the baseline)")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--only", default="W-fit D=128,W-scale,W-dense")
    ap.add_argument("--timeout", type=int, default=240, help="seconds per bench run")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    mods = [m.split("=", 1) for m in args.module]
    names = [n for n, _ in mods]
    runs = {n: [] for n in names}
    report = {"modules": dict(mods), "rounds": args.rounds, "runs": runs}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            order = mods if r % 2 == 0 else mods[::-1]  # alternate who goes first
            for name, lib in order:
                runs[name].append(run_once(name, lib, args, tmp, r))
                report["summary"] = summarize(runs, names)
                with open(args.out, "w") as fh:
                    json.dump(report, fh, indent=2)
    meta = runs[names[0]][0]["meta"]
    print(f"{meta.get('gpu', meta.get('cpu'))}, torch {meta['torch']}, {args.rounds} rounds, medians of {args.repeats} a run")
    print(f"{'workload':<14}{'pass':<24}" + "".join(f"{n + ' ms':>12}" for n in names) + f"{'ratio':>8}")
    for row in report["summary"]:
        vals = "".join(f"{row[n]['median_ms']:12.3f}" if n in row else f"{'-':>12}" for n in names)
        ratio = row.get(names[-1], {}).get("ratio_to_" + names[0])
        print(f"{row['workload']:<14}{row['pass']:<24}{vals}{ratio:8.3f}" if ratio else f"{row['workload']:<14}{row['pass']:<24}{vals}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
