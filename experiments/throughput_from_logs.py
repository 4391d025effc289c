"""Training throughput from runs' log.jsonl: images/s and data-wait share, medians over the log
records with each run's first record (its compilation) dropped; written as a benchmark JSON.

    PYTHONPATH=python:. python experiments/throughput_from_logs.py --device "NVIDIA H100 80GB HBM3" \\
        --torch 2.11.0+cu130 --out bench/results/train_throughput_h100.json \\
        NAME=RECORD_DIR[@COMMIT] ...
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path


def summarise(record: Path) -> dict:
    rows = [json.loads(x) for x in (record / "log.jsonl").read_text().splitlines() if x.strip()]
    cfg = json.loads((record / "config.json").read_text())
    rows = [r for r in rows if "images_per_s" in r][1:]  # the first: compilation
    ips = [r["images_per_s"] for r in rows]
    wait = [r["data_wait_share"] for r in rows]
    # whether the step ran compiled: the log says so where it has the field; else the
    # configuration, unless a stdout log of the run reports the compile's failure
    failed = any("torch.compile failed" in f.read_text(errors="replace")
                 for f in record.glob("stdout*.log"))
    compiled = (all(r["compiled"] for r in rows) if rows and "compiled" in rows[0]
                else bool(cfg.get("compile")) and not failed)
    return {"record": str(record), "steps": rows[-1]["step"], "batch_size": cfg["batch_size"],
            "compile": compiled, "compile_configured": cfg.get("compile"), "amp": cfg.get("amp"), "log_records": len(rows),
            "note": "the first log record (its compilation) dropped",
            "images_per_s_median_of_log": statistics.median(ips),
            "images_per_s_min_of_log": min(ips), "images_per_s_max_of_log": max(ips),
            "data_wait_share_median_of_log": statistics.median(wait),
            "data_wait_share_max_of_log": max(wait)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="NAME=RECORD_DIR[@COMMIT]")
    p.add_argument("--device", required=True)
    p.add_argument("--torch", required=True)
    p.add_argument("--benchmark", default="nbf train at the shipped configuration with the GPU "
                   "data engine, 15 planning workers, from the runs' log.jsonl")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    runs = {}
    for spec in a.runs:
        name, rest = spec.split("=", 1)
        path, _, commit = rest.partition("@")
        runs[name] = dict(summarise(Path(path)), **({"git_commit": commit} if commit else {}))
    Path(a.out).write_text(json.dumps({"benchmark": a.benchmark, "device": a.device,
                                       "torch": a.torch, "runs": runs}, indent=1) + "\n")
    for k, v in runs.items():
        print(f"{k}: {v['images_per_s_median_of_log']:.0f} images/s, data wait "
              f"{100 * v['data_wait_share_median_of_log']:.1f} % ({v['log_records']} records)")


if __name__ == "__main__":
    main()
