"""Feature likelihood of a posed Neural Body Volume against an observed feature map.

Scores (docs/method.md sections 3 and 6), per feature pixel i with f_i the unit observed feature:

* object score, the release's expected score over orientations: every orientation's kernel
  features rendered separately (Φ_oi, the block of orientation o), each normalised per pixel,
  the per-kernel orientation weights rendered the same way and normalised over o (π_oi), and
  s_obj(i) = Σ_o π_oi ⟨Φ_oi, f_i⟩ / |Φ_oi|. By default (``"slots"``) only the O weights are
  rendered, and ⟨Φ_oi, f_i⟩ and |Φ_oi|² come from the render's slots
  (``nbf_ext.feature_moments``), so the O·D-channel image is never formed; ``"one_call"``
  renders the blocks and the weights side by side, [B, N, O·D + O], in one call.
* background score s_bg(i) = ⟨b, f_i⟩, b the normalised mean background feature.
* foreground mask m_i: ``"soft"`` (default) the soft silhouette Σ_slots w clamped to [0, 1]
  (differentiable: the body is pulled onto pixels it explains better than the background),
  or ``"hard"``, the release's render mask (first slot occupied; no gradient through it).
  At the ground-truth pose the soft one matches the mesh silhouette better (docs/method.md §2).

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
ORIENTATION_RENDERS = ("slots", "one_call", "detached")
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


class _ObjectScore(torch.autograd.Function):
    """s = Σ_o p_o ⟨Φ_o, f⟩ / |Φ_o| with p = π / (Σπ + ε), written out so that the rendered
    block is read once forward and once backward and its gradient written once, into one
    buffer of the render's shape, instead of the several full-size temporaries (and the
    slice-backward copies) autograd would make.

    Inputs: R [B, h, w, C] whose first O·D channels are the O blocks Φ; Rw [B, h, w, O] the
    rendered weights π, or None when they are R's last O channels (the one-call render).
    Backward: with u_o = ⟨Φ_o, f⟩ / n_o and S = Σπ + ε,
    ∂s/∂Φ_o = (p_o / n_o) (f − u_o Φ_o / n_o), ∂s/∂π_o = (u_o − s) / S (f is data: no grad).
    """

    @staticmethod
    def forward(ctx, R, Rw, observed, O):
        B, h, w, C = R.shape
        D = observed.shape[-1]
        phi = R[..., :O * D].reshape(B, h, w, O, D)
        pi = R[..., C - O:] if Rw is None else Rw
        dots = torch.matmul(phi, observed.unsqueeze(-1)).squeeze(-1)  # B x h x w x O
        norms = torch.linalg.vector_norm(phi, dim=-1).clamp_min(_NORM_EPS)
        total = pi.sum(-1, keepdim=True) + _NORM_EPS
        u = dots / norms
        s = (pi * u).sum(-1) / total.squeeze(-1)
        ctx.O, ctx.D, ctx.joint = O, D, Rw is None
        ctx.save_for_backward(R, observed, pi, norms, u, total, s)
        return s

    @staticmethod
    def backward(ctx, g):
        R, observed, pi, norms, u, total, s = ctx.saved_tensors
        O, D = ctx.O, ctx.D
        B, h, w, C = R.shape
        gs = g.unsqueeze(-1)  # B x h x w x 1
        g_R = g_w = None
        want_pi = ctx.needs_input_grad[0] if ctx.joint else ctx.needs_input_grad[1]
        g_pi = gs * (u - s.unsqueeze(-1)) / total if want_pi else None
        if ctx.needs_input_grad[0]:
            g_R = torch.empty_like(R)
            a = gs * pi / (total * norms)  # B x h x w x O
            b = a * u / norms
            phi = R[..., :O * D].reshape(B, h, w, O, D)
            g_phi = g_R[..., :O * D].view(B, h, w, O, D)
            torch.mul(a.unsqueeze(-1), observed.unsqueeze(-2), out=g_phi)
            g_phi.sub_(b.unsqueeze(-1) * phi)
            if ctx.joint:
                g_R[..., O * D:] = g_pi if g_pi is not None else 0.0
            elif C > O * D:
                g_R[..., O * D:] = 0.0
        if not ctx.joint:
            g_w = g_pi
        return g_R, g_w, None, None


def object_score(R: torch.Tensor, Rw: torch.Tensor | None, observed: torch.Tensor, O: int
                 ) -> torch.Tensor:
    """s_obj [B, h, w] from the render R [B, h, w, C] (first O·D channels: the orientation
    blocks), the rendered orientation weights Rw [B, h, w, O] (None: R's last O channels) and
    the observed features f [B, h, w, D] (unit)."""
    if torch.compiler.is_compiling():
        # traced: the plain expression, whose temporaries inductor fuses away (the Function's
        # backward writes into a strided view, which Dynamo cannot trace)
        return _object_score_expression(R, Rw, observed, O)
    return _ObjectScore.apply(R, Rw, observed, O)


def _object_score_expression(R, Rw, observed, O):
    """``object_score`` in autograd-differentiated operations (same value)."""
    B, h, w, C = R.shape
    D = observed.shape[-1]
    phi = R[..., :O * D].reshape(B, h, w, O, D)
    pi = R[..., C - O:] if Rw is None else Rw
    dots = (phi * observed.unsqueeze(-2)).sum(-1)
    u = dots / torch.linalg.vector_norm(phi, dim=-1).clamp_min(_NORM_EPS)
    return (pi * u).sum(-1) / (pi.sum(-1) + _NORM_EPS)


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
    u = dot / sq.clamp_min(_NORM_EPS ** 2).sqrt()  # the norm clamped as in object_score
    return (pi * u).sum(-1) / (pi.sum(-1) + _NORM_EPS)


def _render_blocks(nbv, out, bank, intrinsics, size, k, mode):
    """(RenderOutput, rendered weights [B, h, w, O] or None when they are the render's last O
    channels).

    ``"slots"`` renders the weights only (the blocks' score comes from the slots). The
    renderer's backward scatters a feature gradient to every channel once any kernel feature
    needs one; the orientation weights depend on the pose, so in ``"one_call"`` all O·D + O
    channels get it; ``"detached"`` drops the weights' pose gradient.
    """
    w = out.orientation_weights.to(bank.dtype)
    if mode == "slots":
        r = nbv.render(out, w.contiguous(), intrinsics, size, k)
        return r, r.features
    r = nbv.render(out, kernel_channels(bank, w.detach() if mode == "detached" else w),
                   intrinsics, size, k)
    return r, None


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
               max_kernels_per_pixel: int = 10, temperature: float = ROBUST_TEMPERATURE,
               orientation_render: str = "slots") -> LikelihoodOutput:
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
        orientation_render: ``"slots"`` (the weights rendered alone, the blocks' score from
            the render's slots: ``slot_object_score``), ``"one_call"`` (blocks and weights in
            one render) or ``"detached"`` (one call, no gradient through the orientation
            weights): the same values up to float32 rounding, different costs
    """
    if mask not in MASK_RULES:
        raise ValueError(f"mask must be one of {MASK_RULES}, got {mask!r}")
    if orientation_render not in ORIENTATION_RENDERS:
        raise ValueError(f"orientation_render must be one of {ORIENTATION_RENDERS}, "
                         f"got {orientation_render!r}")
    B, h, w, D = observed.shape
    N, O, Db = bank.shape
    if Db != D:
        raise ValueError(f"bank has D = {Db}, the observed features D = {D}")
    r, rw = _render_blocks(nbv, out, bank, intrinsics, (h, w), max_kernels_per_pixel,
                           orientation_render)
    if orientation_render == "slots":
        s_obj = slot_object_score(r.indices, r.weights, rw, observed, bank)
    else:
        s_obj = object_score(r.features, rw, observed, O)
    m = foreground_mask(r, mask)
    loss, occ = scores_to_loss(s_obj, s_bg, m, robust, temperature)
    return LikelihoodOutput(loss=loss, s_obj=s_obj, s_bg=s_bg, mask=m, occlusion=occ, render=r)
