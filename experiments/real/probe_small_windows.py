"""Probe: a dense search with small windows, and which rule could keep its people only.

    python experiments/real/probe_small_windows.py OUT.json IMAGE... [--sides 48,64,96] \
        [--size 256] [--clahe] [--person NAME:x0,y0,x1,y1 ...]

Every square window of each side (stepping half a side) of each image, resized to SIZE
(cubic; ``--clahe``: then its lightness contrast-normalised), through nbf's PoseDetector
window detector (its thresholds and MIN_SCORE); detections cut by their window's edge are
dropped, the rest deduplicated. Each is labelled: "found" (the same person as one nbf's
photo search finds), "on_found" (inside a found person's box, not the same person: it
would be a second, false person), "person" (its landmarks' centre inside a `--person` box:
people by eye that the search misses) or "clutter". Per detection: upper-body presence
(the score nbf keeps at MIN_SCORE), the source window's side and the box's fill of it,
how many windows found it, the confirmation at three crops (margin @ size), and the
largest detection and presence thresholds of the task at which its window still gives it
(``LEVELS``; 0: below the lowest).
"""

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from nbf.detect import mediapipe_pose as M

LEVELS = (0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.99)
CONFIRMS = ((1.4, 512), (2.0, 512), (1.4, 256))


def thresholded(d, f):
    from mediapipe.tasks.python import BaseOptions, vision

    opts = vision.PoseLandmarkerOptions(
        base_options=BaseOptions(model_asset_buffer=M.pose_bundle()),
        running_mode=vision.RunningMode.IMAGE, num_poses=M.MAX_PEOPLE,
        min_pose_detection_confidence=d, min_pose_presence_confidence=f)
    with M.quiet_native_logs():
        return vision.PoseLandmarker.create_from_options(opts)


def clahe(bgr):
    lab = cv2.cvtColor(bgr, cv2.COLOR_BGR2LAB)
    lab[..., 0] = cv2.createCLAHE(2.0, (4, 4)).apply(lab[..., 0])
    return cv2.cvtColor(lab, cv2.COLOR_LAB2BGR)


def window(img, x, y, side, size, norm):
    w = cv2.resize(img[y:y + side, x:x + side], (size, size), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(clahe(w) if norm else w)


def levels(tasks, img, p, src, size, norm):
    """The largest detection threshold (presence at 0.3) and the largest presence threshold
    (detection at 0.3) at which the window that found ``p`` still gives it."""
    import mediapipe as mp

    side, x, y = src
    image = mp.Image(image_format=mp.ImageFormat.SRGB,
                     data=np.ascontiguousarray(window(img, x, y, side, size, norm)[..., ::-1]))
    k = side / size

    def survives(task):
        for lms in task.detect(image).pose_landmarks:
            l2 = np.array([[(q.x * size + 0.5) * k - 0.5 + x, (q.y * size + 0.5) * k - 0.5 + y]
                           for q in lms])
            d = np.linalg.norm(l2 - p.landmarks2d[:, :2], axis=1)
            if np.median(d) < 0.1 * (p.box[3] - p.box[1]):
                return True
        return False

    d = max([v for v in LEVELS if survives(tasks[(v, 0.3)])], default=0.0)
    f = max([v for v in LEVELS if survives(tasks[(0.3, v)])], default=0.0)
    return d, f


def search(det, img, side, size, norm):
    H, W = img.shape[:2]
    out = []
    for y in M._starts(H, side):
        for x in M._starts(W, side):
            for q in det._detect(window(img, x, y, side, size, norm), 0, 0, size, size):
                k = side / size  # window pixels → image pixels
                l2 = q.landmarks2d.copy()
                l2[:, 0] = (l2[:, 0] + 0.5) * k - 0.5 + x
                l2[:, 1] = (l2[:, 1] + 0.5) * k - 0.5 + y
                box = tuple(float(v) for v in (np.array(q.box) * k + [x, y, x, y]))
                mask = np.zeros((H, W), np.float32)
                mask[y:y + side, x:x + side] = cv2.resize(q.mask, (side, side),
                                                          interpolation=cv2.INTER_AREA)
                p = replace(q, landmarks2d=l2, box=box, mask=mask)
                if not M._cut(p, (x, y, x + side, y + side), W, H):
                    out.append((p, (side, x, y)))
    return out


def confirm(det, img, p, margin, size):
    old = (M.CONFIRM_MARGIN, M.CONFIRM_SIZE)
    M.CONFIRM_MARGIN, M.CONFIRM_SIZE = margin, size
    try:
        return bool(det.confirmed(img, p))
    finally:
        M.CONFIRM_MARGIN, M.CONFIRM_SIZE = old


def label(p, found, persons):
    if any(M.same_person(p, f) for f in found):
        return "found"
    c = p.landmarks2d[:25, :2].mean(0)
    if any(b[0] <= c[0] <= b[2] and b[1] <= c[1] <= b[3] for b in persons):
        return "person"
    if any(f.box[0] <= c[0] <= f.box[2] and f.box[1] <= c[1] <= f.box[3] for f in found):
        return "on_found"
    return "clutter"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("images", nargs="+")
    ap.add_argument("--sides", default="48,64,96")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--clahe", action="store_true")
    ap.add_argument("--person", nargs="*", default=[])
    a = ap.parse_args()
    persons = {}
    for s in a.person:
        name, b = s.split(":")
        persons.setdefault(name, []).append(tuple(map(float, b.split(","))))
    det = M.PoseDetector(masks=True, fine=True)
    tasks = {(d, f): thresholded(d, f) for d in LEVELS for f in LEVELS if 0.3 in (d, f)}
    out = json.loads(Path(a.out).read_text()) if Path(a.out).exists() else {}
    for path in a.images:
        img = cv2.imread(path)
        t0 = time.time()
        found = det(img)
        raw = []
        for s in map(int, a.sides.split(",")):
            raw += search(det, img, s, a.size, a.clahe)
        rows = []
        for p in M.dedupe([p for p, _ in raw]):
            src = next(w for q, w in raw if q is p)
            x0, y0, x1, y1 = p.box
            m = p.mask[int(y0):int(np.ceil(y1)), int(x0):int(np.ceil(x1))] > 0.5
            d, f = levels(tasks, img, p, src, a.size, a.clahe)
            rows.append(dict(
                label=label(p, found, persons.get(Path(path).stem, [])),
                score=round(p.score, 3), box=[round(v, 1) for v in p.box],
                height=round(y1 - y0, 1), side=src[0], fill=round((y1 - y0) / src[0], 3),
                mask_in_box=round(float(m.mean()) if m.size else 0.0, 3),
                hits=sum(M.same_person(p, q) for q, _ in raw),
                confirm={f"{mg}@{sz}": confirm(det, img, p, mg, sz) for mg, sz in CONFIRMS},
                detection_level=d, presence_level=f))
        out[Path(path).stem] = dict(found=len(found), seconds=round(time.time() - t0, 1),
                                    sides=a.sides, size=a.size, clahe=a.clahe,
                                    detections=rows)
        Path(a.out).write_text(json.dumps(out, indent=1))
        print(path, len(found), "found;", len(rows), "window detections;",
              {k: sum(r["label"] == k for r in rows)
               for k in ("found", "person", "on_found", "clutter")},
              f"{time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
