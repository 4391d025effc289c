"""``FeatureBank``: the maximum-likelihood kernel features and the background queue
(docs/method.md section 5).

Statistics. The mean image feature of each visible (kernel, orientation) is a per-id sum over
feature pixels. It is computed with ``nbf_ext.splat`` with one slot per pixel (K = 1, weight 1,
index kernel·O + orientation, −1 off the body or under an occluder): splat is exactly this
scatter-sum (docs/renderer.md's transpose of the renderer), runs as a compiled kernel on CPU and
CUDA, is differentiable in the features (the contrastive queries need that), and takes the
renderer's soft weights unchanged should a caller want render-weighted statistics instead of
hard labels. The labels come from the ground truth (``nbf.nbv.labels.feature_labels``), never
from a render of the current prediction.

Update. φ ← normalize(m φ + (1 − m) x̄), m = 0.9, x̄ the batch mean (of unit features, not
re-normalised) of each (kernel, orientation) seen in the batch; rows not seen keep their value.
Under torch.distributed the sums and counts are all-reduced and the background samples
all-gathered (in rank order) before the update, so every rank holds the same bank.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import nn

import nbf_ext

DEFAULT_MOMENTUM = 0.9
DEFAULT_QUEUE_SIZE = 2160  # release: 10 background features per image, 2160 in all
DEFAULT_BACKGROUND_PER_IMAGE = 10


def label_ids(kernel_map: torch.Tensor, orientation_map: torch.Tensor,
              occluded_map: torch.Tensor, num_orientations: int) -> torch.Tensor:
    """Row id kernel·O + orientation per feature pixel, −1 off the body or occluded.
    kernel_map, orientation_map [B, h, w] int64 (−1 background); occluded_map [B, h, w] bool
    → [B, h, w] int64."""
    fg = (kernel_map >= 0) & ~occluded_map
    return torch.where(fg, kernel_map * num_orientations + orientation_map.clamp(min=0), -1)


def id_sums(features: torch.Tensor, ids: torch.Tensor, num_rows: int
            ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Per-image sums of the features of each row id. features [B, D, h, w]; ids [B, h, w]
    (−1 ignored) → (sums [B, num_rows, D], counts [B, num_rows]); differentiable in features."""
    f = features.float().permute(0, 2, 3, 1)  # B x h x w x D
    idx = ids[..., None].to(torch.int32)
    w = (ids >= 0)[..., None].to(f.dtype)
    return nbf_ext.splat(idx, w, f.contiguous(), num_rows)


class FeatureBank(nn.Module):
    """Unit kernel features ``features`` [N, O, D] and a background queue ``background`` [M, D].

    Both start as random unit vectors (seeded by ``generator`` when given); ``queue_ptr`` is
    the next queue slot to overwrite.
    """

    def __init__(self, num_kernels: int, num_orientations: int, feature_dim: int,
                 queue_size: int = DEFAULT_QUEUE_SIZE, momentum: float = DEFAULT_MOMENTUM,
                 generator: Optional[torch.Generator] = None):
        super().__init__()
        for name, v in (("num_kernels", num_kernels), ("num_orientations", num_orientations),
                        ("feature_dim", feature_dim), ("queue_size", queue_size)):
            if v < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"momentum must be in [0, 1), got {momentum}")
        self.momentum = float(momentum)
        feats = torch.randn(num_kernels, num_orientations, feature_dim, generator=generator)
        bg = torch.randn(queue_size, feature_dim, generator=generator)
        self.register_buffer("features", F.normalize(feats, dim=-1))
        self.register_buffer("background", F.normalize(bg, dim=-1))
        self.register_buffer("queue_ptr", torch.zeros((), dtype=torch.int64))

    @classmethod
    def from_state_dict(cls, state: dict, momentum: float = DEFAULT_MOMENTUM) -> "FeatureBank":
        N, O, D = state["features"].shape
        bank = cls(N, O, D, state["background"].shape[0], momentum)
        bank.load_state_dict({k: v.float() if v.is_floating_point() else v
                              for k, v in state.items()}, strict=True)
        return bank

    @property
    def num_kernels(self) -> int:
        return self.features.shape[0]

    @property
    def num_orientations(self) -> int:
        return self.features.shape[1]

    @property
    def feature_dim(self) -> int:
        return self.features.shape[2]

    @property
    def num_rows(self) -> int:
        return self.num_kernels * self.num_orientations

    def rows(self) -> torch.Tensor:
        """The kernel features as rows kernel·O + orientation [N·O, D]."""
        return self.features.reshape(self.num_rows, self.feature_dim)

    def background_feature(self) -> torch.Tensor:
        """The background model at test time: the normalised queue mean [D]."""
        return F.normalize(self.background.mean(0), dim=0)

    @torch.no_grad()
    def update(self, sums: torch.Tensor, counts: torch.Tensor) -> None:
        """Momentum update from batch sums [N·O, D] and counts [N·O] (already summed over
        the batch and, in distributed training, over the ranks); rows with no count stay.
        Every row is computed and the unseen ones kept by ``where``: no boolean index, so a
        CUDA step never waits here for the device."""
        seen = counts > 0
        mean = sums / torch.where(seen, counts, torch.ones_like(counts))[:, None]
        rows = self.rows()
        new = F.normalize(self.momentum * rows + (1.0 - self.momentum) * mean, dim=-1)
        rows.copy_(torch.where(seen[:, None], new.to(rows.dtype), rows))

    @torch.no_grad()
    def update_from_labels(self, features: torch.Tensor, ids: torch.Tensor) -> None:
        """Update from a feature map [B, D, h, w] and row ids [B, h, w] (``label_ids``)."""
        self.update_from_sums(*id_sums(features.detach(), ids, self.num_rows))

    @torch.no_grad()
    def update_from_sums(self, sums: torch.Tensor, counts: torch.Tensor) -> None:
        """Update from per-image id sums [B, N·O, D] and counts [B, N·O] (``id_sums``),
        summed over the batch and, under torch.distributed, over the ranks."""
        sums, counts = sums.sum(0), counts.sum(0)
        if dist.is_available() and dist.is_initialized():
            stats = torch.cat([sums, counts[:, None]], dim=1)
            dist.all_reduce(stats)
            sums, counts = stats[:, :-1], stats[:, -1]
        self.update(sums, counts)

    @torch.no_grad()
    def enqueue(self, samples: torch.Tensor, valid: torch.Tensor) -> None:
        """Push background features [P, D] where ``valid`` [P] (bool) into the ring buffer,
        oldest overwritten first; under torch.distributed all ranks' samples, in rank order."""
        samples = samples.detach().float()
        if dist.is_available() and dist.is_initialized():
            world = dist.get_world_size()
            got = [torch.empty_like(samples) for _ in range(world)]
            ok = [torch.empty_like(valid) for _ in range(world)]
            dist.all_gather(got, samples)
            dist.all_gather(ok, valid.contiguous())
            samples, valid = torch.cat(got), torch.cat(ok)
        # the valid samples in order, the last M of them when there are more: sample i goes to
        # slot ptr + (its rank among the valid - the valid ones dropped); the others to a spare
        # row M that is thrown away (no boolean index: no wait for the device)
        M, D = self.background.shape
        valid = valid.bool()
        rank = torch.cumsum(valid.to(torch.int64), 0) - 1
        n = valid.sum()
        drop = (n - M).clamp(min=0)
        keep = valid & (rank >= drop)
        slot = torch.where(keep, (self.queue_ptr + rank - drop) % M, M)
        buf = torch.cat([self.background, self.background.new_zeros(1, D)])
        buf.index_copy_(0, slot, F.normalize(samples, dim=-1).to(buf.dtype))
        self.background.copy_(buf[:M])
        self.queue_ptr.copy_((self.queue_ptr + n.clamp(max=M)) % M)


def sample_background(features: torch.Tensor, kernel_map: torch.Tensor, per_image: int,
                      generator: Optional[torch.Generator] = None
                      ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Up to ``per_image`` random off-body feature pixels of each image.

    features [B, D, h, w]; kernel_map [B, h, w] (−1 off the body) → (samples [B·per_image, D],
    valid [B·per_image] bool: False where an image has fewer background pixels)."""
    B, D = features.shape[:2]
    bg = (kernel_map < 0).reshape(B, -1)
    # on the generator's device (the CPU without one): a CUDA generator draws the scores where
    # the features are, with no host-side draw and copy in a training step
    dev = generator.device if generator is not None else torch.device("cpu")
    score = torch.rand(bg.shape, generator=generator, device=dev).to(bg.device)
    score = torch.where(bg, score, -1.0)
    k = min(per_image, bg.shape[1])
    top, idx = score.topk(k, dim=1)
    flat = features.reshape(B, D, -1)
    picked = torch.gather(flat, 2, idx[:, None, :].expand(-1, D, -1))  # B x D x k
    return picked.permute(0, 2, 1).reshape(B * k, D), (top >= 0).reshape(-1)

