"""The occlusion patch of docs/method.md §7 and the AdvOcc sliding-window grid.

A square textured patch is pasted on the crop; joints under it (or outside the crop) lose
their visibility flag, which is what the evaluation masks by.

AdvOcc grid. The protocol is defined on a 224-pixel reference crop: patch size ``a`` (40 or
80) slides with stride ``s`` (10) and takes ``n = ceil((224 − a) / s + 1)`` positions per axis,
so the last row/column hangs over the border: n = 20 for a = 40 and 16 for a = 80, giving the
paper's 400 / 256 positions. At another crop size c every length scales by c / 224 (at 320: 57
/ 114 px patches, top-left corners every 10·320/224 ≈ 14.3 px, rounded to whole pixels).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

ADVOCC_REFERENCE_SIZE = 224
ADVOCC_STRIDE_REF = 10


def advocc_grid_size(patch_ref: int, stride_ref: int = ADVOCC_STRIDE_REF,
                     reference: int = ADVOCC_REFERENCE_SIZE) -> int:
    """Positions per axis: ceil((reference − patch) / stride + 1)."""
    if not 0 < patch_ref <= reference or stride_ref <= 0:
        raise ValueError(f"need 0 < patch ({patch_ref}) <= reference ({reference}), stride > 0")
    return int(math.ceil((reference - patch_ref) / stride_ref + 1))


def advocc_patch_size(patch_ref: int, crop_size: int,
                      reference: int = ADVOCC_REFERENCE_SIZE) -> int:
    """The patch side at ``crop_size``: 40 → 57 and 80 → 114 at 320."""
    return int(round(patch_ref * crop_size / reference))


def advocc_positions(patch_ref: int, crop_size: int, stride_ref: int = ADVOCC_STRIDE_REF,
                     reference: int = ADVOCC_REFERENCE_SIZE) -> np.ndarray:
    """Top-left corners (x, y) in crop pixels of every AdvOcc position, row-major
    (index = row · n + column, row = y). [n², 2] int64."""
    n = advocc_grid_size(patch_ref, stride_ref, reference)
    steps = np.round(np.arange(n) * stride_ref * crop_size / reference).astype(np.int64)
    ys, xs = np.meshgrid(steps, steps, indexing="ij")
    return np.stack([xs.reshape(-1), ys.reshape(-1)], axis=1)


@dataclass(frozen=True)
class Patch:
    """A square occluder: top-left (x, y) and side, in crop pixels (may overhang the crop)."""

    x: int
    y: int
    size: int

    def mask(self, height: int, width: int) -> np.ndarray:
        m = np.zeros((height, width), dtype=bool)
        x0, y0 = max(self.x, 0), max(self.y, 0)
        x1, y1 = min(self.x + self.size, width), min(self.y + self.size, height)
        if x1 > x0 and y1 > y0:
            m[y0:y1, x0:x1] = True
        return m

    def covers(self, xy: np.ndarray) -> np.ndarray:
        """[J] bool: points (x, y) [J, >=2] inside the patch (pixel-centre convention: pixel
        column j covers [j − 0.5, j + 0.5))."""
        x, y = xy[:, 0], xy[:, 1]
        return ((x >= self.x - 0.5) & (x < self.x + self.size - 0.5) &
                (y >= self.y - 0.5) & (y < self.y + self.size - 0.5))


def paste_patch(image: np.ndarray, patch: Patch, texture: np.ndarray) -> np.ndarray:
    """Paste ``texture`` [size, size, 3] into ``image`` [H, W, 3] at ``patch`` (clipped)."""
    h, w = image.shape[:2]
    if texture.shape[:2] != (patch.size, patch.size):
        raise ValueError(f"texture is {texture.shape[:2]}, patch needs {patch.size}²")
    out = image.copy()
    x0, y0 = max(patch.x, 0), max(patch.y, 0)
    x1, y1 = min(patch.x + patch.size, w), min(patch.y + patch.size, h)
    if x1 > x0 and y1 > y0:
        out[y0:y1, x0:x1] = texture[y0 - patch.y:y1 - patch.y, x0 - patch.x:x1 - patch.x]
    return out


def visibility_after_occlusion(keypoints: np.ndarray, width: int, height: int,
                               patch: Optional[Patch] = None) -> np.ndarray:
    """Keypoints [J, 3] with the visibility column zeroed for joints outside the crop or under
    ``patch``. The input is not modified."""
    out = keypoints.copy()
    x, y = out[:, 0], out[:, 1]
    outside = (x < -0.5) | (x >= width - 0.5) | (y < -0.5) | (y >= height - 0.5)
    hidden = outside if patch is None else outside | patch.covers(out)
    out[hidden, 2] = 0.0
    return out


def advocc_patches(patch_ref: int, crop_size: int, stride_ref: int = ADVOCC_STRIDE_REF,
                   reference: int = ADVOCC_REFERENCE_SIZE) -> List["Patch"]:
    """Every AdvOcc patch at ``crop_size`` (e.g. 400 patches of 57 px for 40 at 320), in the
    order of :func:`advocc_positions`. Feed one to ``BodyDataset.get(i, patch)``; a dataset
    without augmentation draws the same texture crop for every position of one image."""
    size = advocc_patch_size(patch_ref, crop_size, reference)
    return [Patch(int(x), int(y), size)
            for x, y in advocc_positions(patch_ref, crop_size, stride_ref, reference)]


@dataclass(frozen=True)
class OcclusionConfig:
    """Random occlusion during training / synthetic data: with probability ``prob`` a square
    patch of side uniform in ``size_range`` (crop pixels). ``placement`` says where its centre
    falls: "uniform", anywhere in the crop; "centre", normal about the crop's centre (where the
    person is) with a standard deviation of a sixth of the side, clipped to the crop, so most
    patches cover the body as the AdvOcc search's worst positions do; "torso", on the
    person's own torso (:func:`torso_patch`), wherever the crop puts it."""

    prob: float = 0.0
    size_range: Tuple[int, int] = (40, 120)
    placement: str = "uniform"


PATCH_PLACEMENTS = ("uniform", "centre", "torso")

# "torso": the centre's standard deviation about the torso's axis, in torso lengths
TORSO_JITTER = 0.25
# LSP-14 indices of the hips (their midpoint: the pelvis) and the neck (constants.LSP_JOINT_NAMES)
LSP_HIPS, LSP_NECK = (2, 3), 12


def draw_patch(rng: np.random.Generator, crop_size: int, size_range: Tuple[int, int],
               placement: str = "uniform") -> Tuple[int, np.ndarray]:
    """The random draws of one patch: its side and three numbers that place it. "uniform" and
    "centre": the centre (x, y) in crop pixels, then 0; "torso": (t, u, v), t uniform in
    [0, 1] along the pelvis → neck segment and (u, v) normal with sd ``TORSO_JITTER``, in
    torso lengths along the crop's axes (:func:`torso_patch` turns them into a square once the
    crop's joints are known)."""
    size = int(rng.integers(size_range[0], size_range[1] + 1))
    if placement == "uniform":
        q = np.append(rng.uniform(0, crop_size, size=2), 0.0)
    elif placement == "centre":
        q = np.append(np.clip(rng.normal(crop_size / 2.0, crop_size / 6.0, size=2), 0,
                              crop_size), 0.0)
    elif placement == "torso":
        q = np.append(rng.uniform(), rng.normal(0.0, TORSO_JITTER, size=2))
    else:
        raise ValueError(f"placement must be one of {PATCH_PLACEMENTS}, got {placement!r}")
    return size, q


def torso_patch(size: int, tuv: np.ndarray, keypoints: np.ndarray, crop_size: int) -> Patch:
    """The "torso" square of side ``size`` for the draws ``tuv`` (:func:`draw_patch`) on a crop
    whose LSP-14 keypoints [14, >=2] (crop pixels) are given: centred at pelvis + t·(neck −
    pelvis) + (u, v)·|neck − pelvis|, clipped to the crop. float64, in the order the GPU
    engine computes it (``synth_gpu._torso_corners``)."""
    kp = np.asarray(keypoints, np.float64)
    pelvis = (kp[LSP_HIPS[0], :2] + kp[LSP_HIPS[1], :2]) * 0.5
    d = kp[LSP_NECK, :2] - pelvis
    length = np.sqrt(d[0] * d[0] + d[1] * d[1])
    c = np.clip(pelvis + tuv[0] * d + length * np.asarray(tuv[1:3], np.float64), 0, crop_size)
    return Patch(int(np.round(c[0] - size / 2)), int(np.round(c[1] - size / 2)), size)


def random_patch(rng: np.random.Generator, crop_size: int,
                 size_range: Tuple[int, int], placement: str = "uniform",
                 keypoints: Optional[np.ndarray] = None) -> Patch:
    """One random patch (:func:`draw_patch`); "torso" needs the crop's LSP-14 ``keypoints``."""
    size, q = draw_patch(rng, crop_size, size_range, placement)
    if placement == "torso":
        if keypoints is None:
            raise ValueError("the torso placement needs the crop's keypoints")
        return torso_patch(size, q, keypoints, crop_size)
    return Patch(int(round(q[0] - size / 2)), int(round(q[1] - size / 2)), size)
