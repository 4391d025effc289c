"""Merge ab_gallery.py outputs and give paired differences (95 % bootstrap) to references.

    python experiments/real/summarize_ab.py OUT.json AB1.json AB2.json ... --ref regression/w=1
"""

import argparse
import json

import numpy as np


def boot(d, n=4000, seed=0):
    d = d[np.isfinite(d)]
    rng = np.random.default_rng(seed)
    m = rng.choice(d, (n, len(d))).mean(1)
    return [round(float(d.mean()), 4), round(float(np.percentile(m, 2.5)), 4),
            round(float(np.percentile(m, 97.5)), 4)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("inputs", nargs="+")
    ap.add_argument("--ref", action="append", default=[])
    args = ap.parse_args()
    res, people = {}, None
    for f in args.inputs:
        d = json.load(open(f))
        assert people is None or d["people"] == people, "different people"
        people = d["people"]
        res.update(d["results"])
    table = {}
    for k, r in res.items():
        h = np.array(r["held_out"], float)
        row = dict(held_out_mean=round(float(np.nanmean(h)), 4),
                   held_out_median=round(float(np.nanmedian(h)), 4))
        for ref in args.ref:
            if ref in res and ref != k:
                row[f"diff_vs_{ref}"] = boot(h - np.array(res[ref]["held_out"], float))
        if r.get("start_kept"):
            row["start_kept"] = {s: r["start_kept"].count(s) for s in set(r["start_kept"])}
        table[k] = row
        print(k, row)
    json.dump(dict(people=people, table=table, per_person={k: r["held_out"] for k, r in res.items()}),
              open(args.out, "w"), indent=1)


if __name__ == "__main__":
    main()
