"""Probe: the selfie-segmentation models inside the mediapipe 0.10.14 wheel as a second cue
on the small-window pose detections of ``probe_small_windows.py``.

    python experiments/real/probe_selfie_mask.py OUT.json WINDOWS.json GALLERY_DIR \
        [--heat IMAGE --box x0,y0,x1,y1 [--side 48]]

For every detection of WINDOWS.json (labels "person" / "clutter" / "on_found" / "found"),
the general (256 × 256) and the landscape (144 × 256) selfie model on a square window of
``SPAN`` × the box's longer side around it (cubic resize), and the mean mask inside the box;
then, per model, how many not-person detections score at least what each person scores.
``--heat``: the general model alone as a proposal on IMAGE: every window of SIDE (half-side
steps) upscaled to 256, the highest mask per pixel; the fraction of the image over 0.5 and
the mean inside BOX (a person by eye).
"""

import argparse
import json
from pathlib import Path

import cv2
import numpy as np

from nbf.detect import mediapipe_pose as M

SPAN = 2.0


def models():
    import mediapipe as mp

    with M.quiet_native_logs():
        return {k: mp.solutions.selfie_segmentation.SelfieSegmentation(model_selection=v)
                for k, v in (("general", 0), ("landscape", 1))}


def mask_mean(seg, img, box, span=SPAN, size=256):
    H, W = img.shape[:2]
    x0, y0, x1, y1 = box
    half = span * max(x1 - x0, y1 - y0) / 2
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    X0, Y0 = int(max(cx - half, 0)), int(max(cy - half, 0))
    X1, Y1 = int(min(cx + half, W)), int(min(cy + half, H))
    sub = cv2.resize(img[Y0:Y1, X0:X1], (size, size), interpolation=cv2.INTER_CUBIC)
    m = np.asarray(seg.process(np.ascontiguousarray(sub[..., ::-1])).segmentation_mask,
                   np.float32)
    m = cv2.resize(m, (X1 - X0, Y1 - Y0), interpolation=cv2.INTER_AREA)
    part = m[int(max(y0 - Y0, 0)):int(np.ceil(y1 - Y0)), int(max(x0 - X0, 0)):int(np.ceil(x1 - X0))]
    return round(float(part.mean()) if part.size else 0.0, 3)


def heat(seg, img, side, box):
    H, W = img.shape[:2]
    out = np.zeros((H, W), np.float32)
    for y in M._starts(H, side):
        for x in M._starts(W, side):
            t = cv2.resize(img[y:y + side, x:x + side], (256, 256), interpolation=cv2.INTER_CUBIC)
            m = np.asarray(seg.process(np.ascontiguousarray(t[..., ::-1])).segmentation_mask,
                           np.float32)
            m = cv2.resize(m, (side, side), interpolation=cv2.INTER_AREA)
            out[y:y + side, x:x + side] = np.maximum(out[y:y + side, x:x + side], m)
    x0, y0, x1, y1 = box
    return dict(side=side, box=list(box), over_half=round(float((out > 0.5).mean()), 3),
                box_mean=round(float(out[y0:y1, x0:x1].mean()), 3))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("windows")
    ap.add_argument("gallery")
    ap.add_argument("--heat")
    ap.add_argument("--box", default="799,322,809,343")
    ap.add_argument("--side", type=int, default=48)
    a = ap.parse_args()
    segs = models()
    rows = []
    for stem, v in json.loads(Path(a.windows).read_text()).items():
        img = cv2.imread(str(next(Path(a.gallery).glob(stem + ".*"))))
        for d in v["detections"]:
            rows.append(dict(image=stem, label=d["label"], score=d["score"], box=d["box"],
                             confirmed=d["confirm"]["1.4@512"], pose_mask=d["mask_in_box"],
                             **{k: mask_mean(s, img, d["box"]) for k, s in segs.items()}))
    summary = {}
    for k in segs:
        for p in (r for r in rows if r["label"] == "person"):
            worse = [r for r in rows if r["label"] in ("clutter", "on_found") and r[k] >= p[k]]
            summary.setdefault(k, []).append(dict(
                person=p["box"], value=p[k], false_at_least=len(worse),
                false_max=max([r[k] for r in rows if r["label"] in ("clutter", "on_found")]),
                false_at_least_and_score=sum(r["score"] >= p["score"] for r in worse)))
    extra = {}
    if a.heat:
        box = tuple(int(v) for v in a.box.split(","))
        extra["heat"] = dict(image=a.heat, **heat(segs["general"], cv2.imread(a.heat), a.side, box))
        print(extra["heat"])
    Path(a.out).write_text(json.dumps(dict(windows=a.windows, span=SPAN, summary=summary,
                                           **extra, detections=rows), indent=1))
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
