"""Random body poses: a per-joint angle-limit table and structured pose families.

Angles are Euler XYZ in degrees in each joint's local frame (``geometry.euler_xyz_to_matrix``),
which for SMPL's rest pose (T-pose, y up, the body facing +z, the person's left at +x) reads:

* x: flexion/extension. Hip −x lifts the thigh forward; knee +x bends the calf back; spine +x
  bends forward; neck/head +x nods down.
* y: twist about the vertical for legs and spine; for arms (which lie along ±x) y swings the
  arm forward (left arm −y, right arm +y) and bends the elbow forward the same way.
* z: sideways. Hip z spreads the legs (left +z, right −z); shoulder z lowers the arm (left
  arm −z, right arm +z).

The table below holds the range allowed for every sampled pose (families are clipped to it);
it is wider than the typical range but excludes joint configurations no person can reach.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Tuple

import numpy as np

from ..body.constants import ANGLE_LIMITS_DEG
from .geometry import euler_xyz_to_axis_angle
from .skeleton import NUM_SMPL_JOINTS, SMPL_INDEX, SMPL_JOINTS

# ANGLE_LIMITS_DEG lives in nbf.body.constants (the fitter's joint-limit prior reads it too)
# and is re-exported here.


def limits_array() -> np.ndarray:
    """The table as ``[24, 3, 2]`` degrees (root row: unbounded, ±180)."""
    lim = np.zeros((NUM_SMPL_JOINTS, 3, 2))
    lim[0] = [[-180, 180]] * 3
    for name, ranges in ANGLE_LIMITS_DEG.items():
        lim[SMPL_INDEX[name]] = np.array(ranges, dtype=np.float64)
    return lim


_LIMITS = limits_array()
_LOW, _HIGH = (np.ascontiguousarray(_LIMITS[..., i]) for i in (0, 1))  # for np.clip

# --------------------------------------------------------------------------------------------
# Structured families: each returns Euler angles [24, 3] in degrees before noise and clipping.
# --------------------------------------------------------------------------------------------


def _set(e: np.ndarray, name: str, x: float = 0.0, y: float = 0.0, z: float = 0.0) -> None:
    e[SMPL_INDEX[name]] = (x, y, z)


def _arms_down(e: np.ndarray, rng: np.random.Generator, spread: float = 10.0) -> None:
    _set(e, "left_shoulder", 0, rng.uniform(-15, 10), -75 + rng.uniform(-spread, spread))
    _set(e, "right_shoulder", 0, rng.uniform(-10, 15), 75 + rng.uniform(-spread, spread))
    _set(e, "left_elbow", 0, -rng.uniform(0, 40), 0)
    _set(e, "right_elbow", 0, rng.uniform(0, 40), 0)


def family_standing(rng: np.random.Generator) -> np.ndarray:
    e = np.zeros((NUM_SMPL_JOINTS, 3))
    _arms_down(e, rng, spread=20.0)
    _set(e, "left_hip", rng.uniform(-10, 5), rng.uniform(-10, 10), rng.uniform(0, 12))
    _set(e, "right_hip", rng.uniform(-10, 5), rng.uniform(-10, 10), -rng.uniform(0, 12))
    _set(e, "left_knee", rng.uniform(0, 10))
    _set(e, "right_knee", rng.uniform(0, 10))
    _set(e, "head", rng.uniform(-10, 15), rng.uniform(-30, 30), rng.uniform(-10, 10))
    return e


def family_walking(rng: np.random.Generator) -> np.ndarray:
    """One gait cycle sampled at a random phase: legs in antiphase, arms swing opposite."""
    e = np.zeros((NUM_SMPL_JOINTS, 3))
    phase = rng.uniform(0, 2 * np.pi)
    stride = rng.uniform(20, 40)
    for side, offset, sign in (("left", 0.0, 1.0), ("right", np.pi, -1.0)):
        sw = np.sin(phase + offset)
        _set(e, f"{side}_hip", -stride * sw - 5, 0, sign * 3)
        # the knee bends most while the leg swings through, a quarter cycle ahead of the hip
        _set(e, f"{side}_knee", 10 + 45 * max(0.0, np.cos(phase + offset)))
        _set(e, f"{side}_ankle", 10 * sw)
        arm = 25 * sw  # the arm swings against the same-side leg
        _set(e, f"{side}_shoulder", 0, sign * arm, -sign * 72)
        _set(e, f"{side}_elbow", 0, -sign * rng.uniform(10, 35), 0)
    _set(e, "spine1", rng.uniform(0, 8), 6 * np.sin(phase))
    return e


def family_reaching(rng: np.random.Generator) -> np.ndarray:
    e = family_standing(rng)
    sides = [s for s in ("left", "right") if rng.uniform() < 0.6] or ["right"]
    for side in sides:
        sign = 1.0 if side == "left" else -1.0
        # forward (y) and up (z) by random amounts: anything from a forward point to overhead
        _set(e, f"{side}_shoulder", rng.uniform(-40, 40), -sign * rng.uniform(20, 100),
             sign * rng.uniform(-60, 60))
        _set(e, f"{side}_elbow", 0, -sign * rng.uniform(0, 60), 0)
    _set(e, "spine1", rng.uniform(-5, 25), rng.uniform(-20, 20), rng.uniform(-10, 10))
    return e


def family_crouching(rng: np.random.Generator) -> np.ndarray:
    e = np.zeros((NUM_SMPL_JOINTS, 3))
    depth = rng.uniform(0.5, 1.0)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        _set(e, f"{side}_hip", -110 * depth, 0, sign * rng.uniform(5, 30))
        _set(e, f"{side}_knee", 130 * depth)
        _set(e, f"{side}_ankle", 30 * depth)
    _set(e, "spine1", 30 * depth)
    _set(e, "spine2", 10 * depth)
    _arms_down(e, rng)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        _set(e, f"{side}_shoulder", 0, -sign * rng.uniform(20, 80), -sign * rng.uniform(40, 75))
        _set(e, f"{side}_elbow", 0, -sign * rng.uniform(20, 90), 0)
    return e


def family_sitting(rng: np.random.Generator) -> np.ndarray:
    e = np.zeros((NUM_SMPL_JOINTS, 3))
    _arms_down(e, rng)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        _set(e, f"{side}_hip", -rng.uniform(75, 100), rng.uniform(-10, 10),
             sign * rng.uniform(0, 20))
        _set(e, f"{side}_knee", rng.uniform(70, 110))
        _set(e, f"{side}_shoulder", 0, -sign * rng.uniform(10, 50), -sign * rng.uniform(55, 80))
        _set(e, f"{side}_elbow", 0, -sign * rng.uniform(30, 90), 0)
    _set(e, "spine1", rng.uniform(-10, 15))
    return e


def family_free(rng: np.random.Generator) -> np.ndarray:
    """Uniform inside a shrunken copy of the limit table (the full range is rare in life)."""
    lo, hi = _LIMITS[..., 0], _LIMITS[..., 1]
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    e = mid + 0.6 * half * rng.uniform(-1, 1, size=mid.shape)
    e[0] = 0.0
    return e


FamilyFn = Callable[[np.random.Generator], np.ndarray]
FAMILIES: Tuple[Tuple[str, FamilyFn], ...] = (
    ("standing", family_standing), ("walking", family_walking), ("reaching", family_reaching),
    ("crouching", family_crouching), ("sitting", family_sitting), ("free", family_free),
)


@dataclass(frozen=True)
class PoseSamplerConfig:
    """Mixture weights of the families (order of ``FAMILIES``) and the per-joint noise."""

    family_weights: Tuple[float, ...] = (0.2, 0.25, 0.2, 0.1, 0.1, 0.15)
    noise_deg: float = 6.0


class PoseSampler:
    """Samples SMPL body poses (axis-angle, ``[69]``) clipped to :data:`ANGLE_LIMITS_DEG`."""

    def __init__(self, config: PoseSamplerConfig = PoseSamplerConfig()):
        w = np.asarray(config.family_weights, dtype=np.float64)
        if w.shape != (len(FAMILIES),) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError(f"family_weights needs {len(FAMILIES)} non-negative weights, "
                             f"got {config.family_weights}")
        self.config = config
        self.weights = w / w.sum()

    def sample_euler(self, rng: np.random.Generator) -> Tuple[str, np.ndarray]:
        """Returns (family name, Euler angles [24, 3] in degrees, root row zero)."""
        k = int(rng.choice(len(FAMILIES), p=self.weights))
        name, fn = FAMILIES[k]
        e = fn(rng) + rng.normal(0.0, self.config.noise_deg, size=(NUM_SMPL_JOINTS, 3))
        e = np.clip(e, _LOW, _HIGH)
        e[0] = 0.0
        return name, e

    def sample(self, rng: np.random.Generator) -> Tuple[str, np.ndarray]:
        """Returns (family name, body pose [69] axis-angle) for joints 1..23."""
        name, e = self.sample_euler(rng)
        aa = euler_xyz_to_axis_angle(np.deg2rad(e[1:]))
        return name, aa.reshape(-1).astype(np.float32)


__all__ = ["ANGLE_LIMITS_DEG", "FAMILIES", "PoseSampler", "PoseSamplerConfig", "limits_array",
           "SMPL_JOINTS"]
