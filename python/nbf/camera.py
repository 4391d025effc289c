"""Camera helpers of the method: torch, batched, differentiable, dtype and device of the inputs.

Conventions, stated once:

* Camera frame: OpenCV (x right, y down, z forward), metres. A point X projects to
  u = fx·X/Z + cx, v = fy·Y/Z + cy.
* Pixel centres at integer coordinates: pixel (i, j) covers [j − ½, j + ½] × [i − ½, i + ½],
  an S-pixel image spans [−½, S − ½] and its centre is (S − 1)/2 (the crop convention of
  ``nbf.data.pipeline.crop_matrix``; the renderer ``nbf_ext.render`` uses the same).
* Weak perspective (s, tx, ty), the regression head's camera: a body point X (camera axes,
  origin at the body's translation) lands at normalized crop coordinates s·(X + tx, Y + ty)
  in [−1, 1]. Seen through a pinhole of focal length f centred on an S-pixel crop, that is the
  translation t = (tx, ty, 2f/(S·s)) (SPIN's conversion; docs/method.md's f = 5000 at S = 320).
* Feature map of stride r: feature pixel i covers crop pixels r·i … r·i + r − 1, whose centre
  is r·i + (r − 1)/2; so crop coordinate u sits at (u + ½)/r − ½ in the feature map, and
  intrinsics scale as f' = f/r, c' = (c + ½)/r − ½.
* The flip of 3DNBF's fitter (:func:`flip_180`): the body turned 180° about the camera's y axis
  through its root joint, with its pose mirrored left/right. On camera-frame points that is
  p ↦ D (p − root) + root with D = R_y(180°)·diag(−1, 1, 1) = diag(1, 1, −1): a reflection in
  depth through the root, which keeps the orthographic silhouette exactly (front/back
  ambiguity) and swaps the body's left and right.
"""

from __future__ import annotations

import torch

from .body.constants import NUM_BODY_JOINTS, SMPL_FLIP_PERMUTATION

DEFAULT_FOCAL = 5000.0  # pixels at the reference crop (docs/method.md §4)
DEFAULT_CROP_SIZE = 320  # the network's input crop, pixels
DEFAULT_FEATURE_STRIDE = 4  # 320-px crop → 80 × 80 feature map

# Non-root joints of SMPL's mirror permutation, as body_pose indices (joint j ↦ j − 1).
BODY_FLIP_PERMUTATION = tuple(p - 1 for p in SMPL_FLIP_PERMUTATION[1:])

# Relative tolerance of intrinsics_from_matrix's pinhole check: float32 crop matrices built in
# float64 carry rotation round-off of ~1e-7 of the focal length in their skew entries.
PINHOLE_RTOL = 1e-5


def _check_last(name: str, t: torch.Tensor, shape: tuple[int, ...]) -> None:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.ndim < len(shape) + 1 or tuple(t.shape[-len(shape):]) != shape:
        want = ", ".join(["B"] + [str(s) for s in shape])
        raise ValueError(f"{name} must have shape ({want}), got {tuple(t.shape)}")


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not value > 0:
        raise ValueError(f"{name} must be > 0, got {value}")
    return value


def weak_perspective_to_translation(cam: torch.Tensor, focal: float = DEFAULT_FOCAL,
                                    crop_size: float = DEFAULT_CROP_SIZE) -> torch.Tensor:
    """Weak-perspective camera (s, tx, ty) [B, 3] → perspective translation [B, 3]:
    t = (tx, ty, 2·focal/(crop_size·s)). ``s`` ≤ 0 puts the body at or behind the camera
    (t_z = ±inf or < 0); callers that regress ``s`` keep it positive."""
    _check_last("cam", cam, (3,))
    focal, crop_size = _check_positive("focal", focal), _check_positive("crop_size", crop_size)
    s, tx, ty = cam.unbind(-1)
    return torch.stack([tx, ty, (2.0 * focal / crop_size) / s], dim=-1)


def translation_to_weak_perspective(transl: torch.Tensor, focal: float = DEFAULT_FOCAL,
                                    crop_size: float = DEFAULT_CROP_SIZE) -> torch.Tensor:
    """Inverse of :func:`weak_perspective_to_translation`: transl [B, 3] → (s, tx, ty) [B, 3]
    with s = 2·focal/(crop_size·t_z)."""
    _check_last("transl", transl, (3,))
    focal, crop_size = _check_positive("focal", focal), _check_positive("crop_size", crop_size)
    tx, ty, tz = transl.unbind(-1)
    return torch.stack([(2.0 * focal / crop_size) / tz, tx, ty], dim=-1)


def crop_intrinsics(batch_size: int, focal: float = DEFAULT_FOCAL,
                    crop_size: int = DEFAULT_CROP_SIZE, dtype: torch.dtype = torch.float32,
                    device: torch.device | str | None = None) -> torch.Tensor:
    """The crop camera of :func:`weak_perspective_to_translation` as intrinsics [B, 4]:
    (f, f, (S − 1)/2, (S − 1)/2), the principal point at the crop's centre."""
    focal, crop_size = _check_positive("focal", focal), _check_positive("crop_size", crop_size)
    c = (crop_size - 1.0) / 2.0
    out = torch.empty(batch_size, 4, dtype=dtype, device=device)
    out[:, :2] = focal
    out[:, 2:] = c
    return out


def intrinsics_from_matrix(K: torch.Tensor, check: bool = True) -> torch.Tensor:
    """Pinhole matrices K [B, 3, 3] → intrinsics (fx, fy, cx, cy) [B, 4].

    ``check`` raises ValueError when K is not a plain pinhole matrix (skew, or a last row other
    than (0, 0, 1), beyond PINHOLE_RTOL of the focal length), since those terms would be lost.
    The check reads the values back to the host: pass ``check=False`` inside a captured step.
    """
    _check_last("K", K, (3, 3))
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    if check:
        off = torch.stack([K[..., 0, 1], K[..., 1, 0], K[..., 2, 0], K[..., 2, 1],
                           K[..., 2, 2] - 1.0], dim=-1).abs().amax(-1)
        scale = torch.maximum(fx.abs(), fy.abs())
        if bool((off > PINHOLE_RTOL * scale.clamp_min(1.0)).any()):
            raise ValueError("K must be pinhole matrices [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]; "
                             f"largest off-pattern entry {float(off.max()):.3g}")
    return torch.stack([fx, fy, cx, cy], dim=-1)


def feature_map_intrinsics(intrinsics: torch.Tensor,
                           stride: float = DEFAULT_FEATURE_STRIDE) -> torch.Tensor:
    """Intrinsics of a crop [B, 4] → those of its stride-``stride`` feature map [B, 4]:
    f' = f/stride, c' = (c + ½)/stride − ½ (pixel centres at integers on both grids)."""
    _check_last("intrinsics", intrinsics, (4,))
    stride = _check_positive("stride", stride)
    f, c = intrinsics[..., :2], intrinsics[..., 2:]
    return torch.cat([f / stride, (c + 0.5) / stride - 0.5], dim=-1)


def _signs(like: torch.Tensor, negate_rows: tuple[int, ...], negate_cols: tuple[int, ...]):
    """diag(r) · 1 · diag(c) as a [3, 3] tensor of ±1 on like's device, filled in place from
    Python scalars (no host tensor is built, so it is safe inside a CUDA graph capture)."""
    r = torch.ones(3, 1, dtype=like.dtype, device=like.device)
    c = torch.ones(1, 3, dtype=like.dtype, device=like.device)
    for i in negate_rows:
        r[i] = -1.0
    for j in negate_cols:
        c[0, j] = -1.0
    return r * c


def mirror_rotations(R: torch.Tensor) -> torch.Tensor:
    """Conjugate rotations by the mirror M = diag(−1, 1, 1): M R M, for R [..., 3, 3].

    Elementwise sign changes (exact), so mirroring twice gives R back bit for bit."""
    _check_last("R", R, (3, 3))
    return R * _signs(R, (0,), (0,))


def mirror_pose(body_pose: torch.Tensor) -> torch.Tensor:
    """Mirror a body pose left/right: body_pose [B, 23, 3, 3] (rotation matrices) →
    [B, 23, 3, 3], each joint taking its mirror partner's rotation conjugated by diag(−1, 1, 1)
    (SMPL's ``SMPL_FLIP_PERMUTATION``; assumes a left/right symmetric template, as SMPL's and
    the shipped one are)."""
    _check_last("body_pose", body_pose, (NUM_BODY_JOINTS, 3, 3))
    # the permutation from selects and one stack: no index tensor is built on the host
    swapped = torch.stack([body_pose[..., j, :, :] for j in BODY_FLIP_PERMUTATION], dim=-3)
    return mirror_rotations(swapped)


def flip_180(global_orient: torch.Tensor, body_pose: torch.Tensor, transl: torch.Tensor,
             root: torch.Tensor, rest_root: torch.Tensor | None = None,
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The body turned 180° about the camera's y axis through ``root``, pose mirrored
    left/right (the front/back hypothesis of 3DNBF's fitter; see the module doc).

    Args:
        global_orient: root rotation (body → camera) [B, 3, 3]
        body_pose: joint rotations [B, 23, 3, 3]
        transl: the body model's translation [B, 3]
        root: the centre of the turn in the camera frame [B, 3]; normally the posed root joint
            (``BodyModel(...).joints[:, 0]``), which then stays where it is
        rest_root: the root joint of the shaped rest body (``BodyOutput.rest_joints[:, 0]``)
            [B, 3]; default ``root − transl``, i.e. ``root`` is the posed root joint
    Returns:
        (global_orient [B, 3, 3], body_pose [B, 23, 3, 3], transl [B, 3]) of the flipped body:
        global_orient' = D · R · diag(−1, 1, 1) with D = diag(1, 1, −1), body_pose' =
        :func:`mirror_pose`, transl' = D·t + (I − D)(root − rest_root) (= t when ``root`` is
        the posed root joint). Applying it twice gives the input back.
    """
    _check_last("global_orient", global_orient, (3, 3))
    _check_last("transl", transl, (3,))
    _check_last("root", root, (3,))
    # D R M: rows scaled by D = diag(1, 1, −1), columns by M = diag(−1, 1, 1)
    orient = global_orient * _signs(global_orient, (2,), (0,))
    pose = mirror_pose(body_pose)
    if rest_root is None:
        return orient, pose, transl.clone()
    _check_last("rest_root", rest_root, (3,))
    # only z changes: D t + (I − D)(root − rest_root) has z = −t_z + 2 (root_z − rest_root_z)
    tz = 2.0 * (root[..., 2] - rest_root[..., 2]) - transl[..., 2]
    return orient, pose, torch.cat([transl[..., :2], tz[..., None]], dim=-1)
