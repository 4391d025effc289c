"""Per-feature-pixel training labels of a batch: kernel, orientation bin, occlusion.

Sources, in order:

1. the batch carries them already (``kernel_map``, ``orientation_map``, ``occluded_map`` at
   feature resolution): used as they are;
2. the batch carries ``surface_map`` (the template vertex seen at each pixel, occluders
   ignored) and ``nbf.nbv.labels.feature_labels`` exists: the ground-truth labels;
3. otherwise (interim, until the surface labels exist): the ground-truth-posed NBV is
   rendered at feature resolution and each pixel takes the kernel of its largest compositing
   weight where the render's alpha exceeds ``INTERIM_ALPHA``; occlusion from the batch's
   ``occlusion_mask``. A warning says so once.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Dict

import torch

import nbf_ext

from ..nbv import NeuralBodyVolume

INTERIM_ALPHA = 0.5
_WARNED = False


@dataclass(frozen=True)
class PixelLabels:
    """kernel_map, orientation_map [B, h, w] int64 (−1 background); occluded_map [B, h, w]
    bool (on the body but hidden by an occluder)."""

    kernel_map: torch.Tensor
    orientation_map: torch.Tensor
    occluded_map: torch.Tensor


def feature_intrinsics(K: torch.Tensor, stride: int) -> torch.Tensor:
    """Crop cameras K [B, 3, 3] → feature-map intrinsics [B, 4] (fx, fy, cx, cy): pixel
    centres at integers on both grids, so c' = (c + 0.5) / stride − 0.5 and f' = f / stride."""
    f = torch.stack([K[:, 0, 0], K[:, 1, 1]], -1) / stride
    c = (torch.stack([K[:, 0, 2], K[:, 1, 2]], -1) + 0.5) / stride - 0.5
    return torch.cat([f, c], -1)


def batch_labels(nbv: NeuralBodyVolume, batch: Dict[str, torch.Tensor], size, stride: int
                 ) -> PixelLabels:
    """Labels of a batch at feature resolution ``size`` (h, w); see the module docstring."""
    if all(k in batch for k in ("kernel_map", "orientation_map", "occluded_map")):
        return PixelLabels(batch["kernel_map"].long(), batch["orientation_map"].long(),
                           batch["occluded_map"].bool())
    joints = batch["smpl_joints3d"][..., :3].float()
    if "surface_map" in batch:
        from ..nbv.labels import feature_labels

        fl = feature_labels(nbv, batch["surface_map"], batch["occlusion_mask"], joints,
                            stride=stride)
        return PixelLabels(fl.kernel_map, fl.orientation_map, fl.occluded_map)
    return _interim_labels(nbv, batch, size, stride)


def _render_nbv(nbv, out, features, intrinsics, size):
    """The one place that renders the NBV (to become ``nbv.render`` once it exists)."""
    return nbf_ext.render(out.means, out.precisions, features, intrinsics, size,
                          cutoff=nbv.render_cutoff)


@torch.no_grad()
def _interim_labels(nbv: NeuralBodyVolume, batch: Dict[str, torch.Tensor], size, stride: int
                    ) -> PixelLabels:
    global _WARNED
    if not _WARNED:
        warnings.warn("nbf.train: the batch has no surface_map; using interim labels from a "
                      "render of the ground-truth NBV (largest compositing weight per pixel)",
                      RuntimeWarning, stacklevel=3)
        _WARNED = True
    pose = batch["pose"].float()
    out = nbv(betas=batch["betas"].float(), global_orient=pose[:, :3], body_pose=pose[:, 3:],
              transl=batch["transl"].float())
    N = nbv.num_kernels
    ones = torch.ones(N, 1, device=pose.device)
    r = _render_nbv(nbv, out, ones, feature_intrinsics(batch["K"].float(), stride), size)
    alpha = r.weights.sum(-1)
    best = r.weights.argmax(-1, keepdim=True)
    kernel = torch.gather(r.indices.long(), -1, best).squeeze(-1)
    kernel = torch.where((alpha > INTERIM_ALPHA) & (kernel >= 0), kernel, -1)
    orient = torch.gather(out.orientation_labels, 1, kernel.clamp(min=0).flatten(1))
    orient = torch.where(kernel >= 0, orient.reshape(kernel.shape), -1)
    occ = batch["occlusion_mask"]
    h, w = size
    # the feature pixel j covers crop pixels stride·j … stride·j + stride − 1: its centre
    occ = occ[:, stride // 2::stride, stride // 2::stride][:, :h, :w].bool()
    return PixelLabels(kernel, orient, occ & (kernel >= 0))
