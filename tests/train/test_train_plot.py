"""The loss-curve PNG draws every logged term, negative repulsion included."""

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from nbf.train.plot import SERIES, draw_loss_curve  # noqa: E402

COLOR = {name: np.array(c) for name, c, _ in SERIES}


def _pixels_of(img, name, tol=30):
    """How many pixels are within ``tol`` of the series' colour (anti-aliased lines blend
    their edges into the white background, their middle keeps the colour)."""
    return int((np.abs(img.astype(int) - COLOR[name]).max(-1) <= tol).sum())


def test_negative_repulsion_and_betas_are_drawn(tmp_path):
    steps = np.arange(0, 100, 5)
    records = [dict(step=int(s), total=50.0 - 0.2 * s, contrastive=8.0 - 0.02 * s,
                    repulsion=0.3 - 0.01 * s,  # crosses zero at step 30 and ends at -0.65
                    betas=1.5 + 0.05 * s) for s in steps]
    path = tmp_path / "curve.png"
    draw_loss_curve(records, path)
    img = cv2.imread(str(path))
    assert img is not None and img.shape[:2] == (480, 900)
    # a line over 20 points spans hundreds of pixels; the legend's text alone is far fewer
    line_pixels = 200
    for name in ("total", "contrastive", "repulsion", "betas"):
        assert _pixels_of(img, name) > line_pixels, name
    # nothing logged, nothing drawn
    assert _pixels_of(img, "joints3d") == 0

    # the part of the repulsion curve below zero is drawn too: the right half of the plot
    # (steps 50..95, repulsion -0.2..-0.65) holds its colour
    right = img[:, img.shape[1] // 2:]
    assert _pixels_of(right, "repulsion") > line_pixels // 2
