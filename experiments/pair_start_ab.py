"""Two arms of ``start_ab.py`` runs on the same crops paired: B's fit − A's fit per setting,
paired 95 % bootstrap interval (``nbf.eval.report.paired_difference``). Checks that both runs
scored the same images with the same init (the CPU fit is deterministic: an arm run twice
ends bit for bit the same). A comma-separated list of runs is pooled (e.g. two runs over
consecutive images, ``--skip``).

    python experiments/pair_start_ab.py RUN_A.json ARM_A RUN_B.json ARM_B [--out pair.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from nbf.eval.report import paired_difference


def pooled(runs: str) -> dict:
    """The settings of one or more start_ab.py runs (comma-separated), images concatenated."""
    out: dict = {}
    for r in runs.split(","):
        for s, v in json.loads(Path(r).read_text())["settings"].items():
            got = out.setdefault(s, {"images": {}})["images"]
            for k, x in v["images"].items():
                got.setdefault(k, []).extend(x)
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run_a")
    p.add_argument("arm_a")
    p.add_argument("run_b")
    p.add_argument("arm_b")
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    ra, rb = (pooled(r) for r in (a.run_a, a.run_b))
    out = {}
    for s in ra:
        if s not in rb:
            continue
        ia, ib = ra[s]["images"], rb[s]["images"]
        if ia["index"] != ib["index"] or ia["init"] != ib["init"]:
            raise SystemExit(f"{s}: the runs scored other images or inits")
        x, y = np.array(ia[a.arm_a]), np.array(ib[a.arm_b])
        d = paired_difference(x, y)
        out[s] = dict(a=float(x.mean()), b=float(y.mean()), init=float(np.mean(ia["init"])),
                      b_minus_a=d, b_minus_init=paired_difference(np.array(ia["init"]), y))
        print(f"{s}: {a.arm_a} {x.mean():.1f}, {a.arm_b} {y.mean():.1f} mm; B − A "
              f"{d['mean']:+.1f} ({d['low']:+.1f} … {d['high']:+.1f}), lower on {d['wins']} "
              f"of {d['n']}")
    if a.out:
        a.out.write_text(json.dumps(dict(a=[str(a.run_a), a.arm_a], b=[str(a.run_b), a.arm_b],
                                         settings=out), indent=1) + "\n")


if __name__ == "__main__":
    main()
