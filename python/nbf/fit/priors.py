"""Pose and shape priors of the fitter (docs/method.md section 6: VPoser cannot be had here).

* ``angle_limit_prior``: squared excess (radians²) of each joint's local Euler XYZ angles
  beyond ``nbf.body.constants.ANGLE_LIMITS_DEG`` (of the nearer of a rotation's two Euler
  triples), summed over joints and axes.
* ``bend_prior``: SMPLify's elbow/knee prior, Σ exp(sign·θ)² on the axis-angle components
  that bend elbows and knees the wrong way (left elbow +y, right elbow −y, knees −x).
* ``betas_prior``: Σ β².
* ``GMMPrior`` / ``load_gmm_prior``: SMPLify's mixture of Gaussians on the 69 body-pose
  axis-angle numbers, in its "max mixture" form: min_k ½ (x − μ_k)ᵀ Σ_k⁻¹ (x − μ_k) −
  log(w_k / ((2π)^{d/2} √det Σ_k)). File layout of ``gmm_08.pkl``: a pickled dict with
  ``means`` [K, 69], ``covars`` [K, 69, 69], ``weights`` [K].
* ``rotation_anchor_prior``: Σ ‖R − R₀‖²_F over a set of rotations (4 (1 − cos θ) each, θ the
  angle between them; 2θ² for small θ): keeps a fit near its starting point where the
  likelihood says little (a stand-in for the paper's VPoser, which cannot be had here).
* ``limb_depth_prior``: Σ over the nine limbs of (l_z − l_z⁰)², the change of each limb's
  depth component (its unit direction's camera z) from the fit's start: the one direction
  the features barely see (a limb turned toward the camera renders almost as one turned
  away), held where the start put it unless the likelihood pays for the move.
* ``keypoint_prior``: Geman–McClure ρ(r) = σ² r² / (σ² + r²) per coordinate of the residual
  between projected joints and given 2D keypoints, weighted by their confidences, divided by
  σ² (so each coordinate costs at most 1) and averaged over the confident ones.

Everything is batched and returns [B]; nothing reads tensors back to the host (the fitter
captures its step in a CUDA graph).
"""

from __future__ import annotations

import math
import os
import pickle

import numpy as np
import torch
from torch import nn

from ..body import constants as BC
from ..body.rotations import matrix_to_axis_angle

# SMPLify's bend prior on body_pose axis-angle [B, 23, 3]: (joint of body_pose, axis, sign);
# SMPL's full-pose indices 55, 58, 12, 15 (left/right elbow y, left/right knee x).
BEND_TERMS = ((17, 1, 1.0), (18, 1, -1.0), (3, 0, -1.0), (4, 0, -1.0))
_ASIN_CLAMP = 1.0 - 1e-6  # keeps asin's gradient finite at gimbal lock
_ATAN_EPS = 1e-12  # keeps atan2's gradient finite at (0, 0)


def angle_limits_radians(dtype=torch.float32, device=None) -> torch.Tensor:
    """The limit table of the 23 body joints as [23, 3, 2] radians (lower, upper)."""
    lim = np.zeros((BC.NUM_BODY_JOINTS, 3, 2))
    for name, ranges in BC.ANGLE_LIMITS_DEG.items():
        lim[BC.SMPL_JOINT_NAMES.index(name) - 1] = ranges
    return torch.as_tensor(np.deg2rad(lim), dtype=dtype, device=device)


def matrix_to_euler_xyz(R: torch.Tensor) -> torch.Tensor:
    """Angles (x, y, z) with R = Rx(x) Ry(y) Rz(z). R [..., 3, 3] → [..., 3] radians
    (y in [−π/2, π/2])."""
    y = torch.asin(R[..., 0, 2].clamp(-_ASIN_CLAMP, _ASIN_CLAMP))
    x = torch.atan2(-R[..., 1, 2], R[..., 2, 2] + _ATAN_EPS)
    z = torch.atan2(-R[..., 0, 1], R[..., 0, 0] + _ATAN_EPS)
    return torch.stack([x, y, z], dim=-1)


def rotation_anchor_prior(R: torch.Tensor, R0: torch.Tensor) -> torch.Tensor:
    """Σ ‖R − R₀‖²_F over all but the batch dimension. R, R0 [B, ..., 3, 3] → [B]."""
    return (R - R0).pow(2).flatten(1).sum(1)


def limb_depth_prior(limb_directions: torch.Tensor, start_depth: torch.Tensor) -> torch.Tensor:
    """Σ_l (l_z − l_z⁰)². limb_directions [B, 9, 3] (unit, camera frame); start_depth [B, 9]
    → [B]."""
    return (limb_directions[..., 2] - start_depth).pow(2).sum(-1)


def _wrap(a: torch.Tensor) -> torch.Tensor:
    """Angles to (−π, π] (smooth: atan2 of their sine and cosine)."""
    return torch.atan2(torch.sin(a), torch.cos(a))


def _euler_branches(body_pose_mats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A rotation's two Euler XYZ triples, (x, y, z) and (x + π, π − y, z + π): the principal
    one (y in [−π/2, π/2]) and the other, both wrapped to (−π, π]."""
    e = matrix_to_euler_xyz(body_pose_mats)
    alt = _wrap(torch.stack([e[..., 0] + math.pi, math.pi - e[..., 1], e[..., 2] + math.pi],
                            dim=-1))
    return e, alt


def _excess(a: torch.Tensor, limits: torch.Tensor) -> torch.Tensor:
    """Per-axis excess of Euler angles [..., 3] beyond limits [..., 3, 2] (0 inside)."""
    return torch.relu(limits[..., 0] - a) + torch.relu(a - limits[..., 1])


def angle_limit_prior(body_pose_mats: torch.Tensor, limits: torch.Tensor) -> torch.Tensor:
    """Σ squared excess beyond the limits. body_pose_mats [B, 23, 3, 3]; limits [23, 3, 2].

    Every rotation has two Euler XYZ triples, (x, y, z) and (x + π, π − y, z + π);
    ``matrix_to_euler_xyz`` returns the one with y in [−π/2, π/2], but the table lets the
    elbows' and shoulders' y reach past ±90° (an elbow bent 110° reads (155°, −70°, 179°)
    there, (−25°, −110°, −1°) on the other branch). A joint pays the excess of whichever
    triple lies nearer its box."""
    e, alt = _euler_branches(body_pose_mats)
    cost = torch.minimum(_excess(e, limits).pow(2).sum(-1), _excess(alt, limits).pow(2).sum(-1))
    return cost.sum(1)


def angle_limit_excess(body_pose_mats: torch.Tensor, limits: torch.Tensor) -> torch.Tensor:
    """Each joint's largest excess (radians) beyond its limits, [..., 23], read on the triple
    that ``angle_limit_prior`` charges (the nearer of the two): 0 for a rotation that one of
    its Euler triples puts inside the box."""
    e, alt = _euler_branches(body_pose_mats)
    ex_e, ex_a = _excess(e, limits), _excess(alt, limits)
    nearer = ex_e.pow(2).sum(-1) <= ex_a.pow(2).sum(-1)
    return torch.where(nearer, ex_e.amax(-1), ex_a.amax(-1))


def bend_prior(body_pose_aa: torch.Tensor) -> torch.Tensor:
    """SMPLify's elbow/knee prior. body_pose_aa [B, 23, 3] → [B]."""
    # Python-int indexing only: no host-to-device copy inside a captured step
    theta = torch.stack([s * body_pose_aa[:, j, a] for j, a, s in BEND_TERMS], dim=-1)
    return torch.exp(theta).pow(2).sum(-1)


def betas_prior(betas: torch.Tensor) -> torch.Tensor:
    """Σ β². betas [B, L] → [B]."""
    return betas.pow(2).sum(-1)


def pose_axis_angle(body_pose_mats: torch.Tensor) -> torch.Tensor:
    """[B, 23, 3, 3] → axis-angle [B, 23, 3] (the parameterisation SMPLify's priors use)."""
    return matrix_to_axis_angle(body_pose_mats)


class GMMPrior(nn.Module):
    """SMPLify's max-mixture pose prior. Buffers: means [K, d], precisions [K, d, d],
    log_norm [K] = log(w_k / ((2π)^{d/2} √det Σ_k))."""

    def __init__(self, means: np.ndarray, covars: np.ndarray, weights: np.ndarray):
        super().__init__()
        means, covars, weights = (np.asarray(a, dtype=np.float64) for a in (means, covars, weights))
        K = weights.shape[0]
        if means.ndim != 2 or means.shape[0] != K:
            raise ValueError(f"means must be [K, d] with K = {K}, got {means.shape}")
        d = means.shape[1]
        if covars.shape != (K, d, d):
            raise ValueError(f"covars must be [K, d, d] = ({K}, {d}, {d}), got {covars.shape}")
        sign, logdet = np.linalg.slogdet(covars)
        if np.any(sign <= 0) or np.any(weights <= 0):
            raise ValueError("covars must be positive definite and weights positive")
        log_norm = np.log(weights) - 0.5 * d * math.log(2 * math.pi) - 0.5 * logdet
        self.register_buffer("means", torch.as_tensor(means, dtype=torch.float32))
        precisions = np.linalg.inv(covars)
        self.register_buffer("precisions", torch.as_tensor(precisions, dtype=torch.float32))
        self.register_buffer("log_norm", torch.as_tensor(log_norm, dtype=torch.float32))

    @property
    def dim(self) -> int:
        return self.means.shape[1]

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        """pose [B, d] (69 body-pose axis-angle numbers for SMPLify's file) → [B]."""
        if pose.shape[-1] != self.dim:
            raise ValueError(f"pose must end in {self.dim}, got shape {tuple(pose.shape)}")
        diff = pose[:, None] - self.means  # B x K x d
        quad = torch.einsum("bki,kij,bkj->bk", diff, self.precisions, diff)
        return (0.5 * quad - self.log_norm).min(dim=1).values


def load_gmm_prior(path: str | os.PathLike) -> GMMPrior:
    """Read an SMPLify-format GMM pickle (``gmm_08.pkl``: means, covars, weights)."""
    if not os.path.exists(path):
        raise FileNotFoundError(f"GMM prior file not found: {path}")
    with open(path, "rb") as fh:
        try:
            data = pickle.load(fh, encoding="latin1")  # SMPLify's file is a Python 2 pickle
        except Exception as exc:
            raise ValueError(f"{path}: not a readable GMM pickle ({exc})") from exc
    if not isinstance(data, dict) or not {"means", "covars", "weights"} <= set(data):
        raise ValueError(f"{path}: expected a dict with means, covars and weights")
    return GMMPrior(data["means"], data["covars"], data["weights"])


def project(points: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
    """Pinhole projection. points [B, J, 3] (camera frame), intrinsics [B, 4] → [B, J, 2]."""
    z = points[..., 2:].clamp(min=1e-6)
    uv = points[..., :2] / z
    return uv * intrinsics[:, None, :2] + intrinsics[:, None, 2:]


def geman_mcclure(residual: torch.Tensor, sigma: float) -> torch.Tensor:
    """ρ(r) = σ² r² / (σ² + r²), elementwise."""
    r2 = residual.pow(2)
    return sigma ** 2 * r2 / (sigma ** 2 + r2)


def keypoint_prior(joints: torch.Tensor, keypoints: torch.Tensor, intrinsics: torch.Tensor,
                   sigma: float) -> torch.Tensor:
    """Robust 2D keypoint term [B] (module doc).

    joints [B, J, 3] camera frame; keypoints [B, J, 3] (u, v, confidence) in the pixel frame
    of ``intrinsics`` [B, 4]; sigma in those pixels."""
    uv = project(joints, intrinsics)
    conf = keypoints[..., 2]
    rho = geman_mcclure(uv - keypoints[..., :2], sigma).sum(-1) / sigma ** 2
    return (conf * rho).sum(-1) / (2.0 * conf.sum(-1)).clamp(min=1e-6)
