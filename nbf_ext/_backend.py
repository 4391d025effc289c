"""Loading the compiled ops (``torch.ops.nbf.*``) and choosing between them and the reference.

``NBF_EXT_LIBRARY`` names a shared library to load instead of the packaged ``nbf_ext._C`` (an
A/B of two builds, or the CMake build). Loading happens once, at import.
"""

from __future__ import annotations

import os
import warnings
from typing import Tuple

import torch


def _load() -> Tuple[bool, str]:
    lib = os.environ.get("NBF_EXT_LIBRARY")
    try:
        if lib:
            torch.ops.load_library(lib)
        else:
            from . import _C  # noqa: F401  (registers torch.ops.nbf.* on import)
        return True, ""
    except (ImportError, OSError) as exc:
        return False, f"{type(exc).__name__}: {exc}"


HAS_EXT, EXT_ERROR = _load()
# Asked once: an op returning a bool inside render() would break torch.compile's graph.
BUILT_WITH_CUDA = HAS_EXT and bool(torch.ops.nbf.built_with_cuda())
_warned = False


def has_extension() -> bool:
    """True when the compiled CPU (and possibly CUDA) kernels are loaded."""
    return HAS_EXT


def has_cuda_kernels() -> bool:
    """True when the compiled module was built with the CUDA kernels."""
    return BUILT_WITH_CUDA


def use_extension(device: torch.device) -> bool:
    """Whether a public op runs its compiled kernels on ``device``; the first time it cannot, a
    warning says why and that the pure-PyTorch reference runs instead."""
    global _warned
    if not HAS_EXT or (device.type == "cuda" and not BUILT_WITH_CUDA):
        if not _warned:
            why = EXT_ERROR or f"it was built without kernels for {device.type}"
            warnings.warn(
                f"nbf_ext: the compiled renderer is not available ({why}); using the pure-PyTorch "
                "reference, which is orders of magnitude slower. Reinstall with "
                "`pip install --no-build-isolation .` to build it.",
                RuntimeWarning,
                stacklevel=3,
            )
            _warned = True
        return False
    return device.type in ("cpu", "cuda")
