"""Which rule for taking a painted view paints AdvOcc crops and spares clean ones? Reads the npz
of ``fill_rule_probe.py`` and, per setting, the distribution of each statistic at the view of
largest margin; then per rule (a view is eligible where the margin exceeds a threshold and the
rule's statistic passes its own; the eligible view of largest margin is taken) the painted crops
of each setting and the regression-level change (the taken view's regression MPJPE − the
init's, mm, summed over the setting's crops / their count). Thresholds are chosen on one npz
(``--fit``) and checked on another (``--check``, a held-out half).

    python experiments/fill_rule_stats.py --fit /tmp/fill_rule_probe_0_63.npz \\
        --check /tmp/fill_rule_probe_64_127.npz
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

SETTINGS = ("clean", "advocc80")


def load(path):
    z = np.load(path)
    d = {s: {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith(s + "/")} for s in SETTINGS}
    for s in SETTINGS:
        r = d[s]
        r["margin"] = r["reg_Fv"] - r["own_Fv"]
        c = r["crop_loss"][:, None]
        r["rel_margin"] = r["margin"] / c
        r["evidence"] = r["reg_Fv"] - c          # what painting cost the crop's regression
        r["regv_gap"] = r["regv_F"] - c          # the view's regression on the crop's features
        r["margin_over_evidence"] = r["margin"] / np.maximum(r["evidence"], 1e-4)
        srt = np.sort(r["margin"], 1)
        r["second_margin"] = np.repeat(srt[:, -2:-1], r["margin"].shape[1], 1)
        r["crop_mirror_mm_v"] = np.repeat(r["crop_mirror_mm"][:, None], r["margin"].shape[1], 1)
    return d


# statistic, direction: "<" keeps views whose statistic is below the threshold
RULES = {
    "regv_gap": "<", "rel_margin": ">", "cover_verts": "<", "cover_joints": "<",
    "change_mm": ">", "evidence": "<", "margin_over_evidence": ">", "crop_mirror_mm_v": ">",
    "cover_verts_v": "<", "crop_loss_v": ">",
}


def take(r, t_margin, stat=None, op=None, t=None):
    ok = r["margin"] > t_margin
    if stat is not None:
        x = r[stat] if stat != "crop_loss_v" else np.repeat(r["crop_loss"][:, None], 16, 1)
        ok &= (x < t) if op == "<" else (x > t)
    m = np.where(ok, r["margin"], -np.inf)
    v = m.argmax(1)
    return np.where(ok.any(1), v, -1)


def score(d, view):
    out = {}
    for s in SETTINGS:
        r, v = d[s], view[s]
        n = np.arange(len(v))
        start = np.where(v >= 0, r["view_mpjpe"][n, np.maximum(v, 0)], r["init_mpjpe"])
        out[s] = dict(painted=int((v >= 0).sum()), n=len(v),
                      reg_change=float((start - r["init_mpjpe"]).mean()))
    return out


def quantiles(d):
    q = {}
    for s in SETTINGS:
        r = d[s]
        n = np.arange(len(r["init_mpjpe"]))
        top = r["margin"].argmax(1)
        q[s] = {}
        for k in list(RULES) + ["margin", "second_margin"]:
            x = (np.repeat(r["crop_loss"][:, None], 16, 1) if k == "crop_loss_v" else r[k])[n, top]
            q[s][k] = np.round(np.quantile(x, [0.1, 0.25, 0.5, 0.75, 0.9]), 4).tolist()
        q[s]["top_view_mirror_mm"] = np.round(np.quantile(r["top_view_mirror_mm"],
                                                          [0.1, 0.25, 0.5, 0.75, 0.9]), 1).tolist()
        helps = r["view_mpjpe"][n, top] < r["init_mpjpe"]
        q[s]["top_view_helps"] = int(helps.sum())
    return q


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--fit", type=Path, required=True)
    p.add_argument("--check", type=Path)
    p.add_argument("--max-clean", type=int, default=1, help="clean crops a rule may paint")
    p.add_argument("--out", type=Path)
    a = p.parse_args()
    d = load(a.fit)
    res = dict(quantiles=quantiles(d), rules=[])
    print(json.dumps(res["quantiles"], indent=1))
    margins = (0.0, 0.004, 0.008, 0.012, 0.015, 0.02, 0.03)
    cands = [("margin", None, None, None, tm) for tm in margins]
    for stat, op in RULES.items():
        xs = np.concatenate([(np.repeat(d[s]["crop_loss"][:, None], 16, 1) if stat == "crop_loss_v"
                              else d[s][stat]).ravel() for s in SETTINGS])
        for t in np.unique(np.quantile(xs, np.linspace(0.02, 0.98, 49))):
            for tm in margins:
                cands.append((stat, stat, op, float(t), tm))
    best = []
    for name, stat, op, t, tm in cands:
        view = {s: take(d[s], tm, stat, op, t) for s in SETTINGS}
        sc = score(d, view)
        best.append(dict(stat=name, op=op, threshold=t, margin=tm, **sc))
    ok = [b for b in best if b["clean"]["painted"] <= a.max_clean]
    ok.sort(key=lambda b: b["advocc80"]["reg_change"])
    # the best rule of each statistic
    seen, top = set(), []
    for b in ok:
        if b["stat"] not in seen:
            seen.add(b["stat"])
            top.append(b)
    if a.check:
        dc = load(a.check)
        for b in top:
            view = {s: take(dc[s], b["margin"], None if b["stat"] == "margin" else b["stat"],
                            b["op"], b["threshold"]) for s in SETTINGS}
            b["held_out"] = score(dc, view)
    for b in top:
        print(json.dumps(b))
    res["rules"] = top
    res["all_margin_only"] = [b for b in best if b["stat"] == "margin"]
    if a.out:
        a.out.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
