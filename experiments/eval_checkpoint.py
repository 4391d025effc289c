"""A trained network on held-out people: kernel identification and regression error.

On ``--num`` images of the synthetic ``test`` population (people, textures and seed disjoint
from training; no augmentation, no occluders): the features' kernel identification against
the bank (top-1 over the N·O rows, own kernel in any bin, within the 1-ring; on visible
pixels, labels from the engine's z-buffer) and the regression head's MPJPE / PA-MPJPE /
PCKh (standard protocol, LSP-14; the prediction is the template posed with the predicted
pose and β, the truth the test body's own skeleton).

    PYTHONPATH=python:. python experiments/eval_checkpoint.py --weights FILE --out F.json \
        [--num 256] [--seed 1000] [--device cuda] [--crop 320]

``--crop`` evaluates at another crop size than the shipped 320 px (a network trained at a
smaller crop, such as the first stage of experiments/results/nbf_net_cur).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from nbf.body import load_template
from nbf.body.rotations import rot6d_to_matrix
from nbf.data.pipeline import REFERENCE_CROP, PipelineConfig
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.eval import evaluate_joints, facing_spread_deg, procrustes_rotation_deg
from nbf.model import kernel_identification, load_pretrained
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.labels import feature_labels

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402


@torch.no_grad()
def evaluate(weights: str, num: int, seed: int, device: torch.device, batch: int = 32,
             workers: int = 4, crop: int = REFERENCE_CROP) -> dict:
    net, bank = load_pretrained(weights, map_location=device)
    net, bank = net.to(device), bank.to(device)
    blob = torch.load(weights, map_location="cpu", weights_only=True)
    nbv = NeuralBodyVolume.from_settings(load_template(), blob["nbv"]).to(device)
    body = load_template().to(device)
    adjacency = nbv.adjacency_matrix()
    data = SynthPeople(SynthConfig(num_samples=num, seed=seed, population="test",
                                   occluder_prob=0.0, crop_size=crop,
                                   pipeline=PipelineConfig(crop_size=crop)))
    loader = DataLoader(data, batch_size=batch, num_workers=workers)
    feats_hits, preds, truths, roots = [], [], [], []
    for b in loader:
        b = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in b.items()}
        out = net(b["image"].float())
        lab = feature_labels(nbv, b["surface_map"], b["occlusion_mask"],
                             b["smpl_joints3d"][..., :3].float())
        ident = kernel_identification(out.features, lab.kernel_map, lab.orientation_map,
                                      lab.occluded_map, bank.features, adjacency)
        feats_hits.append(ident)
        R = rot6d_to_matrix(out.pose6d.float())
        posed = body(betas=out.betas.float(), global_orient=R[:, :1], body_pose=R[:, 1:])
        preds.append(posed.joints_lsp)
        roots.append(R[:, 0])
        truths.append(b["keypoints3d"][..., :3].float())
    pixels = sum(h["pixels"] for h in feats_hits)
    ident = {k: sum(h[k] * h["pixels"] for h in feats_hits) / max(pixels, 1)
             for k in ("top1", "top1_kernel", "ring1")}
    m = evaluate_joints(torch.cat(preds), torch.cat(truths))
    # how far the skeleton is turned as a whole: the error PA-MPJPE forgives
    turn = procrustes_rotation_deg(torch.cat(preds), torch.cat(truths))
    return {"kernel_identification": dict(ident, pixels=pixels),
            "regression": {"mpjpe_mm": m.mpjpe, "pa_mpjpe_mm": m.pa_mpjpe, "pckh3d": m.pckh,
                           "n": m.num_samples,
                           "rotation_median_deg": float(turn.median()),
                           "rotation_over_90_share": float((turn > 90).double().mean()),
                           "facing_spread_deg": facing_spread_deg(torch.cat(roots))},
            "checkpoint_step": int(blob.get("step", -1)),
            "nbv": blob["nbv"], "bank_rows": int(bank.num_rows)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True, help="file written by export_pretrained")
    p.add_argument("--num", type=int, default=256)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--crop", type=int, default=REFERENCE_CROP, help="crop size, px")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    dev = torch.device(a.device)
    t0 = time.perf_counter()
    res = evaluate(a.weights, a.num, a.seed, dev, workers=a.workers, crop=a.crop)
    res.update(population="test", seed=a.seed, num_images=a.num, occluders="none", crop=a.crop,
               protocol="standard", seconds=round(time.perf_counter() - t0, 1),
               device=_meta.device_name(dev) if dev.type == "cuda" else _meta.cpu_model(),
               torch=torch.__version__, commit=_meta.git_commit())
    _meta.write_json(a.out, res, indent=1)
    ki, rg = res["kernel_identification"], res["regression"]
    print(f"kernel id top1 {ki['top1']:.3f}  own kernel {ki['top1_kernel']:.3f}  "
          f"1-ring {ki['ring1']:.3f}  ({ki['pixels']} px) | regression MPJPE "
          f"{rg['mpjpe_mm']:.1f} PA-MPJPE {rg['pa_mpjpe_mm']:.1f} mm, turned by a median "
          f"{rg['rotation_median_deg']:.0f}° on {rg['n']} images")


if __name__ == "__main__":
    main()
