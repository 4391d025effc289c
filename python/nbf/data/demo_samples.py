"""The sample crops shipped for ``nbf demo``: a few synthetic ``test``-population people with
their ground truth, one of them under an AdvOcc@80 patch.

File (``assets/demo_samples.npz``, a plain zip of .npy arrays, no pickles): ``jpeg`` uint8 [T]
the JPEG files one after another, ``jpeg_offsets`` int64 [n + 1]; ``K`` [n, 3, 3] the crop
cameras; ``keypoints3d`` [n, 14, 3] the LSP-14 ground-truth joints (camera frame, m; the
person's own skeleton); ``smpl_joints3d`` [n, 24, 3]; ``pose`` [n, 72] axis-angle; ``betas``
[n, L]; ``transl`` [n, 3]; ``visible`` [n, 14] bool (not under the patch, inside the crop);
``patch`` [n, 3] int64 (x, y, side of the occluder in crop pixels; −1 none); ``provenance``
a one-line description.

Regenerate (byte for byte, with the same nbf, numpy, torch and OpenCV):
``python -m nbf.data.demo_samples [--out FILE]``. The zip entries carry a fixed date, so the
file depends on its content only.
"""

from __future__ import annotations

import argparse
import io
import zipfile
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

SAMPLES_PATH = Path(__file__).parent / "assets" / "demo_samples.npz"
SEED = 1000  # the held-out evaluation seed (nbf eval's default draw)
INDICES = (0, 1, 2, 3)
OCCLUDED = (3,)  # which of them get the AdvOcc@80 patch
ADVOCC_PATCH_REF = 80  # px at the protocol's 224 px reference crop: 114 px at 320
JPEG_QUALITY = 90
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_TEXTURE_STREAM = 99


def adverse_patch(keypoints2d: np.ndarray, crop_size: int):
    """The AdvOcc@80 grid position hiding the most visible joints (ties: the patch centre
    nearest the joints' centroid). A fixed adverse position: the worst one for a given
    network needs that network; this one is the worst for any estimate that needs joints."""
    from .occlusion import advocc_patches

    vis = keypoints2d[:, 2] > 0
    pts = keypoints2d[vis, :2]
    centroid = pts.mean(0)
    best, key = None, None
    for p in advocc_patches(ADVOCC_PATCH_REF, crop_size):
        hidden = int(p.covers(pts).sum())
        c = np.array([p.x + p.size / 2.0, p.y + p.size / 2.0])
        k = (-hidden, float(np.linalg.norm(c - centroid)))
        if key is None or k < key:
            best, key = p, k
    return best


def make_samples() -> Dict[str, np.ndarray]:
    """Render the samples (module doc) as the arrays of the file."""
    import cv2

    import nbf

    from .occlusion import paste_patch, visibility_after_occlusion
    from .synth import SynthConfig, SynthPeople

    cfg = SynthConfig(num_samples=max(INDICES) + 1, seed=SEED, population="test",
                      occluder_prob=0.0)
    synth = SynthPeople(cfg)
    own_people = getattr(synth.body, "template_vertex", None) is not None
    jpegs, keys = [], ("K", "keypoints3d", "smpl_joints3d", "pose", "betas", "transl")
    arrays: Dict[str, list] = {k: [] for k in keys + ("visible", "patch")}
    for n, i in enumerate(INDICES):
        r = synth.render(i)
        image, kp = r["image"], r["keypoints2d"]
        patch = np.full(3, -1, np.int64)
        if n in OCCLUDED:
            p = adverse_patch(kp, cfg.crop_size)
            tex = synth.textures.sample(np.random.default_rng([SEED, i, _TEXTURE_STREAM]),
                                        p.size, p.size)
            image = paste_patch(image, p, tex)
            kp = visibility_after_occlusion(kp, cfg.crop_size, cfg.crop_size, p)
            patch[:] = (p.x, p.y, p.size)
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        jpegs.append(buf.reshape(-1))
        for k in keys:
            arrays[k].append(np.asarray(r[k], np.float32)[..., :3] if k.endswith("3d")
                             else np.asarray(r[k], np.float32))
        arrays["visible"].append(kp[:, 2] > 0)
        arrays["patch"].append(patch)
    out = {k: np.stack(v) for k, v in arrays.items()}
    out["jpeg"] = np.concatenate(jpegs).astype(np.uint8)
    out["jpeg_offsets"] = np.cumsum([0] + [len(j) for j in jpegs]).astype(np.int64)
    body = "the population's own people" if own_people else \
        "the template body (this nbf had no separate test people yet)"
    out["provenance"] = np.array(
        f"SynthPeople(population='test', seed={SEED}, occluder_prob=0) samples {list(INDICES)}, "
        f"{cfg.crop_size} px, JPEG q{JPEG_QUALITY}, {body}; sample(s) {list(OCCLUDED)} under an "
        f"AdvOcc@{ADVOCC_PATCH_REF} patch at the grid position hiding the most joints; made by "
        f"python -m nbf.data.demo_samples with nbf {nbf.__version__}")
    return out


def write_samples(path=SAMPLES_PATH, arrays: Optional[Dict[str, np.ndarray]] = None) -> Path:
    """Write the file deterministically (fixed entry dates, sorted names)."""
    arrays = make_samples() if arrays is None else arrays
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w") as z:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.require(arrays[name], requirements="C"),
                                    allow_pickle=False)
            info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            z.writestr(info, buf.getvalue())
    return path


def load_samples(path=None) -> List[dict]:
    """The shipped samples as dicts: ``image`` uint8 [S, S, 3] BGR and the labels of the module
    doc (one sample each), plus ``provenance``."""
    import cv2

    path = Path(path) if path is not None else SAMPLES_PATH
    if not path.is_file():
        raise FileNotFoundError(f"the demo samples {path} are missing: regenerate them with "
                                "python -m nbf.data.demo_samples")
    with np.load(path, allow_pickle=False) as f:
        d = {k: f[k] for k in f.files}
    off, out = d["jpeg_offsets"], []
    for n in range(len(off) - 1):
        img = cv2.imdecode(d["jpeg"][off[n]:off[n + 1]], cv2.IMREAD_COLOR)
        s = {k: d[k][n] for k in ("K", "keypoints3d", "smpl_joints3d", "pose", "betas", "transl",
                                  "visible", "patch")}
        s.update(image=img, provenance=str(d["provenance"].reshape(-1)[0]), index=INDICES[n])
        out.append(s)
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description="regenerate nbf demo's sample crops")
    p.add_argument("--out", default=str(SAMPLES_PATH))
    a = p.parse_args(argv)
    path = write_samples(a.out)
    print(f"wrote {path} ({path.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
