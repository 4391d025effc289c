"""The exceptions a user of nbf sees, and the input checks several commands share.

Each exception means "this input cannot be used", never "nbf broke".

Every one is a ``ValueError`` whose message names the bad input and says how to fix it, in the
words of the Python API (``device must be cpu or cuda``); ``arg`` is the name of the parameter
at fault, where there is one, so that the command line can name its own flag instead
(``nbf fit: --device must be cpu or cuda``). ``nbf.cli`` turns each into one line on stderr and
exit code 2; nothing else in the package prints them.

This module imports nothing at import time, so that any layer can raise its errors.
"""

from __future__ import annotations

from typing import Optional


class NBFError(ValueError):
    """Base of the errors about a user's input. ``arg``: the parameter at fault (its name
    starts the message), or None."""

    def __init__(self, message: str, arg: Optional[str] = None):
        super().__init__(message)
        self.arg = arg


class InputError(NBFError):
    """An argument, image, box or option nbf cannot use."""


class ConfigError(NBFError):
    """A training configuration (file or fields) that is unreadable or invalid."""


class CheckpointError(NBFError):
    """A checkpoint or network file that cannot be used: missing, unreadable, corrupt, of the
    wrong kind, or from another configuration."""


class OutputError(NBFError):
    """An output path that cannot be written (e.g. an existing file where a folder goes)."""


def check_output_folder(path, arg: str = "out") -> None:
    """Raise OutputError when ``path`` exists and is not a folder (checked before any work, so
    that no result is computed only to be lost)."""
    import os

    if os.path.exists(path) and not os.path.isdir(path):
        raise OutputError(f"{arg} {path} is an existing file, not a folder: name a folder "
                          "(new or existing)", arg=arg)


# the first line of a training checkpoint (nbf.train.checkpoint.MAGIC; a test checks they agree)
_TRAINING_MAGIC = b"NBFCKPT1\n"


def check_network_file(path, arg: str = "checkpoint") -> None:
    """Raise CheckpointError unless ``path`` is a file that may be a network file (the ones
    ``nbf.train.checkpoint.export_pretrained`` writes): missing, a folder and, named as such,
    a training checkpoint are refused here; a corrupt file only when it is read."""
    import os

    if os.path.isdir(path):
        raise CheckpointError(f"{arg} {path} is a folder, not a network file", arg=arg)
    if not os.path.isfile(path):
        raise CheckpointError(f"{arg} {path} does not exist", arg=arg)
    with open(path, "rb") as f:
        head = f.read(len(_TRAINING_MAGIC))
    if head == _TRAINING_MAGIC:
        raise CheckpointError(
            f"{arg} {path} is a training checkpoint, not a network file: export its network "
            f"first (nbf export {path} NET.pt, or nbf.train.checkpoint.export_pretrained) "
            "and pass that", arg=arg)


def check_device(device, arg: str = "device") -> None:
    """Raise InputError unless ``device`` is "cpu", "cuda" or "cuda:N" and available."""
    text = str(device)
    if text not in ("cpu", "cuda") and not (text.startswith("cuda:") and text[5:].isdigit()):
        raise InputError(f"{arg} must be cpu, cuda or cuda:N, got {text!r}", arg=arg)
    if text.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise InputError(f"{arg} {text}: no CUDA device is available (use cpu)", arg=arg)
        if ":" in text and int(text[5:]) >= torch.cuda.device_count():
            raise InputError(f"{arg} {text}: this machine has {torch.cuda.device_count()} "
                             "CUDA device(s)", arg=arg)


#: A crop's side must be a multiple of this: the network's deepest stride.
CROP_MULTIPLE = 32


def check_crop_size(size, arg: str = "crop_size", error=InputError) -> None:
    """Raise ``error`` unless ``size`` is a positive multiple of ``CROP_MULTIPLE``."""
    if size < CROP_MULTIPLE or size % CROP_MULTIPLE:
        raise error(f"{arg} must be a positive multiple of {CROP_MULTIPLE} (320 in the "
                    f"method), got {size}", arg=arg)
