"""People in real photographs: MediaPipe BlazePose as a person detector and keypoint source.

``available()`` says whether the optional detector can be imported (``pip install
"nbf[real]"``, docs/inference.md); nothing here imports mediapipe before it is asked for, so
the package works without it. ``landmarks`` holds the adapter from BlazePose's 33 landmarks
to the SMPL joints the fitter's keypoint term takes, ``lift`` the start fitted to the
landmarks' metric 3D points.
"""

from __future__ import annotations

import importlib.util
from typing import Callable

from .landmarks import (BLAZEPOSE_NAMES, JOINT_MAP, SMPL_FROM_BLAZEPOSE, landmark_box,
                        smpl_keypoints, smpl_points3d)

# The fitter's keypoint weight (FitConfig.keypoint_weight) for detected keypoints: the term
# costs at most 1 a coordinate and the likelihood lies in [0, 2] (experiments/real/ has the A/B).
KEYPOINT_WEIGHT = 1.0
HINT = ("nbf: people are not detected without mediapipe: pip install \"nbf[real]\" to find "
        "every person and fit each with 2D keypoints (docs/inference.md)")
_hinted = []


def available() -> bool:
    """Whether mediapipe (the detector) can be imported."""
    return importlib.util.find_spec("mediapipe") is not None


def hint_once(log: Callable[[str], None] = print) -> None:
    """Say once per process how to get people detected."""
    if not _hinted:
        _hinted.append(True)
        log(HINT)


def load_detector(max_people: int | None = None, masks: bool = False, fine: bool = False):
    """A ``mediapipe_pose.PoseDetector``; ImportError (with ``HINT``) without mediapipe."""
    if not available():
        raise ImportError(HINT)
    from .mediapipe_pose import MAX_PEOPLE, PoseDetector

    return PoseDetector(max_people or MAX_PEOPLE, masks=masks, fine=fine)


__all__ = ["BLAZEPOSE_NAMES", "JOINT_MAP", "SMPL_FROM_BLAZEPOSE", "HINT", "KEYPOINT_WEIGHT",
           "available",
           "hint_once", "landmark_box", "load_detector", "smpl_keypoints", "smpl_points3d"]
