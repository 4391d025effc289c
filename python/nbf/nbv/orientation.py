"""Orientation bins of the limbs (docs/method.md section 3): soft weights for fitting, hard labels
for training. Every scheme is differentiable in the limb directions, hence in the pose. Which
scheme a network was trained with is recorded with it (``nbv.orientation_scheme`` and
``nbv.num_orientations`` of a checkpoint or pretrained file), so a network keeps its own bins.

* ``depth`` (default, O = 4; also O = 2, and O = 1 for the ablation): sectors of the depth
  component p = l_z that keep its sign: thresholds t = (−0.3, 0, 0.3) (O = 2: t = (0,); O = 1:
  none), bin j holds t_{j−1} < p ≤ t_j, so bin 0
  points at the camera (p < −0.3), bin 1 slightly toward it, bin 2 slightly away, bin 3 away
  (p > 0.3). Mirroring a limb in depth (p → −p) changes its bin whenever p ≠ 0, which is the
  one thing the image does not show. Soft version with c_j = σ((p − t_j)/τ): w_0 = 1 − c_0,
  w_j = c_{j−1} − c_j, w_{O−1} = c_{O−2} (≥ 0 and summing to 1, since c falls with j).
* ``paper``: O directions evenly spaced on the unit circle of the camera's y–z plane,
  l̂_o = (0, cos 2πo/O, sin 2πo/O); p(o | l) ∝ exp(κ l̂_o · l) (von Mises–Fisher), normalised
  over o. Default κ = 2 / (1 − cos(2π/O)): on a bin direction, each neighbouring bin gets e⁻²
  (≈ 0.14) of its weight, so neighbours overlap smoothly and the argmax is unambiguous
  (κ = 2 for O = 4). A limb along the camera x axis has no y–z component: all bins tie.
* ``release`` (O = 3): by the depth component p = l_z of the direction: bin 0 |p| ≤ 0.3
  (across the image), bin 1 p > 0.3 (pointing away), bin 2 p < −0.3 (pointing at the camera);
  soft version w1 = σ((p − 0.3)/τ), w2 = σ((−p − 0.3)/τ), w0 = 1 − w1 − w2 (≥ 0 always).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

RELEASE_THRESHOLD = 0.3  # |l_z| limit of the "across the image" bin
RELEASE_NUM_BINS = 3
DEFAULT_RELEASE_TEMPERATURE = 0.05  # sigmoid width in units of l_z (release and depth schemes)
# l_z, rising; O = 1 is the single bin of the "no 3D-aware features" ablation
DEPTH_THRESHOLDS = {1: (), 2: (0.0,), 4: (-RELEASE_THRESHOLD, 0.0, RELEASE_THRESHOLD)}
SCHEMES = ("depth", "paper", "release")
NEIGHBOUR_LOG_RATIO = 2.0  # paper scheme: a neighbouring bin gets exp(-2) of the own bin's weight


@dataclass(frozen=True)
class OrientationConfig:
    """Which scheme, how many bins and how soft. ``kappa=None`` takes the default rule above."""

    scheme: str = "depth"
    num_bins: int = 4
    kappa: float | None = None
    temperature: float = DEFAULT_RELEASE_TEMPERATURE

    def __post_init__(self):
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, got {self.scheme!r}")
        if self.scheme == "release" and self.num_bins != RELEASE_NUM_BINS:
            raise ValueError(f"the release scheme has {RELEASE_NUM_BINS} bins, got {self.num_bins}")
        if self.scheme == "depth" and self.num_bins not in DEPTH_THRESHOLDS:
            raise ValueError(f"the depth scheme has {', '.join(map(str, DEPTH_THRESHOLDS))} "
                             f"bins, got {self.num_bins}")
        if self.num_bins < 1:
            raise ValueError(f"num_bins must be >= 1, got {self.num_bins}")

    @property
    def resolved_kappa(self) -> float:
        if self.kappa is not None:
            return float(self.kappa)
        if self.num_bins <= 2:
            return NEIGHBOUR_LOG_RATIO / 2.0  # bins opposite each other: 1 − cos π = 2
        return NEIGHBOUR_LOG_RATIO / (1.0 - math.cos(2.0 * math.pi / self.num_bins))


def paper_bin_directions(num_bins: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """The O bin directions on the camera y–z circle [O, 3]."""
    t = torch.arange(num_bins, dtype=dtype, device=device) * (2.0 * math.pi / num_bins)
    return torch.stack([torch.zeros_like(t), torch.cos(t), torch.sin(t)], dim=-1)


def paper_weights(directions: torch.Tensor, num_bins: int, kappa: float) -> torch.Tensor:
    """vMF bin weights. directions [..., 3] (unit) → [..., O], summing to 1."""
    bins = paper_bin_directions(num_bins, directions.dtype, directions.device)
    return torch.softmax(kappa * directions @ bins.T, dim=-1)


def release_weights(directions: torch.Tensor, temperature: float) -> torch.Tensor:
    """Sigmoid-soft depth bins. directions [..., 3] (unit) → [..., 3], summing to 1."""
    p = directions[..., 2]
    away = torch.sigmoid((p - RELEASE_THRESHOLD) / temperature)
    toward = torch.sigmoid((-p - RELEASE_THRESHOLD) / temperature)
    return torch.stack([1.0 - away - toward, away, toward], dim=-1)


def release_labels(directions: torch.Tensor) -> torch.Tensor:
    """Hard depth bins of the release [...] (int64)."""
    p = directions[..., 2]
    # torch.where, not masked assignment: a boolean-mask write reads the mask's count back to
    # the host, which a CUDA graph capture forbids
    zero = torch.zeros(p.shape, dtype=torch.int64, device=p.device)
    labels = torch.where(p > RELEASE_THRESHOLD, zero + 1, zero)
    return torch.where(p < -RELEASE_THRESHOLD, zero + 2, labels)


def depth_weights(directions: torch.Tensor, num_bins: int, temperature: float) -> torch.Tensor:
    """Sigmoid-soft signed depth sectors. directions [..., 3] (unit) → [..., O], summing to 1."""
    p = directions[..., 2:3]
    # thresholds as Python floats, not a tensor: no host-to-device copy inside a graph capture
    c = [torch.sigmoid((p - t) / temperature) for t in DEPTH_THRESHOLDS[num_bins]]
    return torch.cat([torch.ones_like(p)] + c, -1) - torch.cat(c + [torch.zeros_like(p)], -1)


def depth_labels(directions: torch.Tensor, num_bins: int) -> torch.Tensor:
    """Hard signed depth sectors [...] (int64): the number of thresholds below p (p on a
    threshold goes to the lower bin)."""
    p = directions[..., 2]
    labels = torch.zeros(p.shape, dtype=torch.int64, device=p.device)
    for t in DEPTH_THRESHOLDS[num_bins]:
        labels = labels + (p > t).long()
    return labels


def limb_orientation_weights(directions: torch.Tensor, config: OrientationConfig) -> torch.Tensor:
    """Soft bin weights per limb. directions [B, 9, 3] → [B, 9, O]."""
    if config.scheme == "paper":
        return paper_weights(directions, config.num_bins, config.resolved_kappa)
    if config.scheme == "depth":
        return depth_weights(directions, config.num_bins, config.temperature)
    return release_weights(directions, config.temperature)


def limb_orientation_labels(directions: torch.Tensor, config: OrientationConfig) -> torch.Tensor:
    """Hard bins per limb (training labels). directions [B, 9, 3] → [B, 9] int64."""
    if config.scheme == "paper":
        # argmax of the vMF weights = the bin direction with the largest dot product
        bins = paper_bin_directions(config.num_bins, directions.dtype, directions.device)
        return (directions @ bins.T).argmax(-1)
    if config.scheme == "depth":
        return depth_labels(directions, config.num_bins)
    return release_labels(directions)
