"""Can the fit's loss tell a good start from a bad one? Per image of ``nbf eval``'s draw (the
shipped network, clean and AdvOcc@80 crops made as the eval makes them: the same crops and
patch positions), the fit from the regression init and the fit from the mirrored crop's
regression (``NBFPipeline.mirrored_regression``) are run apart, and their final losses are
printed beside their MPJPE; then the paired differences of keeping the lower-loss fit
(``FitConfig.second_start = "mirror"``) against the init's fit and against the init, and
the oracle choice (the lower MPJPE) as a ceiling. ``truth`` as a start: the sample's labels
on the template (``truth_probe.truth_on_template``): does the truth score below the init?

    PYTHONPATH=python:. python experiments/second_start_probe.py --num 16 \
        --cache /tmp/ss_crops.pt --out experiments/results/second_start/probe_n16_cpu.json

The crops (the AdvOcc search is the slow part on a CPU) are cached in ``--cache``; with
``--from-eval RUN`` the patch positions are read from that ``nbf eval`` run's samples.npz
(same draw) instead of searched again.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from nbf.data.pipeline import normalize_batch
from nbf.eval.advocc import advocc_grid, paste_patches
from nbf.eval.report import paired_difference
from nbf.eval.runner import (EvalConfig, EvalModel, _prepare, _quick_mpjpe, _to,
                             _WithTextures, apply_advocc, synth_data)
from nbf.body.rotations import matrix_to_rot6d, rot6d_to_matrix
from nbf.camera import feature_map_intrinsics
from nbf.fit import FitConfig, parse_fit_option
from nbf.fit.pipeline import NBFPipeline
from nbf.model.unet import OUTPUT_STRIDE

sys.path.insert(0, str(Path(__file__).resolve().parent))
from truth_probe import truth_on_template  # noqa: E402


def paste_from(b, textures, corners, setting):
    """The batch with each image's patch pasted at the corner an eval run chose."""
    positions, size = advocc_grid(setting, b.images.shape[-1], device=b.images.device)
    for j in range(b.images.shape[0]):
        c = torch.as_tensor(corners[int(b.index[j])], device=positions.device)
        i = int(((positions == c).all(1)).nonzero()[0, 0])
        tex = normalize_batch(textures[j][i:i + 1].to(b.images.device))
        b.images[j] = paste_patches(b.images[j:j + 1], positions[i:i + 1], tex)[0, 0]
    return b


def make_crops(pipe, num, seed, settings, device, chunk, from_eval=None, workers=0):
    data = synth_data("test", num, seed, 320)
    cfg = EvalConfig(settings=tuple(settings), seed=seed, search_chunk=chunk, show_progress=False)
    samples = dict(np.load(from_eval / "samples.npz")) if from_eval else None
    out = {}
    for s in settings:
        base = data.dataset(s)
        if s != "clean":
            base = _WithTextures(base, data, s, seed)
        loader = DataLoader(Subset(base, list(range(num))), batch_size=16, shuffle=False,
                            num_workers=workers)
        parts = []
        for raw in loader:
            b = _prepare(raw, device)
            if s != "clean" and samples is not None:
                corners = dict(zip(samples[f"{s}/index"].tolist(), samples[f"{s}/corner"]))
                b = paste_from(b, raw["advocc_textures"], corners, s)
            elif s != "clean":
                b = apply_advocc(b, raw["advocc_textures"], EvalModel("main", pipe), s, cfg)
            truth = truth_on_template(pipe.body_model, _to(raw, device))
            parts.append((b.images.cpu(), b.intrinsics.cpu(), b.gt3d.cpu(), b.index.cpu(),
                          *(t.cpu() for t in truth)))
        out[s] = [torch.cat(x) for x in zip(*parts)]
    return out


def average(a, b):
    """The mean of two estimates: rotations by the 6D mean (Gram-Schmidt of the mean of the
    first two columns), translation and shape by the mean."""
    rot = lambda x, y: rot6d_to_matrix((matrix_to_rot6d(x) + matrix_to_rot6d(y)) / 2)  # noqa
    return (rot(a.global_orient, b.global_orient), rot(a.body_pose, b.body_pose),
            (a.betas + b.betas) / 2, (a.transl + b.transl) / 2)


def run(pipe, images, K, gt, truth, batch, starts):
    """Per image and start: the start's MPJPE and total loss (no anchor), the fit's MPJPE,
    its final total loss and its likelihood alone (no priors, no anchor)."""
    rows = []
    f = pipe.fitter
    for i in range(0, images.shape[0], batch):
        im, k, g = images[i:i + batch], K[i:i + batch], gt[i:i + batch]
        tb = [t[i:i + batch] for t in truth]
        reg, feats = pipe.regress(im, k)
        mir = pipe.mirrored_regression(im, k)
        got = dict(init=(reg.global_orient, reg.body_pose, reg.betas, reg.transl),
                   mirror=(mir.global_orient, mir.body_pose, mir.betas, mir.transl))
        got["average"] = average(reg, mir)
        got["truth"] = (tb[0], tb[1], tb[2], tb[3])
        Kf = feature_map_intrinsics(k, stride=OUTPUT_STRIDE)
        cols = {}
        obs, s_bg = f._inputs(feats, Kf, reg.global_orient, reg.body_pose, reg.betas,
                              reg.transl, None)[:2]
        for name in starts:
            go, bp, be, tr = got[name]
            with torch.no_grad():
                j0 = pipe.body_model(betas=be, global_orient=go[:, None], body_pose=bp,
                                     transl=tr).joints_lsp
            with torch.no_grad():
                l0, _, _ = f.objective(matrix_to_rot6d(go), matrix_to_rot6d(bp), tr, be, obs,
                                       s_bg, Kf)
            r = f.fit(feats, Kf, go, bp, be, tr)
            with torch.no_grad():
                p6 = [matrix_to_rot6d(r.global_orient), matrix_to_rot6d(r.body_pose),
                      r.transl, r.betas]
                _, lk, _ = f.objective(*p6, obs, s_bg, Kf)
            cols[name + "_start"] = _quick_mpjpe(j0, g).tolist()
            cols[name + "_fit"] = _quick_mpjpe(r.joints_lsp, g).tolist()
            cols[name + "_start_loss"] = l0.tolist()
            cols[name + "_flipped"] = (r.hypothesis % 2).tolist()  # the flip check's 180° turn
            cols[name + "_loss"] = r.loss.tolist()
            cols[name + "_lk"] = lk.loss.tolist()
        for j in range(im.shape[0]):
            rows.append({c: v[j] for c, v in cols.items()})
    return rows


def summarise(rows, starts):
    a = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    d = lambda x, y: paired_difference(x, y)  # noqa: E731  (mean of y − x)
    out = dict(n=len(rows), means={k: float(v.mean()) for k, v in a.items() if k != "index"})
    out["flipped"] = {n: int(a[n + "_flipped"].sum()) for n in starts}
    out["fit_minus_init"] = {n: d(a["init_start"], a[n + "_fit"]) for n in starts}
    out["start_minus_init"] = {n: d(a["init_start"], a[n + "_start"]) for n in starts}
    for other in starts:
        out[f"{other}_start_scores_below_init_start"] = int(
            (a[other + "_start_loss"] < a["init_start_loss"]).sum())
        out[f"{other}_start_scores_below_init_fit"] = int(
            (a[other + "_start_loss"] < a["init_loss"]).sum())
        if other == "init":
            continue
        for crit in ("loss", "lk"):
            use = a[other + "_" + crit] < a["init_" + crit]
            pick = np.where(use, a[other + "_fit"], a["init_fit"])
            right = use == (a[other + "_fit"] < a["init_fit"])
            out[f"select_{other}_by_{crit}"] = dict(
                chosen=int(use.sum()), right=int(right.sum()), mean=float(pick.mean()),
                minus_fit=d(a["init_fit"], pick), minus_init=d(a["init_start"], pick))
        out[f"oracle_{other}"] = float(np.minimum(a[other + "_fit"], a["init_fit"]).mean())
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num", type=int, default=16)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--settings", nargs="+", default=["clean", "advocc80"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--search-chunk", type=int, default=64)
    p.add_argument("--workers", type=int, default=0, help="data loader workers")
    p.add_argument("--cache", type=Path)
    p.add_argument("--from-eval", type=Path, help="an nbf eval run of the same draw: its "
                   "AdvOcc positions")
    p.add_argument("--fit-option", action="append", default=[], metavar="KEY=VALUE",
                   help="a FitConfig field for every fit (repeatable)")
    p.add_argument("--out", type=Path)
    p.add_argument("--starts", nargs="+", default=["init", "mirror", "average"],
                   choices=["init", "mirror", "average", "truth"])
    p.add_argument("--show", type=int, default=16, help="per-image rows printed per setting")
    args = p.parse_args(argv)
    torch.set_grad_enabled(True)
    cfg = dataclasses.replace(FitConfig(cuda_graph=args.device != "cpu"),
                              **dict(parse_fit_option(o) for o in args.fit_option))
    pipe = NBFPipeline.from_pretrained(None, args.device, cfg)
    key = (2, args.num, args.seed, tuple(args.settings))  # 2: the truth stored too
    crops = None
    if args.cache and args.cache.is_file():
        got = torch.load(args.cache, weights_only=False)
        crops = got["crops"] if got["key"] == key else None
    if crops is None:
        t = time.perf_counter()
        crops = make_crops(pipe, args.num, args.seed, args.settings, args.device,
                           args.search_chunk, args.from_eval, args.workers)
        print(f"crops made in {time.perf_counter() - t:.0f} s")
        if args.cache:
            torch.save(dict(key=key, crops=crops), args.cache)
    res = {}
    for s in args.settings:
        im, K, gt, idx, *truth = crops[s]
        dev = args.device
        rows = run(pipe, im.to(dev), K.to(dev), gt.to(dev), [t.to(dev) for t in truth],
                   args.batch, args.starts)
        for r, i in zip(rows, idx.tolist()):
            r["index"] = i
        sm = summarise(rows, args.starts)
        res[s] = dict(rows=rows, summary=sm)
        print(f"{s}: image, then per start (" + ", ".join(args.starts) + "): MPJPE of the "
              "start / of its fit, the fit's final loss / likelihood")
        for r in rows[:args.show]:
            print(f"  {r['index']:4d} " + " | ".join(
                f"{r[n + '_start']:4.0f} {r[n + '_start_loss']:.3f} {r[n + '_fit']:4.0f} "
                f"{r[n + '_loss']:.3f} {r[n + '_lk']:.3f}" for n in args.starts))
        print("  means", {k: round(v, 4 if "loss" in k or "lk" in k else 1)
                          for k, v in sm["means"].items()})
        for n in args.starts:
            for k in ("start_minus_init", "fit_minus_init"):
                x = sm[k][n]
                print(f"  {n} {k}: {x['mean']:+.1f} ({x['low']:+.1f} … {x['high']:+.1f})")
        print("  the flip check turned the start on", sm["flipped"])
        for k, v in sm.items():
            if "scores_below" in k:
                print(f"  {k}: {v} of {sm['n']}")
            if k.startswith("select_"):
                x, y = v["minus_fit"], v["minus_init"]
                print(f"  {k}: chosen {v['chosen']}, right {v['right']} of {sm['n']}, mean "
                      f"{v['mean']:.1f}; − init's fit {x['mean']:+.1f} ({x['low']:+.1f} … "
                      f"{x['high']:+.1f}); − init {y['mean']:+.1f} ({y['low']:+.1f} … "
                      f"{y['high']:+.1f})")
        if args.out:  # after each setting: a run stopped at a time limit keeps what it did
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(dict(args=vars(args) | dict(
                cache=str(args.cache), out=str(args.out), from_eval=str(args.from_eval)),
                settings=res), indent=1) + "\n")


if __name__ == "__main__":
    main()
