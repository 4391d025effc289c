"""Texture sources for backgrounds, occluders and the AdvOcc patch.

Two sources share one small interface (``sample(rng, height, width) -> uint8 [H, W, 3]``, BGR
as OpenCV reads images):

* :class:`ProceduralTextures` — a bank of textures generated from a seed, from named families
  (noise, stripes, checks, … hexagons, marble), so everything works with no files at all. The
  families are split 8 train / 8 test (:data:`PROCEDURAL_TRAIN_FAMILIES`,
  :data:`PROCEDURAL_TEST_FAMILIES`) as DTD's categories are.
* :class:`ImageFolderTextures` — random crops of images under a folder, e.g. a Describable
  Textures Dataset tree ``images/<category>/*.jpg``; :func:`dtd_textures` picks the categories
  of the DTD split used by the paper's AdvOcc protocol (20 test / 27 train, below).
"""

from __future__ import annotations

import os
import zlib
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


def _stripes(u: np.ndarray, period: float, duty: float = 0.0) -> np.ndarray:
    return (np.sin(2 * np.pi * u / period) > duty).astype(np.float32)


def _rotated(rng: np.random.Generator, xx: np.ndarray, yy: np.ndarray):
    """Pixel coordinates in a frame turned by a random angle: (u, v)."""
    a = rng.uniform(0, np.pi)
    return xx * np.cos(a) + yy * np.sin(a), -xx * np.sin(a) + yy * np.cos(a)


# Each family maps (rng, size, xx, yy) to a pattern mask [size, size] in [0, 1] that blends two
# palette colours. Families are different generators, not parameter ranges of one, so that a
# network trained on one split has never seen the other's structure.

def _f_noise(rng, size, xx, yy):  # multi-octave smooth noise
    return 0.6 * _smooth_noise(rng, size, int(rng.integers(3, 8))) + \
        0.4 * _smooth_noise(rng, size, int(rng.integers(12, 40)))


def _f_stripes(rng, size, xx, yy):  # straight stripes, slightly wavy
    u, _ = _rotated(rng, xx, yy)
    return _stripes(u + 8 * _smooth_noise(rng, size, 4), rng.uniform(6, 40), rng.uniform(-.5, .5))


def _f_checks(rng, size, xx, yy):
    p = rng.uniform(8, 48)
    return (((xx // p) + (yy // p)) % 2 == 0).astype(np.float32)


def _f_blobs(rng, size, xx, yy):  # thresholded noise
    return (_smooth_noise(rng, size, int(rng.integers(4, 16))) > 0.5).astype(np.float32)


def _f_grid(rng, size, xx, yy):  # thin grid lines
    p, t = rng.uniform(12, 48), rng.uniform(1.5, 5)
    return (((xx % p) < t) | ((yy % p) < t)).astype(np.float32)


def _cell_edges(xx: np.ndarray, yy: np.ndarray, points: np.ndarray, width: float) -> np.ndarray:
    """1 inside the Voronoi cells of ``points`` [n, 2], 0 within ``width`` px of a cell border
    (the gap between the nearest and second-nearest point distances)."""
    from scipy.spatial import cKDTree
    d, _ = cKDTree(points).query(np.stack([xx.ravel(), yy.ravel()], 1), k=2)
    return ((d[:, 1] - d[:, 0]) > width).reshape(xx.shape).astype(np.float32)


def _f_voronoi(rng, size, xx, yy):  # irregular cells with dark cracks between them
    pts = rng.uniform(0, size, (int(rng.integers(12, 48)), 2))
    return _cell_edges(xx, yy, pts, rng.uniform(1.5, 4))


def _f_triangles(rng, size, xx, yy):  # equilateral triangles, up / down ones coloured apart
    p = rng.uniform(12, 48)
    u, v = _rotated(rng, xx, yy)
    a, b = u / p - v / (p * np.sqrt(3)), 2 * v / (p * np.sqrt(3))
    return ((a % 1) + (b % 1) > 1).astype(np.float32)


def _f_speckle(rng, size, xx, yy):  # sparse random flecks
    n = rng.random((size, size)).astype(np.float32) < rng.uniform(0.005, 0.02)
    r = int(rng.integers(2, 5))
    return cv2.dilate(n.astype(np.uint8), np.ones((r, r), np.uint8)).astype(np.float32)


def _f_dots(rng, size, xx, yy):  # polka dots on a grid
    p = rng.uniform(10, 40)
    u, v = _rotated(rng, xx, yy)
    return (np.hypot((u % p) - p / 2, (v % p) - p / 2) < rng.uniform(0.15, 0.4) * p).astype(
        np.float32)


def _f_waves(rng, size, xx, yy):  # sinusoidal bands
    u, v = _rotated(rng, xx, yy)
    amp, lam = rng.uniform(3, 15), rng.uniform(20, 80)
    return _stripes(u + amp * np.sin(2 * np.pi * v / lam), rng.uniform(8, 30))


def _f_hexagons(rng, size, xx, yy):  # a hexagonal tiling (scales, honeycomb), edges dark
    p = rng.uniform(10, 32)
    i, j = np.mgrid[-2:size / p + 3, -2:size / (p * np.sqrt(3) / 2) + 3]
    lattice = np.stack([(i + 0.5 * (j % 2)) * p, j * p * np.sqrt(3) / 2], -1).reshape(-1, 2)
    a = rng.uniform(0, np.pi / 3)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return _cell_edges(xx, yy, lattice @ rot.T, rng.uniform(1.0, 3.0))


def _f_plaid(rng, size, xx, yy):  # crossing bands of two widths, overlaps darker
    p = rng.uniform(20, 60)
    w = rng.uniform(0.15, 0.4)
    return 0.5 * (((xx % p) < w * p).astype(np.float32) + ((yy % p) < w * p))


def _f_zigzag(rng, size, xx, yy):  # chevrons
    u, v = _rotated(rng, xx, yy)
    lam = rng.uniform(10, 40)
    tri = np.abs((u / lam) % 2 - 1) * lam * rng.uniform(0.5, 1.5)
    return _stripes(v + tri, rng.uniform(8, 30))


def _f_marble(rng, size, xx, yy):  # turbulent veins
    u, _ = _rotated(rng, xx, yy)
    turb = _smooth_noise(rng, size, 6) + 0.5 * _smooth_noise(rng, size, 16)
    return 0.5 + 0.5 * np.sin(2 * np.pi * (u / rng.uniform(30, 90) + rng.uniform(2, 5) * turb))


def _f_rings(rng, size, xx, yy):  # concentric rings about a random centre
    cx, cy = rng.uniform(-0.5, 1.5, 2) * size
    return _stripes(np.hypot(xx - cx, yy - cy), rng.uniform(8, 30))


def _f_crosshatch(rng, size, xx, yy):  # two sets of thin diagonal lines
    p, t = rng.uniform(6, 20), rng.uniform(1, 2.5)
    u, v = _rotated(rng, xx, yy)
    return (((u % p) < t) | (((u + v) / np.sqrt(2) % p) < t)).astype(np.float32)


_FAMILY_FN = {
    "noise": _f_noise, "stripes": _f_stripes, "checks": _f_checks, "blobs": _f_blobs,
    "grid": _f_grid, "voronoi": _f_voronoi, "triangles": _f_triangles, "speckle": _f_speckle,
    "dots": _f_dots, "waves": _f_waves, "hexagons": _f_hexagons, "plaid": _f_plaid,
    "zigzag": _f_zigzag, "marble": _f_marble, "rings": _f_rings, "crosshatch": _f_crosshatch,
}

#: Families of the procedural bank, split like DTD: the test population draws backgrounds,
#: occluder and patch textures only from the test families, every other population only from
#: the train families. Fixed constants: changing them changes what "unseen" means.
PROCEDURAL_TRAIN_FAMILIES: Tuple[str, ...] = (
    "noise", "stripes", "checks", "blobs", "grid", "voronoi", "triangles", "speckle")
PROCEDURAL_TEST_FAMILIES: Tuple[str, ...] = (
    "dots", "waves", "hexagons", "plaid", "zigzag", "marble", "rings", "crosshatch")
PROCEDURAL_FAMILIES: Tuple[str, ...] = PROCEDURAL_TRAIN_FAMILIES + PROCEDURAL_TEST_FAMILIES


def split_of_population(population: str) -> str:
    """The texture split a population draws from: "test" for the test population, else
    "train" (the train population and the template)."""
    return "test" if population == "test" else "train"


def procedural_texture(rng: np.random.Generator, size: int = 256,
                       family: Optional[str] = None) -> np.ndarray:
    """One random texture of ``family`` (default: a random one of all), uint8 [size, size, 3]
    BGR: a two-colour pattern mask with shading and grain."""
    if family is None:
        family = PROCEDURAL_FAMILIES[int(rng.integers(len(PROCEDURAL_FAMILIES)))]
    if family not in _FAMILY_FN:
        raise ValueError(f"family must be one of {PROCEDURAL_FAMILIES}, got {family!r}")
    c = _palette(rng, 2)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    m = np.clip(_FAMILY_FN[family](rng, size, xx, yy), 0.0, 1.0)[..., None]
    img = c[0] * m + c[1] * (1 - m)
    grain = rng.normal(0, rng.uniform(2, 12), size=(size, size, 1)).astype(np.float32)
    shade = 0.75 + 0.5 * _smooth_noise(rng, size, 3)[..., None]
    return np.clip(img * shade + grain, 0, 255).astype(np.uint8)


def crop_window(rng: np.random.Generator, h: int, w: int, height: int,
                width: int) -> Tuple[int, int, int, int, bool]:
    """The random window of :func:`_random_crop` on an [h, w] image for a [height, width]
    output: (y, x, crop height, crop width, mirrored). The GPU engine draws the same."""
    scale = rng.uniform(0.5, 1.0)
    ch = max(2, int(min(h, w * height / width) * scale))
    cw = max(2, int(ch * width / height))
    cw, ch = min(cw, w), min(ch, h)
    y = int(rng.integers(0, h - ch + 1))
    x = int(rng.integers(0, w - cw + 1))
    return y, x, ch, cw, bool(rng.uniform() < 0.5)


def _random_crop(rng: np.random.Generator, img: np.ndarray, height: int,
                 width: int) -> np.ndarray:
    """A random crop of ``img`` at a random scale, resized to [height, width, 3]."""
    y, x, ch, cw, flip = crop_window(rng, img.shape[0], img.shape[1], height, width)
    crop = img[y:y + ch, x:x + cw]
    if flip:
        crop = crop[:, ::-1]
    return cv2.resize(np.ascontiguousarray(crop), (width, height), interpolation=cv2.INTER_LINEAR)


@dataclass(frozen=True)
class ProceduralTextureConfig:
    num_textures: int = 48  # spread evenly over the families
    size: int = 256
    seed: int = 0
    families: Tuple[str, ...] = PROCEDURAL_TRAIN_FAMILIES


class ProceduralTextures:
    """A seeded bank of procedural textures of some families; :meth:`sample` crops, flips and
    rescales one. ``families[i]`` is the family of ``bank[i]``."""

    def __init__(self, config: ProceduralTextureConfig = ProceduralTextureConfig()):
        if not config.families or any(f not in _FAMILY_FN for f in config.families):
            raise ValueError(f"families must be a non-empty subset of {PROCEDURAL_FAMILIES}, "
                             f"got {config.families}")
        if config.num_textures < len(config.families):
            raise ValueError(f"num_textures ({config.num_textures}) must be at least the "
                             f"number of families ({len(config.families)})")
        rng = np.random.default_rng(config.seed)
        self.families: List[str] = [config.families[i % len(config.families)]
                                    for i in range(config.num_textures)]
        self.bank: List[np.ndarray] = [procedural_texture(rng, config.size, f)
                                       for f in self.families]

    def __len__(self) -> int:
        return len(self.bank)

    def _choose(self, rng: np.random.Generator) -> int:
        return int(rng.integers(0, len(self.bank)))

    def sample(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        return _random_crop(rng, self.bank[self._choose(rng)], height, width)


def category_split(category: str) -> str:
    """The split ("train" / "test") of an image-folder category. DTD categories follow the
    release's split; any other name is assigned by a stable hash (CRC-32), ~20 in 47 to test
    as in DTD, so a folder of the user's own categories splits the same way on every machine."""
    if category in DTD_TEST_CATEGORIES:
        return "test"
    if category in DTD_TRAIN_CATEGORIES:
        return "train"
    return "test" if zlib.crc32(category.encode("utf-8")) % len(DTD_CATEGORIES) < \
        len(DTD_TEST_CATEGORIES) else "train"


def _check_split(split: Optional[str]) -> None:
    if split not in (None, "train", "test"):
        raise ValueError(f"split must be 'train', 'test' or None, got {split!r}")


class ImageFolderTextures:
    """Random crops of images below ``root`` (any depth), optionally only from some
    categories and / or one split. An image's category is its first-level folder under
    ``root`` (DTD-style ``<category>/*.jpg``), or its file name for images directly in
    ``root``; ``split`` keeps the categories :func:`category_split` assigns to it.
    ``categories[i]`` is the category of ``files[i]``."""

    def __init__(self, root: str | os.PathLike, categories: Optional[Sequence[str]] = None,
                 cache_size: int = 64, split: Optional[str] = None):
        _check_split(split)
        root = Path(root)
        if not root.is_dir():
            raise DataFormatError(f"texture folder {root} does not exist")
        if categories is not None:
            missing = [c for c in categories if not (root / c).is_dir()]
            if missing:
                raise DataFormatError(f"texture folder {root} lacks the category folders "
                                      f"{missing[:5]}{'…' if len(missing) > 5 else ''}")
        files = [p for p in root.rglob("*") if p.suffix.lower() in _IMAGE_EXT]
        if not files:
            raise DataFormatError(f"no images ({', '.join(_IMAGE_EXT)}) under {root}")
        cat = lambda p: p.relative_to(root).parts[0] if p.parent != root else p.stem  # noqa
        keep = [p for p in sorted(files)
                if (categories is None or cat(p) in categories)
                and (split is None or category_split(cat(p)) == split)]
        if not keep:
            raise DataFormatError(f"no images under {root} in the {split} split of its "
                                  f"categories (see nbf.data.textures.category_split)")
        self.files = keep
        self.categories: List[str] = [cat(p) for p in keep]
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

    def _choose(self, rng: np.random.Generator) -> int:
        return int(rng.integers(0, len(self.files)))

    def sample(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        return _random_crop(rng, self._read(self.files[self._choose(rng)]), height, width)


def textures_for_split(split: str, background_dir: Optional[str | os.PathLike] = None,
                       seed: int = 0) -> "ProceduralTextures | ImageFolderTextures":
    """The texture source of one split: the procedural bank of the split's families (seeded
    by ``seed``), or, with ``background_dir`` (e.g. DTD's ``images/``), the images of the
    split's categories."""
    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    if background_dir is not None:
        root = Path(background_dir)
        return ImageFolderTextures(root / "images" if (root / "images").is_dir() else root,
                                   split=split)
    families = PROCEDURAL_TEST_FAMILIES if split == "test" else PROCEDURAL_TRAIN_FAMILIES
    return ProceduralTextures(ProceduralTextureConfig(seed=seed, families=families))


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
