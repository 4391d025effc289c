"""Kernel identification: how well features name the kernel seen at each pixel.

On every visible feature pixel (on the body, not occluded), the feature is compared with all
N·O bank rows; the best row's (kernel, orientation) is the prediction. Reported:

* ``top1``: share of pixels whose best row is exactly their own (kernel, orientation);
* ``top1_kernel``: share whose best row is their own kernel, any orientation;
* ``ring1``: share whose best row's kernel is their own kernel or one of its 1-ring
  neighbours (any orientation) — the tolerance of a fitter that moves kernels by a cell.
"""

from __future__ import annotations

from typing import Dict

import torch

from .bank import label_ids

CHUNK = 8192  # pixels per similarity block: bounds the [P, N·O] matrix in memory


@torch.no_grad()
def kernel_identification(features: torch.Tensor, kernel_map: torch.Tensor,
                          orientation_map: torch.Tensor, occluded_map: torch.Tensor,
                          bank_features: torch.Tensor, adjacency: torch.Tensor
                          ) -> Dict[str, float]:
    """features [B, D, h, w] (unit); kernel_map / orientation_map [B, h, w] int64 (−1
    background); occluded_map [B, h, w] bool; bank_features [N, O, D]; adjacency [N, N] bool
    (1-ring, ``NeuralBodyVolume.adjacency_matrix``) → {"top1", "top1_kernel", "ring1",
    "pixels"} (shares in [0, 1]; NaN when there is no visible pixel)."""
    N, O, D = bank_features.shape
    ids = label_ids(kernel_map, orientation_map, occluded_map, O)
    sel = ids >= 0
    f = features.float().permute(0, 2, 3, 1)[sel]  # P x D
    target = ids[sel]
    rows = bank_features.reshape(N * O, D).float().to(f.device)
    near = adjacency.to(f.device) | torch.eye(N, dtype=torch.bool, device=f.device)
    hits = torch.zeros(3, dtype=torch.float64)
    for s in range(0, f.shape[0], CHUNK):
        best = (f[s:s + CHUNK] @ rows.T).argmax(1)
        t = target[s:s + CHUNK]
        hits[0] += (best == t).sum().item()
        hits[1] += (best // O == t // O).sum().item()
        hits[2] += near[t // O, best // O].sum().item()
    n = int(f.shape[0])
    share = (hits / n).tolist() if n else [float("nan")] * 3
    return {"top1": share[0], "top1_kernel": share[1], "ring1": share[2], "pixels": n}
