"""How far the fitter gets when the features are right: a ceiling for the method on test people.

On ``--num`` held-out ``test``-population images (seed 1000, the first images ``nbf eval`` scores),
the shipped network (or ``--weights``) gives the regression init and its feature map; then the
pipeline's fitter runs twice from that same init:

* ``fit``: on the network's features (what ``nbf eval`` reports);
* ``fit_oracle``: on the features a perfect network would give, built from the data engine's
  labels: each visible body pixel the bank row of its labelled (kernel, orientation), the
  background pixels the bank's background feature, and the pixels where an occluder hides the
  body the network's own features (an occluder is what the robust likelihood must explain away).

The labels come from the test person's own surface (not the template), so the oracle keeps the
gap between the template's kernels and a person who is not the template. ``fit_oracle`` minus
``fit`` is what better features could buy; ``fit_oracle`` against ``init`` shows whether the fitter
itself improves a regression start. Settings: ``clean`` and ``random`` (the engine's random
occluder on every image). Each row also gives how far the skeleton is turned as a whole from
the truth (``nbf.eval.procrustes_rotation_deg``).

    PYTHONPATH=python:. python experiments/fit_oracle.py --num 16 --out experiments/results/fit_oracle_cpu.json
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from nbf.camera import feature_map_intrinsics, intrinsics_from_matrix
from nbf.data.progress import progress
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.eval import evaluate_joints, procrustes_rotation_deg
from nbf.eval.evaluation import fit_config
from nbf.fit.pipeline import NBFPipeline
from nbf.fit.priors import project
from nbf.model.unet import OUTPUT_STRIDE
from nbf.train.labels import batch_labels

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402

SETTINGS = {"clean": 0.0, "random": 1.0}  # occluder probability of the data engine


def oracle_features(pipe: NBFPipeline, labels, net_features: torch.Tensor) -> torch.Tensor:
    """[B, D, h, w] unit features: bank rows at the labelled visible body pixels, the background
    feature off the body, the network's features where an occluder covers the body."""
    bank = pipe.bank.features.float()  # N x O x D
    k, o = labels.kernel_map, labels.orientation_map  # B x h x w, -1 off the body
    body = k >= 0
    rows = bank[k.clamp_min(0), o.clamp_min(0)]  # B x h x w x D
    bg = pipe.bank.background_feature().float().expand_as(rows)
    own = net_features.permute(0, 2, 3, 1)
    hidden = body & labels.occluded_map
    f = torch.where(body[..., None], rows, bg)
    f = torch.where(hidden[..., None], own, f)
    return F.normalize(f, dim=-1).permute(0, 3, 1, 2).contiguous()


def metrics(pred: torch.Tensor, gt3d: torch.Tensor, gt2d: torch.Tensor, K: torch.Tensor) -> dict:
    m = evaluate_joints(pred.double(), gt3d.double(), pred_2d=project(pred, K).double(),
                        target_2d=gt2d[..., :2].double())
    turn = procrustes_rotation_deg(pred, gt3d)
    return {"mpjpe_mm": m.mpjpe, "pa_mpjpe_mm": m.pa_mpjpe, "pckh": m.pckh, "n": m.num_samples,
            "rotation_median_deg": float(turn.median()),
            "rotation_over_90_share": float((turn > 90).double().mean())}


def run(pipe: NBFPipeline, num: int, seed: int, device, batch: int, workers: int,
        settings=tuple(SETTINGS)) -> dict:
    out = {}
    base = SynthConfig(num_samples=num, seed=seed, population="test")
    for setting in settings:
        prob = SETTINGS[setting]
        data = SynthPeople(replace(base, occluder_prob=prob))
        loader = DataLoader(data, batch_size=batch, num_workers=workers)
        preds = {"init": [], "fit": [], "fit_oracle": []}
        gt3d, gt2d, Ks, occ = [], [], [], []
        for b in progress(loader, total=(num + batch - 1) // batch, desc=setting):
            b = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in b.items()}
            images = b["image"].float()
            K = intrinsics_from_matrix(b["K"].float())
            res = pipe(images, K)
            lab = batch_labels(pipe.nbv, b, res.features.shape[-2:], OUTPUT_STRIDE)
            feats = oracle_features(pipe, lab, res.features)
            r = res.init
            Kf = feature_map_intrinsics(K, stride=OUTPUT_STRIDE)
            fo = pipe.fitter.fit(feats, Kf, r.global_orient, r.body_pose, r.betas, r.transl)
            preds["init"].append(r.joints_lsp)
            preds["fit"].append(res.fit.joints_lsp)
            preds["fit_oracle"].append(fo.joints_lsp)
            gt3d.append(b["keypoints3d"][..., :3].float())
            gt2d.append(b["keypoints2d"].float())
            Ks.append(K)
            occ.append((b["occlusion_mask"] > 0).float().mean((1, 2)))
        g3, g2, KK = torch.cat(gt3d), torch.cat(gt2d), torch.cat(Ks)
        out[setting] = {m: metrics(torch.cat(p), g3, g2, KK) for m, p in preds.items()}
        out[setting]["occluded_fraction"] = float(torch.cat(occ).mean())
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="export_pretrained file (default: shipped)")
    p.add_argument("--num", type=int, default=16)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--settings", nargs="+", choices=tuple(SETTINGS), default=list(SETTINGS))
    p.add_argument("--fit-steps", default=None, metavar="A,B",
                   help="the two stages' step counts (default: the release's 40,80)")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    dev = torch.device(a.device)
    pipe = NBFPipeline.from_pretrained(a.weights, device=dev, config=fit_config(a.fit_steps))
    t0 = time.perf_counter()
    res = run(pipe, a.num, a.seed, dev, a.batch, a.workers, tuple(a.settings))
    report = {"population": "test", "seed": a.seed, "num_images": a.num,
              "fit_steps": a.fit_steps,
              "weights": a.weights or "shipped", "protocol": "standard", "settings": res,
              "seconds": round(time.perf_counter() - t0, 1), **_meta.run_info(dev)}
    _meta.write_json(a.out, report, indent=1)
    for s, r in res.items():
        print(s, " | ".join(f"{m} {v['mpjpe_mm']:.1f}/{v['pa_mpjpe_mm']:.1f}/{v['pckh']:.1f}"
                            for m, v in r.items() if isinstance(v, dict)))


if __name__ == "__main__":
    main()
