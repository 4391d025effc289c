"""Texture sources for backgrounds, occluders and the AdvOcc patch.

Two sources share one small interface (``sample(rng, height, width) -> uint8 [H, W, 3]``, BGR
as OpenCV reads images):

* :class:`ProceduralTextures` — a bank of textures generated from a seed (smooth noise, stripes,
  checks, dots, blobs, grids), so everything works with no files at all.
* :class:`ImageFolderTextures` — random crops of images under a folder, e.g. a Describable
  Textures Dataset tree ``images/<category>/*.jpg``; :func:`dtd_textures` picks the categories
  of the DTD split used by the paper's AdvOcc protocol (20 test / 27 train, below).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import cv2
import numpy as np

from .errors import DataFormatError

#: The 47 categories of the Describable Textures Dataset (Cimpoi et al., CVPR 2014).
DTD_CATEGORIES: Tuple[str, ...] = (
    "banded", "blotchy", "braided", "bubbly", "bumpy", "chequered", "cobwebbed", "cracked",
    "crosshatched", "crystalline", "dotted", "fibrous", "flecked", "freckled", "frilly",
    "gauzy", "grid", "grooved", "honeycombed", "interlaced", "knitted", "lacelike", "lined",
    "marbled", "matted", "meshed", "paisley", "perforated", "pitted", "pleated",
    "polka-dotted", "porous", "potholed", "scaly", "smeared", "spiralled", "sprinkled",
    "stained", "stratified", "striped", "studded", "swirly", "veined", "waffled", "woven",
    "wrinkled", "zigzagged",
)

#: The category split of the 3DNBF release (its ``docker/dtd_splits/{test,train}.txt``):
#: AdvOcc test patches come from these 20 categories only; training textures from the rest.
DTD_TEST_CATEGORIES: Tuple[str, ...] = (
    "banded", "bubbly", "bumpy", "crosshatched", "frilly", "gauzy", "marbled", "matted",
    "paisley", "perforated", "pitted", "polka-dotted", "smeared", "spiralled", "sprinkled",
    "stained", "stratified", "striped", "swirly", "veined",
)
DTD_TRAIN_CATEGORIES: Tuple[str, ...] = tuple(
    c for c in DTD_CATEGORIES if c not in DTD_TEST_CATEGORIES)

_IMAGE_EXT = (".jpg", ".jpeg", ".png", ".bmp")


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Value noise in [0, 1]: a coarse random grid upsampled bicubically. [size, size]."""
    g = rng.random((cells, cells)).astype(np.float32)
    n = cv2.resize(g, (size, size), interpolation=cv2.INTER_CUBIC)
    return np.clip(n, 0.0, 1.0)


def _palette(rng: np.random.Generator, k: int) -> np.ndarray:
    """k random colours (float32, 0..255), saturated enough to read as distinct."""
    hsv = np.stack([rng.uniform(0, 180, k), rng.uniform(40, 255, k), rng.uniform(50, 255, k)], 1)
    hsv = hsv.astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0].astype(np.float32)


def procedural_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """One random texture, uint8 [size, size, 3] BGR."""
    kind = int(rng.integers(0, 6))
    c = _palette(rng, 3)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    if kind == 0:  # multi-octave smooth noise, two colours
        n = 0.6 * _smooth_noise(rng, size, int(rng.integers(3, 8))) + \
            0.4 * _smooth_noise(rng, size, int(rng.integers(12, 40)))
        m = n[..., None]
    elif kind == 1:  # stripes at a random angle and period, slightly wavy
        a = rng.uniform(0, np.pi)
        period = rng.uniform(6, 40)
        u = xx * np.cos(a) + yy * np.sin(a) + 8 * _smooth_noise(rng, size, 4)
        m = (np.sin(2 * np.pi * u / period) > rng.uniform(-0.5, 0.5))[..., None]
    elif kind == 2:  # checks
        p = rng.uniform(8, 48)
        m = (((xx // p) + (yy // p)) % 2 == 0)[..., None]
    elif kind == 3:  # dots on a grid
        p = rng.uniform(10, 40)
        r = rng.uniform(0.15, 0.4) * p
        d = np.hypot((xx % p) - p / 2, (yy % p) - p / 2)
        m = (d < r)[..., None]
    elif kind == 4:  # blobs: thresholded noise
        m = (_smooth_noise(rng, size, int(rng.integers(4, 16))) > 0.5)[..., None]
    else:  # grid lines
        p = rng.uniform(12, 48)
        t = rng.uniform(1.5, 5)
        m = (((xx % p) < t) | ((yy % p) < t))[..., None]
    m = m.astype(np.float32)
    img = c[0] * m + c[1] * (1 - m)
    grain = rng.normal(0, rng.uniform(2, 12), size=(size, size, 1)).astype(np.float32)
    shade = 0.75 + 0.5 * _smooth_noise(rng, size, 3)[..., None]
    return np.clip(img * shade + grain, 0, 255).astype(np.uint8)


def _random_crop(rng: np.random.Generator, img: np.ndarray, height: int,
                 width: int) -> np.ndarray:
    """A random crop of ``img`` at a random scale, resized to [height, width, 3]."""
    h, w = img.shape[:2]
    scale = rng.uniform(0.5, 1.0)
    ch = max(2, int(min(h, w * height / width) * scale))
    cw = max(2, int(ch * width / height))
    cw, ch = min(cw, w), min(ch, h)
    y = int(rng.integers(0, h - ch + 1))
    x = int(rng.integers(0, w - cw + 1))
    crop = img[y:y + ch, x:x + cw]
    if rng.uniform() < 0.5:
        crop = crop[:, ::-1]
    return cv2.resize(np.ascontiguousarray(crop), (width, height), interpolation=cv2.INTER_LINEAR)


@dataclass(frozen=True)
class ProceduralTextureConfig:
    num_textures: int = 48
    size: int = 256
    seed: int = 0


class ProceduralTextures:
    """A seeded bank of procedural textures; :meth:`sample` crops, flips and rescales one."""

    def __init__(self, config: ProceduralTextureConfig = ProceduralTextureConfig()):
        rng = np.random.default_rng(config.seed)
        self.bank: List[np.ndarray] = [procedural_texture(rng, config.size)
                                       for _ in range(config.num_textures)]

    def __len__(self) -> int:
        return len(self.bank)

    def sample(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        img = self.bank[int(rng.integers(0, len(self.bank)))]
        return _random_crop(rng, img, height, width)


class ImageFolderTextures:
    """Random crops of images below ``root`` (any depth), optionally only from some
    sub-folders (``categories``: names of the first-level folders, DTD-style)."""

    def __init__(self, root: str | os.PathLike, categories: Optional[Sequence[str]] = None,
                 cache_size: int = 64):
        root = Path(root)
        if not root.is_dir():
            raise DataFormatError(f"texture folder {root} does not exist")
        if categories is None:
            files = [p for p in root.rglob("*") if p.suffix.lower() in _IMAGE_EXT]
        else:
            missing = [c for c in categories if not (root / c).is_dir()]
            if missing:
                raise DataFormatError(f"texture folder {root} lacks the category folders "
                                      f"{missing[:5]}{'…' if len(missing) > 5 else ''}")
            files = [p for c in categories for p in (root / c).rglob("*")
                     if p.suffix.lower() in _IMAGE_EXT]
        if not files:
            raise DataFormatError(f"no images ({', '.join(_IMAGE_EXT)}) under {root}")
        self.files = sorted(files)
        self._cache: dict = {}
        self._cache_size = cache_size

    def __len__(self) -> int:
        return len(self.files)

    def _read(self, path: Path) -> np.ndarray:
        img = self._cache.get(path)
        if img is None:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise DataFormatError(f"cannot decode texture image {path}")
            if len(self._cache) >= self._cache_size:
                self._cache.pop(next(iter(self._cache)))
            self._cache[path] = img
        return img

    def sample(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        path = self.files[int(rng.integers(0, len(self.files)))]
        return _random_crop(rng, self._read(path), height, width)


def dtd_textures(dtd_root: str | os.PathLike, split: str) -> ImageFolderTextures:
    """DTD textures of one split: ``split`` is "test" (20 categories) or "train" (27).
    ``dtd_root`` is the folder holding ``images/<category>/`` (or the ``images`` folder)."""
    if split not in ("test", "train"):
        raise ValueError(f"split must be 'test' or 'train', got {split!r}")
    root = Path(dtd_root)
    if (root / "images").is_dir():
        root = root / "images"
    cats = DTD_TEST_CATEGORIES if split == "test" else DTD_TRAIN_CATEGORIES
    return ImageFolderTextures(root, cats)
