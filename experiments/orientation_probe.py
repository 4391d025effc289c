"""Does a from-scratch run learn the body's global orientation? A small-crop CPU probe.

Trains the shipped network's architecture and losses (``nbf_net_train.toml``) on the streaming
``train`` population at a small crop, constant learning rate after a short warm-up, and every
``--every`` steps scores 32 held-out ``test``-population images (seed 1000, no occluders): the
median angle by which the regression's skeleton is turned from the truth
(``nbf.eval.procrustes_rotation_deg``), the share turned by more than 90°, and the spread
(standard deviation, degrees) of the predicted horizontal facing direction, which is near 0
while the head predicts one direction for every image. ``--pose-weight`` overrides the
rotation term's weight (the release's 60).

    PYTHONPATH=python:. python experiments/orientation_probe.py --crop 128 --batch 16 --steps 600 \\
        --out experiments/results/orientation_probe_cpu.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import torch

from nbf.body.rotations import rot6d_to_matrix
from nbf.data import AugmentConfig, PipelineConfig, SynthConfig, SynthPeople
from nbf.eval import facing_spread_deg, procrustes_rotation_deg
from nbf.model.net import PRETRAINED_PATH
from nbf.train import Trainer
from nbf.train.config import load_config
from nbf.train.data import collate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402

CONFIG = PRETRAINED_PATH.parent / "nbf_net_train.toml"


def score(tr: Trainer, batch) -> dict:
    tr.model.eval()
    with torch.no_grad():
        out = tr.model(batch["image"])
        rot = rot6d_to_matrix(out.pose6d)
        joints = tr.nbv(betas=out.betas, global_orient=rot[:, 0], body_pose=rot[:, 1:]).joints
        turn = procrustes_rotation_deg(joints, batch["smpl_joints3d"][..., :3].float())
    tr.model.train()
    return {"turn_median_deg": float(turn.median()),
            "turn_over_90_share": float((turn > 90).double().mean()),
            "facing_spread_deg": facing_spread_deg(rot[:, 0])}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--crop", type=int, default=128)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--every", type=int, default=100)
    p.add_argument("--pose-weight", type=float, default=None)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    torch.manual_seed(0)
    cfg = load_config(CONFIG)
    loss = cfg.loss if a.pose_weight is None else dataclasses.replace(cfg.loss, pose=a.pose_weight)
    cfg = dataclasses.replace(
        cfg, batch_size=a.batch, steps=a.steps, amp=False, device="cpu", loss=loss,
        log_every=a.every, checkpoint_every=10 * a.steps,
        data=dataclasses.replace(cfg.data, crop_size=a.crop, workers=a.workers),
        optim=dataclasses.replace(cfg.optim, warmup_steps=50, schedule="constant"))
    test = SynthPeople(SynthConfig(num_samples=32, seed=1000, crop_size=a.crop, occluder_prob=0.0,
                                   population="test",
                                   pipeline=PipelineConfig(crop_size=a.crop,
                                                           augment=AugmentConfig())))
    batch = collate([test[i] for i in range(len(test))])
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        tr = Trainer(cfg, d, show_progress=False)
        rows.append(dict(step=0, **score(tr, batch)))
        for s in range(a.every, a.steps + 1, a.every):
            tr.run(stop_at=s)
            logged = tr.history[-1] if tr.history else {}
            rows.append(dict(step=tr.step, train_turn_deg=logged.get("turn_deg"),
                             seconds=round(time.perf_counter() - t0, 1), **score(tr, batch)))
            r = rows[-1]
            print(f"step {r['step']:5d}  test turn median {r['turn_median_deg']:6.1f}°  "
                  f">90° {r['turn_over_90_share']:4.0%}  facing spread "
                  f"{r['facing_spread_deg']:6.1f}°  train turn {r['train_turn_deg'] or 0:6.1f}°",
                  flush=True)
        tr.close()
    report = {"crop": a.crop, "batch": a.batch, "steps": a.steps,
              "pose_weight": cfg.loss.pose, "lr": cfg.optim.lr, "test_images": len(test),
              "rows": rows, **_meta.run_info(torch.device("cpu"))}
    _meta.write_json(a.out, report, indent=1)


if __name__ == "__main__":
    main()
