"""How much of an ``nbf eval`` run's error is the skeleton turned as a whole.

MPJPE counts a wrong global orientation in full; PA-MPJPE removes it with the best rotation.
This reads the per-image joints an eval run keeps (``samples.npz``) and reports, per model,
setting and method, the angle of that rotation (``nbf.eval.procrustes_rotation_deg``): its
median, quartiles and the share of images turned by more than 45° and 90°, beside the MPJPE.

    PYTHONPATH=python:. python experiments/orientation_error.py experiments/results/eval_cpu \\
        --out experiments/results/orientation_error_cpu.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from nbf.eval import procrustes_rotation_deg

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402

THRESHOLDS = (45.0, 90.0)


def summarise(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Rotation-angle statistics of pred [N, 14, 3] against gt [N, 14, 3 or 4]."""
    angle = procrustes_rotation_deg(torch.from_numpy(pred).double(),
                                    torch.from_numpy(gt[..., :3]).double()).numpy()
    q1, med, q3 = np.percentile(angle, [25, 50, 75])
    out = {"n": int(angle.size), "median_deg": float(med), "q1_deg": float(q1),
           "q3_deg": float(q3), "per_image_deg": [round(float(a), 1) for a in angle]}
    for t in THRESHOLDS:
        out[f"share_over_{t:.0f}"] = float((angle > t).mean())
    return out


def run_dir(path: Path) -> dict:
    """{model/setting/method: statistics} of one eval folder's samples.npz."""
    res = json.loads((path / "results.json").read_text())
    z = np.load(path / res.get("samples_file", "samples.npz"))
    keys = sorted({k.rsplit("/", 1)[0] for k in z.files if k.endswith("/joints3d")})
    rows = {}
    for k in keys:  # "setting/method" or "setting/model:method"
        row = summarise(z[f"{k}/joints3d"], z[f"{k.split('/', 1)[0]}/gt3d"])
        row["mpjpe_mm"] = float(np.nanmean(z[f"{k}/mpjpe"]))
        row["pa_mpjpe_mm"] = float(np.nanmean(z[f"{k}/pa_mpjpe"]))
        rows[k] = row
    return {"command": res.get("command"), "commit": res.get("commit"),
            "num_images": res.get("num_images"), "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="nbf eval output folders")
    ap.add_argument("--out", default=None, help="JSON file")
    args = ap.parse_args()
    report = {"runs": {}}
    for r in args.runs:
        report["runs"][r] = run_dir(Path(r))
        print(r)
        for k, row in report["runs"][r]["rows"].items():
            print(f"  {k:28s} median {row['median_deg']:6.1f}°  >45° {row['share_over_45']:4.0%}"
                  f"  >90° {row['share_over_90']:4.0%}  MPJPE {row['mpjpe_mm']:6.1f}"
                  f"  PA {row['pa_mpjpe_mm']:6.1f}")
    if args.out:
        report["run"] = _meta.run_info(torch.device("cpu"))
        _meta.write_json(args.out, report)


if __name__ == "__main__":
    main()
