"""What each candidate rule keeps of probe_small_windows.py's window detections.

    python experiments/real/summarize_small_people.py OUT.json PROBE.json [PROBE.json ...]

Per probe file and rule: the detections kept that are the missed people ("person") and
the false ones kept (clutter, or a second detection inside the box of a person nbf's photo
search finds); detections of people that search finds already are left out. Also, for each
"person" detection, the non-person detections at least as good on every score (presence,
fill, windows, confirmations, detection and presence levels, mask): any rule monotone in
those scores that keeps the person keeps them too.
"""

import json
import sys

RULES = {
    "presence >= 0.5 (MIN_SCORE)": lambda r: True,
    "fill >= 0.5 (FINE_MIN_FILL)": lambda r: r["fill"] >= 0.5,
    "confirmed 1.4@512 (CONFIRM_*)": lambda r: r["confirm"]["1.4@512"],
    "fill >= 0.5 and confirmed (the photo rule)": lambda r: r["fill"] >= 0.5
    and r["confirm"]["1.4@512"],
    "confirmed on 2 of 3 crops": lambda r: sum(r["confirm"].values()) >= 2,
    "task presence threshold 0.9": lambda r: r["presence_level"] >= 0.9,
    "task detection threshold 0.5": lambda r: r["detection_level"] >= 0.5,
    "found by >= 2 windows": lambda r: r["hits"] >= 2,
    "mask >= 0.5 of box and confirmed": lambda r: r["mask_in_box"] >= 0.5
    and r["confirm"]["1.4@512"],
}


def key(r):
    return (r["score"], r["fill"], r["hits"], sum(r["confirm"].values()), r["detection_level"],
            r["presence_level"], r["mask_in_box"])


def main():
    out = {}
    for path in sys.argv[2:]:
        data = json.load(open(path))
        rows = [dict(r, image=name) for name, v in data.items() for r in v["detections"]
                if r["label"] != "found"]
        people = [r for r in rows if r["label"] == "person"]
        false = [r for r in rows if r["label"] != "person"]
        res = {"images": list(data), "window_detections": len(rows),
               "people": len(people), "false": len(false), "rules": {}}
        for name, rule in RULES.items():
            res["rules"][name] = {"people_kept": sum(map(rule, people)),
                                  "false_kept": sum(map(rule, false)),
                                  "false_images": sorted({r["image"] for r in false if rule(r)})}
        res["dominating_false"] = [sum(all(a >= b for a, b in zip(key(f), key(p)))
                                       for f in false) for p in people]
        res["people_scores"] = [{k: p[k] for k in ("image", "score", "box", "fill", "hits",
                                                   "confirm", "detection_level",
                                                   "presence_level", "mask_in_box")}
                                for p in people]
        out[path] = res
        print(path, f"{len(people)} person / {len(false)} false window detections")
        for name, v in res["rules"].items():
            print(f"  {name:45s} people {v['people_kept']}  false {v['false_kept']}"
                  f"  ({len(v['false_images'])} images)")
        print("  non-person detections dominating each person one:", res["dominating_false"])
    with open(sys.argv[1], "w") as fh:
        json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
