"""The regression head: pose (24 joint rotations, 6D), shape β and a weak-perspective camera.

Choice: an iterative (HMR-style) regressor with error feedback, not PARE's part attention.
Why: (1) PARE's attention is learnt best with part-segmentation supervision and adds a
per-joint branch at full feature resolution; the iterative regressor is a few fully connected
layers on pooled features, small enough for a checkpoint shipped inside the package;
(2) in 3DNBF the head only initialises the fitter, and the occlusion robustness that PARE's
attention buys comes here from the feature fitting with its outlier process; (3) it needs no
labels beyond the pose, shape and joints that every training source has.

Input: the bottleneck and decoder stages (features of every scale), each average-pooled to
``grid`` × ``grid`` cells and flattened into one vector per image. ``grid = 1`` is HMR's
global pool; it keeps which channels fire but not where, and a small from-scratch backbone
then holds little of the articulation in it (measured with a head refit on a frozen U-Net), so
2 × 2 cells keep a coarse layout (upper / lower, left / right half) at four times the input width.
Parameters start at a mean (upright body facing the camera, rest pose, β = 0, s = 0.9) and are
refined ``iterations`` times: θ ← θ + MLP([pooled, θ]).
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from ..body.rotations import matrix_to_rot6d

NUM_JOINTS = 24
NUM_BETAS = 10
NUM_CAM = 3
POSE_DIM = NUM_JOINTS * 6
# Weak-perspective scale of a 1.7 m body filling ~80 % of the crop: s = 2 · 0.8 / 1.7.
MEAN_CAM_SCALE = 0.9
# SPIN's small initialisation of the output layers: the first iterations stay near the mean.
OUTPUT_INIT_GAIN = 0.01


def mean_parameters() -> torch.Tensor:
    """[157]: 6D pose (root turned by π about x: upright, facing the camera in OpenCV axes;
    the other joints at rest), β = 0, camera (MEAN_CAM_SCALE, 0, 0)."""
    rot = torch.eye(3).repeat(NUM_JOINTS, 1, 1)
    c, s = math.cos(math.pi), math.sin(math.pi)
    rot[0] = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return torch.cat([matrix_to_rot6d(rot).reshape(-1), torch.zeros(NUM_BETAS),
                      torch.tensor([MEAN_CAM_SCALE, 0.0, 0.0])])


class IterativeRegressor(nn.Module):
    """Pooled multi-scale features → (pose6d [B, 24, 6], betas [B, 10], cam [B, 3])."""

    def __init__(self, in_channels: Sequence[int], hidden: int = 1024, iterations: int = 3,
                 grid: int = 1):
        super().__init__()
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if grid < 1:
            raise ValueError(f"grid must be >= 1, got {grid}")
        self.iterations, self.grid = iterations, grid
        n_par = POSE_DIM + NUM_BETAS + NUM_CAM
        self.register_buffer("mean", mean_parameters(), persistent=False)
        n_in = sum(in_channels) * grid * grid
        self.mlp = nn.Sequential(nn.Linear(n_in + n_par, hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, hidden), nn.ReLU(inplace=True))
        self.out = nn.Linear(hidden, n_par)
        nn.init.xavier_uniform_(self.out.weight, gain=OUTPUT_INIT_GAIN)
        nn.init.zeros_(self.out.bias)

    def pool(self, maps: Sequence[torch.Tensor]) -> torch.Tensor:
        """[B, sum(C) · grid²]: each map's cells, channel-major, maps in order."""
        if self.grid == 1:
            return torch.cat([m.mean(dim=(2, 3)) for m in maps], dim=1)
        return torch.cat([F.adaptive_avg_pool2d(m, self.grid).flatten(1) for m in maps], dim=1)

    def regress(self, pooled: torch.Tensor):
        """The iterations from the pooled vector [B, n_in] → (pose6d, betas, cam)."""
        theta = self.mean.to(pooled.dtype).expand(pooled.shape[0], -1)
        for _ in range(self.iterations):
            theta = theta + self.out(self.mlp(torch.cat([pooled, theta], dim=1)))
        theta = theta.float()
        pose = theta[:, :POSE_DIM].reshape(-1, NUM_JOINTS, 6)
        betas = theta[:, POSE_DIM:POSE_DIM + NUM_BETAS]
        return pose, betas, theta[:, POSE_DIM + NUM_BETAS:]

    def forward(self, maps: Sequence[torch.Tensor]):
        return self.regress(self.pool(maps))
