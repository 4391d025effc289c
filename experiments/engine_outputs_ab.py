"""Did a change to the GPU engine keep its outputs? Plans and painted batches of one tree on CPU
tensors (eager), saved, then compared bitwise with another tree's.

    PYTHONPATH=OLD/python:OLD python experiments/engine_outputs_ab.py dump /tmp/old.pt
    PYTHONPATH=python:. python experiments/engine_outputs_ab.py dump /tmp/new.pt
    python experiments/engine_outputs_ab.py compare /tmp/old.pt /tmp/new.pt

Two configurations (occluders and occlusion squares often, uint8 images; the trainer's
occluder rate, normalized images), batches of 6 and 12 at 96 px in two epochs, the plans of
2,048 samples at 320 px, and of 512 of the test population (its own cloth patterns) with
another seed, in epoch 3 and in one past 2**32 (entropy of two words). About a minute on two
cores.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from nbf.data.occlusion import OcclusionConfig
from nbf.data.pipeline import AugmentConfig, PipelineConfig
from nbf.data.synth import SynthConfig
from nbf.data.synth_gpu import SynthPeopleGPU


def dump(path: str) -> None:
    torch.set_num_threads(1)
    out = {}
    for tag, occ, patch, norm in (("a", 0.6, 0.5, False), ("b", 0.25, 0.0, True)):
        S = 96
        cfg = SynthConfig(num_samples=10**6, seed=5, crop_size=S, occluder_prob=occ,
                          population="train", pipeline=PipelineConfig(
                              crop_size=S, augment=AugmentConfig(), normalize=norm,
                              occlusion=OcclusionConfig(prob=patch, size_range=(10, 40))))
        eng = SynthPeopleGPU(cfg, "cpu")
        for j, idx in enumerate(([0, 5, 9, 17, 33, 41], list(range(100, 112)))):
            plan = eng.plan(idx, epoch=j)
            out.update({f"plan/{tag}{j}/{k}": torch.as_tensor(np.asarray(v)).clone()
                        for k, v in plan.items()})
            out.update({f"paint/{tag}{j}/{k}": v.clone() for k, v in eng.paint(plan).items()})
        big = SynthPeopleGPU(SynthConfig(num_samples=10**7, seed=11, population="train",
                                         occluder_prob=occ, pipeline=PipelineConfig(
                                             augment=AugmentConfig(),
                                             occlusion=OcclusionConfig(prob=patch))), "cpu")
        for j in range(4):
            plan = big.plan(range(1000 + 256 * j, 1000 + 256 * (j + 1)), epoch=j)
            out.update({f"plan320/{tag}{j}/{k}": torch.as_tensor(np.asarray(v)).clone()
                        for k, v in plan.items()})
    test = SynthPeopleGPU(SynthConfig(num_samples=10**6, seed=21, population="test",
                                      occluder_prob=0.5, pipeline=PipelineConfig(
                                          augment=AugmentConfig(),
                                          occlusion=OcclusionConfig(prob=0.3))), "cpu")
    for j, epoch in enumerate((3, 2**32 + 1)):
        plan = test.plan(range(70_000 + 256 * j, 70_000 + 256 * (j + 1)), epoch=epoch)
        out.update({f"plan_test/{j}/{k}": torch.as_tensor(np.asarray(v)).clone()
                    for k, v in plan.items()})
    torch.save(out, path)
    print(f"{len(out)} tensors -> {path}")


def compare(a_path: str, b_path: str) -> int:
    a, b = torch.load(a_path), torch.load(b_path)
    if a.keys() != b.keys():
        print("different keys:", sorted(set(a) ^ set(b)))
        return 1
    bad = [k for k in a if a[k].dtype != b[k].dtype or a[k].shape != b[k].shape
           or not torch.equal(a[k], b[k])]
    print(f"{len(a)} tensors: " + ("bitwise equal" if not bad else f"{len(bad)} differ: {bad}"))
    return 1 if bad else 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("dump").add_argument("out")
    c = sub.add_parser("compare")
    c.add_argument("a")
    c.add_argument("b")
    args = ap.parse_args()
    if args.cmd == "dump":
        dump(args.out)
        return 0
    return compare(args.a, args.b)


if __name__ == "__main__":
    sys.exit(main())
