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

``--keypoints FILE.npz``: the detections read from a file (``write_keypoint_file``) instead of
run, so the GPU machine needs no mediapipe. Each entry is keyed by (setting, image index,
AdvOcc corner) and carries a fingerprint of the crop it was detected on; a crop of the run with
no entry, or whose fingerprint differs, stops the run with a one-line ``InputError``.
"""

from __future__ import annotations

from dataclasses import replace

from typing import Optional

import numpy as np
import torch

from ..camera import feature_map_intrinsics
from ..data.pipeline import denormalize_image
from ..errors import InputError
from ..model.unet import OUTPUT_STRIDE

KEYPOINT_SOURCES = ("none", "mediapipe")
#: A crop's fingerprint: its grey levels averaged over FINGERPRINT_GRID² blocks (uint8).
FINGERPRINT_GRID = 16
# Largest block difference (grey levels) of one crop drawn on two machines: the renders and
# the pasted patch differ there by rounding only (< 1 level a block); another person, pose or
# patch moves whole blocks by tens of levels.
FINGERPRINT_TOLERANCE = 3
#: The draw a keypoint file belongs to (``nbf eval``'s --data, --seed, --crop-size).
FILE_META = ("data", "seed", "crop_size")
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


def crop_fingerprint(crop_bgr: np.ndarray) -> np.ndarray:
    """uint8 [FINGERPRINT_GRID²]: a crop's (uint8 [S, S, 3]) mean grey level per block."""
    g = crop_bgr.astype(np.float64).mean(2)
    n = FINGERPRINT_GRID
    S = (g.shape[0] // n) * n
    blocks = g[:S, :S].reshape(n, S // n, n, S // n).mean((1, 3))
    return np.round(blocks).astype(np.uint8).reshape(-1)


def detect_crop(crop_bgr: np.ndarray) -> tuple:
    """The detector's most confident person on one crop: keypoints [24, 3] (u, v,
    confidence; crop pixels), found (0 or 1), 3D landmarks [33, 3]."""
    from ..detect import smpl_keypoints

    people = _detector()(crop_bgr)
    if not people:
        return np.zeros((24, 3)), 0.0, np.zeros((33, 3))
    best = max(people, key=lambda p: p.score)
    return smpl_keypoints(best.landmarks2d), 1.0, best.landmarks3d


def _crops(images: torch.Tensor) -> list:
    return [np.ascontiguousarray(denormalize_image(im.detach().cpu().numpy())) for im in images]


def detect_keypoints(images: torch.Tensor, source=None, setting: str = "clean",
                     index=None, corner=None) -> tuple:
    """Keypoints [B, 24, 3] (u, v, confidence; crop pixels) of network crops [B, 3, S, S],
    found [B] (1: a person was detected) and the detections' 3D landmarks [B, 33, 3]:
    detected, or with ``source`` a ``KeypointFile``, read for (setting, index [B], corner
    [B, 2])."""
    crops = _crops(images)
    if source is not None:
        kp, found, l3 = source.lookup(setting, index, corner, crops)
    else:
        got = [detect_crop(c) for c in crops]
        kp, found, l3 = (np.stack([g[k] for g in got]) for k in range(3))
    COUNTS["crops"] += len(crops)
    COUNTS["found"] += int(found.sum())
    return torch.from_numpy(kp).float(), torch.from_numpy(found).float(), l3


def eval_crop(data, index: int, setting: str = "clean", corner=(-1, -1), seed: int = 1000
              ) -> np.ndarray:
    """The crop (uint8 [S, S, 3] BGR) that ``nbf eval`` fits for image ``index`` of ``data``
    (``runner.EvalData``) under ``setting``, its AdvOcc patch at ``corner`` (the position the
    reference network's search chose: its report's ``<setting>/corner``), drawn as the runner
    draws it: the same textures (``seed``), normalisation and paste."""
    from .advocc import ADVOCC_SETTINGS, paste_patches
    from . import runner
    from ..data.pipeline import normalize_batch

    image = data.dataset(setting)[index]["image"].float()
    if setting in ADVOCC_SETTINGS:
        positions, size = runner.advocc_grid(setting, data.crop_size)
        hit = ((positions[:, 0] == int(corner[0])) & (positions[:, 1] == int(corner[1])))
        hit = hit.nonzero()[:, 0]
        if len(hit) != 1:
            raise ValueError(f"{setting} image {index}: corner {tuple(corner)} is not a "
                             "position of its grid")
        i = int(hit[0])
        tex = torch.from_numpy(runner.advocc_textures(data.textures, seed, index, setting,
                                                      positions.shape[0], size))
        image = paste_patches(image[None], positions[i:i + 1],
                              normalize_batch(tex[i:i + 1]))[0, 0]
    elif setting not in ("clean", "random"):
        raise ValueError(f"setting must be clean, random or one of {sorted(ADVOCC_SETTINGS)}, "
                         f"got {setting!r}")
    return np.ascontiguousarray(denormalize_image(image.numpy()))


def write_keypoint_file(path, entries: list, meta: dict) -> None:
    """Save detections for ``--keypoints FILE``. entries: dicts of setting, index, corner
    (x, y; (−1, −1) without a patch), crop (uint8 [S, S, 3] BGR, as the network sees it; or
    its ``fingerprint``) and keypoints [24, 3], found, landmarks3d [33, 3] (``detect_crop``);
    meta: ``FILE_META``."""
    def col(k, dtype):
        return np.asarray([e[k] for e in entries], dtype)

    np.savez_compressed(
        path, setting=col("setting", str), index=col("index", np.int64),
        corner=col("corner", np.int64).reshape(-1, 2),
        fingerprint=np.stack([e["fingerprint"] if "fingerprint" in e else
                              crop_fingerprint(e["crop"]) for e in entries]),
        keypoints=col("keypoints", np.float32).reshape(-1, 24, 3),
        found=col("found", np.uint8), landmarks3d=col("landmarks3d", np.float32).reshape(-1, 33, 3),
        **{f"meta_{k}": np.asarray(meta[k]) for k in FILE_META})


class KeypointFile:
    """Detections read from ``write_keypoint_file``'s file, for one draw (``FILE_META``)."""

    def __init__(self, path, data: Optional[str] = None, seed: Optional[int] = None,
                 crop_size: Optional[int] = None):
        self.path = str(path)
        try:
            with np.load(path, allow_pickle=False) as f:
                z = dict(f)
            self.meta = {k: z.pop(f"meta_{k}").item() for k in FILE_META}
            self._keys = {(str(s), int(i), int(c[0]), int(c[1])): n for n, (s, i, c) in
                          enumerate(zip(z["setting"], z["index"], z["corner"]))}
            self._z = {k: z[k] for k in ("fingerprint", "keypoints", "found", "landmarks3d")}
        except Exception as err:  # np.load's many ways to fail on a file of another kind
            raise InputError(f"keypoints {path}: not a keypoint file of nbf eval "
                             f"(nbf.eval.keypoints.write_keypoint_file): {err}",
                             arg="keypoints") from None
        want = dict(data=data, seed=seed, crop_size=crop_size)
        bad = [f"{k} {self.meta[k]} (this run: {v})" for k, v in want.items()
               if v is not None and self.meta[k] != v]
        if bad:
            raise InputError(f"keypoints {path} was detected on another draw: "
                             + ", ".join(bad), arg="keypoints")

    def __len__(self) -> int:
        return len(self._keys)

    def entries(self) -> list:
        """The file's entries (as ``write_keypoint_file`` takes them, with fingerprints)."""
        z = self._z
        return [dict(setting=k[0], index=k[1], corner=k[2:], fingerprint=z["fingerprint"][n],
                     keypoints=z["keypoints"][n], found=z["found"][n],
                     landmarks3d=z["landmarks3d"][n]) for k, n in self._keys.items()]

    def lookup(self, setting: str, index, corner, crops: list) -> tuple:
        """(keypoints [B, 24, 3], found [B], landmarks3d [B, 33, 3]) of crops (uint8
        [S, S, 3] each) of ``setting``, image ``index`` [B], AdvOcc ``corner`` [B, 2]."""
        rows = []
        for b, crop in enumerate(crops):
            i = int(index[b])
            c = (-1, -1) if corner is None else tuple(int(v) for v in corner[b])
            n = self._keys.get((setting, i, *c))
            where = f"the {setting} crop of image {i}" + (
                f" with the patch at {c}" if c != (-1, -1) else "")
            if n is None:
                raise InputError(f"keypoints {self.path} has no detection for {where} "
                                 "(detected for another network's AdvOcc search, or fewer "
                                 "images?)", arg="keypoints")
            d = np.abs(crop_fingerprint(crop).astype(int) - self._z["fingerprint"][n])
            if d.max() > FINGERPRINT_TOLERANCE:
                raise InputError(f"keypoints {self.path}: {where} differs from the crop its "
                                 f"detection was made on (up to {d.max()} grey levels)",
                                 arg="keypoints")
            rows.append(n)
        z = self._z
        return (z["keypoints"][rows].astype(np.float64), z["found"][rows].astype(np.float64),
                z["landmarks3d"][rows].astype(np.float64))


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


def fit_with_keypoints(pipe, images, intrinsics, res, weight: float, source=None,
                       setting: str = "clean", index=None, corner=None) -> dict:
    """The ``fit_kp`` and ``fit_kp_lift`` methods' predictions: method → {joints3d
    [B, 14, 3], occlusion}, and found [B]; ``source`` etc.: ``detect_keypoints``."""
    kp, found, l3 = detect_keypoints(images, source, setting, index, corner)
    kpf = kp.clone()
    kpf[..., :2] = (kpf[..., :2] + 0.5) / OUTPUT_STRIDE - 0.5  # crop → feature-map pixels
    kpf = kpf.to(images.device)
    Kf = feature_map_intrinsics(intrinsics, stride=OUTPUT_STRIDE)
    r = res.init
    fitter = keypoint_fitter(pipe, weight)
    fit = fitter.fit(res.features, Kf, r.global_orient, r.body_pose, r.betas, r.transl,
                     keypoints=kpf, second=res.second)  # the fit's starts, plus keypoints
    go, bp, tr = lifted_starts(pipe, res, kp, found, l3, intrinsics)
    lifted = fitter.fit(res.features, Kf, go, bp, r.betas, tr, keypoints=kpf)
    return {METHOD: dict(joints3d=fit.joints_lsp, occlusion=fit.occlusion),
            LIFT_METHOD: dict(joints3d=lifted.joints_lsp, occlusion=lifted.occlusion),
            "found": found}
