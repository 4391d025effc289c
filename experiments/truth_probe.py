"""Does the likelihood prefer the truth? Its loss at the ground-truth pose against the init's and
the fit's, and the fit started at the truth.

On ``--num`` clean ``test``-population images (default: the selection draw, seed 7000) the
pipeline regresses and fits as ``nbf eval`` does. The truth on the template is the sample's
pose and β labels, the translation moved by the mean offset of the 24 joints (the person is
not the template: root-relative, its posed skeleton then lies about 10 mm from the person's,
the floor of every row). Per image, with the fitter's total loss (likelihood and priors):

* ``loss_truth``, ``loss_init``, ``loss_fit``: is the truth the better-scoring pose?
* ``from_truth``: the fitter's 120 steps started at the truth (no flip check: the truth faces
  the right way); where they end (MPJPE, PA-MPJPE) and at what loss.

Every row's error, and the walk from the truth, is also split along the camera's axes (mean
absolute root-relative error in x, y and depth z): what the image shows and what it hides.

``--oracle`` does the same on experiments/fit_oracle.py's perfect features (the init's fit re-run on
them): how far the fit walks from the truth when only the template's difference from the person
moves it.

If the fit from the truth stays there and the truth scores below the fit, the optimisation,
not the features, loses the pose; if the fit walks away from the truth to a lower loss, the
features' optimum is elsewhere and no schedule finds the truth on them.

    PYTHONPATH=python:. python experiments/truth_probe.py --num 64 [--oracle] \
        --save-joints experiments/results/truth_probe/network_seed7000_n64_joints.npz \
        --out experiments/results/truth_probe/network_seed7000_n64_cpu.json
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from nbf.body.rotations import axis_angle_to_matrix, matrix_to_rot6d
from nbf.camera import feature_map_intrinsics, intrinsics_from_matrix
from nbf.data.progress import progress
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.eval import evaluate_joints, procrustes_rotation_deg
from nbf.metrics import mid_hip
from nbf.eval.evaluation import fit_config
from nbf.eval.report import paired_difference
from nbf.fit import Fitter, load_gmm_prior, parse_fit_option
from nbf.fit.likelihood import background_score
from nbf.fit.pipeline import NBFPipeline
from nbf.model.unet import OUTPUT_STRIDE
from nbf.train.labels import batch_labels

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402
from fit_oracle import oracle_features  # noqa: E402

ROWS = ("truth", "init", "fit", "from_truth")


def truth_on_template(bm, b: dict) -> tuple:
    """(global_orient [B, 3, 3], body_pose [B, 23, 3, 3], betas, transl) of the template at the
    sample's labels, translated so its 24 joints' mean matches the person's."""
    pose = b["pose"].float()
    B = pose.shape[0]
    go = axis_angle_to_matrix(pose[:, :3])
    bp = axis_angle_to_matrix(pose[:, 3:].reshape(B, 23, 3))
    be, tr = b["betas"].float(), b["transl"].float()
    with torch.no_grad():
        j = bm(betas=be, global_orient=go, body_pose=bp, transl=tr).joints
    tr = tr + (b["smpl_joints3d"][..., :3].float() - j).mean(1)
    return go, bp, be, tr


def probe_batch(pipe: NBFPipeline, from_truth: Fitter, b: dict, oracle: bool) -> dict:
    fit = pipe.fitter
    K = intrinsics_from_matrix(b["K"].float())
    # the fit needs autograd: no torch.no_grad() here; on oracle features the network's own
    # fit is not needed
    res = pipe(b["image"].float(), K, fit=not oracle)
    Kf = feature_map_intrinsics(K, stride=OUTPUT_STRIDE)
    r, f, feats = res.init, res.fit, res.features
    if oracle:  # the same init, fitted on the features a perfect network would give
        lab = batch_labels(pipe.nbv, b, feats.shape[-2:], OUTPUT_STRIDE)
        feats = oracle_features(pipe, lab, feats)
        f = fit.fit(feats, Kf, r.global_orient, r.body_pose, r.betas, r.transl)
    obs = feats.permute(0, 2, 3, 1).float()
    s_bg = background_score(fit.background, obs)
    truth = truth_on_template(fit.body_model, b)
    ft = from_truth.fit(feats, Kf, *truth[:2], truth[2], truth[3])

    @torch.no_grad()
    def score(go, bp, be, tr):
        loss, _, _ = fit.objective(matrix_to_rot6d(go), matrix_to_rot6d(bp), tr, be, obs, s_bg,
                                   Kf)
        return loss

    with torch.no_grad():
        joints_truth = fit.body_model(betas=truth[2], global_orient=truth[0],
                                      body_pose=truth[1], transl=truth[3]).joints_lsp
    return {
        "joints": {"truth": joints_truth, "init": r.joints_lsp, "fit": f.joints_lsp,
                   "from_truth": ft.joints_lsp},
        "loss": {"truth": score(*truth),
                 "init": score(r.global_orient, r.body_pose, r.betas, r.transl),
                 "fit": score(f.global_orient, f.body_pose, f.betas, f.transl),
                 "from_truth": score(ft.global_orient, ft.body_pose, ft.betas, ft.transl)},
        "gt": b["keypoints3d"][..., :3].float(),
    }


def axis_errors_mm(pred: torch.Tensor, target: torch.Tensor) -> dict:
    """Mean absolute root-relative error (mm) along the camera's x, y (image plane) and z
    (depth) axes, both rooted at their mid-hip: how much of an error the image could show."""
    e = (pred - mid_hip(pred)[:, None]) - (target - mid_hip(target)[:, None])
    return {f"abs_{a}_mm": float(e[..., i].abs().mean() * 1000) for i, a in enumerate("xyz")}


def summarise(joints: dict, loss: dict, gt: torch.Tensor) -> dict:
    out = {"rows": {}}
    per = {}
    for name in ROWS:
        m = evaluate_joints(joints[name].double(), gt.double())
        per[name] = m
        out["rows"][name] = {
            "mpjpe_mm": m.mpjpe, "pa_mpjpe_mm": m.pa_mpjpe,
            "rotation_median_deg": float(procrustes_rotation_deg(joints[name], gt).median()),
            "loss_median": float(loss[name].median()), "loss_mean": float(loss[name].mean()),
            **axis_errors_mm(joints[name], gt)}
    # where the fit from the truth went: along the image plane or in depth
    out["from_truth_walk"] = axis_errors_mm(joints["from_truth"], joints["truth"])
    n = gt.shape[0]
    for other in ("init", "fit", "from_truth"):
        d = (loss["truth"] - loss[other]).tolist()
        out[f"truth_scores_below_{other}"] = sum(x < 0 for x in d)
        out[f"loss_truth_minus_{other}_median"] = statistics.median(d)
    out["num_images"] = n
    # paired over the images (mm): where the fit from the truth ends against the truth and the fit
    for a, b in (("truth", "from_truth"), ("fit", "from_truth"), ("init", "fit")):
        out[f"mpjpe_{b}_minus_{a}_mm"] = paired_difference(per[a].per_sample_mpjpe.numpy(),
                                                           per[b].per_sample_mpjpe.numpy())
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="export_pretrained file (default: shipped)")
    p.add_argument("--num", type=int, default=64)
    p.add_argument("--seed", type=int, default=7000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--oracle", action="store_true",
                   help="fit and score the oracle features of experiments/fit_oracle.py instead of "
                        "the network's (the probe's floor: the template is not the person)")
    p.add_argument("--fit-option", action="append", default=[], metavar="KEY=VALUE",
                   help="a FitConfig field for both fits, as nbf eval takes it (repeatable)")
    p.add_argument("--fit-steps", default=None, metavar="A,B",
                   help="the two stages' step counts for both fits (default: the release's 40,80)")
    p.add_argument("--gmm", default=None, metavar="FILE.pkl",
                   help="an SMPLify-format GMM pose prior for both fits (weight: "
                        "--fit-option gmm_weight=W)")
    p.add_argument("--kappa", type=float, default=None,
                   help="fit (and score) with this vMF concentration of the paper scheme's "
                        "orientation weights instead of the network's NBV's (the labels, an "
                        "argmax, do not change)")
    p.add_argument("--save-joints", default=None, metavar="FILE.npz",
                   help="also write every row's 14 joints [n, 14, 3] (camera frame, m) and gt")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    dev = torch.device(a.device)
    options = dict(parse_fit_option(o) for o in a.fit_option)
    pipe = NBFPipeline.from_pretrained(a.weights, device=dev,
                                       config=dataclasses.replace(fit_config(a.fit_steps),
                                                                  **options),
                                       gmm=load_gmm_prior(a.gmm) if a.gmm else None)
    f = pipe.fitter
    if a.kappa is not None:  # the pipeline's and the fitters' NBV are one object
        pipe.nbv.orientation = dataclasses.replace(pipe.nbv.orientation, kappa=a.kappa)
    from_truth = Fitter(f.nbv, f.bank, f.background,
                        dataclasses.replace(f.config, flip_check=False, two_hypotheses=False),
                        body_model=f.body_model, gmm=f.gmm)
    data = SynthPeople(SynthConfig(num_samples=a.num, seed=a.seed, population="test",
                                   occluder_prob=0.0))
    t0 = time.perf_counter()
    parts = []
    for b in progress(DataLoader(data, batch_size=a.batch), total=-(-a.num // a.batch),
                      desc="truth probe"):
        parts.append(probe_batch(pipe, from_truth, {k: v.to(dev) if isinstance(v, torch.Tensor)
                                                    else v for k, v in b.items()}, a.oracle))
    cat = lambda key: {n: torch.cat([q[key][n] for q in parts]).cpu() for n in ROWS}  # noqa
    joints, loss = cat("joints"), cat("loss")
    gt = torch.cat([q["gt"] for q in parts]).cpu()
    summary = summarise(joints, loss, gt)
    if a.save_joints:
        np.savez_compressed(a.save_joints, gt=gt.numpy(),
                            **{n: joints[n].numpy() for n in ROWS},
                            **{f"loss_{n}": loss[n].numpy() for n in ROWS})
    images = [{f"loss_{n}": float(loss[n][i]) for n in ROWS} for i in range(gt.shape[0])]
    _meta.write_json(a.out, {"population": "test", "seed": a.seed, "num_images": a.num,
                             "weights": a.weights or "shipped", "protocol": "standard",
                             "features": "oracle" if a.oracle else "network",
                             "fit_options": options, "fit_steps": a.fit_steps, "gmm": a.gmm,
                             "kappa": pipe.nbv.orientation.resolved_kappa,
                             "summary": summary, "images": images,
                             "seconds": round(time.perf_counter() - t0, 1),
                             **_meta.run_info(dev)}, indent=1)
    for name, r in summary["rows"].items():
        print(f"{name:11s} MPJPE {r['mpjpe_mm']:6.1f}  PA {r['pa_mpjpe_mm']:6.1f}  "
              f"turn {r['rotation_median_deg']:5.1f}  loss median {r['loss_median']:.4f}")
    for k, v in summary.items():
        if k != "rows":
            print(f"{k:36s} {v}")


if __name__ == "__main__":
    main()
