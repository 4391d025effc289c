"""BlazePose's 33 landmarks and what the fitter can use of them (no mediapipe needed here).

The landmark order is BlazePose's (``BLAZEPOSE_NAMES``; "left" is the person's left, as in
SMPL). ``SMPL_FROM_BLAZEPOSE`` names, for each SMPL joint the landmarks locate, the landmarks
whose mean it is: the limbs' joints one to one, the neck as the middle of the shoulders, the
head as the middle of the ears; the pelvis, spine, collars, feet and hands are left out (no
landmark sits on them). A joint's confidence is the smallest visibility of its landmarks.
"""

from __future__ import annotations

from typing import Dict, Tuple

import numpy as np

from ..body import constants as BC

BLAZEPOSE_NAMES = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
    "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip",
    "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel",
    "right_heel", "left_foot_index", "right_foot_index",
)
NUM_LANDMARKS = len(BLAZEPOSE_NAMES)  # 33

_LIMBS = ("left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
          "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist",
          "right_wrist")
#: SMPL joint name -> the BlazePose landmark names whose mean locates it
SMPL_FROM_BLAZEPOSE: Dict[str, Tuple[str, ...]] = {n: (n,) for n in _LIMBS}
SMPL_FROM_BLAZEPOSE["neck"] = ("left_shoulder", "right_shoulder")
SMPL_FROM_BLAZEPOSE["head"] = ("left_ear", "right_ear")

#: (SMPL joint index, landmark indices) in SMPL joint order
JOINT_MAP = tuple(sorted((BC.SMPL_JOINT_NAMES.index(j), tuple(BLAZEPOSE_NAMES.index(n)
                                                              for n in lms))
                         for j, lms in SMPL_FROM_BLAZEPOSE.items()))
SMPL_JOINTS_NAMED = tuple(j for j, _ in JOINT_MAP)


def _check(landmarks: np.ndarray, cols: int, name: str) -> np.ndarray:
    a = np.asarray(landmarks, dtype=np.float64)
    if a.ndim != 2 or a.shape != (NUM_LANDMARKS, cols):
        raise ValueError(f"{name} must be [{NUM_LANDMARKS}, {cols}], got {a.shape}")
    return a


def smpl_keypoints(landmarks2d: np.ndarray, min_visibility: float = 0.0) -> np.ndarray:
    """2D keypoints of the SMPL joints from BlazePose landmarks.

    landmarks2d [33, 3] (u, v, visibility) in any pixel frame → [24, 3] (u, v, confidence)
    in the same frame; joints no landmark locates, or whose confidence is below
    ``min_visibility``, get confidence 0 (the fitter leaves them out)."""
    lm = _check(landmarks2d, 3, "landmarks2d")
    out = np.zeros((BC.NUM_JOINTS, 3))
    for j, idx in JOINT_MAP:
        out[j, :2] = lm[list(idx), :2].mean(0)
        conf = float(lm[list(idx), 2].min())
        out[j, 2] = conf if conf >= min_visibility else 0.0
    return out


def smpl_points3d(landmarks3d: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The 3D points of the named SMPL joints: (joint indices [K], points [K, 3]) from metric
    landmarks [33, 3] (BlazePose's world landmarks: metres, origin between the hips)."""
    lm = _check(landmarks3d, 3, "landmarks3d")
    idx = np.array([j for j, _ in JOINT_MAP])
    pts = np.stack([lm[list(l)].mean(0) for _, l in JOINT_MAP])
    return idx, pts


def landmark_box(landmarks2d: np.ndarray, width: int, height: int, pad: float = 0.12
                 ) -> Tuple[float, float, float, float]:
    """A person box [x0, y0, x1, y1] (image pixels) from the landmarks' extent.

    The landmarks end at the eyes and the heels: the box grows by ``pad`` × its height on
    every side (the top of the head and the soles), then is clipped to the width × height
    image."""
    lm = _check(landmarks2d, 3, "landmarks2d")
    x0, y0 = lm[:, :2].min(0)
    x1, y1 = lm[:, :2].max(0)
    m = pad * max(y1 - y0, x1 - x0, 1.0)
    x0, y0, x1, y1 = x0 - m, y0 - m, x1 + m, y1 + m
    x0, y0 = max(0.0, x0), max(0.0, y0)
    x1, y1 = min(float(width), x1), min(float(height), y1)
    if not (x1 > x0 + 1 and y1 > y0 + 1):
        raise ValueError("the landmarks lie outside the image")
    return float(x0), float(y0), float(x1), float(y1)
