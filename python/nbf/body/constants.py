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

# Joint-angle limits: Euler XYZ angles (R = Rx(x) @ Ry(y) @ Rz(z), degrees) of each non-root
# joint's LOCAL rotation, in SMPL's rest frame (T-pose, y up, facing +z, the person's left at
# +x). x is flexion (hip −x lifts the thigh forward, knee +x bends the calf back), y twist (for
# the arms: swing forward, left −y / right +y), z sideways (shoulder z lowers the arm, left −z /
# right +z). Wider than typical motion but excluding what no person can reach; the pose
# sampler clips to it and the fitter's joint-limit prior penalises leaving it.
ANGLE_LIMITS_DEG = {
    "left_hip": ((-125, 30), (-40, 40), (-20, 50)),
    "right_hip": ((-125, 30), (-40, 40), (-50, 20)),
    "spine1": ((-20, 45), (-30, 30), (-25, 25)),
    "left_knee": ((0, 150), (-5, 5), (-5, 5)),
    "right_knee": ((0, 150), (-5, 5), (-5, 5)),
    "spine2": ((-10, 25), (-20, 20), (-15, 15)),
    "left_ankle": ((-30, 45), (-15, 15), (-20, 20)),
    "right_ankle": ((-30, 45), (-15, 15), (-20, 20)),
    "spine3": ((-10, 25), (-20, 20), (-15, 15)),
    "left_foot": ((-15, 30), (-5, 5), (-5, 5)),
    "right_foot": ((-15, 30), (-5, 5), (-5, 5)),
    "neck": ((-30, 40), (-45, 45), (-25, 25)),
    "left_collar": ((-10, 10), (-20, 15), (-10, 25)),
    "right_collar": ((-10, 10), (-15, 20), (-25, 10)),
    "head": ((-25, 30), (-35, 35), (-20, 20)),
    "left_shoulder": ((-70, 70), (-110, 40), (-95, 70)),
    "right_shoulder": ((-70, 70), (-40, 110), (-70, 95)),
    "left_elbow": ((-30, 30), (-150, 0), (-10, 10)),
    "right_elbow": ((-30, 30), (0, 150), (-10, 10)),
    "left_wrist": ((-45, 45), (-30, 30), (-70, 70)),
    "right_wrist": ((-45, 45), (-30, 30), (-70, 70)),
    "left_hand": ((-10, 10), (-10, 10), (-10, 10)),
    "right_hand": ((-10, 10), (-10, 10), (-10, 10)),
}
