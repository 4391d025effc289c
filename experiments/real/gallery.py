"""The real-photo gallery of docs/inference.md: `nbf fit` on a folder, then small JPEGs.

    python experiments/real/gallery.py GALLERY_DIR FITS_DIR docs/gallery RESULTS.json \
        [--start regression|lift|both] [--keypoints mediapipe|none]

Runs nbf fit's people path on GALLERY_DIR into FITS_DIR (JSON + PNG per person, one
overlay per image), then writes per image one JPEG (the whole-image overlay beside the
per-person panels, at most 150 KB) into the docs folder, and a results JSON with each
person's checks (keypoint distance over the box height, largest joint-angle excess), the
start each fit kept, the median over people and the Done-when verdicts.
"""

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from nbf.inference import people as IP
from nbf.inference.images import load_pipeline

MAX_BYTES = 150_000
HEIGHT = 360
# People in each gallery image with at least half of their body inside it, counted by eye
# (sports2d frame 200: the crouching man and two people about 35 px tall in a doorway at the
# back, behind a railing: of the nearer 18 x 8 px show, head to hips; of the one behind her a
# head and a dark 5 x 13 px strip, read off a 10x zoom). Not counted: in cam01's top-left
# crop the man's hip and leg at the lower edge, in sports2d frame 200 a strip of a woman
# walking out at the left edge.
PRESENT = {"astronaut": 1, "cameraman": 1, "grace_hopper": 1, "pose2sim_multi_cam01": 3,
           "pose2sim_multi_cam01_background": 1, "pose2sim_multi_cam03": 2,
           "pose2sim_multi_cam04": 2, "sports2d_f050": 2, "sports2d_f200": 3}


def sheet(overlay: np.ndarray, panels) -> np.ndarray:
    """The overlay (height HEIGHT) beside the panels stacked (each HEIGHT / n high, at
    most HEIGHT / 2)."""
    s = HEIGHT / overlay.shape[0]
    left = cv2.resize(overlay, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    if not panels:
        return left
    h = min(HEIGHT // 2, HEIGHT // len(panels))
    rows = [cv2.resize(p, (round(p.shape[1] * h / p.shape[0]), h),
                       interpolation=cv2.INTER_AREA) for p in panels]
    right = np.concatenate(rows, 0)
    right = np.pad(right, ((0, HEIGHT - right.shape[0]), (0, 0), (0, 0)))
    return np.concatenate([left, right], 1)


def write_small(path: Path, image: np.ndarray) -> int:
    for q in (85, 75, 65, 55, 45):
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, q])
        if len(buf) <= MAX_BYTES:
            break
    path.write_bytes(buf.tobytes())
    return len(buf)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("gallery")
    ap.add_argument("fits")
    ap.add_argument("docs")
    ap.add_argument("results")
    ap.add_argument("--start", default=IP.DEFAULT_START)
    ap.add_argument("--keypoints", default="mediapipe")
    ap.add_argument("--steps-scale", type=float, default=1.0)
    ap.add_argument("--fit-option", action="append", default=[], metavar="KEY=VALUE",
                    help="a FitConfig field over nbf fit's (e.g. lr=0.01; numbers only)")
    args = ap.parse_args()
    extra = [(k, float(v)) for k, v in (o.split("=", 1) for o in args.fit_option)]
    fits, docs = Path(args.fits), Path(args.docs)
    fits.mkdir(parents=True, exist_ok=True)
    docs.mkdir(parents=True, exist_ok=True)
    det = IP.use_detector(args.keypoints)
    pipe = load_pipeline(None, "cpu", args.steps_scale,
                         options=IP.keypoint_options(extra, det))
    t0 = time.time()
    IP.fit_people_paths(pipe, det, args.gallery, fits, None, args.start, show_progress=False)
    seconds = time.time() - t0
    people, counts = [], {}
    for img in sorted(Path(args.gallery).iterdir()):
        recs = sorted(fits.glob(f"{img.stem}_person*.json"))
        panels = [cv2.imread(str(r.with_suffix(".png"))) for r in recs]
        size = write_small(docs / f"{img.stem}.jpg",
                           sheet(cv2.imread(str(fits / f"{img.stem}.png")), panels))
        for r in recs:
            rec = json.loads(r.read_text())
            people.append(dict(image=img.name, person=r.stem, box=rec["box"],
                               score=rec.get("detection", {}).get("score"),
                               start=rec["fit"]["start"], loss=rec["fit"]["loss"],
                               **rec.get("checks", {})))
        counts[img.stem] = dict(found=len(recs), present=PRESENT.get(img.stem))
        print(f"{img.name}: {len(recs)} people, {size / 1000:.0f} KB", flush=True)
    kp = np.array([p.get("keypoint_error_box", np.nan) for p in people])
    ex = np.array([p["angle_excess_deg"] for p in people])
    out = dict(command=" ".join(sys.argv), start=args.start, keypoints=args.keypoints,
               keypoint_weight=pipe.fitter.config.keypoint_weight, lr=pipe.fitter.config.lr,
               seconds=round(seconds, 1),
               people=people, counts=counts, median_keypoint_error_box=float(np.nanmedian(kp)),
               people_within_5pct=int(np.sum(kp <= 0.05)), num_people=len(people),
               max_angle_excess_deg=float(ex.max()) if len(ex) else 0.0,
               starts_kept={s: sum(p["start"] == s for p in people)
                            for s in ("regression", "lift")})
    Path(args.results).write_text(json.dumps(out, indent=1))
    print(json.dumps({k: v for k, v in out.items() if k != "people"}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
