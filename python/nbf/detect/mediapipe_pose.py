"""People and their 33 BlazePose landmarks through MediaPipe (``mediapipe==0.10.14``).

That release ships BlazePose's person detector and its full landmark model inside the wheel
(``modules/pose_detection/pose_detection.tflite``, ``modules/pose_landmark/
pose_landmark_full.tflite``). Its one-person "solution" API finds a single person per image;
the multi-person ``PoseLandmarker`` task wants a ``.task`` bundle that later releases download.
``pose_bundle`` writes that bundle from the shipped models (adding the input normalisation
the task reads from each model's metadata: the detector takes pixels mapped to [−1, 1], the
landmark model to [0, 1], as the solution's own graphs feed them), so nothing is downloaded.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import warnings
import zipfile
from dataclasses import dataclass, replace
from functools import lru_cache
from typing import List, Optional, Tuple

import numpy as np

from .landmarks import landmark_box

#: (bundle entry, model path inside the mediapipe package, input mean, input std)
_MODELS = (("pose_detector.tflite", "modules/pose_detection/pose_detection.tflite", 127.5, 127.5),
           ("pose_landmarks_detector.tflite", "modules/pose_landmark/pose_landmark_full.tflite",
            0.0, 255.0))
MAX_PEOPLE = 8
UPPER_BODY = 25  # landmarks 0-24: face, arms, hips (a portrait has no legs to be present)
# A person's least score: on the gallery and its test clip, false detections (foliage, glare)
# scored 0.22-0.43 and people 0.53-1.0 (the portraits lowest: half their body is outside).
MIN_SCORE = 0.5
# The detector's score for a second, smaller person in a frame is often 0.3–0.5 (the task's
# default threshold 0.5 drops it); false detections stay rare at 0.3 on the gallery.
MIN_CONFIDENCE = 0.3
MASK_THRESHOLD = 0.5
# two detections whose landmarks agree to this fraction of the box height are one person
DUPLICATE_DISTANCE = 0.15
DUPLICATE_OVERLAP = 0.5
# A fine window's detection counts only if its box is at least this fraction of the window's
# side tall: the windows are there for people who fill them; on the gallery every detection
# below 0.45 of the side was clutter (ceiling cameras, paper, windows, cables: 0.14-0.45) and
# the one person they find fills 0.88.
FINE_MIN_FILL = 0.5
# Each person is confirmed by the detector again on a square crop around the box (this many
# times its longer side, shown at CONFIRM_SIZE pixels): people are found again there, clutter
# that fired once mostly is not.
CONFIRM_MARGIN = 1.4
CONFIRM_SIZE = 512
# Photographs are searched again with the people found so far greyed out (their masks,
# dilated by MASK_DILATE of their box height), up to this many times: a person behind
# another is otherwise merged with them into one detection. What the grey shapes make the
# detector see is dropped by the confirmation, which runs on the original image.
MASK_ROUNDS = 2
MASK_DILATE = 0.03
GREY = 127


@dataclass(frozen=True)
class Person:
    """One detected person. box [x0, y0, x1, y1] image pixels; landmarks2d [33, 3] (u, v in
    image pixels, pixel centres at integers, visibility in [0, 1]); landmarks3d [33, 3] metres, BlazePose's world frame
    (origin between the hips, x right, y down, z away from the camera); score: the mean
    presence of the head's, arms' and hips' landmarks (the first ``UPPER_BODY``; at least
    ``MIN_SCORE``); mask [H, W] float32 in [0, 1] (None unless asked for)."""

    box: Tuple[float, float, float, float]
    landmarks2d: np.ndarray
    landmarks3d: np.ndarray
    score: float
    mask: Optional[np.ndarray] = None


@contextlib.contextmanager
def quiet_native_logs():
    """Silence what MediaPipe's C++ side writes to the process's stderr while it sets up
    (absl and TensorFlow Lite information lines, a GPU-unavailable note) and Python
    warnings; exceptions still propagate."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


@lru_cache(maxsize=1)
def pose_bundle() -> bytes:
    """The ``PoseLandmarker`` task bundle (zip bytes) made from the models in the wheel."""
    import mediapipe as mp
    from mediapipe.tasks.python.metadata.metadata_writers import metadata_writer, writer_utils

    root = os.path.dirname(mp.__file__)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for entry, rel, mean, std in _MODELS:
            with open(os.path.join(root, rel), "rb") as fh:
                model = bytearray(fh.read())
            w = metadata_writer.MetadataWriter.create(model)
            w.add_general_info(entry, "BlazePose (mediapipe wheel)").add_image_input([mean], [std])
            for i in range(len(writer_utils.get_output_tensor_types(model))):
                w.add_feature_output(name=f"output_{i}")
            z.writestr(entry, bytes(w.populate()[0]))
    return buf.getvalue()


class PoseDetector:
    """Every person of a BGR image (``__call__``), left to right. ``masks``: keep each
    person's segmentation mask in the result. ``fine`` (photographs): also search
    ``fine_tiles`` (people a quarter of the frame's height) and, up to ``MASK_ROUNDS`` times,
    the image with the people found so far greyed out (a person behind another); about 10×
    the detection time of the video search (0.9-2.3 s for a 960 px photograph on the CPU).
    Every person is ``confirmed`` on the original image."""

    def __init__(self, max_people: int = MAX_PEOPLE, min_confidence: float = MIN_CONFIDENCE,
                 masks: bool = False, fine: bool = False):
        from mediapipe.tasks.python import BaseOptions, vision

        self.masks, self.fine = masks, fine
        self._calls = 0
        # protobuf's deprecation note on every result mediapipe 0.10.14 parses: not the user's
        warnings.filterwarnings("ignore", message=r"SymbolDatabase\.GetPrototype")
        opts = vision.PoseLandmarkerOptions(
            base_options=BaseOptions(model_asset_buffer=pose_bundle()),
            running_mode=vision.RunningMode.IMAGE, num_poses=max_people,
            min_pose_detection_confidence=min_confidence,
            min_pose_presence_confidence=min_confidence, output_segmentation_masks=True)
        with quiet_native_logs():
            self._task = vision.PoseLandmarker.create_from_options(opts)

    def close(self) -> None:
        self._task.close()

    def __call__(self, image_bgr: np.ndarray) -> List[Person]:
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3 or image_bgr.dtype != np.uint8:
            raise ValueError(f"image must be uint8 [H, W, 3] BGR, got {image_bgr.dtype} "
                             f"{image_bgr.shape}")
        people = self._search(image_bgr, image_bgr)
        for _ in range(MASK_ROUNDS if self.fine else 0):
            more = [p for p in self._search(_grey_out(image_bgr, people), image_bgr)
                    if not any(same_person(p, k) for k in people)]
            if not more:
                break
            people += more
        if not self.masks:
            people = [replace(p, mask=None) for p in people]
        return sorted(people, key=lambda p: p.box[0])

    def _search(self, image_bgr: np.ndarray, original: np.ndarray) -> List[Person]:
        """The people of one image: the whole image, ``tiles``, ``fine_tiles`` (when
        ``fine``), one detection a person, each ``confirmed`` on ``original``."""
        H, W = image_bgr.shape[:2]
        found = self._detect(image_bgr, 0, 0, W, H)
        for x, y, side in tiles(W, H):
            found += [p for p in self._detect(image_bgr[y:y + side, x:x + side], x, y, W, H)
                      if not _cut(p, (x, y, x + side, y + side), W, H)]
        for x, y, side in fine_tiles(W, H) if self.fine else []:
            found += [p for p in self._detect(image_bgr[y:y + side, x:x + side], x, y, W, H)
                      if not _cut(p, (x, y, x + side, y + side), W, H)
                      and p.box[3] - p.box[1] >= FINE_MIN_FILL * side]
        return [p for p in dedupe(found) if self.confirmed(original, p)]

    def confirmed(self, image_bgr: np.ndarray, person: Person) -> bool:
        """Whether the detector finds ``person`` again (``same_person`` by landmarks) on the
        square crop around its box (``CONFIRM_MARGIN``), resized to ``CONFIRM_SIZE``."""
        import cv2

        H, W = image_bgr.shape[:2]
        x0, y0, x1, y1 = person.box
        half = CONFIRM_MARGIN * max(x1 - x0, y1 - y0) / 2
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        X0, Y0 = int(max(cx - half, 0)), int(max(cy - half, 0))
        X1, Y1 = int(min(cx + half, W)), int(min(cy + half, H))
        k = CONFIRM_SIZE / max(X1 - X0, Y1 - Y0)
        sub = cv2.resize(image_bgr[Y0:Y1, X0:X1], (round((X1 - X0) * k), round((Y1 - Y0) * k)),
                         interpolation=cv2.INTER_CUBIC if k > 1 else cv2.INTER_AREA)
        h, w = sub.shape[:2]
        for q in self._detect(np.ascontiguousarray(sub), 0, 0, w, h, masks=False):
            l2 = q.landmarks2d.copy()  # crop pixel centres → image pixel centres
            l2[:, 0] = (l2[:, 0] + 0.5) * (X1 - X0) / w - 0.5 + X0
            l2[:, 1] = (l2[:, 1] + 0.5) * (Y1 - Y0) / h - 0.5 + Y0
            if same_person(replace(person, mask=None), replace(q, landmarks2d=l2, box=person.box)):
                return True
        return False

    def _detect(self, image_bgr: np.ndarray, x: int, y: int, W: int, H: int,
                masks: bool = True) -> List[Person]:
        """The people of one window of the image (its corner at x, y) in image pixels."""
        import mediapipe as mp

        h, w = image_bgr.shape[:2]
        rgb = np.ascontiguousarray(image_bgr[..., ::-1])
        image = mp.Image(image_format=mp.ImageFormat.SRGB, data=rgb)
        if self._calls < 2:  # the native side logs its set-up on the first calls
            with quiet_native_logs():
                res = self._task.detect(image)
        else:
            res = self._task.detect(image)
        self._calls += 1
        masks = res.segmentation_masks or [None] * len(res.pose_landmarks)
        people = []
        for lms, world, m in zip(res.pose_landmarks, res.pose_world_landmarks, masks):
            # normalised [0, 1] edge to edge → pixel centres at integers (nbf.camera)
            l2 = np.array([[p.x * w + x - 0.5, p.y * h + y - 0.5, p.visibility] for p in lms],
                          np.float64)
            l3 = np.array([[p.x, p.y, p.z] for p in world], np.float64)
            score = float(np.mean([p.presence for p in lms[:UPPER_BODY]]))
            if score < MIN_SCORE:
                continue
            mask = None
            if m is not None and masks:
                mask = np.zeros((H, W), np.float32)
                mask[y:y + h, x:x + w] = np.asarray(m.numpy_view(), np.float32).reshape(h, w)
            try:
                box = landmark_box(l2, W, H)
            except ValueError:
                continue
            if mask is not None:
                box = _mask_box(mask, box) or box
            people.append(Person(box, l2, l3, score, mask))
        return people

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def fine_tiles(W: int, H: int, min_side: int = 256) -> List[Tuple[int, int, int]]:
    """Square windows (x, y, side) of half the shorter edge, stepping half a side both ways
    (none when that side would be under ``min_side`` pixels): people a quarter of the
    frame's height, whom the whole image and ``tiles`` show too small."""
    side = min(W, H) // 2
    if side < min_side:
        return []
    return [(x, y, side) for y in _starts(H, side) for x in _starts(W, side)]


def tiles(W: int, H: int) -> List[Tuple[int, int, int]]:
    """Square windows (x, y, side) of a W × H image beside the whole image: side the shorter
    edge, stepping half a side along the longer one (none for a square image). The detector
    sees the whole image at 224 px; in a tall or wide frame a person of a third of its height
    is then too small for it, and whole inside one window at twice the size."""
    side = min(W, H)
    long = max(W, H)
    if long <= side * 1.2:
        return []
    return [(s, 0, side) if W > H else (0, s, side) for s in _starts(long, side)]


def _starts(length: int, side: int) -> List[int]:
    """Window starts along an edge of ``length``: every half ``side``, the last flush with
    the end (replacing a start less than a quarter side before it)."""
    starts = list(range(0, max(length - side, 0), side // 2))
    if starts and length - side - starts[-1] < side // 4:
        starts.pop()
    return starts + [max(length - side, 0)]


def same_person(a: Person, b: Person, tol: float = DUPLICATE_DISTANCE) -> bool:
    """Whether two detections are one person: their segmentation masks overlap by more than
    ``DUPLICATE_OVERLAP`` of the smaller one (a second detection on a part of a body), or
    their landmarks visible in both lie within ``tol`` × the larger box height (median)."""
    if a.mask is not None and b.mask is not None:
        ma, mb = a.mask > MASK_THRESHOLD, b.mask > MASK_THRESHOLD
        small = min(int(ma.sum()), int(mb.sum()))
        if small and (ma & mb).sum() > DUPLICATE_OVERLAP * small:
            return True
    vis = (a.landmarks2d[:, 2] > 0.5) & (b.landmarks2d[:, 2] > 0.5)
    if vis.sum() < 3:
        vis = np.ones(len(vis), bool)
    d = np.linalg.norm(a.landmarks2d[vis, :2] - b.landmarks2d[vis, :2], axis=1)
    h = max(a.box[3] - a.box[1], b.box[3] - b.box[1])
    return float(np.median(d)) < tol * h


def dedupe(people: List[Person]) -> List[Person]:
    """One detection per person: the most confident of each group of ``same_person``."""
    kept: List[Person] = []
    for p in sorted(people, key=lambda p: -p.score):
        if not any(same_person(p, k) for k in kept):
            kept.append(p)
    return kept


def _cut(person: Person, window, W: int, H: int, margin: float = 0.02) -> bool:
    """Whether a window's detection reaches an edge of the window inside the image (the
    person is cut there, and whole in the image or in the next window)."""
    x0, y0, x1, y1 = window
    lo, hi = person.landmarks2d[:, :2].min(0), person.landmarks2d[:, :2].max(0)
    m = margin * max(x1 - x0, y1 - y0)
    return bool((x0 > 0 and lo[0] < x0 + m) or (y0 > 0 and lo[1] < y0 + m)
                or (x1 < W and hi[0] > x1 - m) or (y1 < H and hi[1] > y1 - m))


def _grey_out(image_bgr: np.ndarray, people: List[Person]) -> np.ndarray:
    """The image with each person's mask (dilated by ``MASK_DILATE`` of their box height)
    painted ``GREY``."""
    import cv2

    out = image_bgr.copy()
    for p in people:
        if p.mask is None:
            continue
        k = max(3, int(MASK_DILATE * (p.box[3] - p.box[1]))) | 1
        m = cv2.dilate((p.mask > MASK_THRESHOLD).astype(np.uint8), np.ones((k, k), np.uint8))
        out[m > 0] = GREY
    return out


def _mask_box(mask: np.ndarray, box) -> Optional[Tuple[float, float, float, float]]:
    """The extent of ``mask`` > MASK_THRESHOLD inside ``box`` (None when empty)."""
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    sub = mask[y0:y1, x0:x1] > MASK_THRESHOLD
    ys, xs = np.nonzero(sub)
    if len(xs) < 16:
        return None
    return (float(x0 + xs.min()), float(y0 + ys.min()), float(x0 + xs.max() + 1),
            float(y0 + ys.max() + 1))


