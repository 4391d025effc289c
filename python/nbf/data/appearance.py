"""Appearance of synthetic people: clothing regions, colours, patterns, skin, hair, light.

Each visible surface point gets a *region* (skin, top, bottom, shoes, hair) from its body part
(the SMPL joint with the largest skinning weight) and its rest-pose position; per sample the engine
draws sleeve and leg lengths, a colour per region, a pattern per garment and a light, then
shades every pixel by Lambert's law on interpolated vertex normals.

Patterns are functions of the *rest-pose* surface point under the pixel, so they stay glued
to the body when it moves (stripes follow the torso, checks bend with the legs).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import cv2
import numpy as np
import torch

from .skeleton import SMPL_INDEX

SKIN, TOP, BOTTOM, SHOES, HAIR = range(5)
NUM_REGIONS = 5

#: Skin tones (RGB) spanning light to dark, from common photographic references.
SKIN_TONES_RGB = np.array([
    (255, 224, 196), (241, 194, 167), (224, 172, 135), (198, 144, 110), (176, 118, 84),
    (141, 85, 57), (110, 68, 44), (84, 51, 33), (236, 188, 150), (205, 155, 115),
], np.float32)
HAIR_RGB = np.array([(25, 20, 18), (55, 38, 28), (95, 65, 40), (190, 160, 110),
                     (130, 60, 35), (140, 140, 140)], np.float32)

_HEAD = {"neck", "head"}
_TORSO = {"pelvis", "spine1", "spine2", "spine3", "left_collar", "right_collar"}
_LEG = {"left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
        "left_foot", "right_foot"}
_ARM = {"left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist",
        "right_wrist", "left_hand", "right_hand"}


def _part_mask(parts: np.ndarray, names) -> np.ndarray:
    return np.isin(parts, [SMPL_INDEX[n] for n in names])


def surface_regions(parts: np.ndarray, rest_points: np.ndarray, rest_joints: np.ndarray,
                    sleeve: float, leg: float) -> np.ndarray:
    """[P] region id of P surface points given their body part [P] and rest-pose position
    [P, 3] (vertices, or per-pixel interpolated points).

    Garment edges are straight cuts in the T-pose rest frame, so hems look sewn, not like
    the jagged border of the skinning parts: sleeves end at ``sleeve`` ∈ [0, 1] of the way
    shoulder → wrist (along x, the arms lie along ±x), trousers at ``leg`` ∈ [0, 1] of the way
    hip → ankle (along y), the waist at spine1's height, the neckline just under the neck
    joint, shoes below the ankle. Hair: the crown and the back of the head down to the nape.
    """
    J = lambda name: rest_joints[SMPL_INDEX[name]]  # noqa: E731
    x, y, z = np.abs(rest_points[:, 0]), rest_points[:, 1], rest_points[:, 2]
    region = np.full(len(parts), SKIN, np.int64)
    torso = _part_mask(parts, _TORSO | _HEAD)
    arm, leg_v = _part_mask(parts, _ARM), _part_mask(parts, _LEG)
    neck_cut = J("neck")[1] - 0.03
    region[torso & (y < neck_cut)] = TOP
    region[torso & (y < J("spine1")[1])] = BOTTOM
    sh, wr = abs(J("left_shoulder")[0]), abs(J("left_wrist")[0])
    region[arm & (x < sh + sleeve * (wr - sh))] = TOP
    hip, ankle = J("left_hip")[1], J("left_ankle")[1]
    region[leg_v & (y > hip - leg * (hip - ankle))] = BOTTOM
    region[leg_v & (y < ankle + 0.03)] = SHOES
    head = parts == SMPL_INDEX["head"]
    hj = J("head")
    region[head & ((y > hj[1] + 0.08) | ((z < hj[2]) & (y > hj[1] - 0.04)))] = HAIR
    return region


@dataclass(frozen=True)
class LightConfig:
    ambient: Tuple[float, float] = (0.25, 0.5)
    diffuse: Tuple[float, float] = (0.5, 0.85)
    spread: float = 1.2  # light direction (x, y) offsets ~ U(±spread) around the view axis


@dataclass
class Outfit:
    """One sample's appearance draw."""

    sleeve: float  # sleeve length, fraction shoulder → wrist
    leg: float  # trouser length, fraction hip → ankle
    colors: np.ndarray  # [NUM_REGIONS, 3] BGR float 0..255
    second: np.ndarray  # [NUM_REGIONS, 3] pattern colour
    pattern: np.ndarray  # [NUM_REGIONS] pattern id (0 solid, 1 h-stripes, 2 v-stripes, 3 checks)
    period: np.ndarray  # [NUM_REGIONS] pattern period in metres
    light_dir: np.ndarray  # [3] unit, from the surface towards the light (camera frame)
    ambient: float
    diffuse: float


def _cloth_color(rng: np.random.Generator) -> np.ndarray:
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(0, 230), rng.uniform(35, 245)]]], np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].astype(np.float32)


def sample_outfit(rng: np.random.Generator, light: LightConfig = LightConfig()) -> Outfit:
    colors = np.stack([_cloth_color(rng) for _ in range(NUM_REGIONS)])
    second = np.stack([_cloth_color(rng) for _ in range(NUM_REGIONS)])
    skin = SKIN_TONES_RGB[rng.integers(len(SKIN_TONES_RGB))] * rng.uniform(0.9, 1.1, 3)
    colors[SKIN] = np.clip(skin[::-1], 0, 255)
    colors[HAIR] = HAIR_RGB[rng.integers(len(HAIR_RGB))][::-1]
    colors[SHOES] *= 0.5
    pattern = rng.choice(4, size=NUM_REGIONS, p=[0.45, 0.2, 0.15, 0.2])
    pattern[[SKIN, HAIR, SHOES]] = 0
    lx, ly = rng.uniform(-light.spread, light.spread, 2)
    d = np.array([lx, ly - 0.5, -1.0])  # from above on average; camera looks along +z
    sleeve = rng.uniform(0.85, 1.0) if rng.uniform() < 0.5 else rng.uniform(0.1, 0.45)
    leg = rng.uniform(0.85, 1.02) if rng.uniform() < 0.6 else rng.uniform(0.2, 0.55)
    return Outfit(sleeve=float(sleeve), leg=float(leg), colors=colors, second=second,
                  pattern=pattern, period=rng.uniform(0.03, 0.12, NUM_REGIONS),
                  light_dir=d / np.linalg.norm(d), ambient=float(rng.uniform(*light.ambient)),
                  diffuse=float(rng.uniform(*light.diffuse)))


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted vertex normals [V, 3] of a mesh with outward counter-clockwise faces."""
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    fn = torch.linalg.cross(v1 - v0, v2 - v0)
    n = torch.zeros_like(verts)
    for i in range(3):
        n.index_add_(0, faces[:, i], fn)
    return torch.nn.functional.normalize(n, dim=1, eps=1e-12)


def shade(region: torch.Tensor, rest_xyz: torch.Tensor, normal: torch.Tensor,
          outfit: Outfit) -> torch.Tensor:
    """Colour [P, 3] (BGR 0..255) of P visible pixels from their region [P], rest-pose
    surface point [P, 3] and camera-frame unit normal [P, 3]."""
    base = torch.from_numpy(outfit.colors)[region]
    alt = torch.from_numpy(outfit.second)[region]
    pat = torch.from_numpy(outfit.pattern)[region]
    period = torch.from_numpy(outfit.period.astype(np.float32))[region]
    phase_y = torch.floor(rest_xyz[:, 1] / period)
    phase_x = torch.floor((rest_xyz[:, 0] + rest_xyz[:, 2]) / period)
    use_alt = torch.zeros_like(pat, dtype=torch.bool)
    use_alt |= (pat == 1) & (phase_y.remainder(2) == 0)
    use_alt |= (pat == 2) & (phase_x.remainder(2) == 0)
    use_alt |= (pat == 3) & ((phase_x + phase_y).remainder(2) == 0)
    albedo = torch.where(use_alt[:, None], alt, base)
    light = torch.from_numpy(outfit.light_dir.astype(np.float32))
    lambert = (normal @ light).clamp_min(0.0)
    return (albedo * (outfit.ambient + outfit.diffuse * lambert)[:, None]).clamp(0, 255)
