"""A/B of a video's start: each track from its previous frame's fit vs every frame afresh
(the lifted start), on the same frames; scored on the keypoint distance over the box height
(all keypoints, the Done-when number) per frame, paired.

    python experiments/real/ab_video_carry.py VIDEO OUT.json [--every 1] [--steps-scale 0.5]
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from nbf.inference import people as IP
from nbf.inference.images import load_pipeline


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("video")
    ap.add_argument("out")
    ap.add_argument("--every", type=int, default=1)
    ap.add_argument("--steps-scale", type=float, default=0.5)
    args = ap.parse_args()
    det = IP.use_detector("mediapipe")
    pipe = load_pipeline(None, "cpu", args.steps_scale, options=IP.keypoint_options([], det))
    res = {}
    for carry in (True, False):
        out = Path(args.out).with_suffix(f".{'carry' if carry else 'fresh'}")
        out.mkdir(parents=True, exist_ok=True)
        IP.fit_video(pipe, det, Path(args.video), out, None, True, "lift", args.every,
                     show_progress=False, carry=carry)
        traj = json.loads((out / f"{Path(args.video).stem}_trajectory.json").read_text())
        per = {}
        for tr in traj["tracks"].values():
            for f, fit in zip(tr["frames"], tr["fits"]):
                per[f] = fit["checks"].get("keypoint_error_box", np.nan)
        res["carry" if carry else "fresh"] = per
    frames = sorted(set(res["carry"]) & set(res["fresh"]))
    c = np.array([res["carry"][f] for f in frames])
    f = np.array([res["fresh"][f] for f in frames])
    d = c - f
    rng = np.random.default_rng(0)
    m = rng.choice(d, (4000, len(d))).mean(1)
    summary = dict(frames=frames, carry=c.tolist(), fresh=f.tolist(),
                   carry_median=float(np.median(c)), fresh_median=float(np.median(f)),
                   diff_mean=float(d.mean()), diff_ci95=[float(np.percentile(m, 2.5)),
                                                         float(np.percentile(m, 97.5))],
                   every=args.every, steps_scale=args.steps_scale)
    Path(args.out).write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k not in ("carry", "fresh")}))


if __name__ == "__main__":
    sys.exit(main())
