"""Probe: BlazeFace (the face models inside the mediapipe 0.10.14 wheel) as a cue for people
the pose search misses, and what it finds that is not a person.

    python experiments/real/probe_faces.py OUT.json IMAGE... [--sides 0,32,48,96,192] \
        [--min-score 0.2] [--mask-from 0.4] [--person NAME:x0,y0,x1,y1 ...]

Each image whole (side 0) and in square windows of each side (stepping half a side),
each window resized (cubic) to the model's input, through the full-range and the
short-range face detector at a low score threshold; detections from overlapping windows
with IoU above 0.3 are one (the best score kept, ``hits`` windows). Each is labelled
"explained" (its centre inside a box nbf's photo search finds: that person's own face, or a
second detection on them), "person" (centre inside a ``--person`` box: people by eye the
search misses) or "false". Per detection: model, score, box (image pixels), the window side,
and the selfie-segmentation model's mean mask over the face box and over the body box
extrapolated below it (``body_box``), on a window around it (``segment``; for detections
scoring at least ``--mask-from`` and every "person" one).
"""

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from nbf.detect import mediapipe_pose as M

MODELS = {"full": 1, "short": 0}
INPUT = {"full": 192, "short": 128}


def face_models(min_score):
    """The solution's two face graphs with their detection threshold at ``min_score``: each
    graph fixes its own (0.6 full range, 0.5 short range) inside, under the solution's
    ``min_detection_confidence``, so the probe sets that node's option itself."""
    from mediapipe.python.solution_base import SolutionBase
    from mediapipe.python.solutions import face_detection as F

    out = {}
    for k, path in (("full", F._FULL_RANGE_GRAPH_FILE_PATH),
                    ("short", F._SHORT_RANGE_GRAPH_FILE_PATH)):
        node = f"facedetection{k}range__facedetection__TensorsToDetectionsCalculator"
        with M.quiet_native_logs():
            out[k] = SolutionBase(binary_graph_path=path, outputs=["detections"],
                                  calculator_params={f"{node}.min_score_thresh": min_score})
    return out


def segmenter():
    import mediapipe as mp

    with M.quiet_native_logs():
        return mp.solutions.selfie_segmentation.SelfieSegmentation(model_selection=0)


def faces(model, img, x, y, side, size):
    """Face boxes (score, [x0, y0, x1, y1] image pixels) of one window resized to size."""
    H, W = img.shape[:2]
    if side:
        win = img[y:y + side, x:x + side]
        win = cv2.resize(win, (size, size), interpolation=cv2.INTER_CUBIC)
        w = h = side
    else:
        win, x, y, w, h = img, 0, 0, W, H
    res = model.process({"image": np.ascontiguousarray(win[..., ::-1])})
    out = []
    for d in res.detections or []:
        b = d.location_data.relative_bounding_box
        box = [x + b.xmin * w, y + b.ymin * h, x + (b.xmin + b.width) * w,
               y + (b.ymin + b.height) * h]
        out.append((float(d.score[0]), box))
    return out


def iou(a, b):
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    u = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - ix * iy
    return ix * iy / u if u > 0 else 0.0


def body_box(face, W, H, heads=7.5):
    """A standing body's box from its face box: ``heads`` face heights tall from the top of
    the face, three face widths wide, clipped to the image."""
    x0, y0, x1, y1 = face
    h, cx = y1 - y0, (x0 + x1) / 2
    return [max(cx - 1.5 * (x1 - x0), 0), max(y0 - 0.3 * h, 0), min(cx + 1.5 * (x1 - x0), W),
            min(y0 + heads * h, H)]


def segment(seg, img, box, size=256):
    """The selfie segmenter's mask over a square window of twice the box's longer side around
    it (resized to ``size``); returns the mask's mean inside ``box`` in image pixels."""
    H, W = img.shape[:2]
    x0, y0, x1, y1 = box
    half = max(x1 - x0, y1 - y0)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    X0, Y0 = int(max(cx - half, 0)), int(max(cy - half, 0))
    X1, Y1 = int(min(cx + half, W)), int(min(cy + half, H))
    sub = cv2.resize(img[Y0:Y1, X0:X1], (size, size), interpolation=cv2.INTER_CUBIC)
    m = seg.process(np.ascontiguousarray(sub[..., ::-1])).segmentation_mask
    m = cv2.resize(np.asarray(m, np.float32), (X1 - X0, Y1 - Y0), interpolation=cv2.INTER_AREA)
    bx = [int(max(x0 - X0, 0)), int(max(y0 - Y0, 0)), int(np.ceil(x1 - X0)), int(np.ceil(y1 - Y0))]
    part = m[bx[1]:bx[3], bx[0]:bx[2]]
    return round(float(part.mean()) if part.size else 0.0, 3)


def label(box, found, persons):
    c = ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2)
    inside = lambda b: b[0] <= c[0] <= b[2] and b[1] <= c[1] <= b[3]  # noqa: E731
    if any(inside(b) for b in persons):
        return "person"
    if any(inside(p.box) for p in found):
        return "explained"
    return "false"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("images", nargs="+")
    ap.add_argument("--sides", default="0,32,48,96,192")
    ap.add_argument("--min-score", type=float, default=0.2)
    ap.add_argument("--mask-from", type=float, default=0.4)
    ap.add_argument("--person", nargs="*", default=[])
    a = ap.parse_args()
    persons = {}
    for s in a.person:
        name, b = s.split(":")
        persons.setdefault(name, []).append(tuple(map(float, b.split(","))))
    det = M.PoseDetector(masks=False, fine=True)
    models, seg = face_models(a.min_score), segmenter()
    out = json.loads(Path(a.out).read_text()) if Path(a.out).exists() else {}
    for path in a.images:
        img = cv2.imread(path)
        H, W = img.shape[:2]
        t0 = time.time()
        found = det(img)
        raw = []
        for side in map(int, a.sides.split(",")):
            if side > min(W, H):
                continue
            starts = ([(0, 0)] if not side else
                      [(x, y) for y in M._starts(H, side) for x in M._starts(W, side)])
            for name, model in models.items():
                for x, y in starts:
                    raw += [(name, side, s, b) for s, b in faces(model, img, x, y, side,
                                                                  INPUT[name])]
        raw.sort(key=lambda r: -r[2])
        kept = []
        for r in raw:
            same = next((k for k in kept if k["model"] == r[0] and iou(k["box"], r[3]) > 0.3),
                        None)
            if same is not None:
                same["hits"] += 1
                continue
            kept.append(dict(model=r[0], side=r[1], score=round(r[2], 3),
                             box=[round(v, 1) for v in r[3]], hits=1))
        for k in kept:
            k["label"] = label(k["box"], found, persons.get(Path(path).stem, []))
            k["height"] = round(k["box"][3] - k["box"][1], 1)
            if k["score"] >= a.mask_from or k["label"] == "person":
                k["mask_face"] = segment(seg, img, k["box"])
                k["mask_body"] = segment(seg, img, body_box(k["box"], W, H))
        out[Path(path).stem] = dict(found=[[round(v, 1) for v in p.box] for p in found],
                                    seconds=round(time.time() - t0, 1), sides=a.sides,
                                    min_score=a.min_score, detections=kept)
        Path(a.out).write_text(json.dumps(out, indent=1))
        best = {lb: max([k["score"] for k in kept if k["label"] == lb], default=None)
                for lb in ("explained", "person", "false")}
        print(path, len(found), "found;", len(kept), "faces;",
              {lb: sum(k["label"] == lb for k in kept) for lb in best}, "best", best,
              f"{time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
