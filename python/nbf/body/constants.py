"""Named constants of the SMPL joint layout and of the evaluation joint sets.

Every body model this package loads (a user's SMPL file or the shipped Anny-derived template)
uses SMPL's 24-joint tree, so the names and parents below are the single source of truth.
"""

NUM_JOINTS = 24
NUM_BODY_JOINTS = 23  # all joints but the root; body_pose is (B, 23 * 3) in axis-angle

SMPL_JOINT_NAMES = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)

# parent of each joint in SMPL's kinematic tree (-1 for the root)
SMPL_PARENTS = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21,
)

# left/right mirror of each SMPL joint (itself for the spine, neck and head)
SMPL_FLIP_PERMUTATION = (
    0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20, 23, 22,
)

# Human3.6M's 17 evaluation joints in their usual order.
H36M_JOINT_NAMES = (
    "pelvis", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee",
    "left_ankle", "spine", "thorax", "nose", "head_top", "left_shoulder", "left_elbow",
    "left_wrist", "right_shoulder", "right_elbow", "right_wrist",
)

# The 14 LSP-order joints used for MPJPE / PA-MPJPE / PCKh (docs/method.md section 7).
LSP_JOINT_NAMES = (
    "right_ankle", "right_knee", "right_hip", "left_hip", "left_knee", "left_ankle",
    "right_wrist", "right_elbow", "right_shoulder", "left_shoulder", "left_elbow",
    "left_wrist", "neck", "head_top",
)

# LSP-14 taken from H36M-17 (the usual convention: LSP's "neck" is H36M's thorax).
H36M_TO_LSP = (3, 2, 1, 4, 5, 6, 16, 15, 14, 11, 12, 13, 8, 10)

# H36M-17 pelvis index, used to root joint sets for evaluation.
H36M_PELVIS = 0
