"""Why the oracle demo stops short of its truth: what the default objective scores there, and how
well each feature set sees a limb's depth.

1. On the demo's oracle problem (``nbf.inference.demo.oracle_problem``), the default objective
   (likelihood, priors, the depth anchor at the default weight against the perturbed start) at
   the truth, at the start and at the end of each arm's fit (arms as oracle_ab.py's; the
   demo's stages ``TRANSL_STAGES``, no flip check).
2. The bank's depth contrast: the mean cosine between a kernel's orientation rows (1: the bins
   are one feature, so the orientation, depth included, is not in the features).
3. Depth seen against the image plane: per limb, |ΔL| summed over turns of ±10° about the
   in-plane axis perpendicular to the limb (out of the image plane) and about the camera's z
   axis (in it), ΔL the likelihood's change; their ratio, on the demo's features at its start
   and truth and, on the first 16 cached people of oracle_ab.py, on oracle and network
   features at the network's init and at the truth.

    PYTHONPATH=python:experiments:experiments/objective:. python \\
        experiments/objective/demo_depth_probe.py --cache /tmp/oab4.pt \\
        --arm def= --arm lr005=lr=0.005 --out X.json

(The record's explore and σ arms need the fitter options of notes/objective.md's section "The
oracle demo's 30 mm", removed after that A/B.)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nbf.body import constants as BC
from nbf.body.rotations import axis_angle_to_matrix, matrix_to_rot6d
from nbf.camera import feature_map_intrinsics, intrinsics_from_matrix
from nbf.data.demo_samples import load_samples
from nbf.fit import TRANSL_STAGES, FitConfig, Fitter
from nbf.fit.pipeline import NBFPipeline
from nbf.inference.demo import _metrics, oracle_problem
from nbf.model.unet import OUTPUT_STRIDE
from nbf.nbv.labels import feature_labels

from fit_oracle import oracle_features
from oracle_ab import parse_arm

# (the joint whose rotation turns the limb, the limb's end joint): arms and legs
LIMBS = ((16, 18), (17, 19), (18, 20), (19, 21), (1, 4), (2, 5), (4, 7), (5, 8))
TURN = math.radians(10.0)


def bank_contrast(bank: torch.Tensor) -> float:
    b = F.normalize(bank.float(), dim=-1)
    c = torch.einsum("nod,npd->nop", b, b)
    off = ~torch.eye(b.shape[1], dtype=torch.bool)
    return float(c[:, off].mean())


@torch.no_grad()
def depth_seen(fitter, feats, Kf, go, bp, betas, transl) -> torch.Tensor:
    """[B, 8]: per limb, the likelihood's |change| under the depth turns over that under the
    in-plane turns."""
    obs, s_bg, K, go, bp, be, tr, _ = fitter._inputs(feats, Kf, go, bp, betas, transl, None)

    def lik(pose):
        params = [matrix_to_rot6d(go), matrix_to_rot6d(pose), tr, be]
        return fitter._evaluate(params, obs, s_bg, K, None)[1].loss

    L0 = lik(bp)
    joints = fitter.nbv(betas=be, global_orient=go, body_pose=bp, transl=tr).joints
    glob = [go]  # each joint's camera-frame rotation
    for j in range(1, BC.NUM_JOINTS):
        glob.append(glob[BC.SMPL_PARENTS[j]] @ bp[:, j - 1])
    z = torch.tensor([0.0, 0.0, 1.0]).expand(bp.shape[0], 3)
    ratios = []
    for a, b in LIMBS:
        d = F.normalize(joints[:, b] - joints[:, a], dim=-1)
        cost = []
        for axis in (F.normalize(torch.cross(d, z, dim=-1), dim=-1), z):
            c = 0.0
            for sign in (1.0, -1.0):
                Q = axis_angle_to_matrix(axis * sign * TURN)
                pose = bp.clone()
                pose[:, a - 1] = glob[BC.SMPL_PARENTS[a]].transpose(-1, -2) @ Q @ glob[a]
                c = c + (lik(pose) - L0).abs()
            cost.append(c)
        ratios.append(cost[0] / cost[1].clamp_min(1e-8))
    return torch.stack(ratios, 1)


def pct(x) -> list:
    return [round(float(v), 3) for v in np.percentile(np.asarray(x).ravel(), [10, 50, 90])]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cache", default="/tmp/oab4.pt", help="oracle_ab.py's prepared data")
    p.add_argument("--num", type=int, default=16, help="cached people for part 3")
    p.add_argument("--arm", action="append", default=[])
    p.add_argument("--out", required=True)
    a = p.parse_args()
    torch.set_num_threads(1)
    samples = load_samples()
    o = oracle_problem(samples)
    gt = torch.from_numpy(np.stack([s["keypoints3d"] for s in samples])).float()
    t = lambda k: torch.from_numpy(np.stack([s[k] for s in samples])).float()  # noqa: E731
    bp_true = axis_angle_to_matrix(t("pose")[:, 3:].reshape(-1, 23, 3))
    base = FitConfig(stages=TRANSL_STAGES, flip_check=False, cuda_graph=False)
    betas = o.betas if o.betas is not None else torch.zeros(len(samples), o.nbv.num_betas)
    ref = Fitter(o.nbv, o.bank, o.bg, base, body_model=o.body)
    obs, s_bg, K, go, bp0, be, tr0, _ = ref._inputs(o.features, o.Kf, o.global_orient,
                                                    o.body_pose0, betas, o.transl0, None)
    with torch.no_grad():
        z0 = o.nbv(betas=be, global_orient=go, body_pose=bp0, transl=tr0).limb_directions[..., 2]
    anchor = (matrix_to_rot6d(go), matrix_to_rot6d(bp0), z0)

    @torch.no_grad()
    def score(pose_go, pose_bp, transl):
        total, lk, _ = ref.objective(matrix_to_rot6d(pose_go), matrix_to_rot6d(pose_bp), transl,
                                     be, obs, s_bg, K, None, anchor=anchor)
        return [round(float(v), 4) for v in total], [round(float(v), 4) for v in lk.loss]

    out = {"default_objective": {"truth": score(go, bp_true, t("transl")),
                                 "start": score(go, bp0, tr0)}, "arms": {}}
    for text in a.arm:
        name, _, _, opts, _, _ = parse_arm(text)
        cfg = dataclasses.replace(base, **opts)
        r = Fitter(o.nbv, o.bank, o.bg, cfg, body_model=o.body).fit(
            o.features, o.Kf, go, bp0, betas, tr0)
        out["arms"][name] = {"fit_mpjpe_mm": [round(v, 1) for v in
                                              _metrics(o.init_lsp, r.joints_lsp, gt)["fit_mpjpe"]],
                             "default_objective": score(r.global_orient, r.body_pose, r.transl)}
    print(json.dumps(out, indent=1), flush=True)

    pipe = NBFPipeline.from_pretrained(None)
    bank = pipe.bank.features.float()
    out["bank_contrast"] = {"demo": bank_contrast(o.bank), "shipped": bank_contrast(bank)}
    seen = {"demo_start": depth_seen(ref, o.features, o.Kf, go, bp0, betas, tr0),
            "demo_truth": depth_seen(ref, o.features, o.Kf, go, bp_true, betas, t("transl"))}
    data = torch.load(a.cache, weights_only=True)
    net = Fitter(pipe.nbv, bank, pipe.bank.background_feature().float(),
                 FitConfig(cuda_graph=False), body_model=pipe.body_model)
    shim = type("P", (), {"bank": type("B", (), {
        "features": bank, "background_feature": pipe.bank.background_feature})})
    for s in range(0, a.num, 8):
        d = {k: v[s:s + 8] for k, v in data.items()}
        Kf = feature_map_intrinsics(intrinsics_from_matrix(d["K"].float()), stride=OUTPUT_STRIDE)
        lab = feature_labels(pipe.nbv, d["surface_map"], d["occlusion_mask"],
                             d["smpl_joints3d"][..., :3].float(), stride=OUTPUT_STRIDE)
        for kind, feats in (("oracle", oracle_features(shim, lab, d["features"].float())),
                            ("network", F.normalize(d["features"].float(), dim=1))):
            for at in ("init", "truth"):
                r = depth_seen(net, feats, Kf, d[f"{at}_go"], d[f"{at}_bp"], d[f"{at}_betas"],
                               d[f"{at}_transl"])
                key = f"{kind}_{at}"
                seen[key] = torch.cat([seen[key], r]) if key in seen else r
    out["depth_seen_over_plane"] = {
        k: {"limbs_p10_p50_p90": pct(v), "per_person_median": pct(v.median(1).values)}
        for k, v in seen.items()}
    print(json.dumps({k: out[k] for k in ("bank_contrast", "depth_seen_over_plane")}, indent=1))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
