"""Probe: BlazePose's landmark model run straight on a region of interest placed from a face
(no pose detector), as a check of the faces of ``probe_faces.py``.

    python experiments/real/probe_face_roi.py OUT.json FACES.json GALLERY_DIR \
        [--model full] [--min-score 0.4]

The wheel's ``PoseLandmarkByRoiCpu`` subgraph (the landmark half of the pose solution) in a
graph of its own: an image and a square ROI in, the 33 landmarks and the model's pose
presence score out (the subgraph's 0.5 presence gate set to 0). For every face at least
MIN_SCORE (and every "person" one), ROIs centred below the face where a standing body's
hips are (``HIPS`` face heights under its top), of ``SIDES`` face heights; per face the best
over them of: the pose presence, the mean presence of the upper-body landmarks (nbf's
person score, ``mediapipe_pose.UPPER_BODY``) and whether the nose landmark falls on the face
(its box grown by one face height), whether the landmarks' centre lies in a found person's
box (``on_found``), and how far the landmarks move between the ROI sides (``spread``, face
heights). Then how many "person" / "false" / "explained" faces
each threshold keeps.
"""

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from nbf.detect import mediapipe_pose as M

HIPS = 4.0
SIDES = (8.0, 10.0, 12.0)
GATE = "poselandmarkbyroicpu__tensorstoposelandmarksandsegmentation__"


def landmark_graph():
    from google.protobuf import text_format
    from mediapipe.framework import calculator_pb2
    from mediapipe.python._framework_bindings import validated_graph_config
    from mediapipe.python.solution_base import SolutionBase

    cfg = text_format.Parse('''
        input_stream: "image" input_stream: "roi" output_stream: "landmarks"
        node { calculator: "PoseLandmarkByRoiCpu"
               input_side_packet: "MODEL_COMPLEXITY:model_complexity"
               input_side_packet: "ENABLE_SEGMENTATION:enable_segmentation"
               input_stream: "IMAGE:image" input_stream: "ROI:roi"
               output_stream: "LANDMARKS:landmarks" }''', calculator_pb2.CalculatorGraphConfig())
    v = validated_graph_config.ValidatedGraphConfig()
    v.initialize(graph_config=cfg)
    full = calculator_pb2.CalculatorGraphConfig()
    full.ParseFromString(v.binary_config)  # expanded, so the inner score can be an output
    full.output_stream.append(GATE + "pose_presence_score")
    with M.quiet_native_logs():
        return SolutionBase(graph_config=full,
                            side_inputs={"model_complexity": 1, "enable_segmentation": False},
                            outputs=["landmarks", GATE + "pose_presence_score"],
                            calculator_params={GATE + "ThresholdingCalculator.threshold": 0.0})


def run_roi(graph, rgb, cx, cy, side):
    from mediapipe.framework.formats import rect_pb2

    H, W = rgb.shape[:2]
    roi = rect_pb2.NormalizedRect(x_center=cx / W, y_center=cy / H, width=side / W,
                                  height=side / H, rotation=0.0)
    r = graph.process({"image": rgb, "roi": roi})
    flag = float(getattr(r, GATE + "pose_presence_score") or 0.0)
    if r.landmarks is None:
        return flag, 0.0, None
    lm = r.landmarks.landmark
    upper = float(np.mean([p.presence for p in lm[:M.UPPER_BODY]]))
    return flag, upper, np.array([[p.x * W - 0.5, p.y * H - 0.5] for p in lm])


def check(graph, rgb, face, found):
    x0, y0, x1, y1 = face
    fh = y1 - y0
    best = dict(presence=0.0, upper=0.0, nose_on_face=False, upper_nose=0.0, on_found=False)
    points = []
    for s in SIDES:
        flag, upper, lms = run_roi(graph, rgb, (x0 + x1) / 2, y0 + HIPS * fh, s * fh)
        nose = None if lms is None else lms[0]
        if lms is not None:
            points.append(lms[:M.UPPER_BODY])
            c = lms[:M.UPPER_BODY].mean(0)
            best["on_found"] |= any(b[0] <= c[0] <= b[2] and b[1] <= c[1] <= b[3] for b in found)
        on = nose is not None and x0 - fh <= nose[0] <= x1 + fh and y0 - fh <= nose[1] <= y1 + fh
        best["presence"] = max(best["presence"], round(flag, 3))
        best["upper"] = max(best["upper"], round(upper, 3))
        best["nose_on_face"] |= bool(on)
        if on:
            best["upper_nose"] = max(best["upper_nose"], round(upper, 3))
    # how far the upper-body landmarks move between the ROI sides, in face heights (median
    # over landmarks of the largest spread): a body in the image stays, a guess follows the ROI
    best["spread"] = (round(float(np.median(np.ptp(np.stack(points), 0).max(-1))) / fh, 2)
                      if len(points) == len(SIDES) else None)
    return best


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("faces")
    ap.add_argument("gallery")
    ap.add_argument("--model", default="full")
    ap.add_argument("--min-score", type=float, default=0.4)
    a = ap.parse_args()
    graph = landmark_graph()
    rows, t0 = [], time.time()
    for stem, v in json.loads(Path(a.faces).read_text()).items():
        img = cv2.imread(str(next(Path(a.gallery).glob(stem + ".*"))))
        rgb = np.ascontiguousarray(img[..., ::-1])
        for f in v["detections"]:
            if f["model"] != a.model or (f["score"] < a.min_score and f["label"] != "person"):
                continue
            rows.append(dict(image=stem, label=f["label"], score=f["score"], box=f["box"],
                             height=f["height"], **check(graph, rgb, f["box"], v["found"])))
        print(stem, len(rows), f"{time.time() - t0:.0f} s", flush=True)
    rules = {}
    for key in ("presence", "upper", "upper_nose"):
        for t in (0.3, 0.5, 0.7, 0.9):
            sel = [r for r in rows if r[key] >= t and r["score"] >= a.min_score]
            rules[f"{key} >= {t}"] = {lb: sum(r["label"] == lb for r in sel)
                                      for lb in ("person", "false", "explained")}
    people = [r for r in rows if r["label"] == "person"]
    Path(a.out).write_text(json.dumps(dict(model=a.model, min_score=a.min_score, hips=HIPS,
                                           sides=SIDES, rules=rules, people=people,
                                           faces=rows), indent=1))
    print(json.dumps(rules))
    print([(r["score"], r["presence"], r["upper"], r["nose_on_face"]) for r in people])


if __name__ == "__main__":
    main()
