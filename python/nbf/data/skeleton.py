"""Joint sets, their left/right flips and the keypoint conventions of the real formats.

Everything here is a named constant or a small pure function over numpy arrays; no module in
``nbf.data`` spells a joint index as a bare number.

Conventions
-----------
* ``SMPL_JOINTS``: the 24 joints of SMPL's kinematic tree, in SMPL's order.
* ``LSP_JOINTS``: the 14 evaluation joints of docs/method.md §7, in LSP order (the first 14 of
  SPIN's 24-joint ``part`` / ``S`` arrays).
* Keypoint arrays are ``[..., J, 3]`` with (x, y, visibility) in pixels, OpenCV convention:
  the centre of pixel column ``j`` is at x = j.
"""

from __future__ import annotations

from typing import Dict, List, Sequence

import numpy as np

from nbf.body.constants import LSP_JOINT_NAMES, SMPL_JOINT_NAMES, SMPL_PARENTS as _PARENTS

# The joint layout is defined once, in nbf.body.constants; these are list views of it.
SMPL_JOINTS: List[str] = list(SMPL_JOINT_NAMES)
NUM_SMPL_JOINTS = len(SMPL_JOINTS)
SMPL_INDEX: Dict[str, int] = {n: i for i, n in enumerate(SMPL_JOINTS)}
SMPL_PARENTS: List[int] = list(_PARENTS)

LSP_JOINTS: List[str] = list(LSP_JOINT_NAMES)
NUM_LSP_JOINTS = len(LSP_JOINTS)
LSP_INDEX: Dict[str, int] = {n: i for i, n in enumerate(LSP_JOINTS)}

#: SPIN/PARE ``part`` and ``S`` arrays hold 24 joints whose first 14 are LSP's.
SPIN_NUM_JOINTS = 24


def _mirror_name(name: str) -> str:
    if name.startswith("left_"):
        return "right_" + name[len("left_"):]
    if name.startswith("right_"):
        return "left_" + name[len("right_"):]
    return name


def flip_permutation(names: Sequence[str]) -> np.ndarray:
    """Index array ``p`` with ``flipped[i] = original[p[i]]`` for a left/right mirror."""
    index = {n: i for i, n in enumerate(names)}
    return np.array([index[_mirror_name(n)] for n in names], dtype=np.int64)


SMPL_FLIP_PERM = flip_permutation(SMPL_JOINTS)
LSP_FLIP_PERM = flip_permutation(LSP_JOINTS)

# LSP joints that have an SMPL joint at (nearly) the same place. SMPL's hips sit higher and
# more inside than LSP's, and SMPL has no head top, so these are approximations used only
# where a format carries nothing better (documented at each use).
LSP_FROM_SMPL_APPROX: Dict[str, str] = {
    n: n for n in LSP_JOINTS if n in SMPL_INDEX
}

# mmhuman3d HumanData's default 'human_data' convention has 190 keypoints; these are the
# positions of the ones this package reads (the list is mmhuman3d's HUMAN_DATA).
HUMAN_DATA_NUM_KEYPOINTS = 190
HUMAN_DATA_INDEX: Dict[str, int] = {
    **{n: i for i, n in enumerate(SMPL_JOINTS[:22])},  # SMPL-X body order = SMPL's first 22
    "right_hip_extra": 144, "left_hip_extra": 145, "neck_extra": 146, "headtop": 147,
    "left_hand": 188, "right_hand": 189,
}
HUMAN_DATA_LSP_NAMES: List[str] = [
    "right_ankle", "right_knee", "right_hip_extra", "left_hip_extra", "left_knee",
    "left_ankle", "right_wrist", "right_elbow", "right_shoulder", "left_shoulder",
    "left_elbow", "left_wrist", "neck_extra", "headtop",
]
HUMAN_DATA_SMPL_NAMES: List[str] = SMPL_JOINTS[:22] + ["left_hand", "right_hand"]

# 3DPW's poses2d: OpenPose COCO-18 (nose, neck, r-shoulder, r-elbow, r-wrist, l-shoulder,
# l-elbow, l-wrist, r-hip, r-knee, r-ankle, l-hip, l-knee, l-ankle, r-eye, l-eye, r-ear, l-ear).
COCO18_JOINTS: List[str] = [
    "nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder",
    "left_elbow", "left_wrist", "right_hip", "right_knee", "right_ankle", "left_hip",
    "left_knee", "left_ankle", "right_eye", "left_eye", "right_ear", "left_ear",
]


def select_joints(src: np.ndarray, src_names: Sequence[str], dst_names: Sequence[str],
                  index: Dict[str, int] | None = None) -> np.ndarray:
    """Reorder ``src`` ``[..., Js, C]`` into ``dst_names`` order ``[..., Jd, C]``.

    Joints of ``dst_names`` missing from the source come out as zeros (so their visibility /
    confidence column is 0: "not annotated", never a made-up position).
    """
    if index is None:
        index = {n: i for i, n in enumerate(src_names)}
    out = np.zeros(src.shape[:-2] + (len(dst_names), src.shape[-1]), dtype=src.dtype)
    for d, name in enumerate(dst_names):
        s = index.get(name)
        if s is not None and s < src.shape[-2]:
            out[..., d, :] = src[..., s, :]
    return out


def flip_keypoints_2d(kp: np.ndarray, width: int, perm: np.ndarray) -> np.ndarray:
    """Mirror keypoints ``[..., J, 3]`` about the vertical centre line of an image ``width``
    pixels wide (pixel-centre convention: column j ↦ width − 1 − j) and swap left/right."""
    out = kp[..., perm, :].copy()
    out[..., 0] = (width - 1) - out[..., 0]
    return out


def flip_points_3d(pts: np.ndarray, perm: np.ndarray) -> np.ndarray:
    """Mirror camera-frame points ``[..., J, C>=3]`` (x ↦ −x) and swap left/right."""
    out = pts[..., perm, :].copy()
    out[..., 0] = -out[..., 0]
    return out


def flip_smpl_pose(pose: np.ndarray) -> np.ndarray:
    """Mirror an SMPL pose ``[..., 72]`` (axis-angle, 24 joints) left/right.

    Conjugating a rotation by the reflection diag(−1, 1, 1) maps its axis-angle (a, b, c) to
    (a, −b, −c); the joints then trade places with their mirror partners. This assumes the
    template is left/right symmetric, as SMPL's (and the shipped template's) is.
    """
    p = pose.reshape(pose.shape[:-1] + (NUM_SMPL_JOINTS, 3))[..., SMPL_FLIP_PERM, :].copy()
    p[..., 1:] *= -1.0
    return p.reshape(pose.shape)
