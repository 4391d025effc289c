"""Contact sheets: crops with their 2D joints and LSP skeleton drawn (visible green, hidden
red), for eyeballing a dataset."""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from .skeleton import LSP_INDEX

LSP_BONES = [(a, b) for a, b in (
    ("right_ankle", "right_knee"), ("right_knee", "right_hip"), ("left_ankle", "left_knee"),
    ("left_knee", "left_hip"), ("right_hip", "left_hip"), ("right_wrist", "right_elbow"),
    ("right_elbow", "right_shoulder"), ("left_wrist", "left_elbow"),
    ("left_elbow", "left_shoulder"), ("right_shoulder", "neck"), ("left_shoulder", "neck"),
    ("neck", "head_top"), ("right_hip", "right_shoulder"), ("left_hip", "left_shoulder"))]
_LEFT = (255, 160, 0)  # BGR: left limbs blue-ish, right limbs orange, so flips are visible
_RIGHT = (0, 140, 255)


def draw_lsp(image: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """Draw LSP-14 keypoints [14, 3] on a copy of ``image`` (uint8 BGR)."""
    out = image.copy()
    s = max(1, round(image.shape[0] / 160))
    pt = lambda j: (int(round(kp[j, 0])), int(round(kp[j, 1])))  # noqa: E731
    for a, b in LSP_BONES:
        ia, ib = LSP_INDEX[a], LSP_INDEX[b]
        if kp[ia, 2] > 0 and kp[ib, 2] > 0:
            color = _LEFT if a.startswith("left") else _RIGHT if a.startswith("right") else (
                200, 200, 200)
            cv2.line(out, pt(ia), pt(ib), color, s, cv2.LINE_AA)
    for j in range(len(kp)):
        color = (0, 255, 0) if kp[j, 2] > 0 else (0, 0, 255)
        cv2.circle(out, pt(j), s + 1, color, -1, cv2.LINE_AA)
    return out


def contact_sheet(images: Sequence[np.ndarray], keypoints: Sequence[np.ndarray],
                  cols: int = 4, tile: int = 256) -> np.ndarray:
    """Grid of ``images`` (uint8 BGR, any size) with their keypoints, each tile ``tile`` px."""
    if len(images) == 0:
        raise ValueError("contact_sheet needs at least one image")
    tiles = []
    for img, kp in zip(images, keypoints):
        k = tile / img.shape[0]
        kp = kp.copy()
        kp[:, :2] = (kp[:, :2] + 0.5) * k - 0.5
        tiles.append(draw_lsp(cv2.resize(img, (tile, tile), interpolation=cv2.INTER_AREA), kp))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i:i + cols], axis=1) for i in range(0, len(tiles), cols)]
    return np.concatenate(rows, axis=0)
