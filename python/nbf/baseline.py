"""The references every estimate must beat: predictions that ignore the image.

Both come from draws of the synthetic engine's train population (no images rendered):

* ``constant_skeleton()``: the mean LSP-14 skeleton in the camera frame. Root-relative it is,
  per coordinate, the constant with the least squared error on the training distribution: the
  MPJPE to beat. Its limbs shrink where the bodies' orientations average out, so its PA-MPJPE
  is a weak reference.
* ``constant_pose()``: the mean root-relative skeleton in the body's own frame (each draw
  turned back by its global orientation), the mean articulated pose. PA-MPJPE forgives any
  rotation, so its PA-MPJPE is that of one constant pose: the PA-MPJPE to beat. It is placed
  turned onto the camera-frame mean and at its root, so its MPJPE and 2D keypoints are those of
  a constant too.

``nbf eval --baseline`` adds them to a report as the methods ``constant`` and
``constant_pose`` (2D keypoints: their projection with each image's intrinsics).

The means of the default draws ship with the package (``BASELINE_PATH``, JSON, float64 digits
that read back exactly), so that ``nbf demo`` and ``nbf eval --baseline`` do not draw 1,024
bodies on every run; other draws are computed (and cached per process). Regenerate the file
with ``python -m nbf.baseline`` after a change to the synthetic engine (a test compares
it with a fresh computation).
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path
from typing import Optional, Tuple

import numpy as np
import torch

from .metrics import LSP_HIPS

#: Draws and seed of the means: no training run or evaluation in this repository uses seed 500.
BASELINE_DRAWS, BASELINE_SEED = 1024, 500
BASELINE_PATH = Path(__file__).resolve().parent / "data" / "assets" / "constant_baseline.json"


def _root(joints: np.ndarray) -> np.ndarray:
    """Mid-hip of joints [..., 14, 3], the evaluation's root (``metrics.mid_hip`` in numpy)."""
    return joints[..., list(LSP_HIPS), :].mean(-2)


@functools.lru_cache(maxsize=4)
def training_means(num: int = BASELINE_DRAWS, seed: int = BASELINE_SEED,
                   population: str = "train") -> Tuple[np.ndarray, np.ndarray]:
    """The mean LSP-14 skeleton [14, 3] in the camera frame and the mean root-relative
    skeleton [14, 3] in the body's own frame of ``num`` draws (float64, m; the shipped file
    for the defaults, else computed; cached)."""
    if (num, seed, population) == (BASELINE_DRAWS, BASELINE_SEED, "train"):
        shipped = _read_shipped(BASELINE_PATH)
        if shipped is not None:
            return shipped
    return compute_training_means(num, seed, population)


def _read_shipped(path: Path) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    if not path.is_file():
        return None
    d = json.loads(path.read_text())
    if (d["draws"], d["seed"], d["population"]) != (BASELINE_DRAWS, BASELINE_SEED, "train"):
        return None
    return np.array(d["camera_skeleton"], np.float64), np.array(d["body_pose"], np.float64)


def write_shipped(path: Path = BASELINE_PATH) -> Path:
    """Compute the default means and write them where ``training_means`` reads them."""
    cam, body = compute_training_means(BASELINE_DRAWS, BASELINE_SEED, "train")
    d = dict(description="mean LSP-14 skeleton (camera frame) and mean root-relative pose "
                         "(body frame) of the synthetic train population, in metres: "
                         "nbf.baseline.compute_training_means",
             draws=BASELINE_DRAWS, seed=BASELINE_SEED, population="train",
             camera_skeleton=cam.tolist(), body_pose=body.tolist())
    path.write_text(json.dumps(d, indent=1) + "\n")
    return path


def compute_training_means(num: int, seed: int, population: str = "train"
                           ) -> Tuple[np.ndarray, np.ndarray]:
    """``training_means`` drawn afresh: ``num`` synthetic bodies (a few seconds for 1,024)."""
    from .body.rotations import axis_angle_to_matrix
    from .data.synth import SynthConfig, SynthPeople

    # the engine frames people by a fill fraction of the crop with a focal length that grows
    # with it, so the camera-frame joints do not depend on the crop size
    data = SynthPeople(SynthConfig(num_samples=num, seed=seed, population=population,
                                   occluder_prob=0.0))
    joints, orient = zip(*(data.skeleton(i) for i in range(num)))
    joints = np.stack(joints).astype(np.float64)
    R = axis_angle_to_matrix(torch.from_numpy(np.stack(orient)).double()).numpy()
    rel = joints - _root(joints)[:, None]
    # the global orientation turns the root-relative skeleton as a whole: x_body = x_cam R
    body = np.einsum("nji,nik->njk", rel, R).mean(0)
    return joints.mean(0), body


def _check(num: int) -> None:
    if num < 1:
        raise ValueError(f"num must be >= 1, got {num}")


def constant_skeleton(num: int = BASELINE_DRAWS, seed: int = BASELINE_SEED,
                      population: str = "train") -> torch.Tensor:
    """Mean LSP-14 joints [14, 3] (m, camera frame, float64) of ``num`` draws of
    ``population`` (the defaults' are shipped; others take a few seconds per 1,024)."""
    _check(num)
    return torch.from_numpy(training_means(int(num), int(seed), population)[0].copy())


def constant_pose(num: int = BASELINE_DRAWS, seed: int = BASELINE_SEED,
                  population: str = "train") -> torch.Tensor:
    """The mean body-frame pose [14, 3] (m, float64) of the same draws, turned by the rotation
    that best aligns it with ``constant_skeleton`` (least squares about the root) and placed
    at that skeleton's root."""
    _check(num)
    cam, body = training_means(int(num), int(seed), population)
    root = _root(cam)
    # Kabsch: the rotation R minimising ‖body Rᵀ − (cam − root)‖ (row vectors)
    u, _, vt = np.linalg.svd((cam - root).T @ body)
    d = np.sign(np.linalg.det(u @ vt))
    R = u @ np.diag([1.0, 1.0, d]) @ vt
    return torch.from_numpy(body @ R.T + root)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="write the shipped constant baseline")
    parser.add_argument("--out", default=str(BASELINE_PATH))
    print(write_shipped(Path(parser.parse_args(argv).out)))


if __name__ == "__main__":
    main()
