"""``Fitter``: analysis-by-synthesis of pose and camera against an observed feature map.

The schedule (docs/method.md section 6, release values): Adam, stage 1 = 40 steps on the global
orientation and translation, stage 2 = 80 steps on the global orientation and body pose, lr
0.02, β fixed, the best iterate of each sample kept. Rotations are optimised in 6D
(``nbf.body.rotations``: first two columns). Before it, with ``flip_check`` (the release's and
the default), the 180° flip check (the init and the init turned about the camera's y axis with
the pose mirrored: start from the better), or, with ``two_hypotheses``, both optimised side by
side and the better kept per sample. A second start passed to ``Fitter.fit`` (``second=``; the
pipeline builds it from the mirrored crop's regression when ``FitConfig.second_start`` says so)
gets its own flip check and is optimised beside the first; per sample the fit of lower final
loss is kept.

Batched throughout: B samples (2B with two hypotheses) are one batch of every call, and
Adam acts per element, so samples never interact. One optimisation step (NBV forward, render,
likelihood, priors, backward, Adam) works on static tensors only and never reads a value back
to the host, so on CUDA it is captured once as a CUDA graph and replayed for every step; the
stage switch, the moment reset and the step counter are device-side tables indexed by a
device counter. On the CPU (or with ``cuda_graph=False``) the same step runs eagerly.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, Optional

import torch

from ..body import constants as BC
from ..body.model import pose_to_rotmats
from ..body.rotations import matrix_to_rot6d, rot6d_to_matrix
from ..camera import flip_180
from ..nbv.limbs import NUM_LIMBS
from . import priors as P
from .likelihood import ROBUST_TEMPERATURE, background_score, likelihood

PARAM_NAMES = ("global_orient", "body_pose", "transl", "betas")
_PARAM_INDEX = {n: i for i, n in enumerate(PARAM_NAMES)}


@dataclass(frozen=True)
class Stage:
    """``steps`` Adam steps on the parameters named in ``params`` (from ``PARAM_NAMES``)."""

    steps: int
    params: tuple[str, ...]


RELEASE_STAGES = (Stage(40, ("global_orient", "transl")), Stage(80, ("global_orient", "body_pose")))
# The release's schedule freezes the translation after stage 1, where it was fitted under the
# init's (wrong) limb pose, so stage 2 cannot undo a depth error made there. This variant keeps
# the translation free in stage 2 as well (docs/fit.md, Schedule, compares the two).
TRANSL_STAGES = (Stage(40, ("global_orient", "transl")),
                 Stage(80, ("global_orient", "body_pose", "transl")))
# the names `nbf fit` and `nbf eval` take for them (--fit-schedule)
FIT_SCHEDULES = {"release": RELEASE_STAGES, "transl": TRANSL_STAGES}
# FitConfig.second_start: "none", or "mirror": the regression of the horizontally mirrored
# crop, mirrored back (built by nbf.fit.pipeline, which runs the network)
SECOND_STARTS = ("none", "mirror")
# FitConfig.regression_average: how the views' regressions combine (NBFPipeline.average_regressions)
REGRESSION_AVERAGES = ("mean", "median")


@dataclass(frozen=True)
class FitConfig:
    """Everything the fitter does, in one place. Defaults: the release's stages and flip check
    with lr 0.002 (the release's on unoccluded images) and the depth anchor at 0.05
    (``RELEASE_FIT`` is the release's own: lr 0.02, no depth anchor, no painted views, no
    averaged regression, the robust temperature 0.1, the L2 prior on β and the bend prior);
    docs/fit.md gives the A/B. ``temperature``: the robust loss's soft maximum between the body
    and the background model (0.2; ``likelihood.ROBUST_TEMPERATURE``, the release's, is 0.1).

    Prior weights multiply terms added to the likelihood loss (which lies in [0, 2]):
    ``angle_limit_weight`` × Σ rad² beyond the joint limits, ``bend_weight`` × SMPLify's
    elbow/knee term (4 at the zero pose), ``betas_weight`` × Σβ², ``gmm_weight`` × the GMM
    prior (when the Fitter has one), ``keypoint_weight`` × the Geman–McClure keypoint term
    (when keypoints are passed; ``keypoint_sigma`` in pixels of the feature map).
    ``anchor_orient_weight`` / ``anchor_pose_weight`` × Σ ‖R − R₀‖²_F of the global
    orientation / the 23 body joints against the hypothesis's starting point (the init, or its
    flip): 0 in the release, which has VPoser instead; they hold the fit where the likelihood
    is flat (docs/fit.md). ``depth_anchor_weight`` × Σ_l (l_z − l_z⁰)² over the nine limbs'
    unit directions against the starting point's (``priors.limb_depth_prior``): holds what the
    features barely see, the limbs' depth, and leaves the rest free.
    ``bank_depth``: the anchor and the low lr stand in for depth the bank does not encode, so
    both follow the bank's own evidence (``bank_depth_blindness``: its kernels' orientation
    rows alike at mean cosine ``blind_similarity`` or above count as one feature, b = 1;
    orthogonal rows, b = 0): the fitter uses the anchor weight b · ``depth_anchor_weight``
    and lr b · ``lr`` + (1 − b) · ``seeing_lr``. So ``lr`` and ``depth_anchor_weight`` are the
    values for a depth-blind bank (the shipped one: b = 1, exactly those values); a bank whose
    rows tell the bins apart fits without the anchor at ``seeing_lr`` (docs/fit.md).
    ``second_start``: what the pipeline passes the fitter as a second start
    (``SECOND_STARTS``; default "mirror", docs/fit.md; not with ``two_hypotheses``, which
    fits the init's flip as the second row instead; the fitter itself fits whatever
    ``Fitter.fit`` gets as ``second``).
    ``fill_view``: the pipeline paints squares of a grid over the crop one at a time; where
    one view's regression explains that view's features better than the crop's regression
    does by more than ``fill_margin`` (total loss), the sample is fitted in that view from
    its regression (the second start: the view's mirrored regression; ``NBFPipeline.
    fill_view``; the reported init stays the crop's regression). ``fill_loss_drop``: a view
    is eligible only where painting lowers the crop regression's own total loss by more than
    this, L(reg | F_v) < L(reg | F) − fill_loss_drop (−inf: every view is); a square over
    body the regression explains raises that loss, one over an occluder that misleads the
    network lowers it. Both on by default (drop 0.01), with ``betas_weight`` 0: the fit holds
    β fixed, so the prior on it only moves the choice between starts (docs/fit.md).
    ``flip_regression``: the pipeline's regression (the fit's start, and what ``nbf eval``
    reports as the init) is the mean of the crop's and the mirrored crop's regression
    (``NBFPipeline.regress``; on by default, docs/fit.md); the painted views keep the single
    pass.
    ``regression_roll`` (degrees, 0: off; 15 by default): two more views enter that mean, the
    crop turned in the image plane by ±roll about its centre (a roll of the camera about its
    optical axis, ``NBFPipeline.view_regression``), each with its mirror under
    ``flip_regression``.
    ``regression_zoom`` (1: off): one more view, the crop scaled by that factor about its
    centre (a change of focal length), with its mirror under ``flip_regression``. Each view
    costs one more pass of the network. ``regression_average``: ``"mean"`` (the default) or
    ``"median"``, the views' geometric median (each joint's rotation, β and the translation
    apart), which a minority of views that the occluder misleads cannot drag.
    ``compile``: the step's objective (with its backward) and its Adam update go through
    ``torch.compile``, which fuses the step's several hundred small operations into a few
    kernels; each new batch shape compiles first (tens of seconds; inductor caches the result
    on disk), and the values equal the eager step's up to float32 rounding. Over a whole fit
    that rounding can still move a single sample's result: the renderer's choice of the K
    nearest kernels is discontinuous (on 32 test images, CPU, the compiled and eager fits end
    8 mm apart for the median image and their means 2.5 mm apart, not significantly;
    docs/fit.md), so compare them on means over many images.
    """

    stages: tuple[Stage, ...] = RELEASE_STAGES
    lr: float = 0.002
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    robust: bool = True
    temperature: float = 0.2
    max_kernels_per_pixel: int = 10
    flip_check: bool = True
    two_hypotheses: bool = False
    second_start: str = "mirror"
    fill_view: bool = True
    flip_regression: bool = True
    regression_roll: float = 15.0
    regression_zoom: float = 1.0
    regression_average: str = "mean"
    fill_margin: float = 0.008
    fill_loss_drop: float = 0.01
    keep_best: bool = True
    angle_limit_weight: float = 1.0
    bend_weight: float = 0.0
    betas_weight: float = 0.0
    gmm_weight: float = 1e-4
    keypoint_weight: float = 0.1
    keypoint_sigma: float = 25.0
    anchor_orient_weight: float = 0.0
    anchor_pose_weight: float = 0.0
    depth_anchor_weight: float = 0.05
    bank_depth: bool = True
    blind_similarity: float = 0.8
    seeing_lr: float = 0.005
    cuda_graph: bool = True
    compile: bool = False

    def __post_init__(self):
        if not self.stages:
            raise ValueError("stages must not be empty")
        for s in self.stages:
            bad = [p for p in s.params if p not in PARAM_NAMES]
            if bad or s.steps < 0:
                raise ValueError(f"bad stage {s}: params from {PARAM_NAMES}, steps >= 0")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
        if not self.seeing_lr > 0:
            raise ValueError(f"seeing_lr must be > 0, got {self.seeing_lr}")
        if not 0 < self.blind_similarity <= 1:
            raise ValueError(f"blind_similarity must be in (0, 1], got {self.blind_similarity}")
        if math.isnan(self.fill_loss_drop) or self.fill_loss_drop == math.inf:
            raise ValueError(f"fill_loss_drop must be a number or -inf, got {self.fill_loss_drop}")
        if not 0 <= self.regression_roll <= 45:
            raise ValueError(f"regression_roll must be in [0, 45] degrees, got "
                             f"{self.regression_roll}")
        if not 0.5 <= self.regression_zoom <= 2:
            raise ValueError(f"regression_zoom must be in [0.5, 2], got {self.regression_zoom}")
        if self.regression_average not in REGRESSION_AVERAGES:
            raise ValueError(f"regression_average must be one of {REGRESSION_AVERAGES}, "
                             f"got {self.regression_average!r}")
        if self.second_start not in SECOND_STARTS:
            raise ValueError(f"second_start must be one of {SECOND_STARTS}, "
                             f"got {self.second_start!r}")

    @property
    def num_steps(self) -> int:
        return sum(s.steps for s in self.stages)

    @property
    def optimised(self) -> tuple[str, ...]:
        return tuple(n for n in PARAM_NAMES if any(n in s.params for s in self.stages))


# the release's fit: lr 0.02, no depth anchor, the flip check, no painted view, the single-pass
# regression, the robust temperature 0.1, the β and bend priors
RELEASE_FIT = FitConfig(lr=0.02, depth_anchor_weight=0.0, bank_depth=False, flip_check=True,
                        second_start="none", fill_view=False, flip_regression=False,
                        regression_roll=0.0, temperature=ROBUST_TEMPERATURE,
                        betas_weight=1e-3, bend_weight=1e-3)


def bank_depth_blindness(bank: torch.Tensor, blind_similarity: float = 0.8) -> float:
    """How little a bank [N, O, D] tells its orientation bins apart, in [0, 1]: the mean over
    kernels of the mean cosine between two different rows of a kernel, c, as
    clamp(c / blind_similarity, 0, 1). Rows that are one feature (c = 1) give 1: the rendered
    features do not change when a limb turns in depth; orthogonal rows (c = 0) give 0. The
    likelihood's change under a limb's turn out of the image plane grows roughly as 1 − c (on the
    shipped geometry about 0.09 of the in-plane turn's at c = 0.87, 0.64 at c = 0)."""
    O = bank.shape[1]
    if O < 2:
        return 1.0
    b = torch.nn.functional.normalize(bank.detach().double(), dim=-1)
    gram = torch.einsum("nod,npd->nop", b, b)
    c = float((gram.sum((1, 2)) - gram.diagonal(dim1=1, dim2=2).sum(-1)).mean()) / (O * (O - 1))
    return min(1.0, max(0.0, c) / blind_similarity)


@dataclass(frozen=True)
class FitResult:
    """The fit of B samples (camera frame of the feature map, metres).

    global_orient [B, 3, 3]; body_pose [B, 23, 3, 3]; betas [B, L]; transl [B, 3];
    joints [B, 24, 3] the NBV's kinematic joints; joints_lsp [B, 14, 3] the 14 evaluation
    joints from the body model's vertex regressor (None when the Fitter has no body model);
    kernel_means [B, N, 3]; occlusion [B, h, w] (posterior of "occluded" on the body; zeros for
    the plain likelihood); loss [B] at the returned pose; loss_trace [steps, B] the loss at each
    step's starting point (of the kept hypothesis); hypothesis [B] int64 (0: the init, 1: its
    180° flip; with a second start 2: that start, 3: its flip) — what the flip check, the
    two-hypothesis run or the second start's comparison chose.
    """

    global_orient: torch.Tensor
    body_pose: torch.Tensor
    betas: torch.Tensor
    transl: torch.Tensor
    joints: torch.Tensor
    joints_lsp: Optional[torch.Tensor]
    kernel_means: torch.Tensor
    occlusion: torch.Tensor
    loss: torch.Tensor
    loss_trace: torch.Tensor
    hypothesis: torch.Tensor


class _State:
    """The static tensors of one batch shape: parameters, Adam moments, schedule tables,
    inputs, best iterate and trace. A captured graph reads and writes only these."""

    def __init__(self, Be, h, w, D, L, T, num_params, device, dtype, with_keypoints):
        z = lambda *s: torch.zeros(*s, device=device, dtype=dtype)  # noqa: E731
        self.params = [z(Be, 6), z(Be, BC.NUM_BODY_JOINTS, 6), z(Be, 3), z(Be, L)]
        self.m = [torch.zeros_like(p) for p in self.params]
        self.v = [torch.zeros_like(p) for p in self.params]
        self.best = [torch.zeros_like(p) for p in self.params]
        # the start's rotations (6D) and its limbs' depth components
        self.anchor = [z(Be, 6), z(Be, BC.NUM_BODY_JOINTS, 6), z(Be, NUM_LIMBS)]
        self.best_loss = torch.full((Be,), math.inf, device=device, dtype=dtype)
        self.trace = z(max(T, 1), Be)
        self.t = torch.zeros(1, device=device, dtype=torch.long)
        self.active = z(max(T, 1), num_params)
        self.reset = z(max(T, 1))
        self.stage_step = torch.ones(max(T, 1), device=device, dtype=dtype)
        self.observed = z(Be, h, w, D)
        self.s_bg = z(Be, h, w)
        self.intrinsics = z(Be, 4)
        self.keypoints = z(Be, BC.NUM_JOINTS, 3) if with_keypoints else None
        self.graph = None


class Fitter:
    """Fits pose and camera of a Neural Body Volume to feature maps.

    nbv: the NeuralBodyVolume; bank: kernel features [N, O, D] (unit); background: the
    background model, [D] or a queue [M, D] (its normalised mean is used); config: FitConfig;
    body_model: the BodyModel the NBV was built from (optional; gives ``joints_lsp``);
    gmm: a ``priors.GMMPrior`` (optional).
    """

    def __init__(self, nbv, bank: torch.Tensor, background: torch.Tensor,
                 config: FitConfig = FitConfig(), body_model=None, gmm=None):
        N, O = nbv.num_kernels, nbv.num_orientations
        if bank.dim() != 3 or bank.shape[:2] != (N, O):
            raise ValueError(f"bank must be [N, O, D] = [{N}, {O}, D], got {tuple(bank.shape)}")
        if background.dim() not in (1, 2) or background.shape[-1] != bank.shape[-1]:
            raise ValueError(f"background must be [D] or [M, D] with D = {bank.shape[-1]}, "
                             f"got {tuple(background.shape)}")
        self.nbv, self.config = nbv, config
        self.bank = bank.detach()
        self.background = (background.mean(0) if background.dim() == 2 else background).detach()
        self.body_model, self.gmm = body_model, gmm
        dev, dt = nbv.rest_means.device, nbv.rest_means.dtype
        self.limits = P.angle_limits_radians(dt, dev)
        # the depth anchor's weight and the lr this bank gets (FitConfig.bank_depth)
        blind = bank_depth_blindness(self.bank, config.blind_similarity) if config.bank_depth \
            else 1.0
        self.depth_blindness = blind
        self.depth_anchor_weight = config.depth_anchor_weight * blind
        self.lr = config.lr * blind + config.seeing_lr * (1.0 - blind)
        self._states: dict = {}
        self._opt = [_PARAM_INDEX[n] for n in config.optimised]  # indices of PARAM_NAMES
        # the step's two halves; _evaluate (flip check, outputs: a few calls a fit) stays eager
        self._step_objective, self._step_update = self.step_loss, self._update
        if config.compile:
            self._step_objective = torch.compile(self.step_loss, dynamic=False)
            self._step_update = torch.compile(self._update, dynamic=False)
        # bench hook: called with "start", "nbv", "likelihood", "prior", "backward", "optimizer"
        # at the ends of a step's parts (eager only: a set hook turns graph capture off)
        self.timer: Optional[Callable[[str], None]] = None

    # ------------------------------------------------------------------ objective

    def objective(self, go6, bp6, transl, betas, observed, s_bg, intrinsics, keypoints=None,
                  robust: Optional[bool] = None, anchor=None):
        """Total loss [B] and the likelihood output at 6D parameters (module doc); anchor:
        the starting point (go6, bp6, limb depth components [B, 9]) the anchor priors pull
        toward (None: no anchor)."""
        cfg = self.config
        mark = self.timer or (lambda name: None)
        go, bp = rot6d_to_matrix(go6), rot6d_to_matrix(bp6)
        out = self.nbv(betas=betas, global_orient=go, body_pose=bp, transl=transl)
        mark("nbv")
        lk = likelihood(self.nbv, out, self.bank, observed, s_bg, intrinsics,
                        cfg.robust if robust is None else robust, cfg.max_kernels_per_pixel,
                        cfg.temperature)
        mark("likelihood")
        total = lk.loss
        if cfg.angle_limit_weight:
            total = total + cfg.angle_limit_weight * P.angle_limit_prior(bp, self.limits)
        aa = P.pose_axis_angle(bp) if (cfg.bend_weight or self.gmm is not None) else None
        if cfg.bend_weight:
            total = total + cfg.bend_weight * P.bend_prior(aa)
        if cfg.betas_weight:
            total = total + cfg.betas_weight * P.betas_prior(betas)
        if self.gmm is not None and cfg.gmm_weight:
            total = total + cfg.gmm_weight * self.gmm(aa.reshape(aa.shape[0], -1))
        if keypoints is not None and cfg.keypoint_weight:
            total = total + cfg.keypoint_weight * P.keypoint_prior(
                out.joints, keypoints, intrinsics, cfg.keypoint_sigma)
        if anchor is not None and cfg.anchor_orient_weight:
            total = total + cfg.anchor_orient_weight * P.rotation_anchor_prior(
                go, rot6d_to_matrix(anchor[0]))
        if anchor is not None and cfg.anchor_pose_weight:
            total = total + cfg.anchor_pose_weight * P.rotation_anchor_prior(
                bp, rot6d_to_matrix(anchor[1]))
        if anchor is not None and self.depth_anchor_weight:
            total = total + self.depth_anchor_weight * P.limb_depth_prior(out.limb_directions,
                                                                          anchor[2])
        mark("prior")
        return total, lk, out

    def step_loss(self, *args, **kwargs) -> torch.Tensor:
        """``objective``'s total loss [B] alone: what a step differentiates. Compiled, its graph
        then has one output; with the likelihood's maps and the posed volume as outputs too,
        autograd would hand the compiled backward a zero gradient for each of them (a fill of
        the [B, h, w, O·D + O] render among them), and the backward would read them all."""
        return self.objective(*args, **kwargs)[0]

    # ------------------------------------------------------------------ one step

    def _step(self, s: _State) -> None:
        """One Adam step on the static state: no host reads, so it can be captured."""
        mark = self.timer or (lambda name: None)
        mark("start")
        opt = self._opt
        params = [p.requires_grad_(i in opt) for i, p in enumerate(s.params)]
        loss = self._step_objective(*params, s.observed, s.s_bg, s.intrinsics, s.keypoints,
                                    anchor=s.anchor)
        grads = torch.autograd.grad(loss.sum(), [params[i] for i in opt])
        mark("backward")
        self._step_update(s, loss.detach(), grads)
        mark("optimizer")

    def _update(self, s: _State, loss: torch.Tensor, grads) -> None:
        """Trace, best iterate and the Adam update of the optimised parameters, in place."""
        cfg = self.config
        b1, b2 = cfg.adam_betas
        with torch.no_grad():
            s.trace.index_copy_(0, s.t, loss[None])
            if cfg.keep_best:
                better = loss < s.best_loss
                s.best_loss.copy_(torch.where(better, loss, s.best_loss))
                for p, b in zip(s.params, s.best):
                    b.copy_(torch.where(better.view(-1, *[1] * (p.dim() - 1)), p, b))
            active = s.active.index_select(0, s.t)[0]
            keep = 1.0 - s.reset.index_select(0, s.t)
            n = s.stage_step.index_select(0, s.t)
            c1, c2 = 1.0 - torch.pow(b1, n), 1.0 - torch.pow(b2, n)
            for i, g in zip(self._opt, grads):
                p, m, v = s.params[i], s.m[i], s.v[i]
                m.mul_(keep * b1).add_(g, alpha=1.0 - b1)
                v.mul_(keep * b2).addcmul_(g, g, value=1.0 - b2)
                step = (m / c1) / ((v / c2).sqrt() + cfg.adam_eps)
                p.sub_(self.lr * active[i] * step)
            s.t.add_(1)

    # ------------------------------------------------------------------ fit

    def _state(self, Be, h, w, D, L, with_kp, device, dtype) -> _State:
        key = (Be, h, w, D, L, with_kp, device, dtype)
        if key not in self._states:
            s = _State(Be, h, w, D, L, self.config.num_steps, len(PARAM_NAMES), device, dtype,
                       with_kp)
            self._fill_schedule(s)
            self._states[key] = s
        return self._states[key]

    def _fill_schedule(self, s: _State) -> None:
        """The device-side tables: which parameters move at step t, whether t starts a stage
        (fresh Adam moments, as a new optimiser per stage would have) and t's step within it."""
        active, reset, stage_step = (torch.zeros_like(x, device="cpu")
                                     for x in (s.active, s.reset, s.stage_step))
        t = 0
        for stage in self.config.stages:
            for k in range(stage.steps):
                for name in stage.params:
                    active[t, _PARAM_INDEX[name]] = 1.0
                reset[t] = 1.0 if k == 0 else 0.0
                stage_step[t] = k + 1
                t += 1
        stage_step[t:] = 1.0
        s.active.copy_(active)
        s.reset.copy_(reset)
        s.stage_step.copy_(stage_step)

    def _reset(self, s: _State, init: list) -> None:
        with torch.no_grad():
            for p, b, m, v, x in zip(s.params, s.best, s.m, s.v, init):
                p.copy_(x)
                b.copy_(x)
                m.zero_()
                v.zero_()
            for a, x in zip(s.anchor[:2], init):  # the rotations' start
                a.copy_(x)
            go, bp = rot6d_to_matrix(init[0]), rot6d_to_matrix(init[1])
            s.anchor[2].copy_(self.nbv(betas=init[3], global_orient=go, body_pose=bp,
                                       transl=init[2]).limb_directions[..., 2])
        s.best_loss.fill_(math.inf)
        s.trace.zero_()
        s.t.zero_()

    def _run(self, s: _State, init: list) -> None:
        cfg = self.config
        T = cfg.num_steps
        if T == 0:
            self._reset(s, init)
            return
        use_graph = cfg.cuda_graph and s.observed.is_cuda and self.timer is None
        if use_graph and s.graph is None:
            self._capture(s, init)
        self._reset(s, init)
        for _ in range(T):
            if use_graph:
                s.graph.replay()
            else:
                self._step(s)

    def _capture(self, s: _State, init: list) -> None:
        """Warm up on a side stream (autograd and the allocator see every shape once), then
        capture one step; the state is reset before the real run."""
        self._reset(s, init)
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(3):
                self._step(s)
        torch.cuda.current_stream().wait_stream(side)
        self._reset(s, init)
        g = torch.cuda.CUDAGraph()
        with torch.cuda.graph(g):
            self._step(s)
        s.graph = g

    @torch.no_grad()
    def start_loss(self, features: torch.Tensor, intrinsics: torch.Tensor, global_orient,
                   body_pose, betas=None, transl=None) -> torch.Tensor:
        """The total loss [B] (likelihood and priors, no anchor) of a start, as the flip check
        scores it; arguments as ``fit``'s."""
        obs, s_bg, K, go, bp, be, tr, _ = self._inputs(features, intrinsics, global_orient,
                                                       body_pose, betas, transl, None)
        params = [matrix_to_rot6d(go), matrix_to_rot6d(bp), tr, be]
        return self._evaluate(params, obs, s_bg, K, None)[0]

    @torch.no_grad()
    def _evaluate(self, params, observed, s_bg, intrinsics, keypoints, anchor=None):
        loss, lk, out = self.objective(*params, observed, s_bg, intrinsics, keypoints,
                                       anchor=anchor)
        return loss, lk, out

    def fit(self, features: torch.Tensor, intrinsics: torch.Tensor, global_orient: torch.Tensor,
            body_pose: torch.Tensor, betas: Optional[torch.Tensor] = None,
            transl: Optional[torch.Tensor] = None,
            keypoints: Optional[torch.Tensor] = None,
            second: Optional[tuple] = None) -> FitResult:
        """Fit B samples.

        Args:
            features: observed feature map [B, D, h, w], unit per pixel
            intrinsics: fx, fy, cx, cy of the feature map's pixels [B, 4]
            global_orient: init root rotation, matrices [B, 3, 3], 6D [B, 6] or axis-angle [B, 3]
            body_pose: init, matrices [B, 23, 3, 3], 6D [B, 23, 6] / [B, 138] or axis-angle
            betas: shape [B, L] (default zeros; fixed unless a stage names it)
            transl: init camera-frame translation [B, 3] (required)
            keypoints: optional 2D keypoints [B, 24, 3] (u, v, confidence) of the SMPL joints in
                feature-map pixels; confidence 0 leaves a joint out
            second: optional second start (global_orient, body_pose, betas, transl), each as
                the init's; it gets its own flip check, both starts are optimised (2B rows)
                and per sample the one of lower final loss is kept (not with
                ``two_hypotheses``)
        """
        cfg = self.config
        obs, s_bg, K, go, bp, be, tr, kp = self._inputs(features, intrinsics, global_orient,
                                                        body_pose, betas, transl, keypoints)
        B, h, w, D = obs.shape
        two = cfg.two_hypotheses
        if two and second is not None:
            raise ValueError("second: a second start cannot be combined with two_hypotheses")
        cat = lambda a, b: torch.cat([a, b], 0)  # noqa: E731
        flipped = self._flip(go, bp, tr, be) if two or cfg.flip_check else None
        if two:
            init = [cat(x, y) for x, y in zip((go, bp, tr, be), flipped)]
            choice = torch.cat([torch.zeros(B, dtype=torch.long, device=obs.device),
                                torch.ones(B, dtype=torch.long, device=obs.device)])
        else:
            init, choice = self._flip_check((go, bp, tr, be), flipped, obs, s_bg, K, kp)
        if second is not None:
            if len(second) != 4:
                raise ValueError("second must be (global_orient, body_pose, betas, transl)")
            go2, bp2, be2, tr2 = self._pose_inputs(B, *second)
            flipped2 = self._flip(go2, bp2, tr2, be2) if cfg.flip_check else None
            init2, choice2 = self._flip_check((go2, bp2, tr2, be2), flipped2, obs, s_bg, K, kp)
            init = [cat(x, y) for x, y in zip(init, init2)]
            choice = cat(choice, choice2 + 2)
        if init[0].shape[0] == 2 * B:  # two rows a sample: the second half is the other start
            obs, s_bg, K = cat(obs, obs), cat(s_bg, s_bg), cat(K, K)
            kp = cat(kp, kp) if kp is not None else None
        init6 = [matrix_to_rot6d(init[0]), matrix_to_rot6d(init[1]), init[2], init[3]]
        s = self._state(obs.shape[0], h, w, D, be.shape[-1], kp is not None, obs.device, obs.dtype)
        s.observed.copy_(obs)
        s.s_bg.copy_(s_bg)
        s.intrinsics.copy_(K)
        if kp is not None:
            s.keypoints.copy_(kp)
        self._run(s, init6)
        return self._finish(s, B, choice)

    def _inputs(self, features, intrinsics, go, bp, betas, transl, keypoints):
        if features.dim() != 4 or features.shape[1] != self.bank.shape[-1]:
            raise ValueError(f"features must be [B, D, h, w] with D = {self.bank.shape[-1]}, "
                             f"got {tuple(features.shape)}")
        B = features.shape[0]
        dev, dt = self.bank.device, self.bank.dtype
        if intrinsics.shape != (B, 4):
            raise ValueError(f"intrinsics must be [B, 4] = [{B}, 4], got {tuple(intrinsics.shape)}")
        go, bp, betas, transl = self._pose_inputs(B, go, bp, betas, transl)
        if keypoints is not None and keypoints.shape != (B, BC.NUM_JOINTS, 3):
            raise ValueError(f"keypoints must be [B, 24, 3], got {tuple(keypoints.shape)}")
        obs = features.to(dev, dt).permute(0, 2, 3, 1).contiguous()
        s_bg = background_score(self.background, obs)
        kp = keypoints.to(dev, dt) if keypoints is not None else None
        return obs, s_bg, intrinsics.to(dev, dt), go, bp, betas, transl, kp

    def _pose_inputs(self, B, go, bp, betas, transl):
        """A start's (global_orient [B, 3, 3], body_pose [B, 23, 3, 3], betas [B, L],
        transl [B, 3]) on the bank's device and dtype, checked."""
        dev, dt = self.bank.device, self.bank.dtype
        if transl is None or transl.shape != (B, 3):
            raise ValueError(f"transl must be [B, 3] = [{B}, 3], got "
                             f"{None if transl is None else tuple(transl.shape)}")
        go = pose_to_rotmats(go.to(dev, dt), 1, "global_orient")[:, 0]
        bp = pose_to_rotmats(bp.to(dev, dt), BC.NUM_BODY_JOINTS, "body_pose")
        if go.shape[0] != B or bp.shape[0] != B:
            raise ValueError(f"global_orient and body_pose must have batch {B}")
        if betas is None:
            betas = torch.zeros(B, self.nbv.num_betas, device=dev, dtype=dt)
        if betas.shape != (B, self.nbv.num_betas):
            raise ValueError(f"betas must be [B, {self.nbv.num_betas}], got {tuple(betas.shape)}")
        return go, bp, betas.to(dev, dt), transl.to(dev, dt)

    @torch.no_grad()
    def _flip(self, go, bp, tr, be):
        """The init turned 180° about the camera's y axis through its root joint, the pose
        mirrored (``nbf.camera.flip_180``; the root joint stays where it is)."""
        root = self.nbv(betas=be, global_orient=go, body_pose=bp, transl=tr).joints[:, 0]
        fgo, fbp, ftr = flip_180(go, bp, tr, root)
        return fgo, fbp, ftr, be

    def _flip_check(self, init, flipped, obs, s_bg, K, kp):
        """Per sample the better of init and flip (by the total loss), and the choice [B]."""
        B = obs.shape[0]
        if flipped is None:  # no flip check
            return list(init), torch.zeros(B, dtype=torch.long, device=obs.device)
        cat = lambda a, b: torch.cat([a, b], 0)  # noqa: E731
        both = [cat(x, y) for x, y in zip(init, flipped)]
        params = [matrix_to_rot6d(both[0]), matrix_to_rot6d(both[1]), both[2], both[3]]
        loss, _, _ = self._evaluate(params, cat(obs, obs), cat(s_bg, s_bg), cat(K, K),
                                    cat(kp, kp) if kp is not None else None)
        use_flip = loss[B:] < loss[:B]
        chosen = [_where(use_flip, y, x) for x, y in zip(init, flipped)]
        return chosen, use_flip.long()

    @torch.no_grad()
    def _finish(self, s: _State, B: int, choice) -> FitResult:
        """The final iterate's loss, the best iterate per sample, the better hypothesis.
        choice: the hypothesis of each row [B] or [2B] (two rows a sample: the first B the
        first start, the next B the other; per sample the row of lower loss is kept)."""
        final_loss, _, _ = self._evaluate(s.params, s.observed, s.s_bg, s.intrinsics, s.keypoints,
                                          s.anchor)
        if self.config.keep_best:
            better = final_loss < s.best_loss
            params = [_where(better, p, b) for p, b in zip(s.params, s.best)]
        else:
            params = list(s.params)
        loss, lk, out = self._evaluate(params, s.observed, s.s_bg, s.intrinsics, s.keypoints,
                                       s.anchor)
        trace = s.trace[:self.config.num_steps].clone()
        if choice.shape[0] == 2 * B:  # two starts: keep the better per sample
            use_other = loss[B:] < loss[:B]
            pick = lambda x: _where(use_other, x[B:], x[:B])  # noqa: E731
            choice = pick(choice)
            params = [pick(p) for p in params]
            loss, occ = pick(loss), pick(lk.occlusion)
            means, joints = pick(out.means), pick(out.joints)
            trace = torch.where(use_other[None], trace[:, B:], trace[:, :B])
        else:
            occ, means, joints = lk.occlusion, out.means, out.joints
        go, bp = rot6d_to_matrix(params[0]), rot6d_to_matrix(params[1])
        lsp = None
        if self.body_model is not None:
            lsp = self.body_model(betas=params[3], global_orient=go, body_pose=bp,
                                  transl=params[2]).joints_lsp
        return FitResult(global_orient=go, body_pose=bp, betas=params[3].clone(),
                         transl=params[2].clone(), joints=joints, joints_lsp=lsp,
                         kernel_means=means, occlusion=occ, loss=loss, loss_trace=trace,
                         hypothesis=choice)


def parse_fit_option(text: str) -> tuple:
    """``"KEY=VALUE"`` → (key, value) for a scalar ``FitConfig`` field, the value converted to
    the field's type (booleans: true/false/1/0). Raises ValueError naming the allowed keys.
    What the command lines' ``--fit-option`` takes; ``dataclasses.replace`` applies it (and
    FitConfig checks the value)."""
    defaults = FitConfig()
    scalar = [f.name for f in dataclasses.fields(FitConfig)
              if isinstance(getattr(defaults, f.name), (bool, int, float, str))]
    key, sep, value = text.partition("=")
    key, value = key.strip(), value.strip()
    if not sep or key not in scalar:
        raise ValueError(f"fit option must be KEY=VALUE with KEY one of {', '.join(scalar)}; "
                         f"got {text!r}")
    kind = type(getattr(defaults, key))
    try:
        if kind is bool:
            if value.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return key, value.lower() in ("true", "1")
        return key, kind(value)
    except ValueError:
        raise ValueError(f"fit option {key} takes a {kind.__name__}, got {value!r}") from None


def _where(cond: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Per-sample select: cond [B] over tensors [B, ...]."""
    return torch.where(cond.view(-1, *[1] * (a.dim() - 1)), a, b)


__all__ = ["FitConfig", "FitResult", "Fitter", "Stage", "RELEASE_FIT", "RELEASE_STAGES",
           "TRANSL_STAGES", "FIT_SCHEDULES", "PARAM_NAMES", "SECOND_STARTS", "parse_fit_option",
           "bank_depth_blindness"]
