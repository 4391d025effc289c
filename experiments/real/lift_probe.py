"""How much 3D does the detector's own lift hold, and what does the fit do to it? On the
500 clean crops of the keypoint report (synth:test seed 1000, BlazePose detected on the
renders: experiments/results/real/eval_keypoints.npz), against the truth, PA-MPJPE (mm):

* ``blazepose``: BlazePose's metric world landmarks themselves, mapped to 13 of the LSP-14
  joints (no head top: BlazePose has none);
* ``lift``: the body model lifted to them (``nbf.detect.lift.lift_pose``, the template's
  shape, as ``nbf fit`` starts on photographs), LSP-14 from the body model's regressor;
* the report's methods from its samples file (``--samples``): ``init`` (the network's
  regression), ``fit``, ``fit_kp``, ``fit_kp_lift`` (the lifted start fitted with the keypoints:
  what ``nbf fit`` runs on real photographs).

Every method on the crops BlazePose found, paired against ``fit_kp_lift`` (bootstrap over
crops), on 13 joints and, for all but ``blazepose``, on the 14.

    PYTHONPATH=python:. python experiments/real/lift_probe.py --samples eval_kp/samples.npz \\
        --out experiments/results/real/lift_probe_stage5.json
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from nbf.body import constants as BC
from nbf.body import load_template
from nbf.detect import smpl_points3d
from nbf.detect.landmarks import BLAZEPOSE_NAMES
from nbf.detect.lift import lift_pose
from nbf.eval.report import paired_difference
from nbf.metrics import joint_errors, procrustes_align

M_TO_MM = 1000.0
# LSP-14 without the head top, from BlazePose's landmarks (the neck: mid-shoulders)
LSP13 = [n for n in BC.LSP_JOINT_NAMES if n != "head_top"]


def blazepose_lsp13(lm: np.ndarray) -> np.ndarray:
    """landmarks [33, 3] → [13, 3] in LSP order (head top left out)."""
    ix = {n: i for i, n in enumerate(BLAZEPOSE_NAMES)}
    rows = []
    for n in LSP13:
        if n == "neck":
            rows.append(lm[[ix["left_shoulder"], ix["right_shoulder"]]].mean(0))
        else:
            rows.append(lm[ix[n]])
    return np.stack(rows)


def pa_mpjpe(pred: torch.Tensor, target: torch.Tensor) -> np.ndarray:
    """Per-crop PA-MPJPE (mm) of [B, J, 3] against [B, J, 3]."""
    aligned = procrustes_align(pred.double(), target.double())
    return (joint_errors(aligned, target.double()).mean(1) * M_TO_MM).numpy()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keypoints", default="experiments/results/real/eval_keypoints.npz")
    p.add_argument("--samples", required=True, help="the keypoint report's samples.npz")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    z = np.load(a.keypoints)
    s = np.load(a.samples)
    index = s["clean/index"]
    rows = {int(i): r for r, (st, i) in enumerate(zip(z["setting"], z["index"])) if st == "clean"}
    pick = np.array([rows[int(i)] for i in index])
    found = z["found"][pick] > 0
    gt = torch.as_tensor(s["clean/gt3d"][..., :3], dtype=torch.float64)
    keep13 = [BC.LSP_JOINT_NAMES.index(n) for n in LSP13]
    lm = z["landmarks3d"][pick].astype(np.float64)
    vis = z["keypoints"][pick][..., 2]
    per = {}
    per["blazepose"] = pa_mpjpe(torch.as_tensor(np.stack([blazepose_lsp13(x) for x in lm])),
                                gt[:, keep13])
    body = load_template()
    pts, w = [], []
    for b in range(len(pick)):
        idx, p3 = smpl_points3d(lm[b])
        pts.append(p3)
        w.append(vis[b, idx])
    with torch.no_grad():
        lift = lift_pose(body, torch.as_tensor(np.stack(pts), dtype=torch.float32),
                         torch.as_tensor(np.stack(w), dtype=torch.float32))
        lsp = body(global_orient=lift.global_orient, body_pose=lift.body_pose).joints_lsp
    per14 = {"lift": pa_mpjpe(lsp, gt)}
    per["lift"] = pa_mpjpe(lsp[:, keep13], gt[:, keep13])
    for m in ("init", "fit", "fit_kp", "fit_kp_lift"):
        j = torch.as_tensor(s[f"clean/{m}/joints3d"], dtype=torch.float64)
        per[m] = pa_mpjpe(j[:, keep13], gt[:, keep13])
        per14[m] = pa_mpjpe(j, gt)
    f = found
    out = {"crops": int(len(pick)), "found": int(f.sum()),
           "pa_mpjpe_13_mean": {k: float(v[f].mean()) for k, v in per.items()},
           "pa_mpjpe_14_mean": {k: float(v[f].mean()) for k, v in per14.items()},
           "paired_13_minus_fit_kp_lift": {k: paired_difference(per["fit_kp_lift"][f], v[f])
                                           for k, v in per.items() if k != "fit_kp_lift"}}
    for k, v in out["pa_mpjpe_13_mean"].items():
        d = out["paired_13_minus_fit_kp_lift"].get(k)
        print(f"{k:12s} PA-MPJPE (13) {v:6.1f}" + (
            f"   − fit_kp_lift {d['mean']:+6.1f} ({d['low']:+.1f} … {d['high']:+.1f})" if d else ""))
    with open(a.out, "w") as fh:
        json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
