"""Evaluation: the paper's pose metrics and occlusion protocols.

Layering: the metrics are the core's stateless maths on joint tensors (``nbf.metrics``,
re-exported here); ``advocc`` pastes the AdvOcc patches into crop batches on the device and finds each
image's worst position with a caller's predictor (the grid comes from ``nbf.data.occlusion``).
"""

from .advocc import WorstPositions, advocc_grid, paste_patches, visible_under_patches, \
    worst_positions
from ..metrics import (JointMetrics, evaluate_joints, facing_spread_deg, mid_hip, pckh,
                      procrustes_align, procrustes_rotation_deg)

__all__ = ["JointMetrics", "WorstPositions", "advocc_grid", "evaluate_joints", "facing_spread_deg",
           "mid_hip", "paste_patches", "pckh", "procrustes_align", "procrustes_rotation_deg",
           "visible_under_patches", "worst_positions"]
