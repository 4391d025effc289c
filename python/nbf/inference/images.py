"""``nbf fit``: images in, fitted 3D bodies out (one JSON and one panel PNG per person).

This module sits on top of ``nbf.fit`` (tensors in, tensors out) and does what a user's
images need first: reading, cropping, the crop camera, batching, and the files written back.

Crops. Without a box the whole image is the crop: padded to a square (black) around its
centre and resized to ``CROP_SIZE``. A box [x0, y0, x1, y1] (image pixels) is made square
around its centre with side ``BOX_SCALE`` × its longer side (the training crops frame a body
at 0.6–0.92 of the crop), padded where it leaves the image, resized the same way.

Camera. By default the crop's camera is the training crops' one: f = 5000 px at a 320 px crop,
the principal point at the crop's centre; outputs are then in that virtual camera. With a
focal length of the original image (``focal``, in image pixels) the crop's camera is that
camera cut and scaled by the crop (principal point at the image centre), so outputs are in
the image's own camera frame.

All 3D outputs are in metres in the camera frame (OpenCV axes: x right, y down, z forward).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from nbf.camera import DEFAULT_CROP_SIZE, DEFAULT_FOCAL
from nbf.errors import InputError, check_output_folder
from nbf.loading import load_pipeline  # the pipeline nbf fit runs; nbf.infer.load_pipeline is documented

CROP_SIZE = DEFAULT_CROP_SIZE
BOX_SCALE = 1.3  # square side / longer box side: a tight box fills ~0.77 of the crop
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
MIN_IMAGE_SIDE = 32  # px a side: a smaller image holds too few pixels for a 320 px crop


# ---------------------------------------------------------------------------- crops

@dataclass(frozen=True)
class Crop:
    """One person's crop: ``image`` uint8 [S, S, 3] BGR; ``intrinsics`` [4] (fx, fy, cx, cy)
    in crop pixels; ``affine`` [2, 3] image pixel → crop pixel; ``box`` the user's box (None:
    the whole image); ``name`` the output file stem; ``source`` the image path."""

    image: np.ndarray
    intrinsics: np.ndarray
    affine: np.ndarray
    box: Optional[Tuple[float, float, float, float]]
    name: str
    source: str


def read_image(path) -> np.ndarray:
    """uint8 BGR [H, W, 3] of an image file; InputError when it cannot be read."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(f"image {path} does not exist")
    data = np.fromfile(str(path), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if img is None or img.size == 0:
        raise InputError(f"image {path} cannot be read (not an image, or corrupt)")
    if min(img.shape[:2]) < MIN_IMAGE_SIDE:
        raise InputError(f"image {path} is {img.shape[1]} x {img.shape[0]} px, smaller than "
                         f"the {MIN_IMAGE_SIDE} px a side nbf fits")
    return img


def check_box(box, width: int, height: int, where: str) -> Tuple[float, float, float, float]:
    """A box [x0, y0, x1, y1] that overlaps a width × height image, else InputError naming
    ``where``. Its parts outside the image are padded black, as the crop's are."""
    try:
        x0, y0, x1, y1 = (float(v) for v in box)
    except (TypeError, ValueError):
        raise InputError(f"{where}: a box must be [x0, y0, x1, y1], got {box!r}") from None
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)) or not (x0 < x1 and y0 < y1):
        raise InputError(f"{where}: box {box} needs x0 < x1 and y0 < y1")
    if x1 <= 0 or y1 <= 0 or x0 >= width or y0 >= height:
        raise InputError(f"{where}: box {box} lies outside the image ({width} x {height} px)")
    return x0, y0, x1, y1


def make_crop(image: np.ndarray, box=None, focal: Optional[float] = None,
              crop_size: int = CROP_SIZE, name: str = "image", source: str = "") -> Crop:
    """The square crop of ``image`` (module doc) and its camera."""
    import cv2

    H, W = image.shape[:2]
    if box is None:
        cx, cy, side = W / 2.0, H / 2.0, float(max(W, H))
    else:
        x0, y0, x1, y1 = check_box(box, W, H, source or name)
        cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
        side = BOX_SCALE * max(x1 - x0, y1 - y0)
    s = crop_size / side
    # pixel centres at integers: u = (x + 0.5 − left) · s − 0.5
    left, top = cx - side / 2.0, cy - side / 2.0
    A = np.array([[s, 0.0, (0.5 - left) * s - 0.5], [0.0, s, (0.5 - top) * s - 0.5]])
    crop = cv2.warpAffine(image, A, (crop_size, crop_size), flags=cv2.INTER_AREA
                          if s < 1 else cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    if focal is None:
        f = DEFAULT_FOCAL * crop_size / DEFAULT_CROP_SIZE  # the training crops' camera
        c = ((crop_size - 1) / 2.0, (crop_size - 1) / 2.0)
    else:
        if not focal > 0:
            raise InputError(f"focal must be > 0, got {focal}", arg="focal")
        f = focal * s
        c = tuple(A[:, :2] @ np.array([(W - 1) / 2.0, (H - 1) / 2.0]) + A[:, 2])
    K = np.array([f, f, c[0], c[1]], np.float64)
    return Crop(crop, K, A, None if box is None else tuple(float(v) for v in box), name, source)


def load_boxes(path) -> Dict[str, List[List[float]]]:
    """Read a boxes file: a JSON object mapping an image's file name to one box
    [x0, y0, x1, y1] or a list of boxes (image pixels)."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"boxes file {path} does not exist") from None
    except (OSError, ValueError) as err:
        raise InputError(f"boxes file {path} is not valid JSON: {err}") from None
    if not isinstance(raw, dict):
        raise InputError(f"boxes file {path} must hold an object {{image name: box or boxes}}")
    out = {}
    for key, val in raw.items():
        if not isinstance(val, list) or not val:
            raise InputError(f"boxes file {path}: {key!r} must be [x0, y0, x1, y1] or a list "
                             "of them")
        boxes = val if isinstance(val[0], list) else [val]
        for b in boxes:
            if not isinstance(b, list) or len(b) != 4:
                raise InputError(f"boxes file {path}: {key!r} has a box {b!r}, not "
                                 "[x0, y0, x1, y1]")
        out[str(key)] = boxes
    return out


def list_images(target) -> List[Path]:
    """The image files of a path: itself, or a folder's images (sorted by name)."""
    target = Path(target)
    if target.is_dir():
        files = sorted(p for p in target.iterdir()
                       if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputError(f"folder {target} holds no images ({', '.join(IMAGE_SUFFIXES)})")
        return files
    if not target.exists():
        raise InputError(f"image {target} does not exist")
    return [target]


def output_names(files: Sequence[Path]) -> Dict[Path, str]:
    """The output stem of each image: its file stem, or its whole file name where two images
    share a stem (``person.jpg`` and ``person.png`` write ``person.jpg.json`` and
    ``person.png.json``), so that no result overwrites another."""
    from collections import Counter

    stems = Counter(p.stem for p in files)
    return {p: p.name if stems[p.stem] > 1 else p.stem for p in files}


def crops_of(path: Path, boxes: Optional[Dict[str, list]], focal: Optional[float],
             name: Optional[str] = None) -> List[Crop]:
    """Every crop of one image file (one per box, or the whole image); ``name`` the output
    stem (default the file's stem)."""
    img = read_image(path)
    name = name or path.stem
    entry = None if boxes is None else boxes.get(path.name, boxes.get(str(path)))
    if entry is None:
        return [make_crop(img, None, focal, name=name, source=str(path))]
    many = len(entry) > 1
    return [make_crop(img, b, focal, name=f"{name}_box{k}" if many else name,
                      source=str(path)) for k, b in enumerate(entry)]


# ---------------------------------------------------------------------------- running

def run_crops(pipeline, crops: Sequence[Crop]):
    """Regression and fit of crops (one batch). -> PipelineOutput."""
    from nbf.data.pipeline import normalize_image

    images = torch.from_numpy(np.stack([normalize_image(c.image) for c in crops]))
    K = torch.from_numpy(np.stack([c.intrinsics for c in crops])).float()
    dev = pipeline.device
    return pipeline(images.to(dev), K.to(dev))


def _pose_dict(go, bp, betas, transl, joints, lsp, focal: float, crop_size: int) -> dict:
    from nbf.body.rotations import matrix_to_axis_angle
    from nbf.camera import translation_to_weak_perspective

    R = torch.cat([go[None], bp], 0).double()
    cam = translation_to_weak_perspective(transl[None].float(), focal=focal, crop_size=crop_size)
    r = lambda t, n=6: np.round(t.detach().cpu().double().numpy(), n).tolist()  # noqa: E731
    return {"pose_axis_angle": r(matrix_to_axis_angle(R)), "betas": r(betas),
            "transl": r(transl), "cam_weak_perspective": r(cam[0]),
            "joints24": r(joints), "joints_lsp14": r(lsp)}


def result_records(crops: Sequence[Crop], out) -> List[dict]:
    """The JSON record of each crop (module doc; pose in SMPL order, axis-angle)."""
    recs = []
    for i, c in enumerate(crops):
        S = c.image.shape[0]
        f = float(c.intrinsics[0])
        init, fit = out.init, out.fit
        rec = {"image": c.source, "box": list(c.box) if c.box else None, "crop_size": S,
               "crop_intrinsics": [float(v) for v in c.intrinsics],
               "image_to_crop_affine": np.round(c.affine, 8).tolist(),
               "units": "metres, camera frame (x right, y down, z forward)",
               "init": _pose_dict(init.global_orient[i], init.body_pose[i], init.betas[i],
                                  init.transl[i], init.joints[i], init.joints_lsp[i], f, S)}
        if fit is not None:
            rec["fit"] = _pose_dict(fit.global_orient[i], fit.body_pose[i], fit.betas[i],
                                    fit.transl[i], fit.joints[i], fit.joints_lsp[i], f, S)
            rec["fit"].update(loss=float(fit.loss[i]), hypothesis=int(fit.hypothesis[i]),
                              loss_trace=np.round(fit.loss_trace[:, i].cpu().numpy(), 6).tolist())
        recs.append(rec)
    return recs


def fit_paths(target, out_dir, checkpoint=None, boxes_file=None, device="cpu", batch_size=2,
              steps_scale=1.0, focal=None, show_progress=True, log=print,
              schedule="release", options=(), gmm=None, keypoints="none", start=None,
              every=1, max_frames=None) -> Tuple[int, int]:
    """``nbf fit``: fit every image of ``target`` (a file or folder), write ``NAME.json`` and
    ``NAME.png`` per crop into ``out_dir``. An unreadable image (or a bad box) in a folder is
    reported and skipped. Returns (images done, images skipped)."""
    from tqdm import tqdm

    from nbf.inference.panels import fit_panel

    if batch_size < 1:
        raise InputError(f"batch_size must be >= 1, got {batch_size}", arg="batch_size")
    if focal is not None and not focal > 0:
        raise InputError(f"focal must be > 0, got {focal}", arg="focal")
    check_output_folder(out_dir, "out_dir")
    from nbf.inference import people as infer_people

    if boxes_file is None or infer_people.is_video(target):  # people found (nbf.infer_people)
        detector = infer_people.use_detector(keypoints)
        if detector is not None or infer_people.is_video(target):
            pipeline = load_pipeline(checkpoint, device, steps_scale, schedule=schedule,
                                     options=infer_people.keypoint_options(options, detector),
                                     gmm=gmm)
            if detector is None and keypoints == "auto":
                infer_people.hint_missing(log)
            Path(out_dir).mkdir(parents=True, exist_ok=True)
            return infer_people.fit_people_paths(
                pipeline, detector, target, Path(out_dir), focal,
                start or infer_people.DEFAULT_START, every, max_frames, log, show_progress)
    files = list_images(target)
    stems = output_names(files)
    boxes = load_boxes(boxes_file) if boxes_file else None
    if boxes is not None:
        names = {p.name for p in files} | {str(p) for p in files}
        for k in boxes:
            if k not in names:
                log(f"nbf fit: warning: boxes file names {k!r}, which is not among the images")
    single = len(files) == 1 and not Path(target).is_dir()
    # a single image's problems are errors: found before the network loads
    first = crops_of(files[0], boxes, focal, stems[files[0]]) if single else None
    pipeline = load_pipeline(checkpoint, device, steps_scale, schedule=schedule,
                             options=options, gmm=gmm)
    if boxes_file is None and keypoints == "auto":  # after the input checks: one line, once
        infer_people.hint_missing(log)
    out = Path(out_dir)
    pending: List[Crop] = []
    done = skipped = 0
    bar_on = show_progress
    bar = tqdm(files, desc="nbf fit", unit="image", disable=not bar_on)

    def flush():
        if pending:
            out.mkdir(parents=True, exist_ok=True)
            res = run_crops(pipeline, pending)
            for c, rec, png in zip(pending, result_records(pending, res),
                                   fit_panel(pipeline, pending, res)):
                (out / f"{c.name}.json").write_text(json.dumps(rec, indent=1))
                _write_png(out / f"{c.name}.png", png)
            pending.clear()

    for path in bar:
        try:
            crops = first or crops_of(path, boxes, focal, stems[path])
        except InputError as err:
            (bar.write if bar_on else log)(f"nbf fit: skipped: {err}")
            skipped += 1
            continue
        done += 1
        for c in crops:
            pending.append(c)
            if len(pending) >= batch_size:
                flush()
    flush()
    return done, skipped


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")
