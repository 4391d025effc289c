"""``nbf demo``: the whole inference on the shipped sample crops, with its errors.

Samples: four synthetic ``test``-population people with ground truth, one under an AdvOcc@80
patch (``nbf.data.demo_samples``). With a trained network (the shipped file or
``--checkpoint``) the demo runs what ``nbf fit`` runs — the network, the regression init,
the fitting — and prints MPJPE / PA-MPJPE (standard protocol, LSP-14) of init and fit, and
beside them what predictions that ignore the image score on the same people (the mean
training skeleton's MPJPE and the mean pose's PA-MPJPE, ``nbf.baseline``): the errors to
beat.

Without a trained network nothing here can estimate a pose from an image, and the demo says so.
It then shows the fitter alone on ORACLE features: a random feature bank rendered at each
person's ground-truth pose (plus noise; the occluder's pixels replaced by clutter), fitted
from a perturbed ground truth. Every line and picture of that mode is labelled as such.

Speed: on a CPU the fitting schedule is cut by ``DEMO_STEPS_SCALE`` and the painted-view
search (``FitConfig.fill_view``: sixteen more network passes a crop) is left out (both
printed), and the image-free references are the shipped means (``nbf.baseline``), not 1,024
fresh draws, so that the demo takes a few seconds on two cores; ``--steps-scale 1
--painted-view on`` runs what ``nbf fit`` runs.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import numpy as np
import torch

DEMO_STEPS_SCALE = 0.5  # 20 + 40 steps instead of 40 + 80 on the CPU
ORACLE_DIM = 16  # feature channels of the oracle mode's random bank
ORACLE_NOISE = 0.3  # per-pixel noise norm before renormalising (cosine to the clean ≈ 0.96)
PERTURB_DEG = 20.0  # oracle mode's start: these joints turned by this much about random axes
PERTURBED_JOINTS = (0, 1, 3, 4, 15, 16, 17, 18)  # hips, knees, shoulders, elbows (body_pose)
PERTURB_TRANSL = (0.08, -0.06, 0.3)  # m
ORACLE_SEED = 0


@dataclass(frozen=True)
class DemoResult:
    """mode "network" or "oracle"; per-sample and mean errors (mm) of init and fit."""

    mode: str
    init_mpjpe: List[float]
    init_pa_mpjpe: List[float]
    fit_mpjpe: List[float]
    fit_pa_mpjpe: List[float]
    seconds: float
    summary: Path


def run_demo(out_dir: str = "nbf_demo", checkpoint: Optional[str] = None,
             steps_scale: Optional[float] = None, num: Optional[int] = None,
             device: str = "cpu", painted_view: Optional[bool] = None,
             log=print) -> DemoResult:
    """Run the demo (module doc); write panels, ``summary.png`` and ``summary.json`` into
    ``out_dir``. ``checkpoint`` None: the shipped network; the oracle mode where no network
    file exists.
    ``painted_view`` None: on, except on the CPU (the network mode's ``FitConfig.fill_view``).
    Every argument is checked (InputError, CheckpointError, OutputError) before any work."""
    from nbf.data.demo_samples import INDICES, load_samples
    from nbf.errors import InputError, check_device, check_network_file, check_output_folder
    from nbf.model.net import PRETRAINED_PATH

    start = time.perf_counter()
    if num is not None and not 1 <= num <= len(INDICES):
        raise InputError(f"num must be 1 to {len(INDICES)} (the shipped samples), got {num}",
                         arg="num")
    if steps_scale is not None and not steps_scale > 0:
        raise InputError(f"steps_scale must be > 0, got {steps_scale}", arg="steps_scale")
    check_device(device)
    check_output_folder(out_dir, "out_dir")
    if checkpoint:
        check_network_file(checkpoint)
    scale = steps_scale
    on_cpu = str(device).startswith("cpu")
    path = Path(checkpoint) if checkpoint else PRETRAINED_PATH
    if scale is None:  # the network mode on two CPU cores needs the cut; the oracle mode,
        # which measures the fitter, and a GPU do not
        scale = DEMO_STEPS_SCALE if on_cpu and path.is_file() else 1.0
    view = (not on_cpu) if painted_view is None else bool(painted_view)
    samples = load_samples()[:num]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log(f"nbf demo: {len(samples)} held-out synthetic people ({samples[0]['provenance']})")
    if scale != 1.0:
        log(f"fitting schedule cut to {scale:g} x the release's 40 + 80 steps for a fast demo "
            "(--steps-scale 1 for the full schedule)")
    if path.is_file():
        mode, header = "network", f"network {path}"
        if not view:
            log("painted-view search off for a fast demo (--painted-view on: what nbf fit "
                "runs, about 4 s more on two cores)")
        rows, metrics = _network_mode(samples, str(path), scale, device, view, log)
    else:
        mode = "oracle"
        header = "NO TRAINED NETWORK SHIPPED - ORACLE features (not image inference)"
        log(f"\nNO TRAINED NETWORK IS SHIPPED with this nbf ({path} is missing), so nothing "
            "here can estimate a pose from an image.\nShown instead: the FITTER ALONE on "
            "ORACLE features - a random feature bank rendered at each person's ground-truth "
            "pose, with noise (the occluder's pixels replaced by clutter), fitted from the "
            "ground truth perturbed by "
            f"{PERTURB_DEG:g} deg at {len(PERTURBED_JOINTS)} joints and {PERTURB_TRANSL} m "
            "(no flip check: the start faces the right way; translation free in both stages).\n"
            "This measures the fitter, not the method. Pass --checkpoint FILE (a network "
            "written by nbf.train.checkpoint.export_pretrained) for real inference.\n")
        rows, metrics = _oracle_mode(samples, scale, log)
    settings = dict(steps_scale=scale, painted_view=view if mode == "network" else None)
    return _report(samples, metrics, mode, header, rows, out, start, settings, log)


# ---------------------------------------------------------------------------- the two modes

def _network_mode(samples, path, scale, device, view, log):
    from nbf.inference.images import Crop, run_crops
    from nbf.loading import load_pipeline
    from nbf.inference.panels import fit_panel

    pipe = load_pipeline(path, device, scale, options=(("fill_view", view),))
    crops = [Crop(s["image"], _intrinsics(s["K"]), np.eye(3)[:2], None, f"sample_{n}",
                  "nbf demo sample") for n, s in enumerate(samples)]
    t0 = time.perf_counter()
    res = run_crops(pipe, crops)
    log(f"network + fitting of {len(crops)} crops: {time.perf_counter() - t0:.1f} s on {device}")
    gt = torch.from_numpy(np.stack([s["keypoints3d"] for s in samples])).float()
    metrics = _metrics(res.init.joints_lsp.cpu(), res.fit.joints_lsp.cpu(), gt)
    return _with_notes(fit_panel(pipe, crops, res), crops, metrics), metrics


@dataclass
class OracleProblem:
    """The oracle mode's fitting problem on the demo samples (``oracle_problem``)."""

    body: object
    nbv: object
    bank: torch.Tensor  # [N, O, ORACLE_DIM]
    bg: torch.Tensor  # [ORACLE_DIM]
    global_orient: torch.Tensor  # [B, 3, 3], the truth (the start faces the right way)
    betas: Optional[torch.Tensor]  # None where the samples' β are not the template's
    K: torch.Tensor  # [B, 4] crop intrinsics
    Kf: torch.Tensor  # [B, 4] feature-map intrinsics
    features: torch.Tensor  # [B, ORACLE_DIM, h, h]
    body_pose0: torch.Tensor  # [B, 23, 3, 3], the perturbed start
    transl0: torch.Tensor  # [B, 3]
    init_lsp: torch.Tensor  # [B, 14, 3], the start's evaluation joints


def oracle_problem(samples) -> OracleProblem:
    """A random bank rendered at each sample's truth with noise (``_oracle_features``) and the
    start ``_perturb`` makes, all from ``ORACLE_SEED``: what the oracle mode fits."""
    import torch.nn.functional as F

    from nbf.body import load_template
    from nbf.body.rotations import axis_angle_to_matrix
    from nbf.camera import feature_map_intrinsics
    from nbf.model.unet import OUTPUT_STRIDE
    from nbf.nbv import NeuralBodyVolume

    g = torch.Generator().manual_seed(ORACLE_SEED)
    body = load_template()
    nbv = NeuralBodyVolume.from_body_model(body)
    bank = F.normalize(torch.randn(nbv.num_kernels, nbv.num_orientations, ORACLE_DIM,
                                   generator=g), dim=-1)
    bg = F.normalize(torch.randn(ORACLE_DIM, generator=g), dim=0)
    t = lambda k: torch.from_numpy(np.stack([s[k] for s in samples])).float()  # noqa: E731
    pose, transl = t("pose"), t("transl")
    betas = t("betas") if t("betas").shape[1] == nbv.num_betas else None
    go, bp = axis_angle_to_matrix(pose[:, :3]), axis_angle_to_matrix(pose[:, 3:].reshape(-1, 23, 3))
    S = samples[0]["image"].shape[0]
    K = torch.from_numpy(np.stack([_intrinsics(s["K"]) for s in samples])).float()
    Kf = feature_map_intrinsics(K, stride=OUTPUT_STRIDE)
    feats = _oracle_features(nbv, bank, bg, go, bp, betas, transl, Kf, S // OUTPUT_STRIDE,
                             [s["patch"] for s in samples], g, OUTPUT_STRIDE)
    bp0, tr0 = _perturb(pose[:, 3:].reshape(-1, 23, 3), transl, g)
    with torch.no_grad():
        init_lsp = body(betas=betas, global_orient=go[:, None], body_pose=bp0,
                        transl=tr0).joints_lsp
    return OracleProblem(body, nbv, bank, bg, go, betas, K, Kf, feats, bp0, tr0, init_lsp)


def _oracle_mode(samples, scale, log):
    from nbf.fit import TRANSL_STAGES, FitConfig, Fitter
    from nbf.loading import scale_steps
    from nbf.inference.panels import panel

    o = oracle_problem(samples)
    nbv, go, bp0, tr0, betas = o.nbv, o.global_orient, o.body_pose0, o.transl0, o.betas
    # the start is known to face the right way (no flip check), and the translation stays free
    # in stage 2 (TRANSL_STAGES): from these starts the release's frozen translation ends
    # worse (docs/fit.md, Schedule)
    cfg = FitConfig(stages=TRANSL_STAGES, flip_check=False, cuda_graph=False)
    fitter = Fitter(nbv, o.bank, o.bg, scale_steps(cfg, scale), body_model=o.body)
    t0 = time.perf_counter()
    fit = fitter.fit(o.features, o.Kf, go, bp0, betas, tr0)
    log(f"fitting {len(samples)} samples: {time.perf_counter() - t0:.1f} s on cpu")
    gt = torch.from_numpy(np.stack([s["keypoints3d"] for s in samples])).float()
    metrics = _metrics(o.init_lsp, fit.joints_lsp, gt)
    zero = torch.zeros(len(samples), nbv.num_betas) if betas is None else betas
    rows = []
    for n, s in enumerate(samples):
        init = dict(go=go[n], bp=bp0[n], betas=zero[n], transl=tr0[n])
        fitted = dict(go=fit.global_orient[n], bp=fit.body_pose[n], betas=fit.betas[n],
                      transl=fit.transl[n])
        notes = {0: "ORACLE features", 1: f"perturbed GT {metrics['init_mpjpe'][n]:.0f} mm",
                 2: f"fit {metrics['fit_mpjpe'][n]:.0f} mm"}
        rows.append(panel(nbv, s["image"], o.K[n].numpy(), init, fitted,
                          fit.occlusion[n].numpy(), notes))
    return rows, metrics


def _oracle_features(nbv, bank, bg, go, bp, betas, transl, Kf, h, patches, g, stride):
    """The bank rendered at the truth, normalised, with noise; background pixels ``bg``; the
    pixels under an occluder patch replaced by random unit features. -> [B, D, h, h]."""
    import torch.nn.functional as F

    with torch.no_grad():
        out = nbv(betas=betas, global_orient=go, body_pose=bp, transl=transl)
        emitted = torch.einsum("bno,nod->bnd", out.orientation_weights, bank)
        r = nbv.render(out, emitted, Kf, (h, h))
        m = r.weights.sum(-1, keepdim=True).clamp(0, 1)
        f = m * F.normalize(r.features, dim=-1, eps=1e-6) + (1 - m) * bg
        f = f + torch.randn(f.shape, generator=g) * (ORACLE_NOISE / math.sqrt(bank.shape[-1]))
        for b, p in enumerate(patches):
            if p[2] > 0:  # feature pixel j covers crop pixels [stride j, stride (j + 1))
                x0, y0 = max(int(p[0]) // stride, 0), max(int(p[1]) // stride, 0)
                x1, y1 = (int(p[0] + p[2]) + stride - 1) // stride, \
                    (int(p[1] + p[2]) + stride - 1) // stride
                f[b, y0:y1, x0:x1] = torch.randn(f[b, y0:y1, x0:x1].shape, generator=g)
        return F.normalize(f, dim=-1).permute(0, 3, 1, 2).contiguous()


def _perturb(body_pose_aa, transl, g):
    """The oracle mode's start: ``PERTURBED_JOINTS`` turned by ``PERTURB_DEG`` about random
    axes, the translation moved by ``PERTURB_TRANSL``. -> (body_pose [B, 23, 3, 3], transl)."""
    import torch.nn.functional as F

    from nbf.body.rotations import axis_angle_to_matrix

    aa = body_pose_aa.clone()
    for j in PERTURBED_JOINTS:
        axis = F.normalize(torch.randn(aa.shape[0], 3, generator=g), dim=-1)
        aa[:, j] = aa[:, j] + axis * math.radians(PERTURB_DEG)
    return axis_angle_to_matrix(aa), transl + torch.tensor(PERTURB_TRANSL)


# ---------------------------------------------------------------------------- output

def _intrinsics(K) -> np.ndarray:
    K = np.asarray(K, np.float64)
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def _metrics(init_lsp, fit_lsp, gt) -> dict:
    from nbf.metrics import evaluate_joints

    a, b = evaluate_joints(init_lsp.float(), gt), evaluate_joints(fit_lsp.float(), gt)
    L = lambda x: [float(v) for v in x]  # noqa: E731
    return dict(init_mpjpe=L(a.per_sample_mpjpe), init_pa_mpjpe=L(a.per_sample_pa_mpjpe),
                fit_mpjpe=L(b.per_sample_mpjpe), fit_pa_mpjpe=L(b.per_sample_pa_mpjpe))


def _baseline(samples) -> dict:
    """Mean errors (mm) of the image-free references on the samples: the constant skeleton's
    MPJPE and the constant pose's PA-MPJPE."""
    from nbf.baseline import constant_pose, constant_skeleton
    from nbf.metrics import evaluate_joints

    gt = torch.from_numpy(np.stack([s["keypoints3d"] for s in samples])).double()
    n = len(samples)
    skel = evaluate_joints(constant_skeleton().expand(n, -1, -1), gt)
    pose = evaluate_joints(constant_pose().expand(n, -1, -1), gt)
    return dict(constant_mpjpe=skel.mpjpe, constant_pose_pa_mpjpe=pose.pa_mpjpe)


def _with_notes(rows, crops, metrics):
    from nbf.inference.panels import label

    S = crops[0].image.shape[0]
    out = []
    for n, row in enumerate(rows):
        row = row.copy()
        row[:, S:2 * S] = label(row[:, S:2 * S], f"init {metrics['init_mpjpe'][n]:.0f} mm", 1)
        row[:, 2 * S:3 * S] = label(row[:, 2 * S:3 * S], f"fit {metrics['fit_mpjpe'][n]:.0f} mm",
                                    1)
        out.append(row)
    return out


def _report(samples, metrics, mode, header, rows, out, start, settings, log) -> DemoResult:
    import cv2

    from nbf.inference.panels import label

    log(f"{'sample':<10}{'occluder':<12}{'init MPJPE':>11}{'PA':>7}{'fit MPJPE':>11}{'PA':>7}"
        "   (mm, standard protocol, LSP-14)")
    for n, s in enumerate(samples):
        occ = "AdvOcc@80" if s["patch"][2] > 0 else "-"
        log(f"{n:<10}{occ:<12}{metrics['init_mpjpe'][n]:>11.1f}"
            f"{metrics['init_pa_mpjpe'][n]:>7.1f}{metrics['fit_mpjpe'][n]:>11.1f}"
            f"{metrics['fit_pa_mpjpe'][n]:>7.1f}")
    mean = {k: float(np.mean(v)) for k, v in metrics.items()}
    log(f"{'mean':<22}{mean['init_mpjpe']:>11.1f}{mean['init_pa_mpjpe']:>7.1f}"
        f"{mean['fit_mpjpe']:>11.1f}{mean['fit_pa_mpjpe']:>7.1f}"
        + ("   <- ORACLE features: the fitter alone, not the method" if mode == "oracle" else ""))
    baseline = _baseline(samples)
    log(f"{'constant':<22}{baseline['constant_mpjpe']:>11.1f}"
        f"{baseline['constant_pose_pa_mpjpe']:>7.1f}"
        "   <- ignores the image (mean training skeleton / pose): the errors to beat")
    for n, row in enumerate(rows):
        cv2.imwrite(str(out / f"sample_{n}.png"), row)
    sheet = np.concatenate(rows, 0)
    band = label(np.zeros((24, sheet.shape[1], 3), np.uint8), header)
    sheet = np.concatenate([band, sheet], 0)
    summary = out / "summary.png"
    if not cv2.imwrite(str(summary), sheet):
        raise OSError(f"could not write {summary}")
    seconds = time.perf_counter() - start
    (out / "summary.json").write_text(json.dumps(
        dict(mode=mode, header=header, provenance=samples[0]["provenance"], protocol="standard",
             units="mm", settings=settings, per_sample=metrics, mean=mean, baseline=baseline,
             seconds=round(seconds, 1)), indent=1))
    log(f"wrote {summary} and sample_*.png (columns: input | init | fit | occlusion map) "
        f"in {seconds:.1f} s")
    return DemoResult(mode=mode, seconds=seconds, summary=summary, **metrics)
