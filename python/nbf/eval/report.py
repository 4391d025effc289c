"""The evaluation's outputs: ``results.json``, ``samples.npz``, ``report.md`` and PNG figures.

``write_report(out_dir, results, meta)`` takes ``runner.run_evaluation``'s rank-0 result and
a dict of run facts (command, commit, device, data, …). Figures are drawn with OpenCV only:
error against occluder size, per-joint errors, and a grid of the worst cases with their
occluder and the fit's occlusion posterior.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import cv2
import numpy as np

from ..body.constants import LSP_JOINT_NAMES
from ..data.preview import LSP_BONES
from ..data.skeleton import LSP_INDEX
from .runner import CONSTANT, CONSTANT_POSE, OCCLUDER_REF_SIZE

RESULTS_FILE, SAMPLES_FILE, REPORT_FILE = "results.json", "samples.npz", "report.md"
FIG_OCCLUDER, FIG_JOINTS, FIG_WORST = "error_vs_occluder.png", "per_joint.png", "worst_cases.png"
SETTING_TITLE = {"clean": "clean", "random": "random occluders", "advocc40": "AdvOcc@40",
                 "advocc80": "AdvOcc@80"}
#: The paper's AdvOcc@80 MPJPE (3DPW-based AdvOcc): regression start, 3DNBF (docs/method.md §8).
PAPER_ADVOCC80 = {"init": 171.4, "fit": 140.7}
BOOTSTRAP_DRAWS = 2000
# BGR colours of the methods in the figures: truth, regression init, fits
_COLOURS = {"gt": (60, 200, 60), "init": (40, 40, 230), "fit": (230, 120, 30),
            "fit_plain": (200, 60, 200), "fit_kp": (0, 200, 230), "fit_kp_lift": (0, 120, 255),
            CONSTANT: (150, 150, 150),
            CONSTANT_POSE: (110, 110, 110)}
_OTHER = [(0, 170, 230), (130, 130, 0), (90, 90, 90), (180, 180, 40)]


def method_title(method: str) -> str:
    model, _, m = method.rpartition(":")
    base = {"init": "regression init", "fit": "3DNBF fitting",
            "fit_plain": "3DNBF fitting, plain likelihood",
            "fit_kp": "3DNBF fitting + detected 2D keypoints",
            "fit_kp_lift": "3DNBF fitting + keypoints, lifted start",
            CONSTANT: "constant skeleton (training mean)",
            CONSTANT_POSE: "constant pose (body-frame mean)"}.get(m, m)
    return f"{model}: {base}" if model else base


def _colour(method: str, k: int) -> tuple:
    return _COLOURS.get(method, _OTHER[k % len(_OTHER)])


# ------------------------------------------------------------------------------- JSON / NPZ

def results_dict(results: dict, meta: dict) -> dict:
    """The JSON summary: run facts, then per setting and method mpjpe / pa_mpjpe / pckh / n."""
    settings = {}
    for s, r in results.items():
        settings[s] = {m: {k: v["summary"][k] for k in ("mpjpe", "pa_mpjpe", "pckh", "n")}
                       for m, v in r["metrics"].items()}
    return dict(meta, settings=settings,
                seconds={s: {k: round(v, 2) for k, v in r["seconds"].items()}
                         for s, r in results.items()},
                samples_file=SAMPLES_FILE)


def sample_arrays(results: dict) -> Dict[str, np.ndarray]:
    """Per-sample arrays, keys ``<setting>/<name>`` and ``<setting>/<method>/<name>``."""
    out = {}
    for s, r in results.items():
        rec = r["records"]
        for k in ("index", "gt3d", "gt2d", "corner", "search_error", "occluded_fraction"):
            out[f"{s}/{k}"] = rec[k]
        for m, v in r["metrics"].items():
            out[f"{s}/{m}/joints3d"] = rec["methods"][m]["joints3d"]
            out[f"{s}/{m}/joints2d"] = rec["methods"][m]["joints2d"]
            for k in ("mpjpe", "pa_mpjpe", "per_joint"):
                out[f"{s}/{m}/{k}"] = v[k]
    return out


# ------------------------------------------------------------------------------- report.md

def paired_difference(a: np.ndarray, b: np.ndarray, seed: int = 0) -> dict:
    """Mean of b − a over samples where both are finite, its 95 % bootstrap interval, and how
    many samples b beats a on (lower error)."""
    ok = np.isfinite(a) & np.isfinite(b)
    d = (b - a)[ok]
    if len(d) == 0:
        return dict(mean=float("nan"), low=float("nan"), high=float("nan"), wins=0, n=0)
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), (BOOTSTRAP_DRAWS, len(d)))].mean(1)
    return dict(mean=float(d.mean()), low=float(np.percentile(means, 2.5)),
                high=float(np.percentile(means, 97.5)), wins=int((d < 0).sum()), n=len(d))


def markdown_table(results: dict) -> List[str]:
    settings = list(results)
    methods = list(next(iter(results.values()))["metrics"])
    head = "| method | " + " | ".join(f"{SETTING_TITLE.get(s, s)} MPJPE / PA-MPJPE / PCKh"
                                       for s in settings) + " |"
    lines = [head, "|---|" + "---|" * len(settings)]
    for m in methods:
        cells = []
        for s in settings:
            v = results[s]["metrics"][m]["summary"]
            cells.append(f"{v['mpjpe']:.1f} / {v['pa_mpjpe']:.1f} / {v['pckh']:.1f}")
        lines.append(f"| {method_title(m)} | " + " | ".join(cells) + " |")
    return lines


def _claim(setting: str, r: dict, a: str, b: str, metric: str = "mpjpe") -> Optional[str]:
    ma, mb = r["metrics"].get(a), r["metrics"].get(b)
    if ma is None or mb is None:
        return None
    va, vb = ma["summary"][metric], mb["summary"][metric]
    d = paired_difference(ma[metric], mb[metric])
    verdict = "lowers" if d["high"] < 0 else "raises" if d["low"] > 0 else \
        "does not significantly change"
    rel = 100.0 * (vb - va) / va if va else float("nan")
    name = {"mpjpe": "MPJPE", "pa_mpjpe": "PA-MPJPE"}[metric]
    return (f"* {SETTING_TITLE.get(setting, setting)}: {method_title(b)} {verdict} {name} "
            f"relative to {method_title(a)}: {va:.1f} → {vb:.1f} mm ({vb - va:+.1f} mm, "
            f"{rel:+.1f} %; paired 95 % interval {d['low']:+.1f} … {d['high']:+.1f} mm; "
            f"better on {d['wins']} of {d['n']} images).")


def _gain_claim(setting: str, r: dict, model: str) -> Optional[str]:
    """Does fitting gain more on ``model``'s features than on the reference's? The paired
    difference of the two gains (fit − init MPJPE per image). Every model fits from its own
    init on the same crops, so this comparison holds whichever model the AdvOcc search used,
    where one of final MPJPE favours the models the search was not aimed at."""
    m = r["metrics"]
    keys = ("init", "fit", f"{model}:init", f"{model}:fit")
    if any(k not in m for k in keys):
        return None
    ref = np.asarray(m["fit"]["mpjpe"]) - np.asarray(m["init"]["mpjpe"])
    other = np.asarray(m[f"{model}:fit"]["mpjpe"]) - np.asarray(m[f"{model}:init"]["mpjpe"])
    ok = np.isfinite(ref) & np.isfinite(other)
    d = paired_difference(ref, other)
    verdict = "gains more" if d["high"] < 0 else "gains less" if d["low"] > 0 else \
        "gains about as much"
    return (f"* {SETTING_TITLE.get(setting, setting)}: fitting on {model}'s features {verdict} "
            f"than on the main network's: fit − init MPJPE {other[ok].mean():+.1f} against "
            f"{ref[ok].mean():+.1f} mm (difference {d['mean']:+.1f} mm; paired 95 % interval "
            f"{d['low']:+.1f} … {d['high']:+.1f} mm; {d['n']} images). Each fit starts from its "
            f"own network's init on the same crops, so this holds whichever network the "
            f"AdvOcc search used.")


def claims(results: dict) -> List[str]:
    """The honest-claims lines: per occluded setting, does fitting beat its own regression
    start, and (where present) plain vs robust, each other model against the reference (its
    fit against the reference's, its fit against its own init, and the two fits' gains), and
    the reference's init and fit against the baselines (MPJPE against the constant skeleton,
    PA-MPJPE against the constant pose)."""
    lines = []
    occluded = [s for s in results if s != "clean"] + (["clean"] if "clean" in results else [])
    for s in occluded:
        r = results[s]
        others = [m[:-len(":fit")] for m in r["metrics"] if m.endswith(":fit")]
        for a, b, metric in [("init", "fit", "mpjpe"), ("fit_plain", "fit", "mpjpe")] + [
                ("fit", f"{o}:fit", "mpjpe") for o in others] + [
                (f"{o}:init", f"{o}:fit", "mpjpe") for o in others] + [
                (CONSTANT, m, "mpjpe") for m in ("init", "fit")] + [
                (CONSTANT_POSE, m, "pa_mpjpe") for m in ("init", "fit")]:
            line = _claim(s, r, a, b, metric)
            if line:
                lines.append(line)
        for o in others:
            line = _gain_claim(s, r, o)
            if line:
                lines.append(line)
    if "advocc80" in results and "fit" in results["advocc80"]["metrics"]:
        v = results["advocc80"]["metrics"]
        ours = v["init"]["summary"]["mpjpe"], v["fit"]["summary"]["mpjpe"]
        p = PAPER_ADVOCC80
        lines.append(f"* The paper (3DPW-based AdvOcc@80): fitting cuts MPJPE from {p['init']} "
                     f"to {p['fit']} mm ({100 * (p['fit'] - p['init']) / p['init']:+.1f} %); "
                     f"here {ours[0]:.1f} → {ours[1]:.1f} mm "
                     f"({100 * (ours[1] - ours[0]) / ours[0]:+.1f} %). Different data: compare "
                     f"the direction and relative size, not the millimetres.")
    if not any("fit" in r["metrics"] for r in results.values()):
        lines.append("* Only the regression was run (ablation `init`): no fitting claim to test.")
    return lines


def report_markdown(results: dict, meta: dict) -> str:
    n = {s: next(iter(r["metrics"].values()))["summary"]["n"] for s, r in results.items()}
    secs = {s: sum(r["seconds"].values()) for s, r in results.items()}
    lines = [f"# 3DNBF evaluation: {meta.get('data', '?')}", "",
             f"{meta.get('metric_protocol', 'standard')} protocol; MPJPE and PA-MPJPE in mm on "
             "the 14 LSP joints, PCKh@0.5 (%) on the 2D projections; images per setting: "
             + ", ".join(f"{SETTING_TITLE.get(s, s)} {n[s]}" for s in results) + ".", ""]
    if meta.get("unfinished"):
        lines += [f"**Unfinished run**: the settings {', '.join(meta['unfinished'])} had not "
                  "finished when this report was written.", ""]
    lines += markdown_table(results)
    lines += ["", "## What the numbers say", ""] + claims(results)
    lines += ["", "## Run", "", "```", meta.get("command", "?"), "```", "",
              f"* commit: `{meta.get('commit', '?')}`",
              f"* device: {meta.get('device', '?')} (torch {meta.get('torch', '?')}, "
              f"{meta.get('world_size', 1)} process(es))",
              "* models: " + ", ".join(f"{k} = `{v}`" for k, v in meta.get("models", {}).items()),
              f"* AdvOcc search: {meta.get('search', 'regression')}; textures: "
              f"{meta.get('textures', 'procedural test families')}; seed {meta.get('seed', '?')}",
              "* seconds per setting: " + ", ".join(f"{s} {secs[s]:.0f}" for s in results), "",
              f"Figures: `{FIG_OCCLUDER}`, `{FIG_JOINTS}`, `{FIG_WORST}`; per-sample arrays: "
              f"`{SAMPLES_FILE}`.", ""]
    return "\n".join(lines)


# ------------------------------------------------------------------------------- figures

def _text(img, s, xy, scale=0.45, colour=(20, 20, 20), thick=1):
    cv2.putText(img, s, (int(xy[0]), int(xy[1])), cv2.FONT_HERSHEY_SIMPLEX, scale, colour,
                thick, cv2.LINE_AA)


def _legend(img, methods: Sequence[str], x: int, y: int) -> None:
    for k, m in enumerate(methods):
        cv2.rectangle(img, (x, y + 18 * k - 9), (x + 12, y + 18 * k + 3), _colour(m, k), -1)
        _text(img, method_title(m), (x + 18, y + 18 * k + 2))


def _nice_max(v: float) -> float:
    if not np.isfinite(v) or v <= 0:
        return 1.0
    step = 10 ** np.floor(np.log10(v))
    return float(np.ceil(v / step * 1.05) * step)


def figure_error_vs_occluder(results: dict, W: int = 720, H: int = 420) -> Optional[np.ndarray]:
    """MPJPE per method against the AdvOcc patch side (0 = clean, 40, 80 at 224 px)."""
    settings = [s for s in ("clean", "advocc40", "advocc80") if s in results]
    if not settings:
        return None
    methods = list(results[settings[0]]["metrics"])
    img = np.full((H, W, 3), 255, np.uint8)
    x0, y0, x1, y1 = 70, 40, W - 270, H - 60  # room for the longest legend label
    vmax = _nice_max(max(results[s]["metrics"][m]["summary"]["mpjpe"]
                         for s in settings for m in methods))
    X = lambda size: x0 + (x1 - x0) * size / 80.0  # noqa: E731
    Y = lambda v: y1 - (y1 - y0) * v / vmax  # noqa: E731
    cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
    for k in range(6):
        v = vmax * k / 5
        cv2.line(img, (x0 - 4, int(Y(v))), (x0, int(Y(v))), (0, 0, 0), 1)
        _text(img, f"{v:.0f}", (x0 - 45, Y(v) + 4))
    for size in (0, 40, 80):
        _text(img, str(size), (X(size) - 8, y1 + 20))
    _text(img, "AdvOcc patch side (px at 224; 0 = clean)", (x0 + 40, y1 + 45))
    _text(img, "MPJPE (mm)", (10, 25))
    for k, m in enumerate(methods):
        pts = [(int(X(OCCLUDER_REF_SIZE[s])), int(Y(results[s]["metrics"][m]["summary"]["mpjpe"])))
               for s in settings]
        for a, b in zip(pts, pts[1:]):
            cv2.line(img, a, b, _colour(m, k), 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, p, 4, _colour(m, k), -1, cv2.LINE_AA)
    _legend(img, methods, x1 + 12, y0 + 10)
    return img


def figure_per_joint(results: dict, W: int = 900) -> np.ndarray:
    """Mean error per LSP joint (mm, rooted at the mid-hip), one panel per setting, one bar
    per method."""
    settings = list(results)
    methods = list(results[settings[0]]["metrics"])
    J = len(LSP_JOINT_NAMES)
    row = 6 * len(methods) + 6
    panel_h = 30 + J * row + 20
    label_w, margin = 120, 20
    img = np.full((panel_h * len(settings) + 30 + 18 * len(methods), W, 3), 255, np.uint8)
    vmax = _nice_max(max(np.nanmean(results[s]["metrics"][m]["per_joint"], 0).max()
                         for s in settings for m in methods))
    bar_w = W - label_w - margin - 60
    for p, s in enumerate(settings):
        top = p * panel_h
        _text(img, f"{SETTING_TITLE.get(s, s)}: mean error per joint (mm, 0 - {vmax:.0f})",
              (10, top + 20), 0.5)
        for j, name in enumerate(LSP_JOINT_NAMES):
            y = top + 30 + j * row
            _text(img, name, (10, y + row / 2 + 3), 0.4)
            for k, m in enumerate(methods):
                v = float(np.nanmean(results[s]["metrics"][m]["per_joint"][:, j]))
                x1 = label_w + int(bar_w * min(v / vmax, 1.0)) if np.isfinite(v) else label_w
                cv2.rectangle(img, (label_w, y + 3 + 6 * k), (x1, y + 7 + 6 * k),
                              _colour(m, k), -1)
    _legend(img, methods, 10, panel_h * len(settings) + 18)
    return img


def _draw_joints(img: np.ndarray, kp: np.ndarray, colour, k: float, thick: int) -> None:
    xy = np.round((kp[:, :2] + 0.5) * k - 0.5).astype(int)  # crop pixels → tile pixels
    pt = lambda j: (int(xy[j, 0]), int(xy[j, 1]))  # noqa: E731
    for a, b in LSP_BONES:
        cv2.line(img, pt(LSP_INDEX[a]), pt(LSP_INDEX[b]), colour, thick, cv2.LINE_AA)


def _worst_tile(w: dict, tile: int) -> np.ndarray:
    S = w["image"].shape[0]
    k = tile / S
    crop = cv2.resize(w["image"], (tile, tile), interpolation=cv2.INTER_AREA)
    for m, kp in w["pred2d"].items():
        _draw_joints(crop, kp, _colour(m, 0), k, 2)
    _draw_joints(crop, w["gt2d"], _COLOURS["gt"], k, 2)
    occ = cv2.resize(w["occluder"].astype(np.uint8) * 255, (tile, tile),
                     interpolation=cv2.INTER_NEAREST)
    if w["posterior"] is not None:
        post = cv2.resize((np.clip(w["posterior"], 0, 1) * 255).astype(np.uint8), (tile, tile),
                          interpolation=cv2.INTER_NEAREST)
        right = cv2.applyColorMap(post, cv2.COLORMAP_VIRIDIS)
    else:
        right = np.full((tile, tile, 3), 40, np.uint8)
    edges = cv2.Canny(occ, 50, 150) > 0  # the true occluder's outline over the posterior
    right[cv2.dilate(edges.astype(np.uint8), np.ones((2, 2), np.uint8)) > 0] = (255, 255, 255)
    out = np.concatenate([crop, right], 1)
    caption = f"#{w['index']}  " + "  ".join(f"{m} {e:.0f}" for m, e in w["errors"].items())
    cv2.rectangle(out, (0, 0), (2 * tile, 18), (255, 255, 255), -1)
    _text(out, caption, (4, 13), 0.42)
    return out


def figure_worst(results: dict, tile: int = 200, per_row: int = 2) -> Optional[np.ndarray]:
    """Per setting a row block of its worst cases (crop with truth green, init red, fit blue;
    next to it the fit's occlusion posterior with the true occluder outlined in white)."""
    rows = []
    for s, r in results.items():
        tiles = [_worst_tile(w, tile) for w in r["worst"]]
        if not tiles:
            continue
        while len(tiles) % per_row:
            tiles.append(np.full_like(tiles[0], 255))
        head = np.full((24, tiles[0].shape[1] * per_row, 3), 255, np.uint8)
        _text(head, f"{SETTING_TITLE.get(s, s)}: worst cases (MPJPE mm); truth green, init "
              "red, fit blue | fit's occlusion posterior, occluder outlined", (6, 17), 0.42)
        rows.append(head)
        rows += [np.concatenate(tiles[i:i + per_row], 1) for i in range(0, len(tiles), per_row)]
    return np.concatenate(rows, 0) if rows else None


# ------------------------------------------------------------------------------- all of it

def write_report(out_dir, results: dict, meta: dict) -> Dict[str, Path]:
    """Write every output into ``out_dir``; → {kind: path}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"results": out / RESULTS_FILE, "samples": out / SAMPLES_FILE,
             "report": out / REPORT_FILE}
    paths["results"].write_text(json.dumps(results_dict(results, meta), indent=1))
    np.savez_compressed(paths["samples"], **sample_arrays(results))
    paths["report"].write_text(report_markdown(results, meta))
    for name, fig in ((FIG_OCCLUDER, figure_error_vs_occluder(results)),
                      (FIG_JOINTS, figure_per_joint(results)), (FIG_WORST, figure_worst(results))):
        if fig is not None:
            cv2.imwrite(str(out / name), fig)
            paths[name] = out / name
    return paths
