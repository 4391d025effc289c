"""Write a synthetic dataset to disk in the SPIN/PARE npz layout that
:func:`~nbf.data.formats.load_spin_npz` reads back:

    DIR/images/000000.jpg      DIR/masks/000000.png (silhouette 0/255)
    DIR/parts/000000.png       (SMPL joint index + 1 per pixel, 0 = background)
    DIR/occluders/000000.png   (random occluders 0/255; the silhouette includes what they hide)
    DIR/annotations.npz        DIR/preview.png (first samples with their joints)

Besides SPIN's keys the npz holds ``smpl_joints2d, smpl_joints3d, trans, focal_length,
principal_point, maskname, partname, occname`` and the synthetic extras ``bbox`` (x0, y0, x1, y1),
``family`` (pose family) and ``yaw`` (degrees).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Dict, List, Optional

import cv2
import numpy as np
from torch.utils.data import DataLoader, Dataset

from .formats import AnnotationTable, write_spin_npz
from .preview import contact_sheet
from .progress import progress
from .synth import SynthConfig, SynthPeople

ANNOTATION_FILE = "annotations.npz"
PREVIEW_FILE = "preview.png"
_LABEL_KEYS = ("keypoints2d", "keypoints3d", "smpl_joints2d", "smpl_joints3d", "pose",
               "betas", "transl", "K", "bbox", "family", "yaw")


class _WriteJob(Dataset):
    """Renders sample i and writes its image files; returns its labels (small)."""

    def __init__(self, synth: SynthPeople, out_dir: Path, keep_images: int):
        self.synth, self.out, self.keep = synth, out_dir, keep_images

    def __len__(self) -> int:
        return len(self.synth)

    def __getitem__(self, i: int) -> Dict[str, object]:
        r = self.synth.render(i)
        name = f"{i:06d}"
        cv2.imwrite(str(self.out / "images" / f"{name}.jpg"), r["image"],
                    [cv2.IMWRITE_JPEG_QUALITY, 95])
        cv2.imwrite(str(self.out / "masks" / f"{name}.png"), r["silhouette"] * 255)
        cv2.imwrite(str(self.out / "parts" / f"{name}.png"), r["part_map"])
        cv2.imwrite(str(self.out / "occluders" / f"{name}.png"), r["occluder_mask"] * 255)
        rec = {k: r[k] for k in _LABEL_KEYS}
        rec["index"] = i
        rec["image"] = r["image"] if i < self.keep else None
        return rec


def _as_is(record):
    """Collate function that leaves a record alone (module-level: picklable for spawn)."""
    return record


def write_synthetic_dataset(out_dir: str | os.PathLike, num: int, seed: int = 0,
                            config: Optional[SynthConfig] = None, body_model=None,
                            workers: int = 0, preview_count: int = 16,
                            show_progress: bool = True) -> Path:
    """Render ``num`` samples with ``seed`` into ``out_dir``; returns the annotation path."""
    if num <= 0:
        raise ValueError(f"num must be positive, got {num}")
    out = Path(out_dir)
    for sub in ("images", "masks", "parts", "occluders"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    cfg = replace(config or SynthConfig(), num_samples=num, seed=seed)
    synth = SynthPeople(cfg, body_model)
    job = _WriteJob(synth, out, preview_count)
    loader = DataLoader(job, batch_size=None, shuffle=False, num_workers=workers,
                        collate_fn=_as_is)
    records: List[Dict[str, object]] = []
    for rec in progress(loader, total=num, desc="nbf data synth", enabled=show_progress):
        records.append(rec)
    records.sort(key=lambda r: r["index"])
    table = _table(records, out, cfg.crop_size)
    ann = out / ANNOTATION_FILE
    write_spin_npz(ann, table, out, extra={
        "bbox": np.stack([r["bbox"] for r in records]),
        "family": np.array([r["family"] for r in records]),
        "yaw": np.array([r["yaw"] for r in records], np.float32)})
    shown = [r for r in records if r["image"] is not None]
    if shown:
        sheet = contact_sheet([r["image"] for r in shown], [r["keypoints2d"] for r in shown])
        cv2.imwrite(str(out / PREVIEW_FILE), sheet)
    return ann


def _table(records: List[Dict[str, object]], out: Path, crop: int) -> AnnotationTable:
    n = len(records)
    st = lambda k: np.stack([r[k] for r in records]).astype(np.float32)  # noqa: E731
    names = [f"{r['index']:06d}" for r in records]
    K = st("K")
    return AnnotationTable(
        source=str(out / ANNOTATION_FILE),
        image_paths=[str(out / "images" / f"{s}.jpg") for s in names],
        center=np.full((n, 2), (crop - 1) / 2.0, np.float32),
        box_size=np.full(n, float(crop), np.float32), keypoints2d=st("keypoints2d"),
        keypoints3d=st("keypoints3d"), smpl_joints2d=st("smpl_joints2d"),
        smpl_joints3d=st("smpl_joints3d"), pose=st("pose"), betas=st("betas"),
        has_smpl=np.ones(n, np.float32), transl=st("transl"),
        focal=np.stack([K[:, 0, 0], K[:, 1, 1]], 1), principal_point=K[:, :2, 2].copy(),
        mask_paths=[str(out / "masks" / f"{s}.png") for s in names],
        part_paths=[str(out / "parts" / f"{s}.png") for s in names],
        occluder_paths=[str(out / "occluders" / f"{s}.png") for s in names])


__all__ = ["write_synthetic_dataset", "ANNOTATION_FILE", "PREVIEW_FILE"]
