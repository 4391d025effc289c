"""The loss-curve PNG, drawn with OpenCV (no plotting library needed)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

SIZE = (900, 480)  # width, height in pixels
MARGIN = 60
# (log key, BGR colour, offset added before plotting): the repulsion term is a mean cosine in
# [-1, 1] and goes negative once background features point away from the bank, which a log axis
# cannot show, so it is drawn as repulsion + 1 (in [0, 2]).
SERIES = (("total", (40, 40, 40), 0.0), ("contrastive", (200, 80, 30), 0.0),
          ("repulsion", (30, 160, 30), 1.0), ("joints3d", (40, 40, 220), 0.0),
          ("joints2d", (200, 40, 200), 0.0), ("pose", (20, 180, 200), 0.0),
          ("betas", (130, 130, 0), 0.0))
LEGEND_STEP = 112  # pixels between the legend's names


def draw_loss_curve(records: Sequence[dict], path: str | Path) -> None:
    """Plot the losses of log records (``step`` and loss keys) on a log₁₀ axis to ``path``
    (``SERIES``: which keys, their colours and offsets)."""
    w, h = SIZE
    img = np.full((h, w, 3), 255, np.uint8)
    steps = np.array([r["step"] for r in records], float)
    vals = {k: np.array([r.get(k, np.nan) for r in records], float) + off
            for k, _, off in SERIES}
    pos = np.concatenate([v[v > 0] for v in vals.values()] or [np.ones(1)])
    if len(steps) == 0 or pos.size == 0:
        cv2.imwrite(str(path), img)
        return
    lo, hi = math.floor(np.log10(pos.min())), math.ceil(np.log10(pos.max()))
    hi = max(hi, lo + 1)
    s0, s1 = steps.min(), max(steps.max(), steps.min() + 1)
    px = lambda s: int(MARGIN + (s - s0) / (s1 - s0) * (w - 2 * MARGIN))  # noqa: E731
    py = lambda v: int(h - MARGIN - (np.log10(v) - lo) / (hi - lo) * (h - 2 * MARGIN))  # noqa
    cv2.rectangle(img, (MARGIN, MARGIN), (w - MARGIN, h - MARGIN), (0, 0, 0), 1)
    for e in range(lo, hi + 1):
        y = py(10.0 ** e)
        cv2.line(img, (MARGIN, y), (w - MARGIN, y), (220, 220, 220), 1)
        cv2.putText(img, f"1e{e}", (5, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, f"step {int(s0)}", (MARGIN, h - 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(img, f"{int(s1)}", (w - MARGIN - 40, h - 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (0, 0, 0), 1)
    for i, (name, color, off) in enumerate(SERIES):
        v = vals[name]
        ok = v > 0
        if ok.sum() == 0:
            continue
        pts = np.array([[px(s), py(x)] for s, x in zip(steps[ok], v[ok])], np.int32)
        cv2.polylines(img, [pts], False, color, 2, cv2.LINE_AA)
        label = f"{name} + {off:g}" if off else name
        cv2.putText(img, label, (MARGIN + 10 + LEGEND_STEP * i, MARGIN - 15),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
    cv2.imwrite(str(path), img)
