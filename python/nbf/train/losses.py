"""Training losses (docs/method.md section 5).

* Contrastive (the release's form of the paper's L_FG, L_3D, L_BG): for each visible kernel of
  each image, the query is the mean of its unit pixel features (one feature per visible kernel
  and image, as the release samples one per kernel), normalised; softmax cross-entropy at
  temperature τ over all N·O bank rows plus the background queue; the target is the query's own
  (kernel, orientation) row; rows of its 1-ring neighbour kernels (every orientation) are
  removed from the negatives; background rows count with weight w_bg in exp-space (log w_bg
  added to their logits); the same kernel's other orientations stay negatives (L_3D).
* Background repulsion: the mean cosine between sampled background features and every kernel
  row, minimised (the release); or, as an option, its soft maximum over the rows,
  τ · logsumexp(cos / τ), which puts the gradient on the rows a background feature matches;
  or the fitter's own decision, τ times the cross-entropy of "background" against every row,
  with the background model (the queue's normalised mean, as the fitter scores it) as one more
  class: the nearest form plus a pull towards the background model, which stops once the
  background model wins the pixel by a margin of a few τ.
* Options, off by default: the mirror limb's rows as hard negatives of the contrastive term
  (a left calf's query weighs the right calf's rows more in its softmax), and a
  foreground / background term on sampled pixels that trains the fitter's own decision, a
  soft best bank row against the background model.
* Regression (release weights): 3D joints (pelvis-rooted, squared error), 2D joints (projected
  with the weak-perspective camera as a perspective one at f = 5000 px per 320 px, squared
  error in units of half the crop, weighted by visibility), pose rotation matrices (squared
  error), β (squared error), camera scale prior exp(−10 s)².
"""

from __future__ import annotations

import math
from typing import Dict, Optional

import torch
import torch.nn.functional as F

from ..camera import DEFAULT_CROP_SIZE, DEFAULT_FOCAL, weak_perspective_to_translation
from ..nbv.limbs import LIMB_FLIP_PERMUTATION

CAM_PRIOR_SHARPNESS = 10.0  # SPIN / PARE: exp(−10 s) penalises scales near and below 0
MIN_CAM_SCALE = 1e-2  # keeps t_z = 2f/(S s) finite while the head is untrained
PELVIS = 0


def contrastive_loss(queries: torch.Tensor, target_rows: torch.Tensor, bank_rows: torch.Tensor,
                     background: torch.Tensor, adjacency: torch.Tensor, num_orientations: int,
                     temperature: float = 0.07, background_weight: float = 0.005,
                     mirror: Optional[torch.Tensor] = None, mirror_weight: float = 1.0
                     ) -> torch.Tensor:
    """queries [Q, D] (unit); target_rows [Q] int64 (kernel·O + orientation); bank_rows
    [N·O, D]; background [M, D]; adjacency [N, N] bool (1-ring, False on the diagonal) →
    mean cross-entropy (scalar; 0 when Q = 0).

    mirror [N, N] bool (``mirror_limb_mask``) with mirror_weight w: the rows of the kernels on
    the query's mirror limb count w times in the softmax's denominator (log w added to their
    logits), hard negatives for the left/right confusion; w = 1 (or no mask) is the release."""
    if queries.shape[0] == 0:
        return queries.sum() * 0.0
    O, NO = num_orientations, bank_rows.shape[0]
    # one product against the bank rows and the queue, scaled and offset in place (the product's
    # backward needs its inputs, not its output); the 1-ring masked in place through an
    # [Q, N, O] view of the bank columns: no [Q, N·O] mask, no concatenation
    classes = torch.cat([bank_rows, background.to(bank_rows.dtype)]).to(queries.dtype)
    logits = queries @ classes.T  # Q x (N·O + M)
    bias = torch.zeros(classes.shape[0], dtype=logits.dtype, device=logits.device)
    bias[NO:] = math.log(background_weight)
    logits.mul_(1.0 / temperature).add_(bias)
    kernel = target_rows // O
    rows = logits[:, :NO].unflatten(1, (NO // O, O))  # Q x N x O, a view
    if mirror is not None and mirror_weight != 1.0:
        rows.add_(mirror[kernel][:, :, None].to(logits.dtype) * math.log(mirror_weight))
    rows.masked_fill_(adjacency[kernel][:, :, None], float("-inf"))
    return F.cross_entropy(logits, target_rows)


def repulsion_loss(background_features: torch.Tensor, valid: torch.Tensor,
                   bank_rows: torch.Tensor) -> torch.Tensor:
    """Mean cosine of background features [P, D] (where ``valid`` [P]) to every bank row
    [N·O, D] (scalar; 0 when none is valid)."""
    x = F.normalize(background_features[valid], dim=-1)
    if x.shape[0] == 0:
        return background_features.sum() * 0.0
    return (x @ bank_rows.T).mean()


def nearest_repulsion_loss(background_features: torch.Tensor, valid: torch.Tensor,
                           bank_rows: torch.Tensor, temperature: float = 0.07) -> torch.Tensor:
    """Mean over the valid background features [P, D] of τ · logsumexp_r(cos(x, row_r) / τ), a
    soft maximum of the cosine to the bank rows [N·O, D] (scalar; 0 when none is valid).
    Every feature is scored and the invalid ones weighted 0: no boolean index, no wait for a
    CUDA device."""
    x = F.normalize(background_features, dim=-1)
    soft = temperature * torch.logsumexp(x @ bank_rows.T / temperature, dim=1)
    w = valid.to(soft.dtype)
    return (soft * w).sum() / w.sum().clamp(min=1.0)


def background_classification_loss(background_features: torch.Tensor, valid: torch.Tensor,
                                   bank_rows: torch.Tensor, background_model: torch.Tensor,
                                   temperature: float = 0.07) -> torch.Tensor:
    """Mean over the valid background features [P, D] of τ · CE: the cross-entropy, at
    temperature τ, of the background model b [D] (unit) as the target among the classes
    (b, the bank rows [N·O, D]), i.e. τ · logsumexp_c(cos(x, c) / τ) − cos(x, b) (scalar; 0
    when none is valid). Its gradient vanishes once b scores above every row by a few τ."""
    x = F.normalize(background_features[valid], dim=-1)
    if x.shape[0] == 0:
        return background_features.sum() * 0.0
    classes = torch.cat([background_model[None].to(x.dtype), bank_rows.to(x.dtype)])
    logits = x @ classes.T / temperature
    target = torch.zeros(x.shape[0], dtype=torch.long, device=x.device)
    return temperature * F.cross_entropy(logits, target)


def mirror_limb_mask(kernel_limb: torch.Tensor) -> torch.Tensor:
    """[N, N] bool: kernel j lies on the mirror limb of kernel i's limb (left calf → the right
    calf's kernels); a limb that is its own mirror (the torso, head included) has none.
    kernel_limb [N] int64 (``NeuralBodyVolume.kernel_limb``)."""
    flip = torch.as_tensor(LIMB_FLIP_PERMUTATION, device=kernel_limb.device)
    own = kernel_limb
    sided = flip[own] != own
    return (flip[own][:, None] == own[None, :]) & sided[:, None]


def foreground_background_loss(foreground: torch.Tensor, fg_valid: torch.Tensor,
                               background: torch.Tensor, bg_valid: torch.Tensor,
                               bank_rows: torch.Tensor, background_model: torch.Tensor,
                               temperature: float = 0.07) -> torch.Tensor:
    """The fitter's foreground / background decision as a binary cross-entropy on pixels.

    A pixel feature x scores as the person by m(x) = logsumexp_r(cos(x, row_r) / τ) −
    cos(x, b) / τ (a soft best bank row against the background model b [D], unit); body pixels
    foreground [P, D] (where fg_valid [P]) are pushed to m > 0, background pixels background
    [P', D] (where bg_valid) to m < 0: the mean of softplus(−m) over the first and of
    softplus(m) over the second, averaged (either side 0 when it has no valid pixel)."""
    b = background_model.to(bank_rows.dtype)

    def margin(x):
        x = F.normalize(x, dim=-1)
        return torch.logsumexp(x @ bank_rows.T / temperature, dim=1) - x @ b / temperature

    fg, bg = foreground[fg_valid], background[bg_valid]
    out = foreground.sum() * 0.0 + background.sum() * 0.0
    if fg.shape[0]:
        out = out + 0.5 * F.softplus(-margin(fg)).mean()
    if bg.shape[0]:
        out = out + 0.5 * F.softplus(margin(bg)).mean()
    return out


def halo_map(kernel_map: torch.Tensor, px: int) -> torch.Tensor:
    """Boolean [B, h, w]: the off-body pixels (``kernel_map`` < 0) within ``px`` pixels
    (chessboard distance) of the person."""
    off = kernel_map < 0
    m = (~off)[:, None].float()
    for _ in range(px):
        m = F.max_pool2d(m, 3, stride=1, padding=1)
    return (m[:, 0] > 0) & off


def project_weak_perspective(joints: torch.Tensor, cam: torch.Tensor) -> torch.Tensor:
    """joints [B, J, 3] (body frame, rooted anywhere) and cam [B, 3] (s, tx, ty) → 2D [B, J, 2]
    in units of half the crop around its centre, through the perspective camera the weak-
    perspective one stands for: t = (tx, ty, 2 f / (S s)), f / S = 5000 / 320."""
    s = cam[:, :1].clamp(min=MIN_CAM_SCALE)
    t = weak_perspective_to_translation(torch.cat([s, cam[:, 1:]], dim=-1))  # B x 3
    f_half = 2.0 * DEFAULT_FOCAL / DEFAULT_CROP_SIZE  # focal in units of half the crop
    p = joints + t[:, None]
    return f_half * p[..., :2] / p[..., 2:3]


def regression_losses(pred_rotmats: torch.Tensor, pred_betas: torch.Tensor, pred_cam: torch.Tensor,
                      pred_joints: torch.Tensor, batch: Dict[str, torch.Tensor],
                      crop_size: int) -> Dict[str, torch.Tensor]:
    """Unweighted regression terms (scalars).

    pred_rotmats [B, 24, 3, 3]; pred_betas [B, 10]; pred_cam [B, 3]; pred_joints [B, 24, 3]
    (the NBV's joints for the predicted pose and β, no translation). batch: ``pose`` [B, 72]
    axis-angle, ``betas`` [B, 10], ``smpl_joints3d`` [B, 24, 4], ``smpl_joints2d`` [B, 24, 3]
    (crop pixels, visibility), ``has_smpl`` and ``has_smpl_joints`` [B].
    """
    from ..body.rotations import axis_angle_to_matrix

    has_smpl = batch["has_smpl"].float()
    has_j = batch["has_smpl_joints"].float()
    gt_rot = axis_angle_to_matrix(batch["pose"].float().reshape(-1, 24, 3))
    pose = _masked_mean(((pred_rotmats - gt_rot) ** 2).flatten(1).mean(1), has_smpl)
    betas = _masked_mean(((pred_betas - batch["betas"].float()) ** 2).mean(1), has_smpl)
    gt3 = batch["smpl_joints3d"][..., :3].float()
    rel_pred = pred_joints - pred_joints[:, PELVIS:PELVIS + 1]
    rel_gt = gt3 - gt3[:, PELVIS:PELVIS + 1]
    j3 = _masked_mean(((rel_pred - rel_gt) ** 2).sum(-1).mean(1), has_j)
    gt2 = batch["smpl_joints2d"].float()
    half = crop_size / 2.0
    gt_xy = (gt2[..., :2] - (crop_size - 1) / 2.0) / half
    vis = gt2[..., 2]
    pr_xy = project_weak_perspective(pred_joints, pred_cam)
    err2 = ((pr_xy - gt_xy) ** 2).sum(-1) * vis
    j2 = err2.sum() / vis.sum().clamp(min=1.0)
    cam = (torch.exp(-CAM_PRIOR_SHARPNESS * pred_cam[:, 0]) ** 2).mean()
    return {"joints3d": j3, "joints2d": j2, "pose": pose, "betas": betas, "cam_scale": cam}


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (values * mask).sum() / mask.sum().clamp(min=1.0)


def kernel_queries(sums: torch.Tensor, counts: torch.Tensor):
    """Per-image kernel queries from per-image id sums [B, R, D] and counts [B, R] →
    (queries [Q, D] unit, target_rows [Q] int64) for every (image, row) with count > 0."""
    b, r = torch.nonzero(counts > 0, as_tuple=True)
    q = F.normalize(sums[b, r] / counts[b, r, None], dim=-1)
    return q, r

