"""``nbf eval --keypoints mediapipe``: the fit with 2D keypoints detected on each test crop.

The detector (``nbf.detect``) runs on the crop as the network sees it (the setting's
occluder pasted in), its most confident person's landmarks become the SMPL joints' 2D
keypoints (``nbf.detect.smpl_keypoints``), and the reference model's fitter runs again from
the same regression with its keypoint term on them (weight ``nbf.detect.KEYPOINT_WEIGHT``
unless ``--fit-option keypoint_weight=...`` says otherwise): the method ``fit_kp``. A crop
where nobody is found is fitted without keypoints (its row says so: ``found`` 0).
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
_DETECTOR = {}
#: crops seen and crops where a person was found, over this process (the report's meta)
COUNTS = {"crops": 0, "found": 0}


def _detector():
    from ..detect import load_detector

    if "det" not in _DETECTOR:
        _DETECTOR["det"] = load_detector(max_people=2)
    return _DETECTOR["det"]


def detect_keypoints(images: torch.Tensor) -> tuple:
    """Keypoints [B, 24, 3] (u, v, confidence; crop pixels) of network crops [B, 3, S, S]
    and found [B] (1: a person was detected)."""
    from ..detect import smpl_keypoints

    det = _detector()
    B = images.shape[0]
    kp = np.zeros((B, 24, 3))
    found = np.zeros(B)
    for b in range(B):
        crop = np.ascontiguousarray(denormalize_image(images[b].detach().cpu().numpy()))
        people = det(crop)
        if people:
            best = max(people, key=lambda p: p.score)
            kp[b] = smpl_keypoints(best.landmarks2d)
            found[b] = 1
    COUNTS["crops"] += B
    COUNTS["found"] += int(found.sum())
    return torch.from_numpy(kp).float(), torch.from_numpy(found).float()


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


def fit_with_keypoints(pipe, images, intrinsics, res, weight: float) -> dict:
    """The ``fit_kp`` method's prediction: joints3d [B, 14, 3], occlusion, found [B]."""
    kp, found = detect_keypoints(images)
    kpf = kp.clone()
    kpf[..., :2] = (kpf[..., :2] + 0.5) / OUTPUT_STRIDE - 0.5  # crop → feature-map pixels
    Kf = feature_map_intrinsics(intrinsics, stride=OUTPUT_STRIDE)
    r = res.init
    fit = keypoint_fitter(pipe, weight).fit(res.features, Kf, r.global_orient, r.body_pose,
                                            r.betas, r.transl, keypoints=kpf.to(images.device))
    return dict(joints3d=fit.joints_lsp, occlusion=fit.occlusion, found=found)
