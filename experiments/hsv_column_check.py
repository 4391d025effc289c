"""Does OpenCV convert a column of HSV pixels (an [N, 1, 3] image) exactly as it converts each
pixel alone? The outfit draws each cloth colour in HSV and converted each as a one-pixel image
(OpenCV's vector path for a row of pixels rounds differently from its scalar one); a column
image (appearance._hsv_to_bgr) has rows of one pixel, so each goes through the scalar path too.
Checked over every (h, s, v) the draw can give (h < 180, s < 230, 35 <= v < 245), against the
one-pixel calls, and the row image for contrast.

    python experiments/hsv_column_check.py --out experiments/results/hsv_column_check.json
"""

from __future__ import annotations

import argparse
import json
import time

import cv2
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    h, s, v = np.meshgrid(np.arange(180), np.arange(230), np.arange(35, 245), indexing="ij")
    hsv = np.stack([h, s, v], -1).reshape(-1, 3).astype(np.uint8)
    t = time.perf_counter()
    column = cv2.cvtColor(hsv[:, None], cv2.COLOR_HSV2BGR)[:, 0]
    row = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0]
    one = np.empty_like(hsv)
    for i in range(len(hsv)):
        one[i] = cv2.cvtColor(hsv[i:i + 1, None], cv2.COLOR_HSV2BGR)[0, 0]
    res = dict(opencv=cv2.__version__, pixels=len(hsv),
               column_differs_from_one_pixel=int((column != one).any(1).sum()),
               row_differs_from_one_pixel=int((row != one).any(1).sum()),
               seconds=time.perf_counter() - t)
    print(json.dumps(res))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
