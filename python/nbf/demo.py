"""``nbf demo``: the whole stack on a few synthetic people, as one picture.

For each sample the synthetic engine renders a textured person with ground truth; the shipped
template's Neural Body Volume is posed with that ground truth and drawn through
``nbf_ext.render`` into the same camera, in limb colours, with the volume's own render settings
(``NeuralBodyVolume.render``). The sheet shows image | NBV |
overlay per row, so a user sees at a glance that body, data and renderer agree.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

import nbf_ext


def pose_nbv(nbv, sample):
    """The NBV posed with a synthetic sample's ground truth (pose, betas, translation), in its
    camera frame. -> NBVOutput with batch 1."""
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)[None]  # noqa: E731
    pose = t(sample["pose"])
    return nbv(betas=t(sample["betas"]), global_orient=pose[:, :3], body_pose=pose[:, 3:], transl=t(sample["transl"]))


def _nbv_image(nbv, sample, size):
    from nbf.nbv.export import limb_colors

    out = pose_nbv(nbv, sample)
    K = np.asarray(sample["K"])
    intr = torch.tensor([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]], dtype=torch.float32)
    start = time.perf_counter()
    r = nbv.render(out, limb_colors(nbv.kernel_limb), intr, (size, size))
    ms = (time.perf_counter() - start) * 1e3
    alpha = r.weights.sum(-1, keepdim=True).clamp(max=1.0)[0].numpy()
    rgb = r.features[0].clamp(0, 1).numpy()
    return rgb, alpha, ms


def run_demo(out_dir: str, num: int = 4, seed: int = 0) -> Path:
    """Write ``out_dir/demo.png`` and return its path."""
    import cv2

    from nbf.body import load_template
    from nbf.data.synth import SynthConfig, SynthPeople
    from nbf.nbv import NeuralBodyVolume

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    bm = load_template()
    nbv = NeuralBodyVolume.from_body_model(bm, num_kernels=858)
    synth = SynthPeople(SynthConfig(num_samples=num, seed=seed), body_model=bm)
    rows, times = [], []
    with torch.no_grad():
        for i in range(num):
            sample = synth.render(i)
            image = sample["image"]  # BGR uint8
            size = image.shape[0]
            rgb, alpha, ms = _nbv_image(nbv, sample, size)
            times.append(ms)
            nbv_bgr = (np.clip(rgb + (1 - alpha) * 0.1, 0, 1)[..., ::-1] * 255).astype(np.uint8)
            overlay = (image * (1 - 0.6 * alpha) + 0.6 * alpha * nbv_bgr).astype(np.uint8)
            rows.append(np.concatenate([image, nbv_bgr, overlay], 1))
    sheet = np.concatenate(rows, 0)
    path = out / "demo.png"
    if not cv2.imwrite(str(path), sheet):
        raise OSError(f"could not write {path}")
    backend = "compiled CPU kernels" if nbf_ext.has_extension() else "pure-PyTorch reference"
    print(f"{num} synthetic people, NBV of {nbv.kernel_limb.numel()} kernels "
          f"rendered at {size}x{size} with the {backend}: median {np.median(times):.1f} ms per image")
    print(f"wrote {path}  (columns: synthetic image | Neural Body Volume | overlay)")
    return path
