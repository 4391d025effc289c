"""Feature likelihood of a posed Neural Body Volume against an observed feature map.

Scores (docs/method.md sections 3 and 6), per feature pixel i with f_i the unit observed feature:

* object score, the release's expected score over orientations: every orientation's kernel
  features rendered separately (Φ_oi, the block of orientation o), each normalised per pixel,
  the per-kernel orientation weights rendered the same way and normalised over o (π_oi), and
  s_obj(i) = Σ_o π_oi ⟨Φ_oi, f_i⟩ / |Φ_oi|. Only the O weights are rendered; ⟨Φ_oi, f_i⟩ and
  |Φ_oi|² come from the render's slots (``nbf_ext.feature_moments``), so the O·D-channel
  image of the blocks is never formed.
* background score s_bg(i) = ⟨b, f_i⟩, b the normalised mean background feature.
* foreground mask m_i: the soft silhouette Σ_slots w clamped to [0, 1] (differentiable: the
  body is pulled onto pixels it explains better than the background). The release's hard
  mask (first slot occupied, no gradient through it) lost to it by A/B (docs/fit.md).

Plain loss: 1 − mean_i [m_i s_obj(i) + (1 − m_i) s_bg(i)].
Robust loss (the outlier process): with a_i = ½ (m_i s_obj + (1 − m_i) s_bg) + ½ (the pixel
explained by the body where it is rendered) and c_i = ½ s_bg(i) + ½ (explained by the
background model: an occluder), 1 − mean_i τ log(½ e^{a_i/τ} + ½ e^{c_i/τ}), τ = 0.1 — a
soft maximum of the two (a mixture with equal priors; off the body a = c and the pixel adds
c). The posterior of "occluded", σ((c_i − a_i)/τ), times m_i (occlusion is a statement about
body pixels) is the occlusion map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

import nbf_ext

ROBUST_TEMPERATURE = 0.1  # release
_NORM_EPS = 1e-6  # per-pixel normalisation of rendered maps; empty pixels stay 0


@dataclass(frozen=True)
class LikelihoodOutput:
    """loss [B] (plain or robust, as asked); s_obj, s_bg, mask [B, h, w]; occlusion [B, h, w]
    (posterior of "occluded" × mask; zeros for the plain loss); render: the RenderOutput."""

    loss: torch.Tensor
    s_obj: torch.Tensor
    s_bg: torch.Tensor
    mask: torch.Tensor
    occlusion: torch.Tensor
    render: nbf_ext.RenderOutput


def slot_object_score(indices: torch.Tensor, weights: torch.Tensor, pi: torch.Tensor,
                      observed: torch.Tensor, bank: torch.Tensor) -> torch.Tensor:
    """s_obj [B, h, w] from the render's slots instead of its feature image.

    The rendered block Φ_o = Σ_s w_s φ_{k_s o} enters the score only through ⟨Φ_o, f⟩ and
    |Φ_o|², which ``nbf_ext.feature_moments`` forms from the K slots (indices, weights
    [B, h, w, K]) and the bank [N, O, D], pixel by pixel, so the O·D-channel image is never
    written or read. pi [B, h, w, O]: the rendered orientation weights; observed [B, h, w, D]
    (unit). The bank and the observed features get no gradient (fitting holds them fixed).
    """
    dot, sq = nbf_ext.feature_moments(indices, weights, bank.detach(), observed.detach())
    u = dot / sq.clamp_min(_NORM_EPS ** 2).sqrt()  # |Φ_o| clamped: empty pixels score 0
    return (pi * u).sum(-1) / (pi.sum(-1) + _NORM_EPS)


def foreground_mask(render: nbf_ext.RenderOutput) -> torch.Tensor:
    """m [B, h, w]: the soft silhouette (module doc)."""
    return render.weights.sum(-1).clamp(0.0, 1.0)


def background_score(background: torch.Tensor, observed: torch.Tensor) -> torch.Tensor:
    """s_bg [B, h, w] = ⟨b, f_i⟩; background [D] (normalised here) or [B, D]."""
    b = F.normalize(background, dim=-1)
    if b.dim() == 1:
        return observed @ b
    return torch.einsum("bhwd,bd->bhw", observed, b)


def scores_to_loss(s_obj: torch.Tensor, s_bg: torch.Tensor, mask: torch.Tensor, robust: bool,
                   temperature: float = ROBUST_TEMPERATURE) -> tuple[torch.Tensor, torch.Tensor]:
    """(loss [B], occlusion [B, h, w]) from per-pixel scores [B, h, w] (module doc)."""
    fg = mask * s_obj + (1.0 - mask) * s_bg
    if not robust:
        return 1.0 - fg.mean((1, 2)), torch.zeros_like(fg)
    a = 0.5 * fg + 0.5
    c = 0.5 * s_bg + 0.5
    both = torch.stack([a, c], dim=0) / temperature
    smax = temperature * (torch.logsumexp(both, dim=0) - math.log(2.0))
    occluded = torch.sigmoid((c - a) / temperature) * mask
    return 1.0 - smax.mean((1, 2)), occluded


def likelihood(nbv, out, bank: torch.Tensor, observed: torch.Tensor, s_bg: torch.Tensor,
               intrinsics: torch.Tensor, robust: bool, max_kernels_per_pixel: int = 10,
               temperature: float = ROBUST_TEMPERATURE) -> LikelihoodOutput:
    """Score a posed NBV against an observed feature map.

    Args:
        nbv: the NeuralBodyVolume (for its render settings)
        out: its NBVOutput in the camera frame (means [B, N, 3], orientation_weights [B, N, O])
        bank: kernel features [N, O, D] (unit)
        observed: the observed features channel-last [B, h, w, D], unit per pixel
        s_bg: background scores [B, h, w] (``background_score``)
        intrinsics: of the feature map [B, 4]
        robust: the outlier process on (True) or the plain loss
    """
    B, h, w, D = observed.shape
    Db = bank.shape[-1]
    if Db != D:
        raise ValueError(f"bank has D = {Db}, the observed features D = {D}")
    # the weights alone are rendered: the blocks' score comes from the slots
    r = nbv.render(out, out.orientation_weights.to(bank.dtype).contiguous(), intrinsics, (h, w),
                   max_kernels_per_pixel)
    s_obj = slot_object_score(r.indices, r.weights, r.features, observed, bank)
    m = foreground_mask(r)
    loss, occ = scores_to_loss(s_obj, s_bg, m, robust, temperature)
    return LikelihoodOutput(loss=loss, s_obj=s_obj, s_bg=s_bg, mask=m, occlusion=occ, render=r)
