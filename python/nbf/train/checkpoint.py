"""Training checkpoints: atomic, checksummed, complete.

File layout: the line ``NBFCKPT1``, the SHA-256 (hex) of the payload on the second line, then
the payload, a ``torch.save`` of a dict of tensors and plain values (loaded with
``weights_only=True``: nothing executable). Writing goes to a temporary file in the same
folder, flushed and fsync'ed, then ``os.replace``d over the target, so a kill mid-write leaves
the previous checkpoint intact. Reading checks the magic line and the checksum before
unpickling anything, so a truncated or bit-flipped file is refused with a CheckpointError that
says which, never loaded in part.

Contents: format version, config (as a dict), step, model, bank, optimizer, scheduler, the
RNG states (python, numpy, torch CPU, every CUDA device) and the trainer's sampling generator.
"""

from __future__ import annotations

import hashlib
import io
import os
import random
import signal
import tempfile
import threading
from pathlib import Path
from typing import Any, Dict

import numpy as np
import torch

from ..errors import CheckpointError

MAGIC = b"NBFCKPT1\n"
FORMAT_VERSION = 1
_DIGEST_LINE = 65  # 64 hex digits and a newline
TMP_SUFFIX = ".tmp"  # save_checkpoint's temporary files: NAME.ckpt.<random>.tmp beside NAME


def output_mode() -> int:
    """The mode ``open()`` gives a new file under the current umask (0644 under 022)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def is_training_checkpoint(path: str | os.PathLike) -> bool:
    """Whether ``path`` starts as a training checkpoint does (its magic line; nothing else is
    read or checked)."""
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def remove_stale_temporaries(folder: str | os.PathLike) -> list:
    """Delete the temporary files a killed :func:`save_checkpoint` left in ``folder``
    (``*.ckpt.*.tmp``); call it where no save can be running. Returns the paths removed."""
    gone = []
    for p in sorted(Path(folder).glob(f"*.ckpt.*{TMP_SUFFIX}")):
        if p.is_file():
            p.unlink()
            gone.append(p)
    return gone


class StopOnSignal:
    """Turns SIGINT and SIGTERM into a request that a loop stop at its next step boundary:
    ``with stop: ... if stop.requested: save and return``. ``signal`` names the first signal
    received (None: none). A second signal raises KeyboardInterrupt at once, for a user who
    will not wait. Installs nothing outside the main thread; restores the old handlers on
    exit. (Forked DataLoader workers inherit the handler, so they keep serving batches until
    the step ends.)"""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.signal: str | None = None
        self._old: dict = {}

    @property
    def requested(self) -> bool:
        return self.signal is not None

    def __enter__(self) -> "StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> bool:
        for s, handler in self._old.items():
            signal.signal(s, handler)
        self._old = {}
        return False

    def _handle(self, signum, frame) -> None:
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum).name


def save_checkpoint(path: str | os.PathLike, state: Dict[str, Any]) -> Path:
    """Write ``state`` (tensors, numbers, strings, lists, dicts) atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(dict(state, format_version=FORMAT_VERSION), buf)
    payload = buf.getvalue()
    digest = hashlib.sha256(payload).hexdigest().encode() + b"\n"
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=TMP_SUFFIX, dir=path.parent)
    try:
        os.fchmod(fd, output_mode())  # mkstemp's 0600 would set the checkpoint apart
        with os.fdopen(fd, "wb") as f:
            f.write(MAGIC + digest)
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(path: str | os.PathLike) -> Dict[str, Any]:
    """Read and verify a checkpoint written by :func:`save_checkpoint` (on the CPU)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    data = path.read_bytes()
    head = len(MAGIC) + _DIGEST_LINE
    if not data.startswith(MAGIC):
        if data.startswith(b"PK"):  # a torch.save zip: export_pretrained writes these
            raise CheckpointError(f"{path} is not an nbf training checkpoint but a torch file, "
                                  "e.g. a network file (export_pretrained's), which inference "
                                  "and init take as it is")
        raise CheckpointError(f"{path} is not an nbf training checkpoint (no {MAGIC[:-1]!r} header)")
    if len(data) <= head:
        raise CheckpointError(f"checkpoint {path} is truncated ({len(data)} bytes)")
    want = data[len(MAGIC):head - 1].decode("ascii", "replace")
    payload = data[head:]
    got = hashlib.sha256(payload).hexdigest()
    if got != want:
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated: its checksum does not "
                              f"match (stored {want[:12]}…, content {got[:12]}…); use an older one")
    try:
        state = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(f"checkpoint {path} does not load: {err}") from None
    if not isinstance(state, dict) or state.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format {state.get('format_version')!r}, "
                              f"this nbf reads {FORMAT_VERSION}")
    return state


def rng_state() -> Dict[str, Any]:
    """The global RNG states (python, numpy, torch, CUDA) as checkpointable values."""
    np_state = np.random.get_state()
    return {
        "python": _to_plain(random.getstate()),
        "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: Dict[str, Any]) -> None:
    random.setstate(_to_tuple(state["python"]))
    n = state["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached"]))
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _to_plain(x):
    return [_to_plain(v) for v in x] if isinstance(x, tuple) else x


def _to_tuple(x):
    return tuple(_to_tuple(v) for v in x) if isinstance(x, list) else x


def export_pretrained(checkpoint: str | os.PathLike, out: str | os.PathLike,
                      dtype: torch.dtype = torch.bfloat16) -> Path:
    """Write the network and bank of a training checkpoint as an inference file (what
    ``nbf.model.load_pretrained`` reads), floating tensors stored as ``dtype``; the whole
    training configuration travels with it under ``train_config``."""
    from ..errors import OutputError
    from ..model.net import PRETRAINED_FORMAT

    if Path(out).is_dir():
        raise OutputError(f"out {out} is a folder: name the network file to write, e.g. "
                          f"{Path(out) / 'nbf_net.pt'}", arg="out")
    state = load_checkpoint(checkpoint)
    cast = lambda sd: {k: v.to(dtype) if v.is_floating_point() else v for k, v in sd.items()}  # noqa
    blob = {"format": PRETRAINED_FORMAT, "net_config": state["config"]["model"],
            "net": cast(state["model"]), "bank": cast(state["bank"]), "step": state["step"],
            "nbv": state["config"]["nbv"],
            "train_config": state["config"]}  # provenance: how the network was trained
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, out)
    return out
