"""Detect the 2D keypoints of nbf eval's synthetic test crops on this (CPU) machine, into one
file for `nbf eval --keypoints FILE.npz` on a GPU machine without mediapipe.

    python experiments/real/detect_eval_keypoints.py OUT.npz [--num 500] [--seed 1000] \
        [--corners SAMPLES.npz] [--reuse OLD.npz] [--limit N]

The clean crops of synth:test (`--num`, `--seed`, `--crop-size` as nbf eval takes them); with
`--corners` (the samples.npz of an nbf eval report of the same network, draw and AdvOcc
settings) also each AdvOcc crop at the corner that report's search chose: the AdvOcc position
depends on the network, so it has to come from a run of it. `--reuse`: keep an earlier file's
entries (no second detection of the same crop). `--limit`: the first N images only (timing).
"""

import argparse
import sys
import time

import numpy as np

from nbf.eval import keypoints as EK
from nbf.eval.advocc import ADVOCC_SETTINGS
from nbf.eval.runner import synth_data


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--num", type=int, default=500)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--crop-size", type=int, default=320)
    ap.add_argument("--corners", default=None)
    ap.add_argument("--reuse", default=None)
    ap.add_argument("--limit", type=int, default=None)
    args = ap.parse_args()
    data = synth_data("test", args.num, args.seed, args.crop_size)
    meta = dict(data=data.name, seed=args.seed, crop_size=data.crop_size)
    entries, have = [], set()
    if args.reuse:
        old = EK.KeypointFile(args.reuse, **meta)
        entries = old.entries()
        have = {(e["setting"], e["index"], tuple(e["corner"])) for e in entries}
    todo = [("clean", i, (-1, -1)) for i in range(args.num)]
    if args.corners:
        z = np.load(args.corners)
        for s in ADVOCC_SETTINGS:
            if f"{s}/index" in z:
                todo += [(s, int(i), tuple(int(v) for v in c))
                         for i, c in zip(z[f"{s}/index"], z[f"{s}/corner"])]
    todo = [t for t in todo if (t[0], t[1], t[2]) not in have
            and (args.limit is None or t[1] < args.limit)]
    t_render = t_detect = 0.0
    for k, (setting, i, corner) in enumerate(todo):
        t0 = time.perf_counter()
        crop = EK.eval_crop(data, i, setting, corner, args.seed)
        t1 = time.perf_counter()
        kp, found, l3 = EK.detect_crop(crop)
        t2 = time.perf_counter()
        t_render, t_detect = t_render + t1 - t0, t_detect + t2 - t1
        entries.append(dict(setting=setting, index=i, corner=corner, crop=crop, keypoints=kp,
                            found=found, landmarks3d=l3))
        if (k + 1) % 100 == 0:
            print(f"{k + 1}/{len(todo)} crops", flush=True)
    EK.write_keypoint_file(args.out, entries, meta)
    n = max(len(todo), 1)
    found = {s: (int(sum(float(e["found"]) for e in entries if e["setting"] == s)),
                 sum(e["setting"] == s for e in entries)) for s in {e["setting"] for e in entries}}
    print(f"{len(todo)} crops detected: {1000 * t_detect / n:.1f} ms a crop to detect, "
          f"{1000 * t_render / n:.1f} ms to draw; found (people, crops): {found}; "
          f"{len(entries)} entries in {args.out}")


if __name__ == "__main__":
    sys.exit(main())
