"""What a face-proposal rule would keep, from ``probe_faces.py`` outputs.

    python experiments/real/summarize_faces.py OUT.json PROBE.json... [--windows W.json]

Per model and window side: detections by label, the best score of each label, and for
each score threshold how many "person" and "false" detections it keeps (a rule "a face no
found person explains becomes a person" keeps the false ones as false people); per found
person, the best face detection inside their box (is their own face found at all). With
``--windows`` (a ``probe_small_windows.py`` output on the same images): the joint rule "a
pose window detection with a short-range face inside its box": for each person detection
there, how many not-person ones score at least as well on pose score, face score and fill.
"""

import argparse
import json
from pathlib import Path

THRESHOLDS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
LABELS = ("explained", "person", "false")


def joint(images, windows, model="short"):
    rows = []
    for img, v in windows.items():
        for d in v["detections"]:
            b = d["box"]
            inside = [f["score"] for f in images[img]["detections"] if f["model"] == model
                      and b[0] <= (f["box"][0] + f["box"][2]) / 2 <= b[2]
                      and b[1] <= (f["box"][1] + f["box"][3]) / 2 <= b[3]]
            rows.append(dict(image=img, label=d["label"], score=d["score"], fill=d["fill"],
                             face=max(inside, default=0.0)))
    false = [r for r in rows if r["label"] in ("clutter", "on_found")]
    out = dict(false=len(false), false_with_face=sum(r["face"] > 0 for r in false), people=[])
    for p in (r for r in rows if r["label"] == "person"):
        dom = [r for r in false if all(r[k] >= p[k] for k in ("score", "face", "fill"))]
        out["people"].append(dict(p, false_at_least=len(dom),
                                  false_images=sorted({r["image"] for r in dom})))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("probes", nargs="+")
    ap.add_argument("--windows")
    a = ap.parse_args()
    images = {}
    for p in a.probes:
        images.update(json.loads(Path(p).read_text()))
    rows = [dict(image=k, **d) for k, v in images.items() for d in v["detections"]]
    out = dict(images=sorted(images), models={})
    for model in sorted({r["model"] for r in rows}):
        mine = [r for r in rows if r["model"] == model]
        per_side = {}
        for side in sorted({r["side"] for r in mine}):
            s = [r for r in mine if r["side"] == side]
            per_side[str(side)] = {lb: dict(n=sum(r["label"] == lb for r in s),
                                            best=max([r["score"] for r in s if r["label"] == lb],
                                                     default=None)) for lb in LABELS}
        keep = {str(t): dict(person=sum(r["label"] == "person" and r["score"] >= t for r in mine),
                             false=sum(r["label"] == "false" and r["score"] >= t for r in mine),
                             false_images=sorted({r["image"] for r in mine
                                                  if r["label"] == "false" and r["score"] >= t}))
                for t in THRESHOLDS}
        found_faces = []
        for k, v in images.items():
            for box in v["found"]:
                inside = [r["score"] for r in mine if r["image"] == k and r["label"] == "explained"
                          and box[0] <= (r["box"][0] + r["box"][2]) / 2 <= box[2]
                          and box[1] <= (r["box"][1] + r["box"][3]) / 2 <= box[3]]
                found_faces.append(dict(image=k, box=box, best=max(inside, default=None)))
        out["models"][model] = dict(
            by_side=per_side, kept_at=keep, found_people_faces=found_faces,
            person_detections=[{k: r[k] for k in ("image", "side", "score", "box", "height",
                                                  "mask_face", "mask_body")}
                               for r in mine if r["label"] == "person"],
            best_false=sorted(({k: r[k] for k in ("image", "side", "score", "box", "height")}
                               for r in mine if r["label"] == "false"),
                              key=lambda r: -r["score"])[:5])
    if a.windows:
        out["pose_and_face"] = joint(images, json.loads(Path(a.windows).read_text()))
        print("pose window + face:", out["pose_and_face"])
    Path(a.out).write_text(json.dumps(out, indent=1))
    for model, m in out["models"].items():
        print(model, "kept at:", {t: (v["person"], v["false"]) for t, v in m["kept_at"].items()})
        print("  found people's faces:", [f["best"] for f in m["found_people_faces"]])
        print("  person:", [(r["side"], r["score"], r["height"]) for r in m["person_detections"]])
        print("  best false:", [(r["image"], r["side"], r["score"]) for r in m["best_false"]])


if __name__ == "__main__":
    main()
