"""How well a Neural Body Volume stands for the mesh it was built from, measured in the image.

The NBV, posed with a sample's ground truth, is rendered at the feature-map resolution (the
crop camera through ``nbf.camera.feature_map_intrinsics``) and compared with the z-buffer
labels of the same sample (``labels.py``):

* foreground: the likelihood's foreground mask, the soft silhouette ``weights.sum(-1) >
  FOREGROUND_THRESHOLD`` (``foreground_mask``), against the mesh silhouette at the same
  resolution (the block rule of ``labels.py``): IoU, and coverage (share of the silhouette
  that is foreground);
* the hard render mask ``indices[..., 0] >= 0`` likewise (IoU only: it is what the release's
  plain likelihood used);
* correspondence over silhouette pixels: the front slot's kernel and the heaviest slot's
  kernel, equal to the labelled kernel (exact) or in its 1-ring, self included (ring); a
  pixel the volume leaves empty counts as a miss; the heaviest slot's ring share is also split
  into uniform pixels (all of the block's crop pixels see the labelled kernel or its 1-ring)
  and mixed ones (the block holds background or a surface that is not a neighbour: the outline,
  or a limb in front of the torso);
* background weight share: the render weight that falls outside the silhouette, of all the
  weight (what an unmasked splat would learn from background pixels).

Takes tensors only (no ``nbf.data``): the tests feed it synthetic samples.
"""

from __future__ import annotations

import dataclasses

import torch

from ..camera import feature_map_intrinsics, intrinsics_from_matrix
from . import labels as L

FOREGROUND_THRESHOLD = 0.5  # soft silhouette level that splits object from background


@dataclasses.dataclass(frozen=True)
class FitQuality:
    """Pooled over all pixels of all samples (fractions in [0, 1]); ``per_sample_iou`` [B]."""

    iou: float
    coverage: float
    hard_iou: float
    front_exact: float
    front_ring: float
    heaviest_exact: float
    heaviest_ring: float
    uniform_share: float  # of silhouette pixels, the uniform ones
    heaviest_ring_uniform: float
    heaviest_ring_mixed: float
    background_weight_share: float
    per_sample_iou: list

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def foreground_mask(render) -> torch.Tensor:
    """The likelihood's foreground [B, H, W] bool: soft silhouette above the threshold."""
    return render.weights.sum(-1) > FOREGROUND_THRESHOLD


def render_ground_truth(nbv, pose: torch.Tensor, betas: torch.Tensor, transl: torch.Tensor,
                        K: torch.Tensor, size: int, stride: int = 4):
    """The NBV posed with ground truth (pose [B, 72] axis-angle, betas [B, L], transl [B, 3],
    camera frame) rendered into the stride-``stride`` feature map of crops of ``size`` pixels
    with crop cameras K [B, 3, 3]; features are ones [N, 1]. → nbf_ext.RenderOutput."""
    out = nbv(betas=betas[:, :nbv.num_betas], global_orient=pose[:, :3], body_pose=pose[:, 3:],
              transl=transl)
    ones = torch.ones(nbv.num_kernels, 1, dtype=out.means.dtype, device=out.means.device)
    h = size // stride
    intrinsics = feature_map_intrinsics(intrinsics_from_matrix(K), stride)
    return nbv.render(out, ones, intrinsics, (h, h))


def fit_quality(nbv, pose: torch.Tensor, betas: torch.Tensor, transl: torch.Tensor,
                K: torch.Tensor, surface_map: torch.Tensor, stride: int = 4) -> FitQuality:
    """Measure the NBV against z-buffer labels (see the module docstring).

    pose [B, 72], betas [B, L], transl [B, 3], K [B, 3, 3] (crop camera), surface_map
    [B, S, S] (template vertex per crop pixel, −1 background).
    """
    B, S, _ = surface_map.shape
    with torch.no_grad():
        r = render_ground_truth(nbv, pose, betas, transl, K, S, stride)
    seen = L.surface_kernels(nbv.vertex_kernel, surface_map)
    kernel_map = L.block_mode(seen, stride, nbv.num_kernels)
    sil = kernel_map >= 0
    fg = foreground_mask(r)
    hard = r.indices[..., 0] >= 0
    ring = nbv.adjacency_matrix() | torch.eye(nbv.num_kernels, dtype=torch.bool,
                                               device=sil.device)
    idx = r.indices.long()
    front = idx[..., 0]
    heavy = idx.gather(-1, r.weights.argmax(-1, keepdim=True)).squeeze(-1)
    heavy = torch.where(r.weights.amax(-1) > 0, heavy, torch.full_like(heavy, -1))
    n_sil = sil.sum().clamp_min(1)
    block = L.blocks(seen, stride)  # B x h x w x s²
    uniform = sil & ((block >= 0) & ring[kernel_map.clamp_min(0)[..., None],
                                         block.clamp_min(0)]).all(-1)

    def share(pred: torch.Tensor, within_ring: bool, where: torch.Tensor = sil) -> float:
        ok = (pred >= 0) & where
        if within_ring:
            hit = ring[kernel_map.clamp_min(0), pred.clamp_min(0)]
        else:
            hit = pred == kernel_map
        return float((ok & hit).sum() / where.sum().clamp_min(1))

    def iou(a: torch.Tensor) -> float:
        return float((a & sil).sum() / (a | sil).sum().clamp_min(1))

    per = ((fg & sil).flatten(1).sum(1) / (fg | sil).flatten(1).sum(1).clamp_min(1))
    wsum = r.weights.sum(-1)
    return FitQuality(
        iou=iou(fg), coverage=float((fg & sil).sum() / n_sil), hard_iou=iou(hard),
        front_exact=share(front, False), front_ring=share(front, True),
        heaviest_exact=share(heavy, False), heaviest_ring=share(heavy, True),
        uniform_share=float(uniform.sum() / n_sil),
        heaviest_ring_uniform=share(heavy, True, uniform),
        heaviest_ring_mixed=share(heavy, True, sil & ~uniform),
        background_weight_share=float(wsum[~sil].sum() / wsum.sum().clamp_min(1e-12)),
        per_sample_iou=[round(float(v), 4) for v in per])
