"""Readers (and one writer) for the annotation files of the real datasets.

Every reader returns an :class:`AnnotationTable`: one row per person crop, columns in this
package's conventions (LSP-14 / SMPL-24 joint order from ``skeleton``, pixels for 2D, metres in
the camera frame for 3D, SMPL axis-angle pose with the global orientation in the camera
frame). Readers check every array's length against the number of images and raise
:class:`DataFormatError` naming the file and the key; they never drop a row silently (3DPW's
invalid-camera frames are kept and flagged unless the caller asks to drop them).

Formats
-------
* SPIN / PARE ``.npz``: ``imgname, center, scale`` (box side = 200·scale px), optional ``part``
  [N, 24, 3] and ``S`` [N, 24, 4] (first 14 = LSP), ``pose`` [N, 72], ``shape`` [N, 10],
  ``has_smpl``; the synthetic writer adds ``smpl_joints2d, smpl_joints3d, trans, focal_length,
  principal_point, maskname, partname, occname``.
* mmhuman3d HumanData ``.npz``: ``image_path, bbox_xywh, keypoints2d(+_mask), keypoints3d,
  smpl{global_orient, body_pose, betas, transl}, meta{gender}``, 190-keypoint 'human_data'
  convention, optionally compressed (``__keypoints_compressed__``).
* 3DPW ``sequenceFiles/<split>/<seq>.pkl``: ``sequence, img_frame_ids, poses, betas, trans,
  cam_poses, cam_intrinsics, jointPositions, poses2d, campose_valid, genders``.
* 3DOH50K ``annots.json``: ``{id: {img_path, bbox, pose, betas, trans, scale, intri, extri,
  lsp_joints_2d, smpl_joints_2d, smpl_joints_3d, ...}}``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

import numpy as np

from .errors import DataFormatError
from .skeleton import (HUMAN_DATA_INDEX, HUMAN_DATA_LSP_NAMES, HUMAN_DATA_NUM_KEYPOINTS,
                       HUMAN_DATA_SMPL_NAMES, NUM_LSP_JOINTS, NUM_SMPL_JOINTS, SPIN_NUM_JOINTS,
                       select_joints)

SPIN_SCALE_UNIT = 200.0  # SPIN's "scale" is the box side in units of 200 px
BOX_EXPAND = 1.2  # readers that build a box from keypoints pad it by 20 % (as the release)


@dataclass
class AnnotationTable:
    """Per-crop annotations, one row per sample. Optional columns are ``None`` when the
    format has no such field. Shapes (N rows):

    image_paths [N] absolute paths; center [N, 2] px; box_size [N] px (square box side);
    keypoints2d [N, 14, 3] LSP (x, y, visibility); pose [N, 72]; betas [N, 10]; has_smpl [N];
    keypoints3d [N, 14, 4]; smpl_joints2d [N, 24, 3]; smpl_joints3d [N, 24, 4] (x, y, z,
    conf, camera frame, metres); transl [N, 3]; focal [N, 2]; principal_point [N, 2];
    mask_paths / part_paths / occluder_paths [N] (silhouette, part map, occluder mask
    images); gender [N] ('m', 'f' or 'n').
    """

    source: str
    image_paths: List[str]
    center: np.ndarray
    box_size: np.ndarray
    keypoints2d: np.ndarray
    pose: np.ndarray
    betas: np.ndarray
    has_smpl: np.ndarray
    keypoints3d: Optional[np.ndarray] = None
    smpl_joints2d: Optional[np.ndarray] = None
    smpl_joints3d: Optional[np.ndarray] = None
    transl: Optional[np.ndarray] = None
    focal: Optional[np.ndarray] = None
    principal_point: Optional[np.ndarray] = None
    mask_paths: Optional[List[str]] = None
    part_paths: Optional[List[str]] = None
    occluder_paths: Optional[List[str]] = None
    gender: Optional[List[str]] = None
    extra: Dict[str, Any] = field(default_factory=dict)

    _SHAPES = {
        "center": (2,), "box_size": (), "keypoints2d": (NUM_LSP_JOINTS, 3), "pose": (72,),
        "betas": (10,), "has_smpl": (), "keypoints3d": (NUM_LSP_JOINTS, 4),
        "smpl_joints2d": (NUM_SMPL_JOINTS, 3), "smpl_joints3d": (NUM_SMPL_JOINTS, 4),
        "transl": (3,), "focal": (2,), "principal_point": (2,),
    }

    def __len__(self) -> int:
        return len(self.image_paths)

    def validate(self) -> "AnnotationTable":
        """Raise :class:`DataFormatError` unless every column has N rows of the right shape."""
        n = len(self.image_paths)
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("source", "image_paths", "extra") or value is None:
                continue
            if len(value) != n:
                raise DataFormatError(f"{self.source}: '{f.name}' has {len(value)} rows but there "
                                      f"are {n} images")
            want = self._SHAPES.get(f.name)
            if want is not None and tuple(np.shape(value)[1:]) != want:
                raise DataFormatError(f"{self.source}: '{f.name}' has rows of shape "
                                      f"{tuple(np.shape(value)[1:])}, expected {want}")
            if want is not None and not np.all(np.isfinite(value)):
                bad = int(np.argwhere(~np.isfinite(np.asarray(value, dtype=np.float64)))[0, 0])
                raise DataFormatError(f"{self.source}: '{f.name}' has a non-finite value in "
                                      f"row {bad}")
        return self


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _require_file(path: Path) -> None:
    if not path.is_file():
        raise DataFormatError(f"annotation file {path} does not exist")


def _load_npz(path: Path) -> Mapping[str, np.ndarray]:
    _require_file(path)
    try:
        return dict(np.load(path, allow_pickle=True))
    except Exception as err:  # zipfile / pickle errors: corrupt or not an npz
        raise DataFormatError(f"cannot read {path} as .npz: {err}") from err


def _get(data: Mapping[str, Any], key: str, source: Path, n: Optional[int] = None,
         shape: Optional[tuple] = None, optional: bool = False) -> Optional[np.ndarray]:
    """``data[key]`` as an array, checked for ``n`` rows and per-row ``shape`` (a shape entry
    of −1 accepts any size)."""
    if key not in data:
        if optional:
            return None
        raise DataFormatError(f"{source}: missing key '{key}' (keys present: "
                              f"{sorted(data)[:12]})")
    arr = np.asarray(data[key])
    if n is not None and (arr.ndim == 0 or len(arr) != n):
        got = "a scalar" if arr.ndim == 0 else f"{len(arr)} rows"
        raise DataFormatError(f"{source}: key '{key}' has {got}, expected {n}")
    if shape is not None:
        rest = arr.shape[1:]
        if len(rest) != len(shape) or any(s not in (-1, r) for s, r in zip(shape, rest)):
            raise DataFormatError(f"{source}: key '{key}' has rows of shape {rest}, expected "
                                  f"{tuple('any' if s == -1 else s for s in shape)}")
    return arr


def _resolve(root: Path, names: np.ndarray) -> List[str]:
    return [str(root / str(p).replace("\\", "/")) for p in names]


def _box_from_points(pts: np.ndarray, source: Path, row: int) -> tuple:
    """Square box (centre, side) around visible points [J, 3], padded by BOX_EXPAND."""
    vis = pts[pts[:, 2] > 0]
    if len(vis) == 0:
        raise DataFormatError(f"{source}: sample {row} has no visible keypoint to build a box "
                              f"from (no bounding box in this format)")
    lo, hi = vis[:, :2].min(0), vis[:, :2].max(0)
    return (lo + hi) / 2.0, float((hi - lo).max() * BOX_EXPAND)


def _homog(joints: np.ndarray, conf: float = 1.0) -> np.ndarray:
    return np.concatenate([joints, np.full(joints.shape[:-1] + (1,), conf, joints.dtype)], -1)


# --------------------------------------------------------------------------------------------
# SPIN / PARE
# --------------------------------------------------------------------------------------------


def load_spin_npz(path: str | os.PathLike, image_root: str | os.PathLike | None = None
                  ) -> AnnotationTable:
    """Read a SPIN/PARE-style ``.npz``. ``imgname`` is relative to ``image_root`` (default:
    the npz's folder)."""
    path = Path(path)
    data = _load_npz(path)
    root = Path(image_root) if image_root is not None else path.parent
    names = _get(data, "imgname", path)
    n = len(names)
    center = _get(data, "center", path, n, (2,)).astype(np.float32)
    scale = _get(data, "scale", path, n).astype(np.float32).reshape(n)
    part = _get(data, "part", path, n, (SPIN_NUM_JOINTS, 3), optional=True)
    s3d = _get(data, "S", path, n, (SPIN_NUM_JOINTS, 4), optional=True)
    pose = _get(data, "pose", path, n, (72,), optional=True)
    shape = _get(data, "shape", path, n, (10,), optional=True)
    has_smpl = _get(data, "has_smpl", path, n, optional=True)
    if has_smpl is None:
        has_smpl = np.full(n, float(pose is not None))
    opt = {k: _get(data, k, path, n, s, optional=True) for k, s in (
        ("smpl_joints2d", (NUM_SMPL_JOINTS, 3)), ("smpl_joints3d", (NUM_SMPL_JOINTS, 4)),
        ("trans", (3,)), ("focal_length", (2,)), ("principal_point", (2,)))}
    masks = _get(data, "maskname", path, n, optional=True)
    parts = _get(data, "partname", path, n, optional=True)
    occs = _get(data, "occname", path, n, optional=True)
    gender = _get(data, "gender", path, n, optional=True)
    table = AnnotationTable(
        source=str(path), image_paths=_resolve(root, names), center=center,
        box_size=scale * SPIN_SCALE_UNIT,
        keypoints2d=(part[:, :NUM_LSP_JOINTS].astype(np.float32) if part is not None
                     else np.zeros((n, NUM_LSP_JOINTS, 3), np.float32)),
        keypoints3d=None if s3d is None else s3d[:, :NUM_LSP_JOINTS].astype(np.float32),
        pose=np.zeros((n, 72), np.float32) if pose is None else pose.astype(np.float32),
        betas=np.zeros((n, 10), np.float32) if shape is None else shape.astype(np.float32),
        has_smpl=has_smpl.astype(np.float32).reshape(n),
        smpl_joints2d=opt["smpl_joints2d"], smpl_joints3d=opt["smpl_joints3d"],
        transl=opt["trans"], focal=opt["focal_length"], principal_point=opt["principal_point"],
        mask_paths=None if masks is None else _resolve(root, masks),
        part_paths=None if parts is None else _resolve(root, parts),
        occluder_paths=None if occs is None else _resolve(root, occs),
        gender=None if gender is None else [str(g) for g in gender],
    )
    return table.validate()


def write_spin_npz(path: str | os.PathLike, table: AnnotationTable,
                   image_root: str | os.PathLike,
                   extra: Optional[Mapping[str, np.ndarray]] = None) -> None:
    """Write ``table`` as a SPIN-style npz that :func:`load_spin_npz` reads back; image paths
    are stored relative to ``image_root``. ``extra``: more per-row arrays to store."""
    table.validate()
    root = Path(image_root)
    rel = lambda paths: np.array([os.path.relpath(p, root) for p in paths])  # noqa: E731
    n = len(table)
    part = np.zeros((n, SPIN_NUM_JOINTS, 3), np.float32)
    part[:, :NUM_LSP_JOINTS] = table.keypoints2d
    out: Dict[str, np.ndarray] = dict(
        imgname=rel(table.image_paths), center=table.center.astype(np.float32),
        scale=(table.box_size / SPIN_SCALE_UNIT).astype(np.float32), part=part,
        pose=table.pose.astype(np.float32), shape=table.betas.astype(np.float32),
        has_smpl=table.has_smpl.astype(np.float32))
    if table.keypoints3d is not None:
        s3d = np.zeros((n, SPIN_NUM_JOINTS, 4), np.float32)
        s3d[:, :NUM_LSP_JOINTS] = table.keypoints3d
        out["S"] = s3d
    for key, value in (("smpl_joints2d", table.smpl_joints2d),
                       ("smpl_joints3d", table.smpl_joints3d), ("trans", table.transl),
                       ("focal_length", table.focal),
                       ("principal_point", table.principal_point)):
        if value is not None:
            out[key] = np.asarray(value, np.float32)
    if table.mask_paths is not None:
        out["maskname"] = rel(table.mask_paths)
    if table.part_paths is not None:
        out["partname"] = rel(table.part_paths)
    if table.occluder_paths is not None:
        out["occname"] = rel(table.occluder_paths)
    if table.gender is not None:
        out["gender"] = np.array(table.gender)
    for key, value in (extra or {}).items():
        if key in out or len(value) != n:
            raise ValueError(f"extra array '{key}' clashes with a SPIN key or has "
                             f"{len(value)} rows, expected {n}")
        out[key] = np.asarray(value)
    np.savez(path, **out)


# --------------------------------------------------------------------------------------------
# mmhuman3d HumanData
# --------------------------------------------------------------------------------------------


def _humandata_keypoints(data: Mapping[str, Any], key: str, path: Path, n: int,
                         dim: int) -> Optional[np.ndarray]:
    """keypoints{2,3}d as [N, 190, dim], undoing mmhuman3d's optional compression (only
    the joints of ``<key>_mask`` stored) and zeroing the confidence of masked-out joints."""
    kp = _get(data, key, path, n, (-1, dim), optional=True)
    if kp is None:
        return None
    mask = _get(data, key + "_mask", path, optional=True)
    compressed = bool(np.asarray(data.get("__keypoints_compressed__", False)).item())
    if compressed:
        if mask is None:
            raise DataFormatError(f"{path}: '{key}' is compressed but '{key}_mask' is missing")
        full = np.zeros((n, len(mask), dim), np.float32)
        full[:, mask.astype(bool)] = kp
        kp = full
    if kp.shape[1] != HUMAN_DATA_NUM_KEYPOINTS:
        raise DataFormatError(f"{path}: key '{key}' has {kp.shape[1]} keypoints; the "
                              f"'human_data' convention has {HUMAN_DATA_NUM_KEYPOINTS}")
    kp = kp.astype(np.float32).copy()
    if mask is not None:
        if len(mask) != kp.shape[1]:
            raise DataFormatError(f"{path}: key '{key}_mask' has {len(mask)} entries, "
                                  f"expected {kp.shape[1]}")
        kp[:, ~mask.astype(bool), -1] = 0.0
    return kp


def load_humandata_npz(path: str | os.PathLike, image_root: str | os.PathLike | None = None
                       ) -> AnnotationTable:
    """Read an mmhuman3d HumanData ``.npz`` (``image_path`` relative to ``image_root``,
    default the npz's folder)."""
    path = Path(path)
    data = _load_npz(path)
    root = Path(image_root) if image_root is not None else path.parent
    names = _get(data, "image_path", path)
    n = len(names)
    bbox = _get(data, "bbox_xywh", path, n, (-1,)).astype(np.float32)
    if bbox.shape[1] not in (4, 5):
        raise DataFormatError(f"{path}: key 'bbox_xywh' has rows of {bbox.shape[1]} values, "
                              f"expected 4 or 5 (x, y, w, h[, conf])")
    center = bbox[:, :2] + bbox[:, 2:4] / 2.0
    box = bbox[:, 2:4].max(1)
    kp2d = _humandata_keypoints(data, "keypoints2d", path, n, 3)
    kp3d = _humandata_keypoints(data, "keypoints3d", path, n, 4)
    sel = lambda kp, names_: select_joints(kp, [], names_, HUMAN_DATA_INDEX)  # noqa: E731
    pose = np.zeros((n, 72), np.float32)
    betas = np.zeros((n, 10), np.float32)
    has_smpl = np.zeros(n, np.float32)
    transl = None
    if "smpl" in data:
        smpl = np.asarray(data["smpl"]).item()
        if not isinstance(smpl, dict):
            raise DataFormatError(f"{path}: key 'smpl' is not a dict")
        pose[:, :3] = _get(smpl, "global_orient", path, n, (3,)).reshape(n, 3)
        pose[:, 3:] = _get(smpl, "body_pose", path, n).reshape(n, -1)[:, :69]
        betas[:] = _get(smpl, "betas", path, n, (-1,))[:, :10]
        if "transl" in smpl:
            transl = _get(smpl, "transl", path, n, (3,)).astype(np.float32)
        has_smpl[:] = 1.0
    gender = None
    if "meta" in data:
        meta = np.asarray(data["meta"]).item()
        if isinstance(meta, dict) and "gender" in meta:
            gender = [str(g) for g in _get(meta, "gender", path, n)]
    table = AnnotationTable(
        source=str(path), image_paths=_resolve(root, names), center=center, box_size=box,
        keypoints2d=(sel(kp2d, HUMAN_DATA_LSP_NAMES) if kp2d is not None
                     else np.zeros((n, NUM_LSP_JOINTS, 3), np.float32)),
        keypoints3d=None if kp3d is None else sel(kp3d, HUMAN_DATA_LSP_NAMES),
        smpl_joints2d=None if kp2d is None else sel(kp2d, HUMAN_DATA_SMPL_NAMES),
        smpl_joints3d=None if kp3d is None else sel(kp3d, HUMAN_DATA_SMPL_NAMES),
        pose=pose, betas=betas, has_smpl=has_smpl, transl=transl, gender=gender)
    return table.validate()
