"""Readers for the two in-the-wild test sets of the paper: 3DPW sequences and 3DOH50K.

Both store SMPL parameters in a world frame with a camera extrinsic per frame; the readers
move the global orientation, the joints and the translation into the camera frame:
R_cam = R_ext · R_go, X_cam = R_ext · X_w + T_ext, and, since SMPL rotates about its root
joint J0 (root joint in world = J0 + t_w), t_cam = R_ext · root_w + T_ext − (root_w − t_w).
"""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path
from typing import Any, Dict, List, Mapping

import numpy as np

from .errors import DataFormatError
from .formats import BOX_EXPAND, AnnotationTable, _box_from_points, _homog, _require_file
from .geometry import axis_angle_to_matrix, matrix_to_axis_angle
from .skeleton import COCO18_JOINTS, LSP_JOINTS, NUM_SMPL_JOINTS, select_joints


def _to_camera(pose: np.ndarray, joints_w: np.ndarray, trans_w: np.ndarray,
               extrinsic: np.ndarray) -> tuple:
    """World-frame SMPL (pose [72], joints [24, 3], trans [3]) → camera frame."""
    R, T = extrinsic[:3, :3], extrinsic[:3, 3]
    pose = pose.astype(np.float64).copy()
    pose[:3] = matrix_to_axis_angle(R @ axis_angle_to_matrix(pose[:3]))
    joints_c = joints_w @ R.T + T
    root_w = joints_w[0]
    transl_c = R @ root_w + T - (root_w - trans_w)
    return pose, joints_c, transl_c


def _project(K: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """[J, 3] camera points → [J, 3] (x, y, 1) pixels."""
    uv = pts @ K.T
    return _homog(uv[:, :2] / uv[:, 2:3])


def _seq(data: Mapping[str, Any], key: str, path: Path, n: int | None = None) -> list:
    if key not in data:
        raise DataFormatError(f"{path}: missing key '{key}' (keys present: {sorted(data)})")
    value = data[key]
    if n is not None and len(value) != n:
        raise DataFormatError(f"{path}: key '{key}' has {len(value)} entries, expected {n}")
    return value


def _actor_array(data: Mapping[str, Any], key: str, path: Path, actor: int, frames: int,
                 row_shape: tuple) -> np.ndarray:
    arr = np.asarray(_seq(data, key, path)[actor], dtype=np.float64)
    if arr.shape != (frames,) + row_shape:
        raise DataFormatError(f"{path}: key '{key}'[{actor}] has shape {arr.shape}, expected "
                              f"{(frames,) + row_shape} ({frames} frames from 'img_frame_ids')")
    return arr


def _pw3d_actor_rows(data: Mapping[str, Any], path: Path, a: int, cam: np.ndarray,
                     K: np.ndarray, images: List[str], drop_invalid: bool,
                     rows: Dict[str, List[Any]]) -> int:
    """Append actor ``a``'s frames to ``rows``; returns how many were dropped."""
    n_frames = len(images)
    poses = _actor_array(data, "poses", path, a, n_frames, (72,))
    trans = _actor_array(data, "trans", path, a, n_frames, (3,))
    joints = _actor_array(data, "jointPositions", path, a, n_frames, (NUM_SMPL_JOINTS * 3,))
    kp2d = _actor_array(data, "poses2d", path, a, n_frames, (3, len(COCO18_JOINTS)))
    valid = _actor_array(data, "campose_valid", path, a, n_frames, ())
    betas = np.asarray(data["betas"][a], dtype=np.float64).reshape(-1)
    if betas.size < 10:
        raise DataFormatError(f"{path}: key 'betas'[{a}] has {betas.size} values, need 10")
    dropped = 0
    for f in range(n_frames):
        if drop_invalid and valid[f] <= 0:
            dropped += 1
            continue
        pose_c, j3d, t_c = _to_camera(poses[f], joints[f].reshape(-1, 3), trans[f], cam[f])
        j2d = _project(K, j3d)
        coco = kp2d[f].T  # 18 x 3
        pts = coco if np.any(coco[:, 2] > 0) else j2d  # box from the SMPL joints if none
        center, box = _box_from_points(pts, path, len(rows["img"]))
        for key, value in (("img", images[f]), ("center", center), ("box", box),
                           ("kp2d", select_joints(coco, COCO18_JOINTS, LSP_JOINTS)),
                           ("pose", pose_c), ("betas", betas[:10]),
                           ("valid", float(valid[f] > 0)), ("j2d", j2d),
                           ("j3d", _homog(j3d)), ("transl", t_c),
                           ("gender", str(data["genders"][a]))):
            rows[key].append(value)
    return dropped


def load_3dpw_pkl(path: str | os.PathLike, dataset_root: str | os.PathLike | None = None,
                  drop_invalid: bool = False) -> AnnotationTable:
    """Read one 3DPW ``sequenceFiles/<split>/<sequence>.pkl``: one row per (actor, frame).

    Images are ``<dataset_root>/imageFiles/<sequence>/image_<frame:05d>.jpg``; ``dataset_root``
    defaults to three levels above the pkl. Frames whose ``campose_valid`` is 0 are kept with
    ``has_smpl = 0`` unless ``drop_invalid`` (the count dropped is ``extra['dropped']``).
    2D keypoints come from ``poses2d`` (OpenPose COCO-18; LSP's head top is absent, so it is
    marked not visible); the box is the padded hull of the visible ones.
    """
    path = Path(path)
    _require_file(path)
    try:
        with open(path, "rb") as f:
            data = pickle.load(f, encoding="latin1")
    except Exception as err:
        raise DataFormatError(f"cannot read {path} as a pickle: {err}") from err
    if not isinstance(data, dict):
        raise DataFormatError(f"{path}: expected a dict, got {type(data).__name__}")
    root = Path(dataset_root) if dataset_root is not None else path.parent.parent.parent
    seq = str(_seq(data, "sequence", path))
    frame_ids = np.asarray(_seq(data, "img_frame_ids", path)).astype(np.int64).reshape(-1)
    n_frames = len(frame_ids)
    actors = len(_seq(data, "poses", path))
    for key in ("betas", "trans", "jointPositions", "poses2d", "campose_valid", "genders"):
        _seq(data, key, path, actors)
    cam = np.asarray(_seq(data, "cam_poses", path, n_frames), dtype=np.float64)
    if cam.shape != (n_frames, 4, 4):
        raise DataFormatError(f"{path}: key 'cam_poses' has shape {cam.shape}, expected "
                              f"{(n_frames, 4, 4)}")
    K = np.asarray(_seq(data, "cam_intrinsics", path), dtype=np.float64)
    if K.shape != (3, 3):
        raise DataFormatError(f"{path}: key 'cam_intrinsics' has shape {K.shape}, expected (3, 3)")

    rows: Dict[str, List[Any]] = {k: [] for k in (
        "img", "center", "box", "kp2d", "pose", "betas", "valid", "j2d", "j3d", "transl",
        "gender")}
    images = [str(root / "imageFiles" / seq / f"image_{i:05d}.jpg") for i in frame_ids]
    dropped = sum(_pw3d_actor_rows(data, path, a, cam, K, images, drop_invalid, rows)
                  for a in range(actors))
    f32 = lambda k: np.asarray(rows[k], dtype=np.float32)  # noqa: E731
    n = len(rows["img"])
    focal = np.tile([K[0, 0], K[1, 1]], (n, 1)).astype(np.float32)
    pp = np.tile([K[0, 2], K[1, 2]], (n, 1)).astype(np.float32)
    table = AnnotationTable(
        source=str(path), image_paths=rows["img"], center=f32("center").reshape(n, 2),
        box_size=f32("box"), keypoints2d=f32("kp2d").reshape(n, len(LSP_JOINTS), 3),
        pose=f32("pose").reshape(n, 72), betas=f32("betas").reshape(n, 10),
        has_smpl=f32("valid"), smpl_joints2d=f32("j2d").reshape(n, NUM_SMPL_JOINTS, 3),
        smpl_joints3d=f32("j3d").reshape(n, NUM_SMPL_JOINTS, 4),
        transl=f32("transl").reshape(n, 3), focal=focal, principal_point=pp,
        gender=rows["gender"], extra={"dropped": dropped, "sequence": seq})
    return table.validate()


def _field(entry: Mapping[str, Any], key: str, path: Path, sid: str, shape: tuple,
           optional: bool = False):
    if key not in entry:
        if optional:
            return None
        raise DataFormatError(f"{path}: sample '{sid}' lacks key '{key}'")
    arr = np.asarray(entry[key], dtype=np.float64)
    if arr.size != int(np.prod(shape)):
        raise DataFormatError(f"{path}: sample '{sid}' key '{key}' has {arr.size} values, "
                              f"expected {int(np.prod(shape))} {shape}")
    return arr.reshape(shape)


def load_3doh50k_json(path: str | os.PathLike, image_root: str | os.PathLike | None = None
                      ) -> AnnotationTable:
    """Read 3DOH50K's ``annots.json`` (``img_path`` relative to ``image_root``, default the
    json's folder, i.e. ``<root>/testset``). Rows follow the sorted sample ids.

    The box is the annotated ``bbox`` padded by 20 %; 2D joints are ``lsp_joints_2d`` (all
    marked visible: the file has no visibility flags). ``smpl_joints_3d`` is taken to be in
    the same world frame as ``pose``/``trans`` and moved to the camera with ``extri``.
    """
    path = Path(path)
    _require_file(path)
    try:
        with open(path, "r") as f:
            annots = json.load(f)
    except Exception as err:
        raise DataFormatError(f"cannot read {path} as JSON: {err}") from err
    if not isinstance(annots, dict) or not annots:
        raise DataFormatError(f"{path}: expected a non-empty object of samples")
    root = Path(image_root) if image_root is not None else path.parent
    rows: Dict[str, List[Any]] = {k: [] for k in (
        "img", "center", "box", "kp2d", "pose", "betas", "j2d", "j3d", "transl", "K")}
    for sid in sorted(annots):
        e = annots[sid]
        if not isinstance(e, dict) or "img_path" not in e:
            raise DataFormatError(f"{path}: sample '{sid}' lacks key 'img_path'")
        bbox = _field(e, "bbox", path, sid, (2, 2))
        pose = _field(e, "pose", path, sid, (72,))
        betas = _field(e, "betas", path, sid, (10,))
        K = _field(e, "intri", path, sid, (3, 3))
        ext = _field(e, "extri", path, sid, (4, 4))
        trans = _field(e, "trans", path, sid, (3,), optional=True)
        lsp2d = _field(e, "lsp_joints_2d", path, sid, (len(LSP_JOINTS), 2))
        j3d_w = _field(e, "smpl_joints_3d", path, sid, (NUM_SMPL_JOINTS, 3), optional=True)
        lo, hi = bbox.min(0), bbox.max(0)
        rows["img"].append(str(root / str(e["img_path"]).replace("\\", "/")))
        rows["center"].append((lo + hi) / 2)
        rows["box"].append(float((hi - lo).max() * BOX_EXPAND))
        rows["kp2d"].append(_homog(lsp2d))
        rows["betas"].append(betas)
        rows["K"].append(K)
        if j3d_w is not None and trans is not None:
            pose_c, j3d, t_c = _to_camera(pose, j3d_w, trans, ext)
        else:
            pose_c = _to_camera(pose, np.zeros((1, 3)), np.zeros(3), ext)[0]
            j3d, t_c = None, None
        rows["pose"].append(pose_c)
        rows["j3d"].append(j3d)
        rows["transl"].append(t_c)
    n = len(rows["img"])
    f32 = lambda k: np.asarray(rows[k], dtype=np.float32)  # noqa: E731
    have3d = all(j is not None for j in rows["j3d"])
    Ks = f32("K")
    table = AnnotationTable(
        source=str(path), image_paths=rows["img"], center=f32("center"), box_size=f32("box"),
        keypoints2d=f32("kp2d"), pose=f32("pose"), betas=f32("betas"),
        has_smpl=np.ones(n, np.float32),
        smpl_joints3d=np.stack([_homog(j) for j in rows["j3d"]]).astype(np.float32)
        if have3d else None,
        smpl_joints2d=np.stack([_project(k, j) for k, j in zip(Ks, rows["j3d"])]).astype(
            np.float32) if have3d else None,
        transl=f32("transl") if have3d else None,
        focal=np.stack([Ks[:, 0, 0], Ks[:, 1, 1]], 1), principal_point=Ks[:, :2, 2].copy())
    return table.validate()
