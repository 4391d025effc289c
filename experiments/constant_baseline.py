"""What a method must beat: one constant skeleton, whatever the image.

The prediction for every test image is the mean of the training draws' root-relative LSP-14
joints (camera frame; mid-hip root) and, for PCKh, the mean of their 2D keypoints in the
crop. Per coordinate this is the constant with the least squared error on the training
distribution, so an image-based estimate that does not beat it has learnt nothing of the
pose from the image. The mean is taken over ``--train-num`` draws of the ``train``
population (``--train-seed``; a seed no evaluation uses) and scored on ``--num`` draws of
the ``test`` population (``--seed``) with the standard protocol, as ``nbf eval`` and
experiments/eval_checkpoint.py score theirs. Also written: the error of the medoid, the training
skeleton closest on average to the others (a real pose rather than a blurred one), and of an
oracle that knows each test image's true global orientation and nothing else: the mean
training skeleton in the body's own frame, turned by that orientation. The gap between the
mean and the oracle is what reading the orientation alone can gain.

    PYTHONPATH=python:. python experiments/constant_baseline.py --out F.json \
        [--num 128] [--seed 7000] [--train-num 1024] [--train-seed 500]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from nbf.body.rotations import axis_angle_to_matrix
from nbf.data.synth import SynthConfig, SynthPeople
from nbf.eval import evaluate_joints
from nbf.baseline import BASELINE_DRAWS, BASELINE_SEED, training_means
from nbf.metrics import mid_hip

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # the bench helpers
import _meta  # noqa: E402


def joints(population: str, num: int, seed: int):
    """Root-relative 3D joints [n, 14, 3] (m), the raw 3D joints, their 2D projections
    [n, 14, 2] (crop px) and the global orientations [n, 3, 3] of ``num`` draws (the engine's
    skeletons, no images rendered)."""
    data = SynthPeople(SynthConfig(num_samples=num, seed=seed, population=population))
    j3, orient = zip(*(data.skeleton(i) for i in range(num)))
    j3 = torch.from_numpy(np.stack(j3)).double()
    uv = j3 @ torch.from_numpy(data.camera_matrix()).double().T
    rot = axis_angle_to_matrix(torch.from_numpy(np.stack(orient)).double())
    return j3 - mid_hip(j3)[:, None], j3, uv[..., :2] / uv[..., 2:], rot


def score(pred3d: torch.Tensor, pred2d: torch.Tensor, gt3d: torch.Tensor,
          gt2d: torch.Tensor) -> dict:
    """Metrics of predictions [1 or n, 14, 3] and [1 or n, 14, 2] against the test draws."""
    n = gt3d.shape[0]
    m = evaluate_joints(pred3d.expand(n, -1, -1), gt3d, pred_2d=pred2d.expand(n, -1, -1),
                        target_2d=gt2d)
    # per image, in the order of the draw: for paired comparisons with nbf eval's samples.npz
    return {"mpjpe_mm": m.mpjpe, "pa_mpjpe_mm": m.pa_mpjpe, "pckh": m.pckh, "n": n,
            "per_sample_mpjpe_mm": [round(float(v), 2) for v in m.per_sample_mpjpe],
            "per_sample_pa_mpjpe_mm": [round(float(v), 2) for v in m.per_sample_pa_mpjpe]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num", type=int, default=128)
    p.add_argument("--seed", type=int, default=7000)
    # the draws nbf eval --baseline averages
    p.add_argument("--train-num", type=int, default=BASELINE_DRAWS)
    p.add_argument("--train-seed", type=int, default=BASELINE_SEED)
    p.add_argument("--out", required=True)
    a = p.parse_args()
    if a.train_seed == a.seed:
        raise SystemExit("--train-seed must differ from --seed: the mean would see the test draws")
    t0 = time.perf_counter()
    tr_rel, _, tr2d, _ = joints("train", a.train_num, a.train_seed)
    _, gt3d, gt2d, gt_rot = joints("test", a.num, a.seed)
    # nbf eval --baseline's means: the camera-frame skeleton and the body-frame pose
    cam_mean, body_mean = (torch.from_numpy(m) for m in
                           training_means(a.train_num, a.train_seed, "train"))
    mean3d = cam_mean - mid_hip(cam_mean[None])[:, None]
    mean2d = tr2d.mean(0, keepdim=True)
    # medoid: the training skeleton with the least mean joint error to all the others
    d = (tr_rel[:, None] - tr_rel[None]).norm(dim=-1).mean(-1)
    k = int(d.mean(1).argmin())
    # the mean pose turned by each test body's orientation (row vectors: x_cam = x_body Rᵀ)
    oracle = body_mean[None] @ gt_rot.transpose(1, 2)
    res = {"mean": score(mean3d, mean2d, gt3d, gt2d),
           "medoid": dict(score(tr_rel[k:k + 1], tr2d[k:k + 1], gt3d, gt2d),
                          train_index=k),
           # 3D only: its 2D keypoints are the mean's, so its PCKh is the mean's
           "oracle_orientation": score(oracle, mean2d, gt3d, gt2d),
           "test": {"population": "test", "seed": a.seed, "num_images": a.num},
           "train": {"population": "train", "seed": a.train_seed, "num_images": a.train_num},
           "protocol": "standard", "occluders": "none",
           "seconds": round(time.perf_counter() - t0, 1), "device": _meta.cpu_model(),
           "torch": torch.__version__, "commit": _meta.git_commit()}
    _meta.write_json(a.out, res, indent=1)
    for name in ("mean", "medoid", "oracle_orientation"):
        r = res[name]
        print(f"{name:6s} MPJPE {r['mpjpe_mm']:.1f}  PA-MPJPE {r['pa_mpjpe_mm']:.1f} mm  "
              f"PCKh {r['pckh']:.1f} %  ({r['n']} test images)")


if __name__ == "__main__":
    main()
