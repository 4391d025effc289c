"""Probe: each face of ``probe_faces.py`` that no found person explains, checked by the pose
detector on a crop around the body extrapolated from it.

    python experiments/real/probe_face_pose.py OUT.json FACES.json GALLERY_DIR \
        [--model full] [--min-score 0.3]

For every such face (score at least MIN_SCORE, label "person" or "false"), the body box of
``probe_faces.body_box`` (7.5 face heights, three face widths); square crops of MARGIN × its
longer side around it, resized to SIZE (cubic), through nbf's window detector (its
thresholds); a crop "confirms" the face when one of its detections puts the median of its
face landmarks (BlazePose 0-10) inside the face box grown by one face height each way and
its landmark box is at least three face heights tall (a body under the face, not a second
face). Per face: which crops confirm, and the best upper-body presence of a confirming
detection; then how many "person" and "false" faces each rule keeps.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from nbf.detect import mediapipe_pose as M

sys.path.insert(0, str(Path(__file__).parent))
from probe_faces import body_box  # noqa: E402

CROPS = ((1.4, 256), (1.4, 512), (2.0, 512))


def check(det, img, face, margin, size):
    H, W = img.shape[:2]
    x0, y0, x1, y1 = body_box(face, W, H)
    half = margin * max(x1 - x0, y1 - y0) / 2
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    X0, Y0 = int(max(cx - half, 0)), int(max(cy - half, 0))
    X1, Y1 = int(min(cx + half, W)), int(min(cy + half, H))
    if X1 - X0 < 2 or Y1 - Y0 < 2:
        return 0.0
    k = size / max(X1 - X0, Y1 - Y0)
    sub = cv2.resize(img[Y0:Y1, X0:X1], (round((X1 - X0) * k), round((Y1 - Y0) * k)),
                     interpolation=cv2.INTER_CUBIC)
    h, w = sub.shape[:2]
    fh = face[3] - face[1]
    grown = (face[0] - fh, face[1] - fh, face[2] + fh, face[3] + fh)
    best = 0.0
    for q in det._detect(np.ascontiguousarray(sub), 0, 0, w, h, masks=False):
        l2 = q.landmarks2d[:, :2].copy()
        l2[:, 0] = (l2[:, 0] + 0.5) * (X1 - X0) / w - 0.5 + X0
        l2[:, 1] = (l2[:, 1] + 0.5) * (Y1 - Y0) / h - 0.5 + Y0
        u, v = np.median(l2[:11], 0)
        tall = l2[:, 1].max() - l2[:, 1].min()
        if grown[0] <= u <= grown[2] and grown[1] <= v <= grown[3] and tall >= 3 * fh:
            best = max(best, q.score)
    return round(float(best), 3)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("faces")
    ap.add_argument("gallery")
    ap.add_argument("--model", default="full")
    ap.add_argument("--min-score", type=float, default=0.3)
    a = ap.parse_args()
    det = M.PoseDetector(masks=False)
    rows, t0 = [], time.time()
    for stem, v in json.loads(Path(a.faces).read_text()).items():
        img = cv2.imread(str(next(Path(a.gallery).glob(stem + ".*"))))
        for f in v["detections"]:
            if (f["model"] != a.model or f["label"] == "explained"
                    or (f["score"] < a.min_score and f["label"] != "person")):
                continue
            rows.append(dict(image=stem, label=f["label"], score=f["score"], box=f["box"],
                             height=f["height"], hits=f["hits"],
                             confirm={f"{m}@{s}": check(det, img, f["box"], m, s)
                                      for m, s in CROPS}))
        print(stem, len(rows), f"{time.time() - t0:.0f} s", flush=True)
    rules = {}
    for name, keep in (
            ("any crop", lambda r: max(r["confirm"].values()) > 0),
            ("2 of 3 crops", lambda r: sum(c > 0 for c in r["confirm"].values()) >= 2),
            ("all crops", lambda r: min(r["confirm"].values()) > 0),
            ("any crop, presence >= 0.8", lambda r: max(r["confirm"].values()) >= 0.8)):
        for t in (t for t in (0.3, 0.4, 0.5) if t >= a.min_score):
            sel = [r for r in rows if r["score"] >= t and keep(r)]
            rules[f"face >= {t}, {name}"] = dict(
                person=sum(r["label"] == "person" for r in sel),
                false=sum(r["label"] == "false" for r in sel),
                false_images=sorted({r["image"] for r in sel if r["label"] == "false"}))
    Path(a.out).write_text(json.dumps(dict(model=a.model, min_score=a.min_score,
                                           crops=[f"{m}@{s}" for m, s in CROPS], rules=rules,
                                           people=[r for r in rows if r["label"] == "person"],
                                           faces=rows), indent=1))
    print(json.dumps(rules, indent=1))
    print([(r["score"], r["height"], r["confirm"]) for r in rows if r["label"] == "person"])


if __name__ == "__main__":
    main()
