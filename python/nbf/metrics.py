"""Pose metrics: MPJPE, PA-MPJPE (similarity Procrustes) and PCKh@0.5, under two protocols.

Inputs are the 14 LSP-order evaluation joints (``nbf.body.constants.LSP_JOINT_NAMES``) in
metres; MPJPE and PA-MPJPE come out in millimetres, PCKh as a percentage. Everything is
batched torch (any device); the Procrustes solve runs in float64.

Protocols (``docs/method.md``, evaluation):

* ``"standard"`` (default): every one of the 14 joints counts; each sample's error is the mean
  over its joints and the dataset's is the mean over samples; prediction and ground truth are
  each rooted at their own pelvis (given by the caller, else the mid-point of their two hips).
* ``"release"``: the released 3DNBF evaluation's choices: joints that are not visible (outside
  the box or under the occluder) are left out, the mean is pooled over the visible
  (sample, joint) pairs, and the ground truth is rooted at its pelvis while the prediction is
  rooted at the mid-point of its hips. The Procrustes alignment then uses the visible joints.

PCKh@0.5 is computed on whatever coordinates it is given (the report uses 2D crop pixels): a
joint is correct when its error is below 0.5 × the ground-truth head segment (neck → head top).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch

from .body.constants import LSP_JOINT_NAMES

PROTOCOLS = ("standard", "release")
M_TO_MM = 1000.0
PCKH_THRESHOLD = 0.5
_LSP = {n: i for i, n in enumerate(LSP_JOINT_NAMES)}
LSP_HIPS = (_LSP["left_hip"], _LSP["right_hip"])
LSP_NECK, LSP_HEAD_TOP = _LSP["neck"], _LSP["head_top"]
NUM_EVAL_JOINTS = len(LSP_JOINT_NAMES)


def _check_joints(name: str, x: torch.Tensor, dims=(2, 3)) -> None:
    if x.ndim != 3 or x.shape[1] != NUM_EVAL_JOINTS or x.shape[2] not in dims:
        raise ValueError(f"{name} must be [B, {NUM_EVAL_JOINTS}, {'|'.join(map(str, dims))}] "
                         f"(LSP-14 joints), got shape {tuple(x.shape)}")


def mid_hip(joints: torch.Tensor) -> torch.Tensor:
    """Mid-point of the two LSP hips. joints [B, 14, d] → [B, d]."""
    return joints[:, list(LSP_HIPS)].mean(1)


def _umeyama(pred: torch.Tensor, target: torch.Tensor, weights: Optional[torch.Tensor]):
    """The weighted least-squares similarity target ≈ s · R (pred − mx) + my, in float64:
    (s [B], R [B, 3, 3] a rotation, mx [B, 1, 3], my [B, 1, 3])."""
    x, y = pred.double(), target.double()
    w = torch.ones(x.shape[:2], dtype=x.dtype, device=x.device) if weights is None \
        else weights.to(x)
    w = w / w.sum(1, keepdim=True).clamp_min(1e-12)  # B x J
    mx = (w[..., None] * x).sum(1, keepdim=True)
    my = (w[..., None] * y).sum(1, keepdim=True)
    xc, yc = x - mx, y - my
    cov = torch.einsum("bj,bjc,bjd->bcd", w, yc, xc)  # B x 3 x 3, Σ w y xᵀ
    U, S, Vh = torch.linalg.svd(cov)
    d = torch.sign(torch.linalg.det(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones_like(S)
    D[:, -1] = d
    R = U @ torch.diag_embed(D) @ Vh
    var_x = (w * (xc ** 2).sum(-1)).sum(1).clamp_min(1e-24)
    return (S * D).sum(1) / var_x, R, mx, my


def procrustes_align(pred: torch.Tensor, target: torch.Tensor,
                     weights: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``pred`` moved by the similarity (scale, rotation, translation) that best fits it to
    ``target`` in the weighted least-squares sense (Umeyama; reflections excluded).

    pred, target [B, J, 3]; weights [B, J] ≥ 0 (None: all 1; a sample needs ≥ 3 joints of
    positive weight for a unique rotation). → [B, J, 3] in pred's dtype.
    """
    s, R, mx, my = _umeyama(pred, target, weights)
    aligned = s[:, None, None] * (pred.double() - mx) @ R.transpose(1, 2) + my
    return aligned.to(pred.dtype)


def procrustes_rotation_deg(pred: torch.Tensor, target: torch.Tensor,
                            weights: Optional[torch.Tensor] = None) -> torch.Tensor:
    """The angle (degrees, [B] float64) of the rotation ``procrustes_align`` applies: how far
    the predicted skeleton is turned as a whole from the truth. PA-MPJPE forgives this part
    of the error and MPJPE does not; near 180° it is a front/back confusion."""
    R = _umeyama(pred, target, weights)[1]
    cos = ((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.arccos(cos))


def facing_spread_deg(global_orient: torch.Tensor) -> float:
    """Circular standard deviation (degrees) of the horizontal facing direction of a batch of
    root rotations [B, 3, 3] (camera frame, OpenCV axes; the root frame's z axis is where the
    body faces): near 0 while a regressor answers one direction for every image."""
    fwd = global_orient[:, :, 2].double()
    yaw = torch.atan2(fwd[:, 0], fwd[:, 2])
    r = float(torch.stack([yaw.cos().mean(), yaw.sin().mean()]).norm().clamp(1e-12, 1.0))
    return math.degrees(math.sqrt(max(0.0, -2.0 * math.log(r))))


def joint_errors(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Euclidean error per joint. [B, J, d] × 2 → [B, J]."""
    return torch.linalg.vector_norm(pred - target, dim=-1)


def pckh(pred: torch.Tensor, target: torch.Tensor, visible: Optional[torch.Tensor] = None,
         threshold: float = PCKH_THRESHOLD) -> torch.Tensor:
    """Correct-keypoint flags [B, 14] (bool): error < threshold × ‖neck − head top‖ of the
    ground truth. pred, target [B, 14, d]; ``visible`` only masks the result (False where
    not visible) — averaging is the caller's protocol."""
    _check_joints("pred", pred)
    _check_joints("target", target)
    head = joint_errors(target[:, [LSP_NECK]], target[:, [LSP_HEAD_TOP]])  # B x 1
    ok = joint_errors(pred, target) < threshold * head
    return ok if visible is None else ok & visible.bool()


@dataclass(frozen=True)
class JointMetrics:
    """Per-dataset values (mm, mm, %) and the count each averages over; ``per_sample_*`` [B]
    (NaN where a sample has no counted joint)."""

    mpjpe: float
    pa_mpjpe: float
    pckh: float
    num_samples: int
    num_joints: int
    per_sample_mpjpe: torch.Tensor
    per_sample_pa_mpjpe: torch.Tensor

    def as_dict(self) -> dict:
        return dict(mpjpe=self.mpjpe, pa_mpjpe=self.pa_mpjpe, pckh=self.pckh,
                    n=self.num_samples, joints=self.num_joints)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-sample mean over masked joints [B] (NaN where none)."""
    m = mask.to(values.dtype)
    return (values * m).sum(1) / m.sum(1).where(m.sum(1) > 0, torch.nan)


def evaluate_joints(pred: torch.Tensor, target: torch.Tensor, protocol: str = "standard",
                    visible: Optional[torch.Tensor] = None,
                    pred_pelvis: Optional[torch.Tensor] = None,
                    target_pelvis: Optional[torch.Tensor] = None,
                    pred_2d: Optional[torch.Tensor] = None,
                    target_2d: Optional[torch.Tensor] = None) -> JointMetrics:
    """MPJPE / PA-MPJPE (mm) and PCKh@0.5 (%) of predicted 3D joints against the truth.

    pred, target [B, 14, 3] (m, camera frame); visible [B, 14] (bool; needed by "release",
    ignored by "standard"); pred_pelvis, target_pelvis [B, 3] the roots ("standard": default
    mid-hip of each; "release": target_pelvis required-or-mid-hip, the prediction always at
    its mid-hip); pred_2d, target_2d [B, 14, 2] for PCKh (default: on the rooted 3D joints).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    _check_joints("pred", pred, (3,))
    _check_joints("target", target, (3,))
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    B = pred.shape[0]
    if protocol == "release":
        if visible is None:
            raise ValueError("the release protocol masks invisible joints: pass visible [B, 14]")
        if tuple(visible.shape) != (B, NUM_EVAL_JOINTS):
            raise ValueError(f"visible must be [{B}, {NUM_EVAL_JOINTS}], got {tuple(visible.shape)}")
        mask = visible.bool()
        pred_root = mid_hip(pred)
    else:
        mask = torch.ones(B, NUM_EVAL_JOINTS, dtype=torch.bool, device=pred.device)
        pred_root = mid_hip(pred) if pred_pelvis is None else pred_pelvis
    target_root = mid_hip(target) if target_pelvis is None else target_pelvis
    p = pred - pred_root[:, None]
    t = target - target_root[:, None]
    err = joint_errors(p, t) * M_TO_MM
    pa_err = joint_errors(procrustes_align(p, t, mask.to(p.dtype)), t) * M_TO_MM
    if pred_2d is not None and target_2d is not None:
        correct = pckh(pred_2d, target_2d)
    else:
        correct = pckh(p, t)
    per_mpjpe, per_pa = _masked_mean(err, mask), _masked_mean(pa_err, mask)
    n_joints = int(mask.sum())
    if protocol == "release":  # pooled over visible (sample, joint) pairs
        pooled = lambda v: float((v * mask).sum() / max(n_joints, 1))  # noqa: E731
        mp, pa, pc = pooled(err), pooled(pa_err), 100.0 * pooled(correct.to(err.dtype))
    else:  # per-sample means, then the mean over samples
        mp, pa = float(per_mpjpe.mean()), float(per_pa.mean())
        pc = 100.0 * float(correct.to(err.dtype).mean(1).mean())
    return JointMetrics(mpjpe=mp, pa_mpjpe=pa, pckh=pc, num_samples=B, num_joints=n_joints,
                        per_sample_mpjpe=per_mpjpe, per_sample_pa_mpjpe=per_pa)
