"""``nbf fit`` on real photographs and videos: every person found, each fitted with 2D keypoints.

Without ``--boxes`` and with the optional detector installed (``nbf.detect``), each image is
searched for people; each person's box becomes a crop (``nbf.infer.make_crop``), the
detector's landmarks become the 2D keypoints of the SMPL joints they locate
(``nbf.detect.smpl_keypoints``), and the fitter adds its keypoint term on them
(``FitConfig.keypoint_weight``). The fit starts from the body lifted to the detector's
metric 3D landmarks (``nbf.detect.lift``; default) or from the network's regression
(``START_MODES``; a person without landmarks always starts from the regression).

Outputs per image NAME: ``NAME_personK.json`` and ``NAME_personK.png`` (the four-column
panel of ``nbf.panels``) per person, left to right, and ``NAME.png``: the whole image with
every fitted body drawn over it and its box. A video gives the same per frame in memory, one
``NAME_trajectory.json`` (each track's fits per frame, and its joints smoothed over time)
and ``NAME_overlay.mp4``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

from ..errors import InputError
from .images import Crop, make_crop, result_records

KEYPOINT_SOURCES = ("none", "mediapipe")
START_MODES = ("regression", "lift")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
FEATURE_STRIDE = 4  # the feature map's stride (nbf.model.unet.OUTPUT_STRIDE)
SMOOTH_WINDOW = 5  # frames of the centred moving average of a video's trajectory
DEFAULT_START = "lift"
# The fit sees the features outside each detected person's mask as background
# (mask_features): on the gallery's 14 people it ends nearer held-out keypoints for 12 of 14,
# by 0.10 points of the box height (95 % [-0.22, +0.02]; [-0.20, -0.04] with the network
# before; experiments/real/).
PERSON_MASKS = True
TRACK_REACH = 0.6  # or when its centre moved less than this × its height (track_affinity)
TRACK_IOU = 0.3  # a person continues a track of the previous frame when their boxes overlap so


@dataclass(frozen=True)
class PersonCrop:
    """A detected person's crop: ``crop`` (``nbf.infer.Crop``); ``person`` the detection
    (``nbf.detect.mediapipe_pose.Person``, None for a user's box without one);
    ``keypoints`` [24, 3] (u, v, confidence) of the SMPL joints in image pixels (None:
    no keypoints)."""

    crop: Crop
    person: object
    keypoints: Optional[np.ndarray]


# ---------------------------------------------------------------------------- geometry

def image_to_crop(points: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Image pixels [..., 2] → crop pixels through the crop's 2 × 3 affine."""
    return points @ affine[:, :2].T + affine[:, 2]


def crop_to_image(points: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Crop pixels [..., 2] → image pixels (the inverse of ``image_to_crop``)."""
    return (points - affine[:, 2]) @ np.linalg.inv(affine[:, :2]).T


def feature_keypoints(keypoints: np.ndarray, affine: np.ndarray,
                      stride: int = FEATURE_STRIDE) -> np.ndarray:
    """Keypoints [24, 3] in image pixels → the fitter's frame, feature-map pixels
    ((u + ½)/stride − ½ of crop pixel u, as ``nbf.camera.feature_map_intrinsics``)."""
    out = keypoints.astype(np.float64).copy()
    out[:, :2] = (image_to_crop(out[:, :2], affine) + 0.5) / stride - 0.5
    return out


def project_to_image(joints: torch.Tensor, crop: Crop) -> np.ndarray:
    """Camera-frame joints [J, 3] of a crop's fit → image pixels [J, 2]."""
    from ..fit.priors import project

    K = torch.as_tensor(crop.intrinsics, dtype=torch.float64)[None]
    uv = project(joints.detach().cpu().double()[None], K)[0].numpy()
    return crop_to_image(uv, crop.affine)


# ---------------------------------------------------------------------------- detection

def detect_people(detector, image: np.ndarray, focal, name: str, source: str,
                  keypoints: bool) -> List[PersonCrop]:
    """One ``PersonCrop`` per detected person, left to right (``NAME_personK``)."""
    from ..detect import smpl_keypoints

    if detector is None:  # no detector: the whole image, as without people found
        return [PersonCrop(make_crop(image, None, focal, name=name, source=source), None, None)]
    people = detector(image)
    out = []
    for k, p in enumerate(people):
        crop = make_crop(image, p.box, focal, name=f"{name}_person{k}", source=source)
        kp = smpl_keypoints(p.landmarks2d) if keypoints else None
        out.append(PersonCrop(crop, p, kp))
    return out


def track_affinity(prev, box) -> float:
    """How well ``box`` continues a track whose last box was ``prev``: their IoU when it is
    at least ``TRACK_IOU``; else, when the centres lie within ``TRACK_REACH`` × the taller
    box's height and the heights agree within a factor 1.5 (a fast walker seen every few
    frames), a small positive score falling with the distance; 0: no match."""
    iou = box_iou(prev, box)
    if iou >= TRACK_IOU:
        return iou
    h0, h1 = prev[3] - prev[1], box[3] - box[1]
    h = max(h0, h1)
    d = math.hypot((prev[0] + prev[2] - box[0] - box[2]) / 2,
                   (prev[1] + prev[3] - box[1] - box[3]) / 2)
    if d < TRACK_REACH * h and max(h0, h1) < 1.5 * min(h0, h1):
        return TRACK_IOU * (1.0 - d / (TRACK_REACH * h)) * 0.5
    return 0.0


def box_iou(a, b) -> float:
    """Intersection over union of two boxes [x0, y0, x1, y1]."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


# ---------------------------------------------------------------------------- fitting

@dataclass(frozen=True)
class PeopleOutput:
    """``out`` the ``PipelineOutput`` (init: the regression; fit: the fit); ``lifted`` the
    start lifted to the 3D landmarks (dict of go, bp, transl tensors [B, ...], None when not
    computed); ``start`` [B] where each fit started ("regression" / "lift" / "previous")."""

    out: object
    lifted: Optional[dict]
    start: List[str]


def lifted_start(pipeline, people: Sequence[PersonCrop], betas: torch.Tensor,
                 fallback) -> dict:
    """The start lifted to each person's 3D landmarks (``nbf.detect.lift``), placed in the
    crop's camera by its 2D keypoints; a person without landmarks keeps ``fallback``'s
    (the regression's) pose and translation."""
    from ..detect import smpl_points3d
    from ..detect.lift import lift_pose, solve_translation

    dev = pipeline.device
    have = [i for i, p in enumerate(people) if p.person is not None and p.keypoints is not None]
    go = fallback.global_orient.clone()
    bp = fallback.body_pose.clone()
    tr = fallback.transl.clone()
    if have:
        pts, w = [], []
        for i in have:
            idx, p3 = smpl_points3d(people[i].person.landmarks3d)
            pts.append(p3)
            w.append(people[i].keypoints[idx, 2])
        pts = torch.as_tensor(np.stack(pts), dtype=torch.float32, device=dev)
        w = torch.as_tensor(np.stack(w), dtype=torch.float32, device=dev)
        sel = torch.as_tensor(have, device=dev)
        lift = lift_pose(pipeline.body_model, pts, w, betas[sel])
        joints = pipeline.body_model(betas=betas[sel], global_orient=lift.global_orient,
                                     body_pose=lift.body_pose).joints
        kp = np.stack([crop_keypoints(people[i]) for i in have])
        K = torch.as_tensor(np.stack([people[i].crop.intrinsics for i in have]),
                            dtype=torch.float64)
        t = solve_translation(joints.cpu(), torch.as_tensor(kp), K).to(dev, tr.dtype)
        go[sel], bp[sel], tr[sel] = lift.global_orient, lift.body_pose, t
    return dict(global_orient=go, body_pose=bp, transl=tr)


def crop_keypoints(p: PersonCrop) -> np.ndarray:
    """A person's keypoints [24, 3] in crop pixels."""
    kp = p.keypoints.astype(np.float64).copy()
    kp[:, :2] = image_to_crop(kp[:, :2], p.crop.affine)
    return kp


def mask_features(features: torch.Tensor, background: torch.Tensor,
                  people: Sequence[PersonCrop]) -> torch.Tensor:
    """Features [B, D, h, w] with the feature-map pixels outside each person's segmentation
    mask (warped into the crop, dilated one feature pixel) set to the background feature
    [D]: the mask as evidence that those pixels are background. People without a mask are
    left as they are."""
    import cv2

    out = features.clone()
    B, D, h, w = features.shape
    for i, p in enumerate(people):
        mask = getattr(p.person, "mask", None)
        if mask is None:
            continue
        S = p.crop.image.shape[0]
        m = cv2.warpAffine(mask.astype(np.float32), p.crop.affine, (S, S), flags=cv2.INTER_LINEAR)
        m = cv2.resize(m, (w, h), interpolation=cv2.INTER_AREA) > 0.5
        m = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        outside = torch.from_numpy(~m).to(features.device)
        out[i][:, outside] = background.to(out)[:, None]
    return out


def fit_people(pipeline, people: Sequence[PersonCrop], start: str = "regression",
               previous: Optional[Sequence[Optional[dict]]] = None,
               person_masks: bool = PERSON_MASKS) -> PeopleOutput:
    """Regression and fit of a batch of people, with their keypoints where they have them.

    start: ``START_MODES``; previous: per person a start carried over from the previous
    video frame (dict of go [3, 3], bp [23, 3, 3]; the translation is re-solved on this
    frame's keypoints) or None; person_masks: the fit sees the features outside each
    detection's mask as background (``mask_features``)."""
    from ..camera import feature_map_intrinsics
    from ..data.pipeline import normalize_image
    from ..fit.pipeline import PipelineOutput

    if start not in START_MODES:
        raise InputError(f"start must be one of {START_MODES}, got {start!r}", arg="start")
    crops = [p.crop for p in people]
    dev = pipeline.device
    images = torch.from_numpy(np.stack([normalize_image(c.image) for c in crops])).to(dev)
    Kc = torch.from_numpy(np.stack([c.intrinsics for c in crops])).float().to(dev)
    reg, feats = pipeline.regress(images, Kc)
    Kf = feature_map_intrinsics(Kc, stride=FEATURE_STRIDE)
    kp = None
    if any(p.keypoints is not None for p in people):
        kp = torch.zeros(len(people), 24, 3)
        for i, p in enumerate(people):
            if p.keypoints is not None:
                kp[i] = torch.from_numpy(feature_keypoints(p.keypoints, p.crop.affine))
        kp = kp.to(dev)
    lifted = None
    begin = dict(global_orient=reg.global_orient, body_pose=reg.body_pose, transl=reg.transl)
    names = ["regression"] * len(people)
    carried = previous is not None and all(p is not None for p in previous)
    if start == "lift" and kp is not None and not carried:
        lifted = lifted_start(pipeline, people, reg.betas, reg)
        begin = lifted
        names = ["lift" if p.person is not None and p.keypoints is not None else "regression"
                 for p in people]
    if previous is not None and any(p is not None for p in previous):
        begin = _with_previous(pipeline, begin, previous, people, reg)
        names = [("previous" if previous[i] is not None else nm) for i, nm in enumerate(names)]
    obs = feats
    if person_masks:
        obs = mask_features(feats, pipeline.bank.background_feature(), people)
    res = pipeline.fitter.fit(obs, Kf, begin["global_orient"], begin["body_pose"], reg.betas,
                              begin["transl"], keypoints=kp)
    return PeopleOutput(PipelineOutput(init=reg, fit=res, features=feats), lifted, names)


def _with_previous(pipeline, start: dict, previous, people, reg) -> dict:
    """``start`` with each person's pose replaced by the previous frame's fit where there
    is one, the translation re-solved on this frame's keypoints (or the regression's)."""
    from ..detect.lift import solve_translation

    go, bp, tr = start["global_orient"].clone(), start["body_pose"].clone(), start["transl"].clone()
    for i, prev in enumerate(previous):
        if prev is None:
            continue
        go[i], bp[i] = prev["go"].to(go), prev["bp"].to(bp)
        if people[i].keypoints is not None:
            J = pipeline.body_model(betas=reg.betas[i:i + 1], global_orient=go[i:i + 1],
                                    body_pose=bp[i:i + 1]).joints
            K = torch.as_tensor(people[i].crop.intrinsics, dtype=torch.float64)[None]
            kp = torch.as_tensor(crop_keypoints(people[i]))[None]
            tr[i] = solve_translation(J.cpu(), kp, K)[0].to(tr)
    return dict(global_orient=go, body_pose=bp, transl=tr)


# ---------------------------------------------------------------------------- checks

def person_checks(p: PersonCrop, joints: torch.Tensor, body_pose: torch.Tensor) -> dict:
    """The fit against the detector: ``keypoint_error`` the median distance (image pixels)
    of the fitted joints' projections to the confident keypoints (visibility ≥ 0.5),
    ``keypoint_error_box`` that over the box height, ``angle_excess_deg`` the largest excess
    of a joint angle beyond ``nbf.body.constants.ANGLE_LIMITS_DEG`` on the Euler triple the
    fitter's prior charges (0: inside)."""
    from ..fit import priors as P

    lim = P.angle_limits_radians(torch.float64)
    excess = P.angle_limit_excess(body_pose.detach().cpu().double(), lim).max()
    out = {"angle_excess_deg": round(float(torch.rad2deg(excess)), 3)}
    if p.keypoints is not None:
        uv = project_to_image(joints, p.crop)
        conf = p.keypoints[:, 2] >= 0.5
        if conf.any():
            d = np.linalg.norm(uv[conf] - p.keypoints[conf, :2], axis=1)
            x0, y0, x1, y1 = p.crop.box
            out["keypoint_error"] = round(float(np.median(d)), 3)
            out["keypoint_error_box"] = round(float(np.median(d)) / (y1 - y0), 5)
            out["keypoints_used"] = int(conf.sum())
    return out


def people_records(people: Sequence[PersonCrop], res: PeopleOutput) -> List[dict]:
    """``nbf.infer.result_records`` plus each person's detection, keypoints, start and
    checks."""
    recs = result_records([p.crop for p in people], res.out)
    fit = res.out.fit
    for i, (p, rec) in enumerate(zip(people, recs)):
        r = lambda a, n=3: np.round(np.asarray(a, np.float64), n).tolist()  # noqa: E731
        if p.keypoints is not None:
            rec["keypoints2d"] = r(p.keypoints)
            rec["keypoints2d_joints"] = "SMPL 24 (u, v in image pixels, confidence)"
        if p.person is not None:
            rec["detection"] = {"score": round(p.person.score, 4),
                                "landmarks2d": r(p.person.landmarks2d),
                                "landmarks3d": r(p.person.landmarks3d, 4)}
        if res.lifted is not None:
            from .images import _pose_dict

            L = res.lifted
            f, S = float(p.crop.intrinsics[0]), p.crop.image.shape[0]
            go, bp, tr = L["global_orient"][i], L["body_pose"][i], L["transl"][i]
            be = res.out.init.betas[i]
            joints, lsp = _posed(go, bp, be, tr)
            rec["init_lift"] = _pose_dict(go, bp, be, tr, joints, lsp, f, S)
        if fit is not None:
            rec["fit"]["start"] = res.start[i]
            rec["checks"] = person_checks(p, fit.joints[i], fit.body_pose[i])
    return recs


_BODY = {}


def _posed(go, bp, betas, transl):
    """Joints [24, 3] and LSP-14 [14, 3] of a pose through the template body model."""
    from ..body import load_template

    body = _BODY.setdefault("template", load_template())
    with torch.no_grad():
        out = body(betas=betas[None].cpu().float(), global_orient=go[None].cpu().float(),
                   body_pose=bp[None].cpu().float(), transl=transl[None].cpu().float())
    return out.joints[0], out.joints_lsp[0]


# ---------------------------------------------------------------------------- pictures

def whole_image_overlay(nbv, image: np.ndarray, people: Sequence[PersonCrop], fit,
                        checks: Optional[Sequence[dict]] = None) -> np.ndarray:
    """``image`` with every fitted body drawn over it (farthest first) and its box, each
    labelled with its index."""
    import cv2

    from ..nbv.export import limb_colors
    from .panels import OVERLAY_ALPHA

    H, W = image.shape[:2]
    out = image.astype(np.float32)
    order = sorted(range(len(people)), key=lambda i: -float(fit.transl[i, 2]))
    dev = nbv.rest_means.device
    for i in order:
        c = people[i].crop
        S = c.image.shape[0]
        with torch.no_grad():
            posed = nbv(betas=fit.betas[i:i + 1], global_orient=fit.global_orient[i:i + 1],
                        body_pose=fit.body_pose[i:i + 1], transl=fit.transl[i:i + 1])
            K = torch.as_tensor(c.intrinsics, dtype=torch.float32, device=dev)[None]
            r = nbv.render(posed, limb_colors(nbv.kernel_limb), K, (S, S))
        alpha = r.weights.sum(-1).clamp(0, 1)[0].cpu().numpy() * OVERLAY_ALPHA
        bgr = r.features[0].clamp(0, 1).cpu().numpy()[..., ::-1] * 255.0
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        a = cv2.warpAffine(alpha.astype(np.float32), c.affine, (W, H), flags=flags)[..., None]
        col = cv2.warpAffine(np.ascontiguousarray(bgr, np.float32), c.affine, (W, H), flags=flags)
        out = out * (1 - a) + col * a
    out = out.round().clip(0, 255).astype(np.uint8)
    t = max(2, int(round(max(H, W) / 400)))
    for i, p in enumerate(people):
        x0, y0, x1, y1 = (int(round(v)) for v in p.crop.box)
        cv2.rectangle(out, (x0, y0), (x1, y1), (0, 255, 0), t)
        text = f"{i}"
        if checks and "keypoint_error_box" in checks[i]:
            text += f"  kp {100 * checks[i]['keypoint_error_box']:.1f}%"
        cv2.putText(out, text, (x0 + 3, max(y0 + 12 * t, 0)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45 * t, (0, 255, 0), t, cv2.LINE_AA)
    return out


def write_image(path: Path, image: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), image):
        raise OSError(f"could not write {path}")


# ---------------------------------------------------------------------------- images

def fit_image_people(pipeline, detector, path: Path, out: Path, focal, keypoints: bool,
                     start: str, batch_size: int = 4, stem: Optional[str] = None) -> int:
    """Detect, fit and write one image's people (module doc). Returns the people fitted
    (0: nobody found; only ``NAME.png`` is written then)."""
    from .images import read_image
    from .panels import fit_panel

    image = read_image(path)
    stem = stem or path.stem
    people = detect_people(detector, image, focal, stem, str(path), keypoints)
    fits, recs = [], []
    for k in range(0, len(people), batch_size):
        part = people[k:k + batch_size]
        res = fit_people(pipeline, part, start)
        for p, rec, png in zip(part, people_records(part, res),
                               fit_panel(pipeline, [q.crop for q in part], res.out)):
            (out / f"{p.crop.name}.json").write_text(json.dumps(rec, indent=1))
            write_image(out / f"{p.crop.name}.png", png)
            recs.append(rec)
        fits.append(res.out.fit)
    if people:
        fit = _cat_fits(fits)
        write_image(out / f"{stem}.png", whole_image_overlay(
            pipeline.nbv, image, people, fit, [r.get("checks", {}) for r in recs]))
    else:
        write_image(out / f"{stem}.png", image)
    return len(people)


def _cat_fits(fits):
    if len(fits) == 1:
        return fits[0]
    f0 = fits[0]
    fields = {}
    for f in ("global_orient", "body_pose", "betas", "transl", "joints", "joints_lsp",
              "kernel_means", "occlusion", "loss", "hypothesis"):
        v = [getattr(x, f) for x in fits]
        fields[f] = None if v[0] is None else torch.cat(v, 0)
    fields["loss_trace"] = torch.cat([x.loss_trace for x in fits], 1)
    return replace(f0, **fields)


# ---------------------------------------------------------------------------- videos

def is_video(path) -> bool:
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def smooth(series: np.ndarray, window: int = SMOOTH_WINDOW) -> np.ndarray:
    """Centred moving average over the first axis (edges: the window shrinks)."""
    n = series.shape[0]
    h = window // 2
    out = np.empty_like(series, dtype=np.float64)
    for t in range(n):
        out[t] = series[max(0, t - h):min(n, t + h + 1)].mean(0)
    return out


def fit_video(pipeline, detector, path: Path, out: Path, focal, keypoints: bool, start: str,
              every: int = 1, max_frames: Optional[int] = None, log=print,
              show_progress: bool = True, carry: bool = True) -> int:
    """Fit a video's people frame by frame (module doc); with ``carry`` each track's fit
    starts from its previous frame's (else every frame starts afresh). Returns the frames
    fitted."""
    import cv2
    from tqdm import tqdm

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(f"video {path} cannot be read (not a video, or corrupt)")
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    want = range(0, total, every) if total else None
    if max_frames is not None and want is not None:
        want = want[:max_frames]
    writer = None
    tracks: Dict[int, dict] = {}
    last: List[Tuple[int, tuple, dict]] = []  # (track id, box, pose) of the previous frame
    next_id = 0
    done = 0
    bar = tqdm(total=len(want) if want is not None else None, desc="nbf fit", unit="frame",
               disable=not show_progress)
    index = -1
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        index += 1
        if index % every:
            continue
        if max_frames is not None and done >= max_frames:
            break
        people = detect_people(detector, frame, focal, f"{path.stem}_f{index:05d}",
                               str(path), keypoints)
        ids, previous = [], []
        free = list(last)
        for p in people:
            best = max(free, key=lambda t: track_affinity(t[1], p.crop.box), default=None)
            if best is not None and track_affinity(best[1], p.crop.box) > 0:
                free.remove(best)
                ids.append(best[0])
                previous.append(best[2])
            else:
                ids.append(next_id)
                next_id += 1
                previous.append(None)
        overlay = frame
        if people:
            res = fit_people(pipeline, people, start, previous=previous if carry else None)
            fit = res.out.fit
            recs = people_records(people, res)
            overlay = whole_image_overlay(pipeline.nbv, frame, people, fit,
                                          [r.get("checks", {}) for r in recs])
            last = []
            for i, (p, tid, rec) in enumerate(zip(people, ids, recs)):
                pose = dict(go=fit.global_orient[i].detach(), bp=fit.body_pose[i].detach())
                last.append((tid, p.crop.box, pose))
                tr = tracks.setdefault(tid, {"frames": [], "fits": [], "joints2d": [],
                                             "joints3d_rooted": []})
                j = fit.joints[i].detach().cpu().double()
                tr["frames"].append(index)
                tr["fits"].append({k: rec[k] for k in ("box", "fit", "checks") if k in rec})
                tr["joints2d"].append(project_to_image(fit.joints[i], p.crop))
                tr["joints3d_rooted"].append((j - j[0]).numpy())
        else:
            last = []
        if writer is None:
            H, W = frame.shape[:2]
            writer = cv2.VideoWriter(str(out / f"{path.stem}_overlay.mp4"),
                                     cv2.VideoWriter_fourcc(*"mp4v"), fps / every, (W, H))
        writer.write(overlay)
        done += 1
        bar.update(1)
    bar.close()
    cap.release()
    if writer is not None:
        writer.release()
    if done == 0:
        raise InputError(f"video {path} has no frames nbf can read")
    traj = {"video": str(path), "fps": fps, "every": every, "frames_fitted": done,
            "smoothing": f"centred moving average over {SMOOTH_WINDOW} fitted frames",
            "units": "joints2d: image pixels; joints3d_rooted: metres, camera axes, minus "
                     "the pelvis", "tracks": {}}
    for tid, tr in tracks.items():
        j2, j3 = np.stack(tr["joints2d"]), np.stack(tr["joints3d_rooted"])
        traj["tracks"][str(tid)] = {
            "frames": tr["frames"], "fits": tr["fits"],
            "joints2d": np.round(j2, 2).tolist(),
            "joints2d_smoothed": np.round(smooth(j2), 2).tolist(),
            "joints3d_rooted": np.round(j3, 5).tolist(),
            "joints3d_rooted_smoothed": np.round(smooth(j3), 5).tolist()}
    (out / f"{path.stem}_trajectory.json").write_text(json.dumps(traj))
    return done


# ---------------------------------------------------------------------------- the command

def use_detector(keypoints: str):
    """The detector ``--keypoints`` asks for: "auto" (mediapipe when installed, else none;
    ``hint_missing`` says how to get it), "mediapipe" (InputError naming the extra when
    missing) or "none". Returns a detector or None."""
    from .. import detect

    if keypoints not in KEYPOINT_SOURCES + ("auto",):
        raise InputError(f"keypoints must be one of {KEYPOINT_SOURCES}, got {keypoints!r}",
                         arg="keypoints")
    if keypoints == "none":
        return None
    if not detect.available():
        if keypoints == "mediapipe":
            raise InputError("keypoints mediapipe: " + detect.HINT.split(": ", 1)[1],
                             arg="keypoints")
        return None
    return detect.load_detector(masks=PERSON_MASKS)


def hint_missing(log=print) -> None:
    """Say once per process how to get people found, when the detector is not installed."""
    from .. import detect

    if not detect.available():
        detect.hint_once(log)


def keypoint_options(options, detector) -> list:
    """``--fit-option`` pairs with the keypoint weight of real photographs
    (``nbf.detect.KEYPOINT_WEIGHT``) added when keypoints are used and the user set none."""
    from ..detect import KEYPOINT_WEIGHT

    options = list(options)
    if detector is not None and not any(k == "keypoint_weight" for k, _ in options):
        options.append(("keypoint_weight", KEYPOINT_WEIGHT))
    return options


def fit_people_paths(pipeline, detector, target, out: Path, focal, start: str,
                     every: int = 1, max_frames: Optional[int] = None, log=print,
                     show_progress: bool = True) -> Tuple[int, int]:
    """``nbf fit`` with people detected: every image of ``target`` (a file or folder) or a
    video. Returns (images or frames done, skipped)."""
    from tqdm import tqdm

    from .images import list_images, output_names

    target = Path(target)
    if detector is not None:  # the finer windows for photographs, not for every video frame
        detector.fine = not is_video(target)
    if is_video(target):
        if not target.is_file():
            raise InputError(f"video {target} does not exist")
        if every < 1:
            raise InputError(f"every must be >= 1, got {every}", arg="every")
        return fit_video(pipeline, detector, target, out, focal, detector is not None, start,
                         every, max_frames, log, show_progress), 0
    files = list_images(target)
    stems = output_names(files)
    single = len(files) == 1 and not target.is_dir()
    done = skipped = 0
    bar = tqdm(files, desc="nbf fit", unit="image", disable=single or not show_progress)
    for path in bar:
        try:
            n = fit_image_people(pipeline, detector, path, out, focal, detector is not None,
                                 start, stem=stems[path])
        except InputError as err:
            if single:
                raise
            (bar.write if show_progress else log)(f"nbf fit: skipped: {err}")
            skipped += 1
            continue
        if n == 0:
            (bar.write if show_progress and not single else log)(
                f"nbf fit: {path.name}: nobody found")
        done += 1
    return done, skipped
