"""AdvOcc on tensors: patches pasted into crop batches on the device, and the worst position.

The grid itself (positions and patch sizes on the 224-pixel reference crop, scaled to the crop)
is ``nbf.data.occlusion``'s; this module does the search the protocol needs without re-warping
on the CPU per position: for a chunk of positions it pastes every patch into every image of a
batch at once (``paste_patches``), runs the caller's predictor on the occluded crops, and keeps,
per image, the position whose MPJPE on the joints that stay visible is largest
(``worst_positions``). Joints under the patch or outside the crop are excluded, with the same
pixel-centre rule as ``Patch.covers``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch

from ..data.occlusion import advocc_patch_size, advocc_positions
from ..metrics import M_TO_MM, joint_errors, mid_hip

ADVOCC_SETTINGS = {"advocc40": 40, "advocc80": 80}


def advocc_grid(setting: str, crop_size: int, device=None):
    """(positions [P, 2] int64 (x, y) top-left corners, patch side) of an AdvOcc setting."""
    if setting not in ADVOCC_SETTINGS:
        raise ValueError(f"setting must be one of {sorted(ADVOCC_SETTINGS)}, got {setting!r}")
    ref = ADVOCC_SETTINGS[setting]
    pos = torch.as_tensor(advocc_positions(ref, crop_size), device=device)
    return pos, advocc_patch_size(ref, crop_size)


def patch_masks(positions: torch.Tensor, size: int, height: int, width: int) -> torch.Tensor:
    """[P, H, W] bool: the pixels each square patch covers (clipped to the image)."""
    ys = torch.arange(height, device=positions.device)
    xs = torch.arange(width, device=positions.device)
    x0, y0 = positions[:, 0, None], positions[:, 1, None]
    in_x = (xs[None] >= x0) & (xs[None] < x0 + size)  # P x W
    in_y = (ys[None] >= y0) & (ys[None] < y0 + size)  # P x H
    return in_y[:, :, None] & in_x[:, None, :]


def paste_patches(images: torch.Tensor, positions: torch.Tensor, textures: torch.Tensor
                  ) -> torch.Tensor:
    """Every patch in every image. images [B, C, H, W]; positions [P, 2] (x, y); textures
    [P, C, s, s] (one texture crop per position, as the protocol draws) → [B, P, C, H, W]."""
    B, C, H, W = images.shape
    P, s = positions.shape[0], textures.shape[-1]
    if textures.shape != (P, C, s, s):
        raise ValueError(f"textures must be [{P}, {C}, s, s], got {tuple(textures.shape)}")
    mask = patch_masks(positions, s, H, W)  # P x H x W
    ys = torch.arange(H, device=images.device)[None] - positions[:, 1, None]  # P x H
    xs = torch.arange(W, device=images.device)[None] - positions[:, 0, None]  # P x W
    ys, xs = ys.clamp(0, s - 1), xs.clamp(0, s - 1)
    p = torch.arange(P, device=images.device)[:, None, None]
    canvas = textures.permute(0, 2, 3, 1)[p, ys[:, :, None], xs[:, None, :]]  # P x H x W x C
    canvas = canvas.permute(0, 3, 1, 2).to(images.dtype)
    return torch.where(mask[None, :, None], canvas[None], images[:, None])


def visible_under_patches(keypoints2d: torch.Tensor, positions: torch.Tensor, size: int,
                          height: int, width: int) -> torch.Tensor:
    """[B, P, J] bool: joint j of image b is inside the crop, labelled visible and not under
    patch p. keypoints2d [B, J, 3] (x, y, visibility) in crop pixels, pixel centres at
    integers (pixel column j covers [j − 0.5, j + 0.5))."""
    x, y = keypoints2d[..., 0, None], keypoints2d[..., 1, None]  # B x J x 1
    inside = (x >= -0.5) & (x < width - 0.5) & (y >= -0.5) & (y < height - 0.5)
    inside = inside & (keypoints2d[..., 2, None] > 0)
    px, py = positions[:, 0].to(x), positions[:, 1].to(x)
    covered = (x >= px - 0.5) & (x < px + size - 0.5) & (y >= py - 0.5) & (y < py + size - 0.5)
    return (inside & ~covered).permute(0, 2, 1)


@dataclass(frozen=True)
class WorstPositions:
    """Per image: the chosen position's index [B], its patch corner [B, 2], the MPJPE there on
    the visible joints (mm) [B], and the whole error map over positions [B, P] (mm)."""

    index: torch.Tensor
    corner: torch.Tensor
    error: torch.Tensor
    errors: torch.Tensor


def worst_positions(predict: Callable[[torch.Tensor], torch.Tensor], images: torch.Tensor,
                    joints3d: torch.Tensor, keypoints2d: torch.Tensor, positions: torch.Tensor,
                    textures: torch.Tensor, chunk: int = 64,
                    target_pelvis: Optional[torch.Tensor] = None) -> WorstPositions:
    """The AdvOcc search: for every image the patch position with the largest MPJPE on the
    joints that stay visible, as judged by ``predict`` (e.g. the regression head: occluded
    crops [n, C, H, W] → LSP-14 joints [n, 14, 3]).

    images [B, C, H, W] (network input); joints3d [B, 14, 3] truth (m); keypoints2d [B, 14, 3];
    positions [P, 2]; textures [P, C, s, s] (already normalised like the images). Prediction
    rooted at its mid-hip, the truth at ``target_pelvis`` (default mid-hip), as the release.
    """
    B, _, H, W = images.shape
    P, s = positions.shape[0], textures.shape[-1]
    vis = visible_under_patches(keypoints2d, positions, s, H, W)  # B x P x J
    gt = joints3d - (mid_hip(joints3d) if target_pelvis is None else target_pelvis)[:, None]
    errors = torch.empty(B, P, device=images.device, dtype=torch.float32)
    for start in range(0, P, chunk):
        sl = slice(start, min(start + chunk, P))
        batch = paste_patches(images, positions[sl], textures[sl])  # B x p x C x H x W
        p = batch.shape[1]
        pred = predict(batch.reshape(B * p, *batch.shape[2:])).reshape(B, p, -1, 3)
        pred = pred - mid_hip(pred.reshape(B * p, -1, 3)).reshape(B, p, 1, 3)
        e = joint_errors(pred, gt[:, None]) * M_TO_MM  # B x p x J
        m = vis[:, sl].to(e.dtype)
        # no visible joint: the position says nothing (−inf keeps it from being chosen)
        errors[:, sl] = torch.where(m.sum(-1) > 0, (e * m).sum(-1) / m.sum(-1).clamp_min(1),
                                    torch.full_like(m[..., 0], -np.inf)).float()
    index = errors.argmax(1)
    return WorstPositions(index=index, corner=positions[index],
                          error=errors.gather(1, index[:, None])[:, 0], errors=errors)
