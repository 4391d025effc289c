"""The nine limbs of 3DNBF (docs/method.md section 3) and their orientations.

A limb is a segment between two SMPL joints; its orientation is the unit vector from its first
joint to its second, taken in the camera frame (OpenCV: x right, y down, z forward).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

LIMB_NAMES = (
    "torso", "left_upper_arm", "right_upper_arm", "left_lower_arm", "right_lower_arm",
    "left_thigh", "right_thigh", "left_calf", "right_calf",
)
NUM_LIMBS = len(LIMB_NAMES)

# (from, to) SMPL joints of each limb; the torso runs from the hip midpoint (joints 1 and 2).
TORSO_FROM = (1, 2)
LIMB_JOINTS = (
    (TORSO_FROM, 12), (16, 18), (17, 19), (18, 20), (19, 21), (1, 4), (2, 5), (4, 7), (5, 8),
)

# SMPL joint → limb, for kernels by their dominant skinning joint: head, collars and spine join
# the torso, hands the lower arms, feet the calves (the release's "nearest limb" rule).
JOINT_TO_LIMB = (
    0,  # pelvis
    5, 6,  # hips → thighs
    0,  # spine1
    7, 8,  # knees → calves
    0,  # spine2
    7, 8,  # ankles → calves
    0,  # spine3
    7, 8,  # feet → calves
    0, 0, 0, 0,  # neck, collars, head
    1, 2,  # shoulders → upper arms
    3, 4,  # elbows → lower arms
    3, 4,  # wrists → lower arms
    3, 4,  # hands → lower arms
)

# left/right mirror of each limb
LIMB_FLIP_PERMUTATION = (0, 2, 1, 4, 3, 6, 5, 8, 7)

# RGB colour (0–255) per limb for previews and glyph exports
LIMB_COLORS = (
    (200, 200, 200), (230, 60, 60), (60, 120, 230), (250, 150, 40), (40, 200, 220),
    (200, 60, 200), (60, 200, 80), (240, 220, 40), (110, 60, 200),
)


def limb_endpoints(joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """joints [B, 24, 3] → limb start and end points, each [B, 9, 3]."""
    # One unbind, not a list index (a host tensor per call) nor a select per use (each one's
    # backward scatters into a zero [B, 24, 3]); the torso's hip pair is stacked back.
    j = joints.unbind(1)
    starts, ends = [], []
    for a, b in LIMB_JOINTS:
        starts.append(torch.stack([j[i] for i in a], 1).mean(1) if isinstance(a, tuple) else j[a])
        ends.append(j[b])
    return torch.stack(starts, 1), torch.stack(ends, 1)


def limb_directions(joints: torch.Tensor, rotation: torch.Tensor | None = None) -> torch.Tensor:
    """Unit limb orientations [B, 9, 3] from joints [B, 24, 3].

    ``rotation`` [B, 3, 3] (optional) is the world-to-camera rotation: pass it when the joints
    are in world coordinates, leave it out when they already are in the camera frame.
    """
    start, end = limb_endpoints(joints)
    d = end - start
    if rotation is not None:
        d = torch.einsum("bij,blj->bli", rotation, d)
    return F.normalize(d, dim=-1, eps=1e-8)
