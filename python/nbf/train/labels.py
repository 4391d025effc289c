"""Per-feature-pixel training labels of a batch: kernel, orientation bin, occlusion.

The labels come from the data, never from the renderer: either the batch carries them at
feature resolution already (``kernel_map``, ``orientation_map``, ``occluded_map``), or it
carries ``surface_map`` (the template vertex seen at each crop pixel, from the engine's
z-buffer, occluders ignored), which ``nbf.nbv.labels.feature_labels`` turns into them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict

import torch

from ..nbv import NeuralBodyVolume
from ..nbv.labels import feature_labels


@dataclass(frozen=True)
class PixelLabels:
    """kernel_map, orientation_map [B, h, w] int64 (−1 background); occluded_map [B, h, w]
    bool (on the body but hidden by an occluder)."""

    kernel_map: torch.Tensor
    orientation_map: torch.Tensor
    occluded_map: torch.Tensor


def batch_labels(nbv: NeuralBodyVolume, batch: Dict[str, torch.Tensor], size, stride: int
                 ) -> PixelLabels:
    """Labels of a batch at feature resolution ``size`` (h, w); see the module docstring."""
    if all(k in batch for k in ("kernel_map", "orientation_map", "occluded_map")):
        return PixelLabels(batch["kernel_map"].long(), batch["orientation_map"].long(),
                           batch["occluded_map"].bool())
    if "surface_map" not in batch:
        raise ValueError("a training batch needs surface labels: 'surface_map' (the synthetic "
                         "engine and its shards carry it) or kernel_map / orientation_map / "
                         "occluded_map at feature resolution")
    joints = batch["smpl_joints3d"][..., :3].float()
    fl = feature_labels(nbv, batch["surface_map"], batch["occlusion_mask"], joints, stride=stride)
    if tuple(fl.kernel_map.shape[-2:]) != tuple(size):
        raise ValueError(f"labels are {tuple(fl.kernel_map.shape[-2:])} at stride {stride}, "
                         f"the features {tuple(size)}")
    return PixelLabels(fl.kernel_map, fl.orientation_map, fl.occluded_map)
