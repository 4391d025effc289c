"""Training labels at the feature-map resolution from a mesh z-buffer's surface map.

The synthetic engine records, per crop pixel, the template vertex whose surface is seen there
when occluders are ignored (``surface_map``, −1 on background). The NBV's ``vertex_kernel``
maps a vertex to the kernel whose surface cell holds it, so the map names the kernel seen at
each pixel: which kernel a feature should be learnt for, independent of how the volume
renders.

Block rule (stride s, feature pixel (i, j) centred at crop coordinate s·i + (s − 1)/2, the
pixel-centre convention of ``nbf.camera.feature_map_intrinsics``): the s × s block of crop
pixels [s·i, s·i + s) × [s·j, s·j + s) decides.

* foreground when MORE than half of the block's pixels are foreground; its kernel is the one
  seen at most of the block's foreground pixels (ties: the smaller kernel index);
* occluded when more than half of the block's pixels lie under an occluder (on background
  too: the map says where the image is not the body's);
* a kernel is visible when it labels at least one foreground feature pixel that is not
  occluded.

Everything is batched torch on the maps' device, without a loop over samples.
"""

from __future__ import annotations

import dataclasses

import torch


@dataclasses.dataclass(frozen=True)
class FeatureLabels:
    """Labels of a batch at the feature-map resolution (h = S / stride, w likewise).

    kernel_map [B, h, w] int64 (−1 background); orientation_map [B, h, w] int64 (the kernel's
    orientation bin, −1 background); occluded_map [B, h, w] bool; kernel_visible [B, N] bool;
    orientation_labels [B, N] int64 (every kernel's bin, from its limb).
    """

    kernel_map: torch.Tensor
    orientation_map: torch.Tensor
    occluded_map: torch.Tensor
    kernel_visible: torch.Tensor
    orientation_labels: torch.Tensor

    @property
    def foreground(self) -> torch.Tensor:
        """[B, h, w] bool: the body's silhouette at the feature resolution."""
        return self.kernel_map >= 0


def blocks(x: torch.Tensor, stride: int) -> torch.Tensor:
    """[B, H, W] → [B, H / stride, W / stride, stride²]: each feature pixel's crop block."""
    B, H, W = x.shape
    h, w = H // stride, W // stride
    return (x.reshape(B, h, stride, w, stride).permute(0, 1, 3, 2, 4)
            .reshape(B, h, w, stride * stride))


def block_majority(mask: torch.Tensor, stride: int) -> torch.Tensor:
    """[B, H, W] bool-like → [B, H / stride, W / stride] bool: more than half of the block."""
    count = blocks(mask != 0, stride).sum(-1)
    return 2 * count > stride * stride


def block_mode(ids: torch.Tensor, stride: int, num_ids: int) -> torch.Tensor:
    """Per block the most frequent id ≥ 0 (ties: the smaller id); −1 unless more than half
    of the block's pixels hold an id ≥ 0. ids [B, H, W] int64 → [B, h, w] int64."""
    b = blocks(ids, stride)  # B x h x w x s²
    valid = b >= 0
    same = (b[..., :, None] == b[..., None, :]) & valid[..., None, :]
    count = same.sum(-1)  # B x h x w x s², 0 at background entries
    score = torch.where(valid, count * (num_ids + 1) + (num_ids - b), torch.full_like(b, -1))
    best = b.gather(-1, score.argmax(-1, keepdim=True)).squeeze(-1)
    foreground = 2 * valid.sum(-1) > stride * stride
    return torch.where(foreground, best, torch.full_like(best, -1))


def surface_kernels(vertex_kernel: torch.Tensor, surface_map: torch.Tensor) -> torch.Tensor:
    """Kernel seen per crop pixel [B, S, S] int64 (−1 background) from the surface map."""
    ids = surface_map.long()
    V = vertex_kernel.shape[0]
    if ids.numel() and int(ids.max()) >= V:
        raise ValueError(f"surface_map names vertex {int(ids.max())}, but the NBV's "
                         f"vertex_kernel covers {V} vertices")
    k = vertex_kernel[ids.clamp_min(0)]
    return torch.where(ids >= 0, k, torch.full_like(k, -1))


def feature_labels(nbv, surface_map: torch.Tensor, occlusion_mask: torch.Tensor,
                   joints_cam: torch.Tensor, stride: int = 4) -> FeatureLabels:
    """Per-feature-pixel kernel, orientation and occlusion labels (rules: module docstring).

    nbv: a ``NeuralBodyVolume`` (its ``vertex_kernel`` and orientation scheme);
    surface_map [B, S, S] int (template vertex, −1 background); occlusion_mask [B, S, S]
    (non-zero under an occluder); joints_cam [B, 24, 3] camera-frame joints (the orientation
    bins are taken in the camera frame); S divisible by ``stride``.
    """
    if surface_map.dim() != 3:
        raise ValueError(f"surface_map must be [B, S, S], got {tuple(surface_map.shape)}")
    if occlusion_mask.shape != surface_map.shape:
        raise ValueError(f"occlusion_mask must match surface_map {tuple(surface_map.shape)}, "
                         f"got {tuple(occlusion_mask.shape)}")
    B, H, W = surface_map.shape
    if stride < 1 or H % stride or W % stride:
        raise ValueError(f"stride must be >= 1 and divide the map size {H}x{W}, got {stride}")
    if joints_cam.shape != (B, 24, 3):
        raise ValueError(f"joints_cam must be [{B}, 24, 3], got {tuple(joints_cam.shape)}")
    vk = nbv.vertex_kernel.to(surface_map.device)
    N = nbv.num_kernels
    kernel_map = block_mode(surface_kernels(vk, surface_map), stride, N)
    occluded = block_majority(occlusion_mask, stride)
    orient = nbv.orientation_labels(joints_cam.to(nbv.rest_means.dtype)).to(surface_map.device)
    fg = kernel_map >= 0
    orientation_map = torch.where(fg, orient.gather(1, kernel_map.clamp_min(0).flatten(1))
                                  .view_as(kernel_map), torch.full_like(kernel_map, -1))
    seen = (fg & ~occluded).flatten(1)
    visible = torch.zeros(B, N + 1, dtype=torch.bool, device=surface_map.device)
    # unseen pixels scatter into the spare column N, which is dropped
    visible.scatter_(1, torch.where(seen, kernel_map.flatten(1), N), True)
    return FeatureLabels(kernel_map=kernel_map, orientation_map=orientation_map,
                         occluded_map=occluded, kernel_visible=visible[:, :N],
                         orientation_labels=orient)
