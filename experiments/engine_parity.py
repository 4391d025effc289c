"""The GPU data engine against the CPU engine on one draw: per-label agreement (JSON) and a
side-by-side picture of 8 samples (CPU engine | GPU engine | difference ×8).

    PYTHONPATH=python python experiments/engine_parity.py --device cuda \
        --out experiments/results/engine_parity_cuda.json --picture docs/images/engine_parity.jpg
"""

from __future__ import annotations

import argparse
import json
import subprocess

import cv2
import numpy as np
import torch

from nbf.data import AugmentConfig, PipelineConfig, SynthConfig, SynthPeople
from nbf.data.synth_gpu import SynthPeopleGPU
from nbf.train.data import collate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--num", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--population", default="train")
    p.add_argument("--out", required=True)
    p.add_argument("--picture", default=None)
    args = p.parse_args()
    cfg = SynthConfig(num_samples=10**6, seed=args.seed, population=args.population,
                      occluder_prob=0.25,
                      pipeline=PipelineConfig(augment=AugmentConfig(), normalize=False))
    cpu, gpu = SynthPeople(cfg), SynthPeopleGPU(cfg, args.device)
    idx = list(range(args.num))
    ref = collate([cpu[i] for i in idx])
    out = {k: v.cpu() for k, v in gpu.paint(gpu.plan(idx)).items()}
    stats = {}
    for k in ("surface_map", "part_map", "silhouette", "occlusion_mask"):
        stats[f"{k}_equal_share"] = float((out[k] == ref[k]).float().mean())
    for k in ("keypoints2d", "smpl_joints2d"):
        stats[f"{k}_max_px"] = float((out[k][..., :2] - ref[k][..., :2]).abs().max())
        stats[f"{k}_visibility_equal_share"] = float((out[k][..., 2] == ref[k][..., 2])
                                                     .float().mean())
    for k in ("keypoints3d", "smpl_joints3d", "transl"):
        stats[f"{k}_max_m"] = float((out[k] - ref[k]).abs().max())
    for k in ("pose", "K", "betas"):
        stats[f"{k}_bitwise"] = bool(torch.equal(out[k], ref[k]))
    d = (out["image"].long() - ref["image"].long()).abs()
    stats.update(image_equal_share=float((d == 0).float().mean()),
                 image_within_1_share=float((d <= 1).float().mean()),
                 image_mean_abs=float(d.float().mean()))
    meta = dict(device=torch.cuda.get_device_name() if args.device == "cuda" else "cpu",
                torch=torch.__version__, opencv=cv2.__version__, samples=args.num,
                seed=args.seed, population=args.population,
                git_commit=subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True,
                                          text=True).stdout.strip())
    with open(args.out, "w") as f:
        json.dump({**meta, **stats}, f, indent=1)
    print(json.dumps(stats, indent=1))
    if args.picture:
        rows = []
        for i in range(min(8, args.num)):
            a, b = ref["image"][i].numpy(), out["image"][i].numpy()
            diff = np.clip(np.abs(a.astype(int) - b.astype(int)) * 8, 0, 255).astype(np.uint8)
            rows.append(np.concatenate([a, b, diff], 1))
        grid = np.concatenate([np.concatenate(rows[:4], 0), np.concatenate(rows[4:8], 0)], 1)
        grid = cv2.resize(grid, (grid.shape[1] // 2, grid.shape[0] // 2),
                          interpolation=cv2.INTER_AREA)
        cv2.imwrite(args.picture, grid, [cv2.IMWRITE_JPEG_QUALITY, 85])


if __name__ == "__main__":
    main()
