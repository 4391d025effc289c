"""A/B on the real gallery: keypoint weight × start, scored on HELD-OUT keypoints.

Every person of the gallery folder is detected once; each configuration fits all of them
in one batch. To score a weight without rewarding it for fitting the very points it is
scored on, the joints are split in two folds: the fit sees the keypoints of one fold and is
scored on the other's (median distance of the fitted joints' projections to the held-out
keypoints with visibility >= 0.5, over the box height), and the folds swap. Also recorded:
the same on all keypoints (the Done-when number), the largest joint-angle excess and the
final loss. Paired per person, 95 % bootstrap intervals of each configuration's mean
difference to the reference (weight 0, regression start).

    python experiments/real/ab_gallery.py GALLERY_DIR OUT.json [--weights 0,0.01,0.1,1]
        [--starts regression,lift,both] [--lrs 0.002,0.01] [--steps-scale F] [--all]
"""

import argparse
import json
import sys
import time
from dataclasses import replace

import numpy as np
import torch

from nbf.inference import people as IP
from nbf.detect import load_detector
from nbf.inference.images import load_pipeline, list_images, read_image

FOLDS = ({"left_elbow", "right_elbow", "left_knee", "right_knee", "neck"},
         {"left_wrist", "right_wrist", "left_ankle", "right_ankle", "head", "left_hip",
          "right_hip", "left_shoulder", "right_shoulder"})


def held_out(p, names):
    from nbf.body.constants import SMPL_JOINT_NAMES
    idx = [SMPL_JOINT_NAMES.index(n) for n in names]
    seen, hidden = p.keypoints.copy(), p.keypoints.copy()
    seen[idx, 2] = 0
    mask = np.ones(24, bool)
    mask[idx] = False
    hidden[mask, 2] = 0
    return replace(p, keypoints=seen), hidden


def score(p, kp, joints):
    uv = IP.project_to_image(joints, p.crop)
    ok = kp[:, 2] >= 0.5
    if not ok.any():
        return np.nan
    d = np.linalg.norm(uv[ok] - kp[ok, :2], axis=1)
    return float(np.median(d)) / (p.crop.box[3] - p.crop.box[1])


def boot(d, n=2000, seed=0):
    d = d[np.isfinite(d)]
    rng = np.random.default_rng(seed)
    m = rng.choice(d, (n, len(d))).mean(1)
    return float(d.mean()), float(np.percentile(m, 2.5)), float(np.percentile(m, 97.5))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("gallery")
    ap.add_argument("out")
    ap.add_argument("--weights", default="0,0.01,0.1,1")
    ap.add_argument("--starts", default="regression,lift,both")
    ap.add_argument("--steps-scale", type=float, default=1.0)
    ap.add_argument("--lrs", default=None, help="fitter learning rates (default nbf fit's)")
    ap.add_argument("--masks", default="0", help="0, 1 or 0,1: the fit sees the features "
                    "outside each person's mask as background (infer_people.mask_features)")
    ap.add_argument("--all", action="store_true", help="also fit on all keypoints")
    args = ap.parse_args()
    torch.manual_seed(0)
    det = load_detector(fine=True, masks=True)  # nbf fit's search of photographs
    pipe = load_pipeline(None, "cpu", args.steps_scale)
    base_cfg = pipe.fitter.config
    people = []
    for f in list_images(args.gallery):
        people += IP.detect_people(det, read_image(f), None, f.stem, str(f), True)
    print(f"{len(people)} people", flush=True)
    results = {}
    lrs = [float(x) for x in args.lrs.split(",")] if args.lrs else [base_cfg.lr]
    masks = [bool(int(x)) for x in args.masks.split(",")]
    for start, lr, w, pm in ((s, lr, float(w), m) for s in args.starts.split(",") for lr in lrs
                             for w in args.weights.split(",") for m in masks):
        pipe.fitter.config = replace(base_cfg, keypoint_weight=w, lr=lr)
        t0 = time.time()
        held = np.zeros((2, len(people)))
        for k, names in enumerate(FOLDS):
            parts = [held_out(p, names) for p in people]
            res = IP.fit_people(pipe, [a for a, _ in parts], start, person_masks=pm)
            held[k] = [score(p, h, res.out.fit.joints[i])
                       for i, (p, (_, h)) in enumerate(zip(people, parts))]
        checks = [{}] * len(people)
        res = None
        if args.all:
            res = IP.fit_people(pipe, people, start, person_masks=pm)
            checks = [IP.person_checks(p, res.out.fit.joints[i], res.out.fit.body_pose[i])
                      for i, p in enumerate(people)]
        key = f"{start}/w={w:g}" + (f"/lr={lr:g}" if args.lrs else "") + (
            f"/mask={int(pm)}" if len(masks) > 1 else "")
        results[key] = dict(
            held_out=np.nanmean(held, 0).tolist(),
            all_kp=[c.get("keypoint_error_box", np.nan) for c in checks],
            angle_excess=[c.get("angle_excess_deg", np.nan) for c in checks],
            start_kept=res.start if res else None,
            seconds=time.time() - t0)
        r = results[key]
        print(f"{key:22s} held-out {np.nanmean(r['held_out']):.4f} "
              f"(median {np.nanmedian(r['held_out']):.4f})  all {np.nanmedian(r['all_kp']):.4f}"
              f"  angle>lim max {np.nanmax(r['angle_excess'] + [0]):.1f}  {r['seconds']:.0f}s",
              flush=True)
    ref = results.get("regression/w=0")
    summary = {}
    for key, r in results.items():
        s = dict(held_out_mean=float(np.nanmean(r["held_out"])),
                 held_out_median=float(np.nanmedian(r["held_out"])),
                 all_kp_median=float(np.nanmedian(r["all_kp"])),
                 within_5pct=int(np.sum(np.array(r["all_kp"]) <= 0.05)),
                 angle_excess_max=float(np.nanmax(r["angle_excess"] + [0])))
        if ref is not None and key != "regression/w=0":
            d = np.array(r["held_out"]) - np.array(ref["held_out"])
            s["held_out_diff_vs_ref"] = boot(d)
        summary[key] = s
    json.dump(dict(people=[p.crop.name for p in people], results=results, summary=summary,
                   folds=[sorted(f) for f in FOLDS]), open(args.out, "w"), indent=1)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    sys.exit(main())
