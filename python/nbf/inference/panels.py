"""The picture of one fit: input crop | regression init | fitted body | occlusion map.

The init and fitted columns draw the Neural Body Volume posed with each estimate over the
crop, rendered with the volume's own settings (``NeuralBodyVolume.render``) in limb colours
(``nbf.nbv.export.limb_colors``) through the crop's camera. The occlusion column is the
fitter's per-pixel posterior of "occluded" (on the body) as a heat map over the greyed crop.
"""

from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np
import torch

OVERLAY_ALPHA = 0.6
TITLES = ("input", "regression init", "fitted", "occlusion (fit)")


def nbv_overlay(nbv, image: np.ndarray, go, bp, betas, transl, intrinsics) -> np.ndarray:
    """``image`` uint8 [S, S, 3] BGR with the NBV posed at (go [3, 3], bp [23, 3, 3], betas
    [L], transl [3]) drawn over it in limb colours; intrinsics [4] of the image's pixels."""
    from nbf.nbv.export import limb_colors

    S = image.shape[0]
    dev = nbv.rest_means.device
    t = lambda x: torch.as_tensor(x).to(dev, torch.float32)[None]  # noqa: E731
    with torch.no_grad():
        out = nbv(betas=t(betas), global_orient=t(go), body_pose=t(bp), transl=t(transl))
        r = nbv.render(out, limb_colors(nbv.kernel_limb), t(np.asarray(intrinsics)), (S, S))
    alpha = r.weights.sum(-1, keepdim=True).clamp(0, 1)[0].cpu().numpy() * OVERLAY_ALPHA
    rgb = r.features[0].clamp(0, 1).cpu().numpy()
    bgr = rgb[..., ::-1] * 255.0
    return (image * (1 - alpha) + alpha * bgr).round().clip(0, 255).astype(np.uint8)


def occlusion_overlay(image: np.ndarray, occlusion: np.ndarray) -> np.ndarray:
    """The posterior ``occlusion`` [h, w] in [0, 1] as a heat map (jet) over the greyed crop."""
    import cv2

    S = image.shape[0]
    occ = cv2.resize(occlusion.astype(np.float32), (S, S), interpolation=cv2.INTER_LINEAR)
    heat = cv2.applyColorMap((occ.clip(0, 1) * 255).astype(np.uint8), cv2.COLORMAP_JET)
    grey = cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    w = (0.25 + 0.6 * occ.clip(0, 1))[..., None]  # where it says "occluded", the heat shows
    return (grey * (1 - w) + heat * w).round().clip(0, 255).astype(np.uint8)


def label(image: np.ndarray, text: str, row: int = 0) -> np.ndarray:
    """``image`` with ``text`` written in its top-left corner (white on a dark band)."""
    import cv2

    out = image.copy()
    y = 16 + 18 * row
    cv2.rectangle(out, (0, y - 14), (min(out.shape[1], 8 + 8 * len(text)), y + 4), (0, 0, 0), -1)
    cv2.putText(out, text, (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                cv2.LINE_AA)
    return out


def panel(nbv, image, intrinsics, init: dict, fit: Optional[dict], occlusion,
          notes: Optional[Dict[int, str]] = None) -> np.ndarray:
    """One row of four columns (``TITLES``). ``init`` / ``fit``: dicts with go, bp, betas,
    transl (``fit`` None: the fitted columns stay empty); occlusion [h, w] or None; ``notes``
    a second caption line per column index (e.g. its joint error)."""
    cols = [image, nbv_overlay(nbv, image, intrinsics=intrinsics, **init)]
    blank = np.zeros_like(image)
    cols.append(nbv_overlay(nbv, image, intrinsics=intrinsics, **fit) if fit else blank)
    cols.append(occlusion_overlay(image, occlusion) if occlusion is not None else blank)
    cols = [label(c, t) for c, t in zip(cols, TITLES)]
    for k, note in (notes or {}).items():
        cols[k] = label(cols[k], note, row=1)
    return np.concatenate(cols, 1)


def fit_panel(pipeline, crops, out) -> List[np.ndarray]:
    """The panel of each crop of a ``PipelineOutput``."""
    rows = []
    for i, c in enumerate(crops):
        init = _params(out.init, i)
        fit = _params(out.fit, i) if out.fit is not None else None
        occ = out.fit.occlusion[i].cpu().numpy() if out.fit is not None else None
        rows.append(panel(pipeline.nbv, c.image, c.intrinsics, init, fit, occ))
    return rows


def _params(res, i: int) -> dict:
    g = lambda x: x[i].detach().cpu()  # noqa: E731
    return dict(go=g(res.global_orient), bp=g(res.body_pose), betas=g(res.betas),
                transl=g(res.transl))
