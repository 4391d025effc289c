"""Pre-rendered synthetic people in memory-mappable shards, and a Dataset that streams them.

The engine renders ~60 images/s per core; training wants more. :func:`write_shards` renders a
:class:`~nbf.data.synth.SynthConfig` once into

    DIR/index.json                 format, version, config, seed, population, counts, keys
    DIR/shard_00000/meta.json      start, count, per key: dtype, per-sample shape, file size
    DIR/shard_00000/<key>.npy      one uncompressed array per label, [count, ...]

holding every key of :meth:`SynthPeople.render` (image uint8 [S, S, 3] BGR, joints, pose,
betas, transl, K, silhouette, part_map, occluder_mask and whatever labels the engine adds:
keys are carried generically). A shard is written into ``shard_k.tmp-<pid>/`` and renamed
into place when complete, so a crash never leaves a half shard; rerunning the same command
resumes (finished shards are kept, stale temporaries removed). ``index.json`` is replaced
atomically and says ``complete`` only when every shard is in place.

:class:`ShardDataset` memory-maps the arrays and runs the same crop / augmentation pipeline
as ``SynthPeople.__getitem__`` with the same per-(seed, epoch, index) generator, so a shard's
sample equals the on-the-fly one.
"""

from __future__ import annotations

import bisect
import contextlib
import dataclasses
import json
import os
import shutil
import typing
from dataclasses import replace
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from ..body.symmetry import template_mirror_permutation
from .errors import DataFormatError
from .pipeline import PipelineConfig
from .progress import progress
from .synth import SynthConfig, SynthPeople, process_rendered, synth_textures

SHARD_FORMAT = "nbf-synth-shards"
SHARD_VERSION = 1
INDEX_FILE = "index.json"
META_FILE = "meta.json"
DEFAULT_SHARD_SIZE = 1000  # 320-px images: ~310 MB of pixels per shard
_NUMERIC_KINDS = "biuf"  # bool, int, uint, float: memory-mapped as they are
_TEXT_KIND = "U"  # fixed-width unicode (e.g. the pose family): saved whole, no pickle
TEXT_DTYPE = "text"  # the index's dtype of a text label


def shard_name(k: int) -> str:
    return f"shard_{k:05d}"


# --------------------------------------------------------------------------- config <-> JSON

def config_to_dict(config: SynthConfig) -> Dict[str, Any]:
    """The config as plain JSON values (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _build(cls, values: Dict[str, Any], where: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise DataFormatError(f"{where}: unknown {cls.__name__} keys {unknown} (written by a "
                              f"newer nbf?)")
    return cls(**{k: _value(hints[k], v, where) for k, v in values.items()})


def _value(hint, value, where: str):
    args = typing.get_args(hint)
    if value is None:
        return None
    if type(None) in args:  # Optional[X]
        hint = next(a for a in args if a is not type(None))
        args = typing.get_args(hint)
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return _build(hint, value, where)
    if typing.get_origin(hint) is tuple and isinstance(value, list):
        return tuple(value)
    return value


def config_from_dict(values: Dict[str, Any], where: str = "config") -> SynthConfig:
    """Inverse of :func:`config_to_dict`; unknown keys raise :class:`DataFormatError`."""
    return _build(SynthConfig, values, where)


# --------------------------------------------------------------------------- files

def _write_json_atomic(path: Path, data: Dict[str, Any]) -> None:
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def _read_json(path: Path) -> Dict[str, Any]:
    if not path.is_file():
        raise DataFormatError(f"shard file {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataFormatError(f"cannot read shard file {path}: {err}") from err
    if not isinstance(data, dict):
        raise DataFormatError(f"shard file {path} does not hold a JSON object")
    return data


def _header(config: SynthConfig, shard_size: int) -> Dict[str, Any]:
    return {"format": SHARD_FORMAT, "version": SHARD_VERSION, "num": config.num_samples,
            "shard_size": shard_size, "seed": config.seed, "population": config.population,
            "config": config_to_dict(config)}


def _num_shards(num: int, shard_size: int) -> int:
    return -(-num // shard_size)


# --------------------------------------------------------------------------- writing

def _allocate(tmp: Path, first: Dict[str, Any], count: int) -> Dict[str, Any]:
    """Per key: a writable memory map [count, ...] (numbers) or a list (text)."""
    out: Dict[str, Any] = {}
    for key, v in first.items():
        a = np.asarray(v)
        if a.dtype.kind in _NUMERIC_KINDS:
            out[key] = np.lib.format.open_memmap(tmp / f"{key}.npy", mode="w+", dtype=a.dtype,
                                                 shape=(count,) + a.shape)
        elif a.dtype.kind == _TEXT_KIND:
            out[key] = []
        else:
            raise ValueError(f"label {key!r} has dtype {a.dtype}: shards hold numbers and "
                             f"text only")
    return out


def _store(arrays: Dict[str, Any], j: int, sample: Dict[str, Any], index: int) -> None:
    if set(sample) != set(arrays):
        raise ValueError(f"sample {index} has keys {sorted(sample)}, the shard's first sample "
                         f"{sorted(arrays)}")
    for key, v in sample.items():
        dest = arrays[key]
        if isinstance(dest, list):
            dest.append(str(v))
            continue
        a = np.asarray(v)
        if a.shape != dest.shape[1:] or a.dtype != dest.dtype:
            raise ValueError(f"label {key!r} of sample {index} is {a.dtype} {a.shape}, the "
                             f"shard's first sample {dest.dtype} {dest.shape[1:]}")
        dest[j] = a


def write_shard(synth: SynthPeople, root: Path, k: int, shard_size: int) -> Dict[str, Any]:
    """Render shard ``k`` of ``synth`` into ``root``; returns its meta. Atomic: the shard
    appears complete under its name or not at all."""
    start = k * shard_size
    count = min(shard_size, len(synth) - start)
    final = root / shard_name(k)
    tmp = root / f"{shard_name(k)}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        arrays: Dict[str, Any] = {}
        for j in range(count):
            sample = synth.render(start + j)
            if j == 0:
                arrays = _allocate(tmp, sample, count)
            _store(arrays, j, sample, start + j)
        meta: Dict[str, Any] = {"name": shard_name(k), "start": start, "count": count,
                                "arrays": {}}
        for key, dest in arrays.items():
            if isinstance(dest, list):
                np.save(tmp / f"{key}.npy", np.array(dest))
            else:
                dest.flush()
            a = np.load(tmp / f"{key}.npy", mmap_mode="r")
            meta["arrays"][key] = {"dtype": a.dtype.str, "shape": list(a.shape[1:]),
                                   "bytes": (tmp / f"{key}.npy").stat().st_size}
            del a
        arrays.clear()  # close the memory maps before the rename
        _write_json_atomic(tmp / META_FILE, meta)
        os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta


class _ShardJob(Dataset):
    """Item j renders and writes shard ``todo[j]`` (one task per worker process)."""

    def __init__(self, synth: SynthPeople, root: Path, shard_size: int, todo: List[int]):
        self.synth, self.root, self.shard_size, self.todo = synth, root, shard_size, todo

    def __len__(self) -> int:
        return len(self.todo)

    def __getitem__(self, j: int) -> Dict[str, Any]:
        return write_shard(self.synth, self.root, self.todo[j], self.shard_size)


def _key_specs(meta: Dict[str, Any]) -> Dict[str, Dict[str, Any]]:
    """Per key: dtype and per-sample shape, text as ``"text"`` (its width varies by shard)."""
    return {key: {"dtype": TEXT_DTYPE if np.dtype(a["dtype"]).kind == _TEXT_KIND
                  else a["dtype"], "shape": a["shape"]} for key, a in meta["arrays"].items()}


@contextlib.contextmanager
def opencv_threads(n: int) -> Iterator[None]:
    """OpenCV's thread count set to ``n`` in this process, then restored. Forked DataLoader
    workers inherit it: with one worker per core, OpenCV's own pool would oversubscribe. Set
    it in the parent before the workers start, not inside a worker."""
    before = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def _as_is(record):
    return record


def _start_or_resume(root: Path, header: Dict[str, Any]) -> Optional[Dict[str, Any]]:
    """Check a folder's existing index against ``header``; returns it (None if new)."""
    path = root / INDEX_FILE
    if not path.exists():
        return None
    old = _read_json(path)
    mine = {k: old.get(k) for k in header}
    if mine != header:
        differ = sorted(k for k in header if old.get(k) != header[k])
        raise DataFormatError(f"{root} holds another shard set (different {differ}); resume "
                              f"with the same arguments or use another folder")
    return old


def write_shards(out_dir: str | os.PathLike, num: int, config: Optional[SynthConfig] = None,
                 body_model=None, shard_size: int = DEFAULT_SHARD_SIZE, workers: int = 0,
                 show_progress: bool = True, engine: Optional[SynthPeople] = None) -> Path:
    """Render ``num`` samples of ``config`` (its seed and population) into shards under
    ``out_dir`` with ``workers`` processes; resumes an interrupted run of the same arguments.
    ``engine``: an already built :class:`SynthPeople` to render with (its config is used;
    give no ``config`` then). Returns the index path."""
    if num <= 0:
        raise ValueError(f"num must be positive, got {num}")
    if shard_size <= 0:
        raise ValueError(f"shard_size must be positive, got {shard_size}")
    if engine is not None:
        if config is not None and config != engine.config:
            raise ValueError("give config or engine, not both")
        if num > len(engine):
            raise ValueError(f"num ({num}) exceeds the engine's {len(engine)} samples")
        config = engine.config
    cfg = replace(config or SynthConfig(), num_samples=num)
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    header = json.loads(json.dumps(_header(cfg, shard_size)))
    old = _start_or_resume(root, header)
    if old is not None and old.get("complete"):
        return root / INDEX_FILE
    if old is None:
        _write_json_atomic(root / INDEX_FILE, {**header, "complete": False, "shards": []})
    for stale in root.glob("shard_*.tmp-*"):  # left by a killed run
        shutil.rmtree(stale, ignore_errors=True)
    n = _num_shards(num, shard_size)
    todo = [k for k in range(n) if not (root / shard_name(k) / META_FILE).is_file()]
    done = num - sum(min(shard_size, num - k * shard_size) for k in todo)
    if todo:
        synth = engine if engine is not None else SynthPeople(cfg, body_model)
        job = _ShardJob(synth, root, shard_size, todo)
        loader = DataLoader(job, batch_size=None, shuffle=False, num_workers=workers,
                            collate_fn=_as_is)
        with opencv_threads(1 if workers > 0 else cv2.getNumThreads()):
            for _ in progress(loader, total=num, desc="nbf data synth --shards",
                              enabled=show_progress, count=lambda meta: meta["count"],
                              initial=done):
                pass
    metas = [_read_json(root / shard_name(k) / META_FILE) for k in range(n)]
    keys = _key_specs(metas[0])
    for m in metas[1:]:
        if _key_specs(m) != keys:
            raise DataFormatError(f"shard {root / m['name']} holds other keys or shapes than "
                                  f"{root / metas[0]['name']}")
    shards = [{"name": m["name"], "start": m["start"], "count": m["count"]} for m in metas]
    _write_json_atomic(root / INDEX_FILE, {**header, "complete": True, "keys": keys,
                                           "shards": shards})
    return root / INDEX_FILE


# --------------------------------------------------------------------------- reading

def read_index(root: str | os.PathLike) -> Dict[str, Any]:
    """A complete shard set's index; :class:`DataFormatError` naming the file otherwise."""
    path = Path(root) / INDEX_FILE
    index = _read_json(path)
    if index.get("format") != SHARD_FORMAT:
        raise DataFormatError(f"{path} is not an nbf shard index (format "
                              f"{index.get('format')!r})")
    if not isinstance(index.get("version"), int) or index["version"] > SHARD_VERSION:
        raise DataFormatError(f"{path} has format version {index.get('version')!r}; this nbf "
                              f"reads up to {SHARD_VERSION}")
    if not index.get("complete"):
        raise DataFormatError(f"{path}: the shard set is incomplete (an interrupted write?); "
                              "write it again with the same arguments to finish it (finished "
                              "shards are kept)")
    for key in ("num", "shards", "keys", "config"):
        if key not in index:
            raise DataFormatError(f"{path} lacks the key {key!r}")
    return index


def _open_shard(root: Path, entry: Dict[str, Any], keys: Dict[str, Any]) -> Dict[str, Any]:
    """Memory-map one shard's arrays, checking them against its meta and the index."""
    folder = root / entry["name"]
    meta = _read_json(folder / META_FILE)
    if meta.get("count") != entry["count"] or meta.get("start") != entry["start"]:
        raise DataFormatError(f"{folder / META_FILE} disagrees with {root / INDEX_FILE} on the "
                              f"shard's start / count")
    arrays = {}
    for key, want in keys.items():
        path = folder / f"{key}.npy"
        if not path.is_file():
            raise DataFormatError(f"shard file {path} does not exist")
        size = meta.get("arrays", {}).get(key, {}).get("bytes")
        if path.stat().st_size != size:
            raise DataFormatError(f"shard file {path} is {path.stat().st_size} bytes, its meta "
                                  f"says {size}: truncated or overwritten")
        try:
            a = np.load(path, mmap_mode="r")
        except (OSError, ValueError) as err:
            raise DataFormatError(f"cannot read shard file {path}: {err}") from err
        shape = (entry["count"],) + tuple(want["shape"])
        dtype = TEXT_DTYPE if a.dtype.kind == _TEXT_KIND else a.dtype.str
        if dtype != want["dtype"] or a.shape != shape:
            raise DataFormatError(f"shard file {path} holds {a.dtype.str} {a.shape}, the index "
                                  f"says {want['dtype']} {shape}")
        arrays[key] = a
    return arrays


class ShardDataset(Dataset):
    """A shard set as a torch Dataset: ``__getitem__`` returns the same dict as
    :meth:`SynthPeople.__getitem__` (crop pipeline, augmentation drawn from
    (seed, epoch, index)); :meth:`raw` returns the stored raw sample.

    ``pipeline`` replaces the stored config's crop pipeline (e.g. to turn augmentation on);
    ``textures`` replaces the texture source (rebuilt from the stored config otherwise: the
    population's split of the procedural bank, or its ``background_dir``)."""

    def __init__(self, root: str | os.PathLike, pipeline: Optional[PipelineConfig] = None,
                 textures=None):
        self.root = Path(root)
        index = read_index(self.root)
        where = str(self.root / INDEX_FILE)
        self.config = config_from_dict(index["config"], where)
        if pipeline is not None:
            self.config = replace(self.config, pipeline=pipeline)
        self.keys: Dict[str, Any] = index["keys"]
        self.entries: List[Dict[str, Any]] = index["shards"]
        self.starts = [int(e["start"]) for e in self.entries]
        total = sum(int(e["count"]) for e in self.entries)
        if total != index["num"] or self.starts != sorted(self.starts):
            raise DataFormatError(f"{where}: shards hold {total} samples, index says "
                                  f"{index['num']}")
        self._num = total
        self._arrays: Dict[int, Dict[str, Any]] = {}
        for k in range(len(self.entries)):  # check every file now, not mid-epoch
            self._arrays[k] = _open_shard(self.root, self.entries[k], self.keys)
        self.textures = textures if textures is not None else synth_textures(self.config)
        self.epoch = 0

    def __len__(self) -> int:
        return self._num

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getstate__(self):  # memory maps are reopened in each worker, not pickled
        state = dict(self.__dict__)
        state["_arrays"] = {}
        return state

    def _shard(self, k: int) -> Dict[str, Any]:
        if k not in self._arrays:
            self._arrays[k] = _open_shard(self.root, self.entries[k], self.keys)
        return self._arrays[k]

    def raw(self, index: int) -> Dict[str, Any]:
        """Stored sample ``index``: the dict :meth:`SynthPeople.render` returned (arrays
        copied out of the memory map; 0-d labels as numpy scalars, text as ``str``)."""
        if not 0 <= index < self._num:
            raise IndexError(f"index {index} out of range for {self._num} samples")
        k = bisect.bisect_right(self.starts, index) - 1
        j = index - self.starts[k]
        out: Dict[str, Any] = {}
        for key, a in self._shard(k).items():
            v = a[j]
            out[key] = (str(v) if a.dtype.kind == _TEXT_KIND else
                        np.array(v) if a.ndim > 1 else v)
        return out

    def __getitem__(self, index: int) -> Dict[str, torch.Tensor]:
        return process_rendered(self.raw(index), index, self.config, self.epoch, self.textures,
                                template_mirror_permutation())


__all__ = ["DEFAULT_SHARD_SIZE", "INDEX_FILE", "SHARD_FORMAT", "SHARD_VERSION", "ShardDataset",
           "config_from_dict", "config_to_dict", "opencv_threads", "read_index", "write_shard",
           "write_shards"]
