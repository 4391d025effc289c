"""Feature likelihood of a posed Neural Body Volume against an observed feature map.

Scores (METHOD.md sections 3 and 6), per feature pixel i with f_i the unit observed feature:

* object score, the release's expected score over orientations: every orientation's kernel
  features are rendered separately, each rendered map normalised per pixel (φ̂_oi), the
  per-kernel orientation weights rendered the same way and normalised over o (π_oi), and
  s_obj(i) = Σ_o π_oi ⟨φ̂_oi, f_i⟩. All of it is ONE render call: the kernel features are
  the O feature blocks and the O weights side by side, [B, N, O·D + O].
* background score s_bg(i) = ⟨b, f_i⟩, b the normalised mean background feature.
* foreground mask m_i: ``"soft"`` (default) the soft silhouette Σ_slots w clamped to [0, 1]
  (differentiable: the body is pulled onto pixels it explains better than the background),
  or ``"hard"``, the release's render mask (first slot occupied; no gradient through it).
  Which one matches the body best is being measured on the NBV side; it is one argument here.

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
MASK_RULES = ("soft", "hard")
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


def kernel_channels(bank: torch.Tensor, orientation_weights: torch.Tensor) -> torch.Tensor:
    """What each kernel emits for the one-call render: [B, N, O·D + O].

    bank [N, O, D] (unit rows); orientation_weights [B, N, O]."""
    N, O, D = bank.shape
    B = orientation_weights.shape[0]
    flat = bank.reshape(1, N, O * D).expand(B, N, O * D)
    return torch.cat([flat, orientation_weights.to(bank.dtype)], dim=-1)


def render_nbv(nbv, out, features: torch.Tensor, intrinsics: torch.Tensor, image_size,
               max_kernels_per_pixel: int = 10) -> nbf_ext.RenderOutput:
    """The NBV rendered with its own settings (the one place that picks the cutoff)."""
    return nbf_ext.render(out.means, out.precisions, features, intrinsics, image_size,
                          max_kernels_per_pixel, cutoff=nbv.render_cutoff)


def object_score(rendered: torch.Tensor, observed: torch.Tensor, num_orientations: int
                 ) -> torch.Tensor:
    """s_obj [B, h, w] from the one-call render [B, h, w, O·D + O] and f [B, h, w, D] (unit)."""
    O = num_orientations
    B, h, w, C = rendered.shape
    D = (C - O) // O
    phi = rendered[..., :O * D].reshape(B, h, w, O, D)
    pi = rendered[..., O * D:]  # B x h x w x O
    dots = torch.einsum("bhwod,bhwd->bhwo", phi, observed)
    norms = phi.pow(2).sum(-1).add(_NORM_EPS ** 2).sqrt()
    pi = pi / (pi.sum(-1, keepdim=True) + _NORM_EPS)
    return (pi * dots / norms).sum(-1)


def foreground_mask(render: nbf_ext.RenderOutput, rule: str) -> torch.Tensor:
    """m [B, h, w] by ``rule`` (see module doc)."""
    if rule == "soft":
        return render.weights.sum(-1).clamp(0.0, 1.0)
    if rule == "hard":
        return (render.indices[..., 0] >= 0).to(render.weights.dtype)
    raise ValueError(f"mask must be one of {MASK_RULES}, got {rule!r}")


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
               intrinsics: torch.Tensor, robust: bool, mask: str = "soft",
               max_kernels_per_pixel: int = 10,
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
        mask: the foreground rule, ``"soft"`` or ``"hard"``
    """
    if mask not in MASK_RULES:
        raise ValueError(f"mask must be one of {MASK_RULES}, got {mask!r}")
    B, h, w, D = observed.shape
    N, O, Db = bank.shape
    if Db != D:
        raise ValueError(f"bank has D = {Db}, the observed features D = {D}")
    feats = kernel_channels(bank, out.orientation_weights)
    r = render_nbv(nbv, out, feats, intrinsics, (h, w), max_kernels_per_pixel)
    s_obj = object_score(r.features, observed, O)
    m = foreground_mask(r, mask)
    loss, occ = scores_to_loss(s_obj, s_bg, m, robust, temperature)
    return LikelihoodOutput(loss=loss, s_obj=s_obj, s_bg=s_bg, mask=m, occlusion=occ, render=r)
