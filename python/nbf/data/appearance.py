"""Appearance of synthetic people: clothing regions, colours, patterns, skin, hair, light.

Each visible surface point gets a *region* (skin, top, bottom, shoes, hair) from its body part
(the SMPL joint with the largest skinning weight) and its rest-pose position; per sample the engine
draws sleeve and leg lengths, a colour per region, a pattern per garment and a light, then
shades every pixel by Lambert's law on interpolated vertex normals.

Patterns are functions of the *rest-pose* surface point under the pixel, so they stay glued
to the body when it moves (stripes follow the torso, checks bend with the legs). Like the
background textures, the pattern families are split: garments of the test population wear only
:data:`CLOTH_TEST_PATTERNS`, all others only :data:`CLOTH_TRAIN_PATTERNS` (plain cloth, a colour
without a pattern, is worn in both: it has no structure to memorise).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Dict, Sequence, Tuple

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


#: Garment pattern families (names index :data:`CLOTH_PATTERNS`; id 0 is plain cloth).
CLOTH_PLAIN = "plain"
CLOTH_TRAIN_PATTERNS: Tuple[str, ...] = ("hstripes", "vstripes", "checks", "diagonal")
CLOTH_TEST_PATTERNS: Tuple[str, ...] = ("dots", "zigzag", "plaid", "waves")
CLOTH_PATTERNS: Tuple[str, ...] = (CLOTH_PLAIN,) + CLOTH_TRAIN_PATTERNS + CLOTH_TEST_PATTERNS
PLAIN_PROB = 0.45  # share of plain garments; the split's patterns share the rest evenly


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
    pattern: np.ndarray  # [NUM_REGIONS] index into CLOTH_PATTERNS (0: plain)
    period: np.ndarray  # [NUM_REGIONS] pattern period in metres
    light_dir: np.ndarray  # [3] unit, from the surface towards the light (camera frame)
    ambient: float
    diffuse: float


_HSV_LOW, _HSV_HIGH = np.array([0.0, 0.0, 35.0]), np.array([180.0, 230.0, 245.0])
_PLAIN_REGIONS = np.array([SKIN, HAIR, SHOES])  # regions that wear no pattern


def _hsv_to_bgr(hsv: np.ndarray) -> np.ndarray:
    """Cloth colours uint8 HSV [..., 3] → BGR float32 [..., 3], converted as a column image,
    one pixel a row: OpenCV's vector path for a row of pixels rounds differently from its
    scalar one, and a row of one pixel takes the scalar path (the same bytes as a one-pixel
    image for every colour the outfit draws: experiments/hsv_column_check.py)."""
    bgr = cv2.cvtColor(hsv.reshape(-1, 1, 3), cv2.COLOR_HSV2BGR)
    return bgr.reshape(hsv.shape).astype(np.float32)


@functools.lru_cache(maxsize=None)
def _pattern_choices(patterns: Tuple[str, ...]) -> Tuple[np.ndarray, np.ndarray]:
    """The pattern ids a garment may wear (plain first) and their probabilities."""
    if not patterns or any(p not in CLOTH_PATTERNS[1:] for p in patterns):
        raise ValueError(f"patterns must be a non-empty subset of {CLOTH_PATTERNS[1:]}, "
                         f"got {patterns}")
    ids = np.array([0] + [CLOTH_PATTERNS.index(p) for p in patterns])
    prob = np.array([PLAIN_PROB] + [(1 - PLAIN_PROB) / len(patterns)] * len(patterns))
    return ids, prob


def draw_outfit(rng: np.random.Generator, light: LightConfig = LightConfig(),
                patterns: Tuple[str, ...] = CLOTH_TRAIN_PATTERNS) -> tuple:
    """:func:`sample_outfit`'s draws alone, in its order, for :func:`outfit_arrays`: cloth
    colours (hue, saturation, value uniform per colour, colour after colour: one call draws
    what 2 · NUM_REGIONS scalar calls would) [2 · NUM_REGIONS, 3], the skin tone and its
    per-channel gain [3], the hair colour, each region's pattern choice [NUM_REGIONS], the
    light's offsets [2], sleeve, leg, pattern periods [NUM_REGIONS], ambient, diffuse."""
    ids, prob = _pattern_choices(tuple(patterns))
    hsv = rng.uniform(_HSV_LOW, _HSV_HIGH, (2 * NUM_REGIONS, 3))
    tone = rng.integers(len(SKIN_TONES_RGB))
    gain = rng.uniform(0.9, 1.1, 3)
    hair = rng.integers(len(HAIR_RGB))
    pick = rng.choice(len(ids), size=NUM_REGIONS, p=prob)
    offsets = rng.uniform(-light.spread, light.spread, 2)
    sleeve = rng.uniform(0.85, 1.0) if rng.uniform() < 0.5 else rng.uniform(0.1, 0.45)
    leg = rng.uniform(0.85, 1.02) if rng.uniform() < 0.6 else rng.uniform(0.2, 0.55)
    period = rng.uniform(0.03, 0.12, NUM_REGIONS)
    return (hsv, tone, gain, hair, pick, offsets, float(sleeve), float(leg), period,
            float(rng.uniform(*light.ambient)), float(rng.uniform(*light.diffuse)))


def outfit_arrays(draws: Sequence[tuple],
                  patterns: Tuple[str, ...] = CLOTH_TRAIN_PATTERNS) -> Dict[str, np.ndarray]:
    """The outfits of :func:`draw_outfit`'s ``draws`` (made with ``patterns``), stacked: each
    :class:`Outfit` field [B, ...] (sleeve, leg, ambient and diffuse [B] float64). The same
    operations for one outfit or a batch, element by element (the same values)."""
    ids, _ = _pattern_choices(tuple(patterns))
    (hsv, tone, gain, hair, pick, offsets, sleeve, leg, period, ambient,
     diffuse) = (np.array(v) for v in zip(*draws))
    drawn = _hsv_to_bgr(hsv.astype(np.uint8))  # B x 2R x 3
    colors, second = drawn[:, :NUM_REGIONS], drawn[:, NUM_REGIONS:]
    skin = SKIN_TONES_RGB[tone] * gain
    colors[:, SKIN] = np.minimum(skin[:, ::-1], 255)  # skin > 0: np.clip(skin, 0, 255)
    colors[:, HAIR] = HAIR_RGB[hair][:, ::-1]
    colors[:, SHOES] *= 0.5
    pattern = ids[pick]
    pattern[:, _PLAIN_REGIONS] = 0
    # from above on average; the camera looks along +z. Each direction divided by its norm as
    # np.linalg.norm evaluates it (sqrt(d · d)), one at a time
    d = np.stack([offsets[:, 0], offsets[:, 1] - 0.5, np.full(len(offsets), -1.0)], 1)
    light_dir = np.stack([v / np.sqrt(v.dot(v)) for v in d])
    return dict(sleeve=sleeve, leg=leg, colors=colors, second=second, pattern=pattern,
                period=period, light_dir=light_dir, ambient=ambient, diffuse=diffuse)


def sample_outfit(rng: np.random.Generator, light: LightConfig = LightConfig(),
                  patterns: Tuple[str, ...] = CLOTH_TRAIN_PATTERNS) -> Outfit:
    """One appearance draw; garments wear plain cloth or one of ``patterns`` (names in
    :data:`CLOTH_PATTERNS`)."""
    a = outfit_arrays([draw_outfit(rng, light, patterns)], patterns)
    return Outfit(sleeve=float(a["sleeve"][0]), leg=float(a["leg"][0]), colors=a["colors"][0],
                  second=a["second"][0], pattern=a["pattern"][0], period=a["period"][0],
                  light_dir=a["light_dir"][0], ambient=float(a["ambient"][0]),
                  diffuse=float(a["diffuse"][0]))


def vertex_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted vertex normals [..., V, 3] of meshes [..., V, 3] of one topology with
    outward counter-clockwise faces."""
    v0, v1, v2 = (verts[..., faces[:, i], :] for i in range(3))
    fn = torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)
    n = torch.zeros_like(verts)
    for i in range(3):
        n.index_add_(-2, faces[:, i], fn)
    return torch.nn.functional.normalize(n, dim=-1, eps=1e-12)


def _even(x: torch.Tensor) -> torch.Tensor:
    return torch.floor(x).remainder(2) == 0


def cloth_pattern_mask(pattern: torch.Tensor, u: torch.Tensor, v: torch.Tensor,
                       period: torch.Tensor) -> torch.Tensor:
    """[P] bool: where a garment shows its second colour, from the pattern id [P] (index into
    :data:`CLOTH_PATTERNS`) and the rest-pose surface coordinates u (x + z, around the body)
    and v (y, up) [P] in units of the pattern period [P] (metres)."""
    a, b = u / period, v / period
    fa, fb = a - torch.floor(a), b - torch.floor(b)
    tri = (2 * fa - 1).abs()  # triangle wave along u, in [0, 1]
    masks = {
        "hstripes": _even(b), "vstripes": _even(a), "checks": _even(torch.floor(a) + b),
        "diagonal": _even(a + b),
        "dots": torch.hypot(fa - 0.5, fb - 0.5) < 0.3,
        "zigzag": _even(b + 0.5 * tri),
        "plaid": (fa < 0.3) ^ (fb < 0.3),
        "waves": _even(b + 0.25 * torch.sin(2 * torch.pi * a)),
    }
    out = torch.zeros_like(pattern, dtype=torch.bool)
    for name, mask in masks.items():
        out |= (pattern == CLOTH_PATTERNS.index(name)) & mask
    return out


def shade(region: torch.Tensor, rest_xyz: torch.Tensor, normal: torch.Tensor,
          outfit: Outfit) -> torch.Tensor:
    """Colour [P, 3] (BGR 0..255) of P visible pixels from their region [P], rest-pose
    surface point [P, 3] and camera-frame unit normal [P, 3]."""
    base = torch.from_numpy(outfit.colors)[region]
    alt = torch.from_numpy(outfit.second)[region]
    pat = torch.from_numpy(outfit.pattern)[region]
    period = torch.from_numpy(outfit.period.astype(np.float32))[region]
    use_alt = cloth_pattern_mask(pat, rest_xyz[:, 0] + rest_xyz[:, 2], rest_xyz[:, 1], period)
    albedo = torch.where(use_alt[:, None], alt, base)
    light = torch.from_numpy(outfit.light_dir.astype(np.float32))
    lambert = (normal @ light).clamp_min(0.0)
    return (albedo * (outfit.ambient + outfit.diffuse * lambert)[:, None]).clamp(0, 255)
