"""Paired comparison of two networks, each under the AdvOcc positions searched against itself.

    python experiments/paired_own_search.py A_FIRST/samples.npz B_FIRST/samples.npz --out OUT.json

A_FIRST is an `nbf eval` run whose first checkpoint is network A (the AdvOcc search used A),
B_FIRST one whose first checkpoint is B; both on the same draw. Per image, A's error under A's
own adversary minus B's under B's, for the methods `init` and `fit` of the first checkpoint of
each run, with nbf.eval.report.paired_difference's bootstrap 95 % interval. The clean
setting has no search, so there A and B are compared within A_FIRST (`init` against the second
checkpoint's `NAME:init`, NAME given by --b-name).
"""

import argparse
import json

import numpy as np

from nbf.eval.report import paired_difference


def paired(x, y):
    """A − B per image: the mean, its interval, on how many images A is lower."""
    d = paired_difference(np.asarray(y, np.float64), np.asarray(x, np.float64))
    return dict(a=float(np.mean(x)), b=float(np.mean(y)), diff=d["mean"],
                ci95=[d["low"], d["high"]], a_better=d["wins"], n=d["n"])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a_first")
    ap.add_argument("b_first")
    ap.add_argument("--b-name", default="plain")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    a, b = np.load(args.a_first), np.load(args.b_first)
    if not np.array_equal(a["advocc80/index"], b["advocc80/index"]):
        raise SystemExit("the two runs are not on the same images")
    out = {}
    for method in ("init", "fit"):
        for metric in ("mpjpe", "pa_mpjpe"):
            key = f"advocc80/{method}/{metric}"
            out[f"advocc80_own_search/{method}/{metric}"] = paired(a[key], b[key])
            out[f"clean/{method}/{metric}"] = paired(
                a[f"clean/{method}/{metric}"], a[f"clean/{args.b_name}:{method}/{metric}"])
    json.dump(out, open(args.out, "w"), indent=1)
    for k, v in out.items():
        print(f"{k:36s} A {v['a']:6.1f}  B {v['b']:6.1f}  A-B {v['diff']:+6.1f} "
              f"[{v['ci95'][0]:+.1f}, {v['ci95'][1]:+.1f}]  A better on {v['a_better']}/{v['n']}")


if __name__ == "__main__":
    main()
