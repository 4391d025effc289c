"""The whole inference: the network (feature map, and the regression init averaged over views
of the crop), then fitting.

``NBFPipeline(net, bank, nbv, body_model)`` takes network-ready crops [B, 3, S, S] and their
crop cameras [B, 4] and returns the regression init and the fitted result side by side, so
every caller (``nbf fit``, ``nbf demo``, ``nbf eval``) compares them the same way.

The regression head predicts a weak-perspective camera (s, tx, ty); it becomes a perspective
translation with the crop's own focal length, t = (tx, ty, 2 f / (S s)) (``nbf.camera``), and
the fitter works in the feature map's camera (``feature_map_intrinsics``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

import torch

from ..body.rotations import rot6d_to_matrix
from ..camera import (feature_map_intrinsics, mirror_pose, mirror_rotations,
                      weak_perspective_to_translation)
from ..model.unet import OUTPUT_STRIDE
from ..nbv import NeuralBodyVolume
from .fitter import FitConfig, Fitter, FitResult

# FitConfig.fill_view: squares of FILL_SIDE × the crop side (the paper's larger occluder, 80 px
# at 224) on a FILL_GRID × FILL_GRID grid spanning the crop, painted over one at a time
FILL_GRID, FILL_SIDE = 4, 0.36


@dataclass(frozen=True)
class Regression:
    """The network's own estimate (camera frame, m): global_orient [B, 3, 3], body_pose
    [B, 23, 3, 3], betas [B, L], transl [B, 3], joints [B, 24, 3], joints_lsp [B, 14, 3]."""

    global_orient: torch.Tensor
    body_pose: torch.Tensor
    betas: torch.Tensor
    transl: torch.Tensor
    joints: torch.Tensor
    joints_lsp: torch.Tensor


@dataclass(frozen=True)
class PipelineOutput:
    """``init`` the regression, ``fit`` the fitted result (``None`` when fitting was skipped),
    ``features`` the observed feature map [B, D, S/4, S/4] the fit was scored on, ``second``
    the second start the fit was given (global_orient, body_pose, betas, transl; ``None``
    without one); ``view`` [B] int64: with ``FitConfig.fill_view`` the painted square each
    sample was fitted in (``NBFPipeline.fill_view``; −1: the crop itself), else ``None``."""

    init: Regression
    fit: Optional[FitResult]
    features: torch.Tensor
    second: Optional[tuple] = None
    view: Optional[torch.Tensor] = None


class NBFPipeline:
    """Network + fitter. ``bank`` is the trained ``nbf.model.FeatureBank``; ``nbv`` must be the
    volume it was trained with (same kernels and orientation bins); ``body_model`` gives the
    14 evaluation joints; ``gmm``: an optional ``nbf.fit.priors.GMMPrior``
    (``nbf.fit.load_gmm_prior``) the fitter adds with ``config.gmm_weight``."""

    def __init__(self, net, bank, nbv: NeuralBodyVolume, body_model,
                 config: FitConfig = FitConfig(), gmm=None):
        if bank.features.shape[:2] != (nbv.num_kernels, nbv.num_orientations):
            raise ValueError(f"the bank holds {tuple(bank.features.shape[:2])} (kernels, bins), "
                             f"the NBV {nbv.num_kernels} x {nbv.num_orientations}")
        self.net, self.bank, self.nbv, self.body_model = net.eval(), bank, nbv, body_model
        self.config = config
        self.fitter = Fitter(nbv, bank.features.float(), bank.background_feature().float(),
                             config, body_model=body_model,
                             gmm=gmm.to(nbv.rest_means.device) if gmm is not None else None)

    @classmethod
    def from_pretrained(cls, path=None, device="cpu", config: FitConfig = FitConfig(),
                        gmm=None) -> "NBFPipeline":
        """The pipeline of a file written by ``nbf.train.checkpoint.export_pretrained`` (default:
        the network shipped in the package); the NBV is rebuilt from the settings it records."""
        from ..body import load_template
        from ..model import load_pretrained
        from ..model.net import PRETRAINED_PATH

        net, bank = load_pretrained(path, map_location="cpu")
        blob = torch.load(path or PRETRAINED_PATH, map_location="cpu", weights_only=True)
        body = load_template()
        nbv = NeuralBodyVolume.from_settings(body, blob["nbv"])
        dev = torch.device(device)
        return cls(net.to(dev), bank.to(dev), nbv.to(dev), body.to(dev), config, gmm)

    @property
    def device(self) -> torch.device:
        return self.nbv.rest_means.device

    @torch.no_grad()
    def regress(self, images: torch.Tensor, crop_intrinsics: torch.Tensor):
        """(Regression, features [B, D, h, w]) of crops [B, 3, S, S] with cameras [B, 4]. With
        ``config.flip_regression`` the regression is the mean of the crops' own and their
        mirrored regression (``mirrored_regression``; ``average_regressions``), and with
        ``config.regression_roll`` / ``regression_zoom`` of the turned and scaled views'
        (``view_regression``) too (their median with ``config.regression_average``): the
        network runs once per view, and the features are the crops' own."""
        return self._regression(images, crop_intrinsics)[:2]

    @torch.no_grad()
    def _regression(self, images: torch.Tensor, crop_intrinsics: torch.Tensor):
        """``regress``'s (regression, features) and the mirrored regression it averaged in
        (None without ``config.flip_regression``)."""
        reg, feats = self._regress(images, crop_intrinsics)
        c = self.config
        mirrored = self.mirrored_regression(images, crop_intrinsics) if c.flip_regression \
            else None
        views = [reg] + ([mirrored] if mirrored is not None else [])
        extra = []  # (roll, zoom) of the turned and scaled views
        if c.regression_roll:
            extra += [(c.regression_roll, 1.0), (-c.regression_roll, 1.0)]
        if c.regression_zoom != 1:
            extra.append((0.0, c.regression_zoom))
        for roll, zoom in extra:
            views.append(self.view_regression(images, crop_intrinsics, roll, zoom))
            if c.flip_regression:
                views.append(self.view_regression(images, crop_intrinsics, roll, zoom,
                                                  mirror=True))
        if len(views) > 1:
            reg = self.average_regressions(*views, median=c.regression_average == "median")
        return reg, feats, mirrored

    @torch.no_grad()
    def _regress(self, images: torch.Tensor, crop_intrinsics: torch.Tensor):
        """``regress`` of the network alone, one pass."""
        _check_inputs(images, crop_intrinsics)
        out = self.net(images)
        R = rot6d_to_matrix(out.pose6d.float())
        # the helper takes one focal length and crops may differ: f = 1, then t_z times each f
        transl = weak_perspective_to_translation(out.cam.float(), focal=1.0,
                                                 crop_size=images.shape[-1])
        transl = torch.cat([transl[:, :2], transl[:, 2:] * crop_intrinsics[:, :1].float()], 1)
        betas = out.betas.float()
        posed = self.body_model(betas=betas, global_orient=R[:, :1], body_pose=R[:, 1:],
                                transl=transl)
        reg = Regression(global_orient=R[:, 0], body_pose=R[:, 1:], betas=betas, transl=transl,
                         joints=posed.joints, joints_lsp=posed.joints_lsp)
        return reg, out.features.float()

    def __call__(self, images: torch.Tensor, crop_intrinsics: torch.Tensor,
                 fit: bool = True) -> PipelineOutput:
        """Regression (averaged over views as ``regress`` says), then
        (``fit``) fitting from it. images [B, 3, S, S] (normalised like the training crops);
        crop_intrinsics [B, 4] (fx, fy, cx, cy in crop pixels)."""
        reg, feats, mirrored = self._regression(images, crop_intrinsics)
        if not fit:
            return PipelineOutput(init=reg, fit=None, features=feats)
        K = feature_map_intrinsics(crop_intrinsics.float(), stride=OUTPUT_STRIDE)
        start, view = reg, None
        if self.config.fill_view:
            images, view, start, feats = self._search_views(images, crop_intrinsics, reg, feats)
        second = None
        # two_hypotheses already fits a second row per sample (the init's flip): it replaces
        # the mirrored start
        if self.config.second_start == "mirror" and not self.config.two_hypotheses:
            m = mirrored if mirrored is not None and view is None else \
                self.mirrored_regression(images, crop_intrinsics)
            second = (m.global_orient, m.body_pose, m.betas, m.transl)
        res = self.fitter.fit(feats, K, start.global_orient, start.body_pose, start.betas,
                              start.transl, second=second)
        return PipelineOutput(init=reg, fit=res, features=feats, second=second, view=view)

    @torch.no_grad()
    def fill_view(self, images: torch.Tensor, crop_intrinsics: torch.Tensor, reg: Regression,
                  features: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(crops [B, 3, S, S], view [B] int64): per sample the crop, or the crop with one
        square of a FILL_GRID × FILL_GRID grid painted with the normalised zero (the mean
        colour), view the square's index (row-major; −1: none). ``reg``: the crops'
        regression; ``features``: the crops' feature map (computed here when
        ``config.fill_loss_drop`` needs it and it is not given).

        For each painted view v the margin is L(reg | F_v) − L(reg_v | F_v): how much better
        the view's own regression reg_v explains the view's features F_v than the crop's
        regression does (``Fitter.start_loss``; one feature map, so the painted pixels count
        the same for both). The view of the largest margin is taken where that margin exceeds
        ``config.fill_margin``. An occluder that misleads the network (features and regression
        together, so that the crop's loss cannot tell) loses its hold once painted over; on a
        clean crop painting over the body only removes evidence, and the margin stays small.
        With a finite ``config.fill_loss_drop`` a view is also required to lower the crop
        regression's loss, L(reg | F_v) < L(reg | F) − fill_loss_drop: removed evidence the
        regression explained raises it (a clean crop's body), a misleading occluder's
        features lower it once painted over."""
        if features is None and math.isfinite(self.config.fill_loss_drop):
            features = self._regress(images, crop_intrinsics)[1]
        out, view, _, _ = self._search_views(images, crop_intrinsics, reg, features)
        return out, view

    @torch.no_grad()
    def _search_views(self, images: torch.Tensor, crop_intrinsics: torch.Tensor,
                      reg: Regression, features: Optional[torch.Tensor]
                      ) -> tuple[torch.Tensor, torch.Tensor, Optional[Regression],
                                 Optional[torch.Tensor]]:
        """``fill_view``'s search, which also keeps each sample's chosen view's regression
        and feature map (the crop's own, ``reg`` and ``features``, where no view is taken), so
        that the fit needs no second pass of the network over the chosen views; without
        ``features`` (only the crops and views wanted) those two are None."""
        S = images.shape[-1]
        side = round(FILL_SIDE * S)
        K = feature_map_intrinsics(crop_intrinsics.float(), stride=OUTPUT_STRIDE)
        pose = (reg.global_orient, reg.body_pose, reg.betas, reg.transl)
        B = images.shape[0]
        best = torch.full((B,), self.config.fill_margin, device=images.device)
        view = torch.full((B,), -1, dtype=torch.long, device=images.device)
        drop = self.config.fill_loss_drop
        if math.isfinite(drop):
            ceiling = self.fitter.start_loss(features, K, *pose) - drop
        kept = None if features is None else dict(_fields(reg), features=features)
        corners = torch.linspace(0, S - side, FILL_GRID).round().long().tolist()
        for v, (y, x) in enumerate((y, x) for y in corners for x in corners):
            painted = images.clone()
            painted[:, :, y:y + side, x:x + side] = 0.0
            r, f = self._regress(painted, crop_intrinsics)
            held = self.fitter.start_loss(f, K, *pose)
            margin = held - self.fitter.start_loss(f, K, r.global_orient, r.body_pose, r.betas,
                                                   r.transl)
            better = margin > best
            if math.isfinite(drop):
                better &= held < ceiling
            best = torch.where(better, margin, best)
            view = torch.where(better, torch.full_like(view, v), view)
            if kept is not None:
                new = dict(_fields(r), features=f)
                kept = {k: torch.where(better.view(-1, *([1] * (t.dim() - 1))), new[k], t)
                        for k, t in kept.items()}
        out = images.clone()
        for v, (y, x) in enumerate((y, x) for y in corners for x in corners):
            hit = (view == v).view(-1, 1, 1, 1)
            out[:, :, y:y + side, x:x + side] = torch.where(
                hit, torch.zeros((), dtype=out.dtype, device=out.device),
                out[:, :, y:y + side, x:x + side])
        if kept is None:
            return out, view, None, None
        feats = kept.pop("features")
        return out, view, Regression(**kept), feats

    @torch.no_grad()
    def mirrored_regression(self, images: torch.Tensor, crop_intrinsics: torch.Tensor
                            ) -> Regression:
        """The regression of the horizontally mirrored crops, mirrored back into the crops'
        camera: a second estimate of the same person whose errors differ from the first's
        (the network is not mirror-equivariant), e.g. when an occluder misleads it.

        The mirrored crop is the scene reflected by M = diag(−1, 1, 1) seen with cx' = S − 1 −
        cx; its estimate reflected back has global orientation M R M, the pose mirrored
        left/right (``nbf.camera.mirror_pose``) and its root joint at M·root, i.e.
        t = M·root' − (root' − t') for the mirrored estimate's root' and t'."""
        S = images.shape[-1]
        Km = crop_intrinsics.clone()
        Km[:, 2] = (S - 1) - crop_intrinsics[:, 2]
        r, _ = self._regress(images.flip(-1), Km)
        root = r.joints[:, 0]
        # M·root' as a sign flip of x (no constant copied to the device on every call)
        return self._moved(r, mirror_rotations(r.global_orient), mirror_pose(r.body_pose),
                           torch.cat([-root[:, :1], root[:, 1:]], 1))

    @torch.no_grad()
    def view_regression(self, images: torch.Tensor, crop_intrinsics: torch.Tensor,
                        roll: float = 0.0, zoom: float = 1.0, mirror: bool = False
                        ) -> Regression:
        """The regression of the crops turned by ``roll`` degrees (clockwise on screen, y
        down) and scaled by ``zoom`` about their centre c = ((S − 1)/2, (S − 1)/2), brought
        back into the crops' camera; ``mirror``: of that view's mirror (``mirrored_regression``).

        The view (``view_crops``; its uncovered border the normalised zero, the mean colour)
        is the same camera rolled about its optical axis by R, with focal length zoom · f: the
        view's estimate turned back by Rᵀ (global orientation Rᵀ G, root joint Rᵀ · root) is an
        estimate in the crops' camera."""
        view, Kv, R3 = view_crops(images, crop_intrinsics, roll, zoom)
        r = self.mirrored_regression(view, Kv) if mirror else self._regress(view, Kv)[0]
        if roll == 0:
            return r
        R3 = R3.to(r.global_orient)
        return self._moved(r, R3.T @ r.global_orient, r.body_pose, r.joints[:, 0] @ R3)

    def _moved(self, r: Regression, global_orient: torch.Tensor, body_pose: torch.Tensor,
               root: torch.Tensor) -> Regression:
        """``r``'s body (its β) posed by ``global_orient`` / ``body_pose`` with its root joint
        at ``root`` [B, 3]: the translation is the root less the shape's root offset, which
        the global orientation does not move (it turns the body about that joint)."""
        transl = root - (r.joints[:, 0] - r.transl)
        posed = self.body_model(betas=r.betas, global_orient=global_orient[:, None],
                                body_pose=body_pose, transl=transl)
        return Regression(global_orient=global_orient, body_pose=body_pose, betas=r.betas,
                          transl=transl, joints=posed.joints, joints_lsp=posed.joints_lsp)

    @torch.no_grad()
    def average_regressions(self, *regs: Regression, median: bool = False,
                            iterations: int = 20) -> Regression:
        """The mean of regressions of the same crops: each joint's rotation the nearest
        rotation to the mean of the matrices (SVD), β and the translation averaged (the
        root joint, translation plus the shape's linear root offset, is then the roots' mean).
        ``median``: the geometric median instead (Weiszfeld's iteration, ``iterations`` steps
        from the mean): of each joint's 3 × 3 matrices (then the nearest rotation), of the β
        vectors and of the translations, each apart."""
        if not regs:
            raise ValueError("average_regressions needs at least one regression")
        R = torch.stack([torch.cat([r.global_orient[:, None], r.body_pose], 1) for r in regs])
        betas = torch.stack([r.betas for r in regs])
        transl = torch.stack([r.transl for r in regs])
        Rm, bm, tm = R.mean(0), betas.mean(0), transl.mean(0)
        if median and len(regs) > 2:
            Rm = _weiszfeld(R.flatten(-2), iterations).unflatten(-1, (3, 3))
            bm, tm = _weiszfeld(betas, iterations), _weiszfeld(transl, iterations)
        U, _, Vh = torch.linalg.svd(Rm)
        d = torch.linalg.det(U @ Vh)  # −1 where the nearest orthogonal matrix is a reflection
        U = torch.cat([U[..., :2], U[..., 2:] * d[..., None, None]], -1)
        Rm = U @ Vh
        posed = self.body_model(betas=bm, global_orient=Rm[:, :1], body_pose=Rm[:, 1:],
                                transl=tm)
        return Regression(global_orient=Rm[:, 0], body_pose=Rm[:, 1:], betas=bm, transl=tm,
                          joints=posed.joints, joints_lsp=posed.joints_lsp)


def _weiszfeld(x: torch.Tensor, iterations: int) -> torch.Tensor:
    """Geometric median over the first axis of points x [V, ..., C] (C the coordinates):
    Weiszfeld's iteration from the mean, each point weighted by 1 / its distance to the
    estimate (floored at 1e-6 · the points' spread, so a point on the estimate stays finite)."""
    m = x.mean(0)
    floor = 1e-6 * (x - m).norm(dim=-1).amax(0, keepdim=True).clamp_min(1e-12)
    for _ in range(iterations):
        w = 1.0 / (x - m).norm(dim=-1, keepdim=True).clamp_min(floor[..., None])
        m = (w * x).sum(0) / w.sum(0)
    return m


def view_crops(images: torch.Tensor, crop_intrinsics: torch.Tensor, roll: float = 0.0,
               zoom: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(view [B, 3, S, S], its cameras [B, 4], R [3, 3]): crops [B, 3, S, S] turned by
    ``roll`` degrees and scaled by ``zoom`` about their centre c = ((S − 1)/2, (S − 1)/2),
    p' = zoom · R₂ (p − c) + c (bilinear, the uncovered border 0); R the camera-frame rotation
    of the view, a camera-frame point X seen in the view as R X through the returned cameras
    (focal zoom · f, principal point zoom · R₂ (p₀ − c) + c; exact for fx = fy)."""
    B, _, S, _ = images.shape
    a = math.radians(roll)
    cos, sin = math.cos(a), math.sin(a)
    # affine_grid maps output pixels to input ones, with align_corners −1 / +1 the corner
    # pixels' centres (so c is 0): p = R₂ᵀ (p' − c) / zoom + c
    theta = images.new_tensor([[cos, sin, 0.0], [-sin, cos, 0.0]]) / zoom
    grid = torch.nn.functional.affine_grid(theta.expand(B, 2, 3), list(images.shape),
                                           align_corners=True)
    view = torch.nn.functional.grid_sample(images, grid, mode="bilinear", padding_mode="zeros",
                                           align_corners=True)
    R2 = crop_intrinsics.new_tensor([[cos, -sin], [sin, cos]])
    c = (S - 1) / 2
    Kv = torch.cat([crop_intrinsics[:, :2] * zoom,
                    zoom * (crop_intrinsics[:, 2:] - c) @ R2.T + c], 1)
    R = torch.eye(3, dtype=crop_intrinsics.dtype, device=crop_intrinsics.device)
    R[:2, :2] = R2
    return view, Kv, R


def _fields(reg: Regression) -> dict:
    """A Regression's tensors by field name (no copies, unlike ``dataclasses.asdict``)."""
    return {f.name: getattr(reg, f.name) for f in dataclasses.fields(reg)}


def _check_inputs(images: torch.Tensor, crop_intrinsics: torch.Tensor) -> None:
    if images.dim() != 4 or images.shape[1] != 3 or images.shape[2] != images.shape[3]:
        raise ValueError(f"images must be square crops [B, 3, S, S], got {tuple(images.shape)}")
    if images.shape[-1] % 32:
        raise ValueError(f"the crop side must be a multiple of 32 (the U-Net's stride), got "
                         f"{images.shape[-1]}")
    if tuple(crop_intrinsics.shape) != (images.shape[0], 4):
        raise ValueError(f"crop_intrinsics must be [{images.shape[0]}, 4] (fx, fy, cx, cy), "
                         f"got {tuple(crop_intrinsics.shape)}")
