"""``nbf eval --keypoints mediapipe``: the fit with 2D keypoints detected on each test crop.

The detector (``nbf.detect``) runs on the crop as the network sees it (the setting's
occluder pasted in), its most confident person's landmarks become the SMPL joints' 2D
keypoints (``nbf.detect.smpl_keypoints``), and the reference model's fitter runs again from
the same regression with its keypoint term on them (weight ``nbf.detect.KEYPOINT_WEIGHT``
unless ``--fit-option keypoint_weight=...`` says otherwise): the method ``fit_kp``. A crop
where nobody is found is fitted without keypoints (its row says so: ``found`` 0).
``fit_kp_lift``: the same fit started from the body lifted to the detection's metric 3D
landmarks (``nbf.detect.lift``, as ``nbf fit`` does on real photographs); a crop without a
detection starts from the regression.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from ..camera import feature_map_intrinsics
from ..data.pipeline import denormalize_image
from ..model.unet import OUTPUT_STRIDE

KEYPOINT_SOURCES = ("none", "mediapipe")
METHOD = "fit_kp"
LIFT_METHOD = "fit_kp_lift"
_DETECTOR = {}
#: crops seen and crops where a person was found, over this process (the report's meta)
COUNTS = {"crops": 0, "found": 0}


def _detector():
    from ..detect import load_detector

    if "det" not in _DETECTOR:
        _DETECTOR["det"] = load_detector(max_people=2)
    return _DETECTOR["det"]


def detect_keypoints(images: torch.Tensor) -> tuple:
    """Keypoints [B, 24, 3] (u, v, confidence; crop pixels) of network crops [B, 3, S, S],
    found [B] (1: a person was detected) and the detections' 3D landmarks [B, 33, 3]."""
    from ..detect import smpl_keypoints

    det = _detector()
    B = images.shape[0]
    kp = np.zeros((B, 24, 3))
    found = np.zeros(B)
    l3 = np.zeros((B, 33, 3))
    for b in range(B):
        crop = np.ascontiguousarray(denormalize_image(images[b].detach().cpu().numpy()))
        people = det(crop)
        if people:
            best = max(people, key=lambda p: p.score)
            kp[b] = smpl_keypoints(best.landmarks2d)
            l3[b] = best.landmarks3d
            found[b] = 1
    COUNTS["crops"] += B
    COUNTS["found"] += int(found.sum())
    return torch.from_numpy(kp).float(), torch.from_numpy(found).float(), l3


def keypoint_fitter(pipe, weight: float):
    """The pipeline's fitter with the keypoint term at ``weight`` (built once)."""
    cached = getattr(pipe, "_keypoint_fitter", None)
    if cached is None or cached.config.keypoint_weight != weight:
        from ..fit.fitter import Fitter

        cached = Fitter(pipe.nbv, pipe.bank.features.float(),
                        pipe.bank.background_feature().float(),
                        replace(pipe.config, keypoint_weight=weight),
                        body_model=pipe.body_model, gmm=pipe.fitter.gmm)
        pipe._keypoint_fitter = cached
    return cached


def lifted_starts(pipe, res, kp, found, l3, intrinsics):
    """The regression's start with each detected crop's pose lifted to its 3D landmarks and
    its translation solved on its keypoints (crop pixels). → (go, bp, transl)."""
    from ..detect import smpl_points3d
    from ..detect.lift import lift_pose, solve_translation

    r = res.init
    go, bp, tr = r.global_orient.clone(), r.body_pose.clone(), r.transl.clone()
    have = [b for b in range(len(found)) if found[b] > 0]
    if have:
        dev = go.device
        pts, w = [], []
        for b in have:
            idx, p3 = smpl_points3d(l3[b])
            pts.append(p3)
            w.append(kp[b, idx, 2].numpy())
        sel = torch.as_tensor(have, device=dev)
        lift = lift_pose(pipe.body_model, torch.as_tensor(np.stack(pts), dtype=torch.float32),
                         torch.as_tensor(np.stack(w), dtype=torch.float32), r.betas[sel])
        J = pipe.body_model(betas=r.betas[sel], global_orient=lift.global_orient,
                            body_pose=lift.body_pose).joints
        t = solve_translation(J.cpu(), kp[have].double(), intrinsics[sel].cpu().double())
        go[sel], bp[sel], tr[sel] = lift.global_orient, lift.body_pose, t.to(tr)
    return go, bp, tr


def fit_with_keypoints(pipe, images, intrinsics, res, weight: float) -> dict:
    """The ``fit_kp`` and ``fit_kp_lift`` methods' predictions: method → {joints3d
    [B, 14, 3], occlusion}, and found [B]."""
    kp, found, l3 = detect_keypoints(images)
    kpf = kp.clone()
    kpf[..., :2] = (kpf[..., :2] + 0.5) / OUTPUT_STRIDE - 0.5  # crop → feature-map pixels
    kpf = kpf.to(images.device)
    Kf = feature_map_intrinsics(intrinsics, stride=OUTPUT_STRIDE)
    r = res.init
    fitter = keypoint_fitter(pipe, weight)
    fit = fitter.fit(res.features, Kf, r.global_orient, r.body_pose, r.betas, r.transl,
                     keypoints=kpf)
    go, bp, tr = lifted_starts(pipe, res, kp, found, l3, intrinsics)
    lifted = fitter.fit(res.features, Kf, go, bp, r.betas, tr, keypoints=kpf)
    return {METHOD: dict(joints3d=fit.joints_lsp, occlusion=fit.occlusion),
            LIFT_METHOD: dict(joints3d=lifted.joints_lsp, occlusion=lifted.occlusion),
            "found": found}
