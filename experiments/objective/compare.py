"""Paired differences between two arms of oracle_ab.py runs on the same images:
``python experiments/objective/compare.py A.json:arm B.json:arm`` prints B − A (mm) of the fit
from the init and of the fit from the truth, with 95 % bootstrap intervals."""

import json
import sys

import numpy as np

from nbf.eval.report import paired_difference


def load(spec):
    path, _, arm = spec.rpartition(":")
    r = json.load(open(path))
    return r["arms"][arm]["per_image"]


a, b = load(sys.argv[1]), load(sys.argv[2])
for key in ("fit", "from_truth"):
    d = paired_difference(np.array(a[key]), np.array(b[key]))
    print(f"{key:10s} B − A {d['mean']:+6.1f} mm ({d['low']:+.1f} … {d['high']:+.1f}), "
          f"B better on {d['wins']} of {d['n']}")
