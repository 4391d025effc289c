"""Crop, augmentation and normalization: one raw sample in, one network-ready sample out.

A *raw sample* is a dict of numpy arrays in original-image coordinates (see
:func:`make_raw_sample`); :func:`process` cuts the square box around ``center`` /
``box_size`` to ``crop_size`` pixels with one affine warp (rotation, scale, flip included) and
moves every label with it:

* 2D keypoints through the same affine (left/right swapped on flip); joints outside the crop
  or under the occlusion patch lose their visibility;
* 3D joints, global orientation and translation by the in-plane rotation Q (a rotation about
  the optical axis commutes with the pinhole projection) and, on flip, the mirror x ↦ −x
  (pose mirrored with :func:`skeleton.flip_smpl_pose`);
* per-pixel maps by the nearest pixel; the surface map's vertex ids (−1 outside the source),
  on flip, through the mirror permutation of the body's vertices (the subject's left side
  becomes its right);
* the camera: a crop scales the focal length by k = crop / box and moves the principal point,
  so the returned ``K`` projects the returned 3D joints onto the returned 2D joints (exactly,
  see :func:`_camera`).

Rotation convention: ``rotation`` degrees turn the image content counter-clockwise on screen.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Optional, Protocol, Tuple

import cv2
import numpy as np

from .geometry import axis_angle_to_matrix, matrix_to_axis_angle
from .occlusion import OcclusionConfig, Patch, paste_patch, random_patch, \
    visibility_after_occlusion
from .skeleton import LSP_FLIP_PERM, NUM_LSP_JOINTS, NUM_SMPL_JOINTS, SMPL_FLIP_PERM, \
    flip_smpl_pose

IMAGENET_MEAN_RGB = (0.485, 0.456, 0.406)
IMAGENET_STD_RGB = (0.229, 0.224, 0.225)
REFERENCE_CROP = 320
REFERENCE_FOCAL = 5000.0  # docs/method.md §4: f = 5000 px at a 320-px crop


class TextureSource(Protocol):
    def sample(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray: ...


@dataclass(frozen=True)
class AugmentConfig:
    """Training-time augmentation (SPIN/PARE-style ranges). Set a probability to 0 to turn a
    step off."""

    flip_prob: float = 0.5
    rotation_deg: float = 30.0  # rotation ~ clip(N(0, σ), ±2σ) ...
    rotation_prob: float = 0.6  # ... applied with this probability
    scale_jitter: float = 0.25  # box side × clip(1 + N(0, σ), 1 ± σ)
    color_noise: float = 0.4  # per-channel gain uniform in [1 − c, 1 + c]
    background_fill_prob: float = 1.0  # texture outside the source image (needs a source)


@dataclass(frozen=True)
class PipelineConfig:
    crop_size: int = REFERENCE_CROP
    augment: Optional[AugmentConfig] = None  # None: evaluation (no randomness)
    occlusion: OcclusionConfig = field(default_factory=OcclusionConfig)
    normalize: bool = True  # ImageNet mean/std, RGB, CHW float32; else HWC uint8 BGR


@dataclass(frozen=True)
class CropParams:
    center: Tuple[float, float]
    box_size: float
    rotation: float = 0.0
    flip: bool = False


def crop_matrix(params: CropParams, crop_size: int) -> np.ndarray:
    """[2, 3] affine taking source pixels to crop pixels (pixel centres at integers: the box
    [c − b/2, c + b/2] maps onto [−0.5, S − 0.5])."""
    k = crop_size / params.box_size
    a = np.deg2rad(params.rotation)
    c, s = np.cos(a), np.sin(a)
    q = np.array([[c, s], [-s, c]])
    lin = k * q
    off = np.full(2, crop_size / 2.0 - 0.5) - lin @ np.asarray(params.center, np.float64)
    m = np.concatenate([lin, off[:, None]], axis=1)
    if params.flip:
        m[0] = -m[0]
        m[0, 2] += crop_size - 1
    return m


def _rot3(rotation_deg, flip) -> np.ndarray:
    """The 3D map matching the crop: flip ∘ Q (rotation about the optical axis). One angle
    (degrees) and flag, or arrays of them [...]: [..., 3, 3]."""
    a = np.deg2rad(np.asarray(rotation_deg, np.float64))
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    q = np.stack([c, s, z, -s, c, z, z, z, o], -1).reshape(a.shape + (3, 3))
    flip = np.asarray(flip, bool)
    if not flip.any():
        return q
    return np.where(flip[..., None, None], np.diag([-1.0, 1.0, 1.0]) @ q, q)


def _clip(x: float, low: float, high: float) -> float:
    """``float(np.clip(x, low, high))`` for a float, as numpy computes it (max, then min, NaN
    kept), without its call's cost."""
    if x != x:
        return x
    x = x if x >= low else low
    return x if x <= high else high


def sample_crop_params(rng: Optional[np.random.Generator], center, box_size: float,
                       aug: Optional[AugmentConfig]) -> CropParams:
    if aug is None or rng is None:
        return CropParams(tuple(map(float, center)), float(box_size))
    s = _clip(1 + rng.normal(0, aug.scale_jitter), 1 - aug.scale_jitter,
              1 + aug.scale_jitter) if aug.scale_jitter > 0 else 1.0
    rot = 0.0
    if aug.rotation_deg > 0 and rng.uniform() < aug.rotation_prob:
        rot = _clip(rng.normal(0, aug.rotation_deg), -2 * aug.rotation_deg,
                    2 * aug.rotation_deg)
    flip = bool(rng.uniform() < aug.flip_prob)
    return CropParams(tuple(map(float, center)), float(box_size) * s, rot, flip)


def _affine_points(m: np.ndarray, kp: np.ndarray) -> np.ndarray:
    out = kp.astype(np.float32).copy()
    out[:, :2] = kp[:, :2] @ m[:, :2].T + m[:, 2]
    return out


def _warp(img: np.ndarray, m: np.ndarray, size: int, nearest: bool = False,
          border=0) -> np.ndarray:
    flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.warpAffine(img, m, (size, size), flags=flags, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=border)


def transform_body(raw: Dict[str, np.ndarray], params: CropParams) -> Dict[str, np.ndarray]:
    """3D labels and the camera through the crop (see module docstring)."""
    out: Dict[str, np.ndarray] = {}
    L = _rot3(params.rotation, params.flip)
    pose = raw["pose"].astype(np.float64).copy()
    pose[:3] = matrix_to_axis_angle(_rot3(params.rotation, False)
                                    @ axis_angle_to_matrix(pose[:3]))
    out["pose"] = (flip_smpl_pose(pose) if params.flip else pose).astype(np.float32)
    for key, perm in (("keypoints3d", LSP_FLIP_PERM), ("smpl_joints3d", SMPL_FLIP_PERM)):
        j = raw[key].astype(np.float64).copy()
        j[:, :3] = j[:, :3] @ L.T
        out[key] = (j[perm] if params.flip else j).astype(np.float32)
    # translation: needs the root joint (absolute, camera frame) to know J0 = root − t.
    root, t = raw["smpl_joints3d"][0, :3].astype(np.float64), raw["transl"].astype(np.float64)
    out["transl"] = (L @ root - (root - t)).astype(np.float32)
    return out


def _camera(raw: Dict[str, np.ndarray], m: np.ndarray, params: CropParams) -> np.ndarray:
    """Crop camera K' = [m; 0 0 1] · K · Lᵀ (L the 3D map of :func:`_rot3`), so that
    K' X' ~ m (K X) for X' = L X. With fx = fy it is again a plain pinhole matrix (focal
    scaled by crop / box, principal point moved); otherwise the rotation adds skew terms."""
    return crop_camera(raw["focal"], raw["principal_point"], m,
                       _rot3(params.rotation, params.flip))


def crop_camera(focal: np.ndarray, principal_point: np.ndarray, m: np.ndarray,
                L: np.ndarray) -> np.ndarray:
    """:func:`_camera` of the affines m [..., 2, 3] and 3D maps L [..., 3, 3] (one camera:
    focal and principal point [2]). [..., 3, 3] float32"""
    f, pp = np.asarray(focal, np.float64), np.asarray(principal_point, np.float64)
    K = np.array([[f[0], 0, pp[0]], [0, f[1], pp[1]], [0, 0, 1]])
    m = np.asarray(m, np.float64)
    A = np.concatenate([m, np.broadcast_to([0.0, 0.0, 1.0], m.shape[:-2] + (1, 3))], -2)
    return (A @ K @ np.swapaxes(L, -1, -2)).astype(np.float32)


def _color_and_fill(img: np.ndarray, inside: Optional[np.ndarray], rng, aug: AugmentConfig,
                    textures: Optional[TextureSource]) -> np.ndarray:
    out = img
    if inside is not None and textures is not None and rng.uniform() < aug.background_fill_prob:
        bg = textures.sample(rng, img.shape[0], img.shape[1])
        out = cv2.copyTo(out, inside, bg)  # the crop where inside, the texture elsewhere
    if aug.color_noise > 0:
        gain = rng.uniform(1 - aug.color_noise, 1 + aug.color_noise, size=3)
        # clip(v · gain) truncated to uint8, as a per-channel table: 20x faster than the
        # float image it replaces (measured), same values
        lut = np.clip(np.arange(256, dtype=np.float32)[:, None] * gain, 0, 255)
        out = cv2.LUT(out, lut.astype(np.uint8).reshape(256, 1, 3))
    return out


# uint8 BGR → normalized float RGB as one per-channel lookup table (cv2.LUT, float output):
# a table lookup instead of a float conversion, a channel flip and two broadcasts.
_NORM_LUT = ((np.arange(256, dtype=np.float32)[None] / 255.0
              - np.array(IMAGENET_MEAN_RGB, np.float32)[:, None])
             / np.array(IMAGENET_STD_RGB, np.float32)[:, None])  # [3 (RGB), 256]
_NORM_LUT_BGR = np.ascontiguousarray(_NORM_LUT[::-1].T).reshape(256, 1, 3)


def normalize_image(img_bgr: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] BGR → float32 [3, H, W] RGB, ImageNet mean/std."""
    hwc = cv2.LUT(np.ascontiguousarray(img_bgr), _NORM_LUT_BGR)
    return np.ascontiguousarray(hwc.transpose(2, 0, 1)[::-1])


def normalize_batch(images: "torch.Tensor", lut: "Optional[torch.Tensor]" = None) -> "torch.Tensor":
    """:func:`normalize_image` for a batch on any device: uint8 [B, H, W, 3] BGR (samples of a
    pipeline with ``normalize=False``) → float32 [B, 3, H, W] RGB. Moving uint8 through the
    loader and normalizing on the GPU carries 4x fewer bytes. ``lut``: the table
    ``_NORM_LUT`` [3 (RGB), 256] already on the images' device (made here when None)."""
    import torch

    if images.dtype != torch.uint8 or images.dim() != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be uint8 [B, H, W, 3], got {images.dtype} "
                         f"{tuple(images.shape)}")
    if lut is None:
        lut = torch.from_numpy(_NORM_LUT).to(images.device)
    idx = images.flip(-1).permute(0, 3, 1, 2).long()  # B x 3 (RGB) x H x W
    return torch.stack([lut[c][idx[:, c]] for c in range(3)], 1)


def denormalize_image(chw: np.ndarray) -> np.ndarray:
    """Inverse of :func:`normalize_image` → uint8 [H, W, 3] BGR."""
    rgb = chw.transpose(1, 2, 0) * np.array(IMAGENET_STD_RGB) + np.array(IMAGENET_MEAN_RGB)
    return np.clip(rgb[..., ::-1] * 255.0 + 0.5, 0, 255).astype(np.uint8)


def process(raw: Dict[str, np.ndarray], config: PipelineConfig,
            rng: Optional[np.random.Generator] = None,
            textures: Optional[TextureSource] = None,
            patch: Optional[Patch] = None,
            surface_mirror: Optional[np.ndarray] = None) -> Dict[str, np.ndarray]:
    """Crop / augment / occlude / normalize one raw sample (see :func:`make_raw_sample`).

    ``patch`` forces an occluder (e.g. an AdvOcc position); otherwise one is drawn with
    ``config.occlusion.prob``. A patch needs ``textures``. ``surface_mirror`` [V] (mirror
    vertex of each vertex, ``nbf.body.symmetry``) maps the surface map's ids on a flip; it is
    needed only when the sample has a surface map and is flipped.
    """
    S = config.crop_size
    aug = config.augment
    params = sample_crop_params(rng, raw["center"], float(raw["box_size"]), aug)
    m = crop_matrix(params, S)
    img = raw["image"]
    identity = np.allclose(m, [[1, 0, 0], [0, 1, 0]]) and img.shape[:2] == (S, S)
    out: Dict[str, np.ndarray] = {}
    crop = img if identity else _warp(img, m, S)
    inside = None
    if not identity and aug is not None and textures is not None:
        inside = _warp(np.ones(img.shape[:2], np.uint8), m, S, nearest=True)
    for key in ("silhouette", "part_map", "occlusion_mask"):  # always present, zeros if absent
        src = raw.get(key)
        if src is None:
            out[key] = np.zeros((S, S), np.uint8)
        else:
            out[key] = src if identity else _warp(src, m, S, nearest=True)
    out["surface_map"] = _surface_map(raw.get("surface_map"), m, S, identity, params.flip,
                                      surface_mirror)
    if aug is not None and rng is not None:
        crop = _color_and_fill(crop, inside, rng, aug, textures)

    if patch is None and rng is not None and config.occlusion.prob > 0 \
            and rng.uniform() < config.occlusion.prob:
        torso = None  # the crop's LSP-14 keypoints, where the patch goes on the torso
        if config.occlusion.placement == "torso":
            torso = _affine_points(m, raw["keypoints2d"])
        patch = random_patch(rng, S, config.occlusion.size_range,
                             config.occlusion.placement, torso)
    occ = out["occlusion_mask"]
    if patch is not None:
        if textures is None:
            raise ValueError("an occlusion patch needs a texture source")
        crop = paste_patch(crop, patch, textures.sample(rng or np.random.default_rng(0),
                                                        patch.size, patch.size))
        occ = occ | patch.mask(S, S).astype(np.uint8)
    out["occlusion_mask"] = occ

    for key, perm in (("keypoints2d", LSP_FLIP_PERM), ("smpl_joints2d", SMPL_FLIP_PERM)):
        kp = _affine_points(m, raw[key])
        if params.flip:
            kp = kp[perm]
        out[key] = visibility_after_occlusion(kp, S, S, patch)
    out.update(transform_body(raw, params))
    out["K"] = _camera(raw, m, params)
    out["image"] = normalize_image(crop) if config.normalize else np.ascontiguousarray(crop)
    for key in ("betas", "has_smpl", "has_keypoints3d", "has_smpl_joints", "has_transl",
                "has_camera", "has_silhouette"):
        out[key] = np.asarray(raw[key], np.float32)
    out["center"] = np.asarray(params.center, np.float32)
    out["box_size"] = np.float32(params.box_size)
    out["rotation"] = np.float32(params.rotation)
    out["flipped"] = np.float32(params.flip)
    return out


def _surface_map(src: Optional[np.ndarray], m: np.ndarray, S: int, identity: bool, flip: bool,
                 mirror: Optional[np.ndarray]) -> np.ndarray:
    """The surface map [S, S] int16 through the crop (−1 where the source has none)."""
    if src is None:
        return np.full((S, S), -1, np.int16)
    out = src.astype(np.int16) if identity else _warp(src.astype(np.int16), m, S, nearest=True,
                                                      border=-1)
    if flip and (out >= 0).any():
        if mirror is None:
            raise ValueError("surface_mirror is required to flip a sample with a surface_map")
        mirror = np.asarray(mirror)
        if int(out.max()) >= mirror.shape[0]:
            raise ValueError(f"surface_mirror has {mirror.shape[0]} vertices, the surface map "
                             f"names vertex {int(out.max())}")
        out = np.where(out >= 0, mirror[np.maximum(out, 0)], -1).astype(np.int16)
    return out


def make_raw_sample(image: np.ndarray, center, box_size: float, *,
                    keypoints2d: np.ndarray, pose=None, betas=None, keypoints3d=None,
                    smpl_joints2d=None, smpl_joints3d=None, transl=None, focal=None,
                    principal_point=None, silhouette=None, part_map=None,
                    occlusion_mask=None, surface_map=None) -> Dict[str, np.ndarray]:
    """Assemble a raw sample, filling absent labels with zeros and ``has_*`` flags of 0 so
    that every processed sample has the same keys and shapes (batchable). ``surface_map``
    [H, W] int16: the body-model vertex seen at each pixel (−1 background); absent, the
    processed sample's map is all −1."""
    z = lambda *s: np.zeros(s, np.float32)  # noqa: E731
    raw = dict(
        image=image, center=np.asarray(center, np.float64), box_size=float(box_size),
        keypoints2d=np.asarray(keypoints2d, np.float32),
        pose=z(72) if pose is None else np.asarray(pose, np.float32),
        betas=z(10) if betas is None else np.asarray(betas, np.float32),
        has_smpl=np.float32(pose is not None),
        keypoints3d=z(NUM_LSP_JOINTS, 4) if keypoints3d is None else np.asarray(keypoints3d),
        has_keypoints3d=np.float32(keypoints3d is not None),
        smpl_joints2d=z(NUM_SMPL_JOINTS, 3) if smpl_joints2d is None else np.asarray(smpl_joints2d),
        smpl_joints3d=z(NUM_SMPL_JOINTS, 4) if smpl_joints3d is None else np.asarray(smpl_joints3d),
        has_smpl_joints=np.float32(smpl_joints3d is not None),
        transl=z(3) if transl is None else np.asarray(transl, np.float32),
        has_transl=np.float32(transl is not None and smpl_joints3d is not None),
        # With no camera, assume docs/method.md §4's f = 5000 at 320 px for the box, centred on it.
        focal=(np.full(2, REFERENCE_FOCAL * box_size / REFERENCE_CROP) if focal is None
               else np.asarray(focal, np.float64)),
        principal_point=(np.asarray(center, np.float64) if principal_point is None
                         else np.asarray(principal_point, np.float64)),
        has_camera=np.float32(focal is not None),
        silhouette=silhouette, part_map=part_map, occlusion_mask=occlusion_mask,
        surface_map=surface_map, has_silhouette=np.float32(silhouette is not None),
    )
    return raw
