"""The reference every estimate must beat: one constant skeleton, whatever the image.

``constant_skeleton()`` is the mean LSP-14 skeleton (camera frame) of draws of the synthetic
engine's train population. Root-relative, its mean is per coordinate the constant with the
least squared error on the training distribution, so a method that does not beat it on test
images has read nothing of the pose from them. ``nbf eval --baseline`` adds it to a report as
the method ``constant`` (its 2D keypoints are its projection with each image's intrinsics).
"""

from __future__ import annotations

import functools

import numpy as np
import torch

#: Draws and seed of the mean: no training run or evaluation in this repository uses seed 500.
BASELINE_DRAWS, BASELINE_SEED = 1024, 500


@functools.lru_cache(maxsize=4)
def _mean(num: int, seed: int, population: str) -> np.ndarray:
    from ..data.synth import SynthConfig, SynthPeople

    # the engine frames people by a fill fraction of the crop with a focal length that grows
    # with it, so the camera-frame joints do not depend on the crop size
    data = SynthPeople(SynthConfig(num_samples=num, seed=seed, population=population,
                                   occluder_prob=0.0))
    return np.mean([data.joints3d(i).astype(np.float64) for i in range(num)], axis=0)


def constant_skeleton(num: int = BASELINE_DRAWS, seed: int = BASELINE_SEED,
                      population: str = "train") -> torch.Tensor:
    """Mean LSP-14 joints [14, 3] (m, camera frame, float64) of ``num`` draws of
    ``population`` (no images rendered; a few seconds for the default 1,024)."""
    if num < 1:
        raise ValueError(f"num must be >= 1, got {num}")
    return torch.from_numpy(_mean(int(num), int(seed), population).copy())
