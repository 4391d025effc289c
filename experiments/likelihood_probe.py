"""What the fitter's likelihood rewards on a network's features: scores, silhouettes and yaw.

On ``--num`` clean ``test``-population images (seed 1000, the first images ``nbf eval``
scores) the pipeline regresses and fits as ``nbf eval`` does; then, per image:

* the scores the likelihood is made of, on the labelled body pixels (visible, from the test
  person's own surface) and off the body: the background score ⟨b, f⟩, the cosine with the
  labelled (kernel, orientation) bank row, and the best cosine over all bank rows; the
  body-like region, where the best row beats the background (its pixels and IoU with the body);
  the same against another background model, the best match over the whole background queue;
  where the off-body pixels lie: the background score and the body-like share within
  ``HALO_PX`` feature pixels of the person's silhouette (the halo a stride-4 network's receptive
  field smears the body into) and beyond it;
* the soft silhouette (> 0.5) of the regression init and of the fit against the labelled body:
  pixels and IoU; on the pixels the fit covers off the body, the rendered object score against
  the background score (what covering background pays or costs);
* the total loss at the init, at the fit, and at the init turned about the camera's vertical
  axis through the root joint by ±45°, ±90° and 180° (pose and translation kept): how much the
  likelihood says about the body's yaw.

    PYTHONPATH=python:. python experiments/likelihood_probe.py --num 16 --out experiments/results/likelihood_probe_cpu.json
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from nbf.body.rotations import axis_angle_to_matrix, matrix_to_rot6d
from nbf.camera import feature_map_intrinsics, intrinsics_from_matrix
from nbf.data.progress import progress
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.eval import procrustes_rotation_deg
from nbf.fit.likelihood import background_score
from nbf.fit.pipeline import NBFPipeline
from nbf.model.unet import OUTPUT_STRIDE
from nbf.train.labels import batch_labels
from nbf.train.losses import halo_map

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402

TURNS_DEG = (-90, -45, 45, 90, 180)
HALO_PX = 2  # feature pixels (8 image pixels at stride 4) around the silhouette


def mean_or_none(values: torch.Tensor, mask: torch.Tensor) -> float | None:
    """Mean of ``values`` (bool counts as 0/1) where ``mask``; None where it is empty."""
    return float(values[mask].float().mean()) if mask.any() else None


def yaw(deg: float, like: torch.Tensor) -> torch.Tensor:
    """Rotation by ``deg`` about the camera's y axis [3, 3]. Left-multiplied onto the global
    orientation it turns the body about its root joint, which the translation keeps in place
    (the body model rotates about the rest root)."""
    aa = torch.tensor([0.0, math.radians(deg), 0.0], dtype=like.dtype, device=like.device)
    return axis_angle_to_matrix(aa)


def probe_batch(pipe: NBFPipeline, b: dict) -> list[dict]:
    fit = pipe.fitter
    K = intrinsics_from_matrix(b["K"].float())
    res = pipe(b["image"].float(), K)  # the fit needs autograd: no torch.no_grad() here
    lab = batch_labels(pipe.nbv, b, res.features.shape[-2:], OUTPUT_STRIDE)
    Kf = feature_map_intrinsics(K, stride=OUTPUT_STRIDE)
    obs = res.features.permute(0, 2, 3, 1).float()
    s_bg = background_score(fit.background, obs)
    body = (lab.kernel_map >= 0) & ~lab.occluded_map
    off = lab.kernel_map < 0
    # off-body pixels near the person (kernel_map covers its occluded parts too) and far from it
    halo = halo_map(lab.kernel_map, HALO_PX)
    far = off & ~halo
    bank = fit.bank  # N x O x D
    s_lab = (obs * bank[lab.kernel_map.clamp_min(0), lab.orientation_map.clamp_min(0)]).sum(-1)
    s_max = torch.einsum("bhwd,nod->bhwno", obs, bank).flatten(-2).amax(-1)
    body_like = s_max > s_bg
    # the alternative background model: the best match over the whole background queue
    queue = torch.nn.functional.normalize(pipe.bank.background.float(), dim=-1)
    s_q = (obs @ queue.T).amax(-1)

    @torch.no_grad()
    def score(go, bp, tr, be):
        loss, lk, _ = fit.objective(matrix_to_rot6d(go), matrix_to_rot6d(bp), tr, be, obs, s_bg,
                                    Kf)
        return loss, lk.s_obj, lk.mask > 0.5

    r, f = res.init, res.fit
    gt3 = b["keypoints3d"][..., :3].float()
    turn_init = procrustes_rotation_deg(r.joints_lsp, gt3)
    turn_fit = procrustes_rotation_deg(f.joints_lsp, gt3)
    loss_i, _, m_i = score(r.global_orient, r.body_pose, r.transl, r.betas)
    loss_f, s_obj_f, m_f = score(f.global_orient, f.body_pose, f.transl, f.betas)
    turned = {d: score(yaw(d, r.global_orient) @ r.global_orient, r.body_pose, r.transl,
                       r.betas)[0] for d in TURNS_DEG}
    rows = []
    for i in range(obs.shape[0]):
        bi, oi = body[i], off[i]
        iou = lambda m: float((m & bi).sum() / (m | bi).sum().clamp_min(1))  # noqa: E731
        cover = m_f[i] & oi  # background the fitted body covers
        hi, fi = halo[i], far[i]
        rows.append({
            "bg_score_body": float(s_bg[i][bi].mean()), "bg_score_off": float(s_bg[i][oi].mean()),
            "label_score_body": float(s_lab[i][bi].mean()),
            "best_row_score_body": float(s_max[i][bi].mean()),
            "best_row_score_off": float(s_max[i][oi].mean()),
            "label_beats_bg_body": float((s_lab[i][bi] > s_bg[i][bi]).float().mean()),
            "best_row_beats_bg_off": float((s_max[i][oi] > s_bg[i][oi]).float().mean()),
            # where the features look more like some kernel than like the background
            "body_like_px": int(body_like[i].sum()), "body_like_iou": iou(body_like[i]),
            "bg_score_halo": mean_or_none(s_bg[i], hi), "bg_score_far": mean_or_none(s_bg[i], fi),
            "best_row_beats_bg_halo": mean_or_none(body_like[i], hi),
            "best_row_beats_bg_far": mean_or_none(body_like[i], fi),
            "body_like_far_px": int((body_like[i] & fi).sum()),
            "fit_covered_halo_share": mean_or_none(hi, cover),
            "queue_max_score_body": float(s_q[i][bi].mean()),
            "label_beats_queue_max_body": float((s_lab[i][bi] > s_q[i][bi]).float().mean()),
            "queue_max_beats_best_row_off": float((s_q[i][oi] > s_max[i][oi]).float().mean()),
            "body_px": int(bi.sum()), "init_px": int(m_i[i].sum()), "fit_px": int(m_f[i].sum()),
            "iou_init": iou(m_i[i]), "iou_fit": iou(m_f[i]),
            "fit_covered_off_px": int(cover.sum()),
            "fit_covered_obj_score": mean_or_none(s_obj_f[i], cover),
            "fit_covered_bg_score": mean_or_none(s_bg[i], cover),
            "loss_init": float(loss_i[i]), "loss_fit": float(loss_f[i]),
            **{f"loss_init_turned_{d}": float(v[i]) for d, v in turned.items()},
            "turn_init_deg": float(turn_init[i]), "turn_fit_deg": float(turn_fit[i]),
        })
    return rows


def summarise(rows: list[dict]) -> dict:
    out = {}
    for k in rows[0]:
        v = [r[k] for r in rows if r[k] is not None]
        out[k] = {"mean": statistics.mean(v), "median": statistics.median(v)}
    for d in TURNS_DEG:
        diff = [r[f"loss_init_turned_{d}"] - r["loss_init"] for r in rows]
        out[f"turned_{d}_beats_init"] = sum(x < 0 for x in diff)
        out[f"turned_{d}_loss_minus_init_median"] = statistics.median(diff)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="export_pretrained file (default: shipped)")
    p.add_argument("--num", type=int, default=16)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--out", required=True)
    a = p.parse_args()
    dev = torch.device(a.device)
    pipe = NBFPipeline.from_pretrained(a.weights, device=dev)
    data = SynthPeople(SynthConfig(num_samples=a.num, seed=a.seed, population="test",
                                   occluder_prob=0.0))
    t0 = time.perf_counter()
    rows = []
    for b in progress(DataLoader(data, batch_size=a.batch), total=-(-a.num // a.batch),
                      desc="probe"):
        rows += probe_batch(pipe, {k: v.to(dev) if isinstance(v, torch.Tensor) else v
                                   for k, v in b.items()})
    summary = summarise(rows)
    _meta.write_json(a.out, {"population": "test", "seed": a.seed, "num_images": a.num,
                             "weights": a.weights or "shipped", "summary": summary,
                             "images": rows, "seconds": round(time.perf_counter() - t0, 1),
                             **_meta.run_info(dev)}, indent=1)
    for k, v in summary.items():
        print(f"{k:36s} {v}" if not isinstance(v, dict)
              else f"{k:36s} mean {v['mean']:9.4f}  median {v['median']:9.4f}")


if __name__ == "__main__":
    main()
