"""Why does the fit recover so little under AdvOcc@80? On the report's crops (synth:test, seed
1000, the shipped network, the patch positions of ``bench/results/eval/samples.npz``; crops
made by ``second_start_probe.make_crops``), per image:

* the init's error taken apart: the global orientation's angle to the truth's (degrees), the
  mid-hip's error across the image and in depth (mm), MPJPE with the truth's global
  orientation put in (what the orientation alone costs), per-limb-group errors (legs, arms,
  torso and head; root-relative, mm), and the visible against the hidden joints (hidden: under
  the patch, self-occluded or outside the crop, the eval's labels);
* how far the fit (the package's defaults: flip check, mirrored second start) moves from the
  init (root-relative joints, mm; the orientation, degrees) and the same decomposition of it;
* the ranking: the total loss (likelihood and priors, no anchor) at the truth on the template,
  at the init, at the fit, and at the fit started at the truth (no flip check). If the fit from
  the truth ends below the fit from the init, the search fails; if above, the objective does.

    PYTHONPATH=python:. python experiments/advocc_fit_probe.py --num 32 \
        --cache /tmp/o4/crops48.pt --out experiments/results/advocc_fit/probe_n32_cpu.json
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

from nbf.body.rotations import matrix_to_rot6d
from nbf.camera import feature_map_intrinsics
from nbf.eval.report import paired_difference
from nbf.fit import FitConfig, Fitter, parse_fit_option
from nbf.fit.likelihood import background_score
from nbf.fit.pipeline import NBFPipeline
from nbf.metrics import mid_hip
from nbf.model.unet import OUTPUT_STRIDE

sys.path.insert(0, str(Path(__file__).resolve().parent))
from second_start_probe import make_crops  # noqa: E402

# LSP-14 order (nbf.body.constants.LSP_JOINT_NAMES)
GROUPS = {"legs": (0, 1, 4, 5), "arms": (6, 7, 10, 11), "torso_head": (2, 3, 8, 9, 12, 13)}
ROWS = ("init", "fit", "truth", "from_truth")


def load_crops(pipe, num, cache, from_eval):
    key = (2, num, 1000, ("clean", "advocc80"))
    if cache and Path(cache).is_file():
        got = torch.load(cache, weights_only=False)
        if got["key"][:2] == key[:2] or got["key"][1] >= num:
            return {s: [x[:num] for x in v] for s, v in got["crops"].items()}
    crops = make_crops(pipe, num, 1000, ["clean", "advocc80"], "cpu", 64, from_eval)
    if cache:
        torch.save(dict(key=key, crops=crops), cache)
    return crops


def angle_deg(Ra, Rb):
    """Geodesic angle between rotations [B, 3, 3] (degrees)."""
    cos = ((Ra.transpose(-1, -2) @ Rb).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))


def rooted(j):
    return j - mid_hip(j)[:, None]


def decompose(bm, go, bp, be, tr, gt, vis, truth_go):
    """Per-image error parts of one estimate (module doc), as numpy arrays."""
    with torch.no_grad():
        j = bm(betas=be, global_orient=go[:, None], body_pose=bp, transl=tr).joints_lsp
        j_o = bm(betas=be, global_orient=truth_go[:, None], body_pose=bp, transl=tr).joints_lsp
    e = (rooted(j) - rooted(gt)).norm(dim=-1) * 1000  # B x 14
    e_o = (rooted(j_o) - rooted(gt)).norm(dim=-1) * 1000
    d = (mid_hip(j) - mid_hip(gt)) * 1000
    out = dict(mpjpe=e.mean(1), mpjpe_truth_orient=e_o.mean(1), orient_deg=angle_deg(go, truth_go),
               root_xy_mm=d[:, :2].norm(dim=-1), root_z_mm=d[:, 2])
    for g, idx in GROUPS.items():
        out[g] = e[:, list(idx)].mean(1)
    v = vis.float()
    out["visible"] = (e * v).sum(1) / v.sum(1).clamp_min(1)
    out["hidden"] = torch.where((1 - v).sum(1) > 0, (e * (1 - v)).sum(1) / (1 - v).sum(1).clamp_min(1),
                                torch.full_like(e[:, 0], float("nan")))
    out["n_hidden"] = (1 - v).sum(1)
    return {k: x.double().numpy() for k, x in out.items()}, j


def run_setting(pipe, from_truth, im, K, gt, vis, truth, batch):
    f, bm = pipe.fitter, pipe.body_model
    per = {r: [] for r in ROWS}
    loss = {r: [] for r in ROWS}
    lk = {r: [] for r in ROWS}
    move = dict(mm=[], deg=[])
    hyp = []
    for i in range(0, im.shape[0], batch):
        sl = slice(i, i + batch)
        out = pipe(im[sl], K[sl])
        reg, res = out.init, out.fit
        tb = [t[sl] for t in truth]
        Kf = feature_map_intrinsics(K[sl], stride=OUTPUT_STRIDE)
        ft = from_truth.fit(out.features, Kf, *tb)
        obs = out.features.permute(0, 2, 3, 1).float()
        s_bg = background_score(f.background, obs)
        est = dict(init=(reg.global_orient, reg.body_pose, reg.betas, reg.transl),
                   fit=(res.global_orient, res.body_pose, res.betas, res.transl),
                   truth=tuple(tb),
                   from_truth=(ft.global_orient, ft.body_pose, ft.betas, ft.transl))
        joints = {}
        for r, (go, bp, be, tr) in est.items():
            d, joints[r] = decompose(bm, go, bp, be, tr, gt[sl], vis[sl], tb[0])
            per[r].append(d)
            with torch.no_grad():
                tot, l, _ = f.objective(matrix_to_rot6d(go), matrix_to_rot6d(bp), tr, be, obs,
                                        s_bg, Kf)
            loss[r].append(tot.numpy())
            lk[r].append(l.loss.numpy())
        move["mm"].append(((rooted(joints["fit"]) - rooted(joints["init"])).norm(dim=-1)
                           .mean(1) * 1000).numpy())
        move["deg"].append(angle_deg(res.global_orient, reg.global_orient).numpy())
        hyp.append(res.hypothesis.numpy())
    cat = lambda xs: np.concatenate(xs)  # noqa: E731
    per = {r: {k: cat([d[k] for d in per[r]]) for k in per[r][0]} for r in ROWS}
    return per, {r: cat(v) for r, v in loss.items()}, {r: cat(v) for r, v in lk.items()}, \
        {k: cat(v) for k, v in move.items()}, cat(hyp)


def summarise(per, loss, lk, move, hyp):
    n = len(loss["init"])
    nanmean = lambda x: float(np.nanmean(x))  # noqa: E731
    s = dict(n=n, rows={r: {k: nanmean(v) for k, v in per[r].items()} for r in ROWS})
    for r in ROWS:
        s["rows"][r]["orient_deg_median"] = float(np.median(per[r]["orient_deg"]))
        s["rows"][r]["orient_over_90"] = int((per[r]["orient_deg"] > 90).sum())
        s["rows"][r]["loss_mean"] = float(loss[r].mean())
        s["rows"][r]["likelihood_mean"] = float(lk[r].mean())
    s["fit_moves_mm"] = nanmean(move["mm"])
    s["fit_turns_deg_median"] = float(np.median(move["deg"]))
    s["hypothesis_counts"] = {int(h): int((hyp == h).sum()) for h in np.unique(hyp)}
    s["fit_minus_init_mm"] = paired_difference(per["init"]["mpjpe"], per["fit"]["mpjpe"])
    for k in ("visible", "hidden", "legs", "arms", "torso_head"):
        s[f"fit_minus_init_{k}_mm"] = paired_difference(per["init"][k], per["fit"][k])
    s["fit_minus_init_orient_deg"] = paired_difference(per["init"]["orient_deg"],
                                                       per["fit"]["orient_deg"])
    for a, b in (("truth", "init"), ("truth", "fit"), ("from_truth", "fit"), ("truth", "from_truth")):
        s[f"loss_{a}_below_{b}"] = int((loss[a] < loss[b]).sum())
        s[f"likelihood_{a}_below_{b}"] = int((lk[a] < lk[b]).sum())
    s["from_truth_mpjpe_mm"] = nanmean(per["from_truth"]["mpjpe"])
    return s


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--num", type=int, default=32)
    p.add_argument("--settings", nargs="+", default=["advocc80", "clean"])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--cache", type=Path)
    p.add_argument("--from-eval", type=Path, default=Path("bench/results/eval"))
    p.add_argument("--fit-option", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", type=Path)
    a = p.parse_args(argv)
    torch.set_grad_enabled(True)
    cfg = dataclasses.replace(FitConfig(cuda_graph=False),
                              **dict(parse_fit_option(o) for o in a.fit_option))
    pipe = NBFPipeline.from_pretrained(None, "cpu", cfg)
    f = pipe.fitter
    from_truth = Fitter(f.nbv, f.bank, f.background,
                        dataclasses.replace(cfg, flip_check=False, second_start="none"),
                        body_model=f.body_model)
    crops = load_crops(pipe, a.num, a.cache, a.from_eval)
    samples = np.load(a.from_eval / "samples.npz")
    res = {}
    for s in a.settings:
        t = time.perf_counter()
        im, K, gt, idx, *truth = crops[s]
        row = {int(i): r for r, i in enumerate(samples[f"{s}/index"])}
        vis = torch.as_tensor(samples[f"{s}/gt2d"][[row[int(i)] for i in idx]][..., 2] > 0)
        per, loss, lk, move, hyp = run_setting(pipe, from_truth, im, K, gt, vis, truth, a.batch)
        sm = summarise(per, loss, lk, move, hyp)
        sm["seconds"] = round(time.perf_counter() - t, 1)
        # the crops are the report's: the init must match its per-image MPJPE
        rep = samples[f"{s}/init/mpjpe"][[row[int(i)] for i in idx]]
        sm["init_vs_report_max_abs_mm"] = float(np.abs(rep - per["init"]["mpjpe"]).max())
        res[s] = dict(summary=sm, images=dict(
            index=idx.tolist(), **{f"{r}_{k}": v.tolist() for r in ROWS for k, v in per[r].items()},
            **{f"loss_{r}": v.tolist() for r, v in loss.items()},
            **{f"lk_{r}": v.tolist() for r, v in lk.items()}, hypothesis=hyp.tolist()))
        print(s, json.dumps(sm, indent=1))
        if a.out:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps(dict(args={k: str(v) for k, v in vars(a).items()},
                                             fit_config=repr(cfg), settings=res), indent=1) + "\n")


if __name__ == "__main__":
    main()
