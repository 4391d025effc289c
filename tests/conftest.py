"""Fixtures shared by the test folders (tests/<package>/): the device and dtype grid, and a
single-threaded torch for modules of small tensors.

``device`` runs a test on the CPU and, where CUDA and the extension's CUDA kernels are there,
on the GPU; ``dtype`` in float32 and float64. A test that takes both runs on their product.
This folder stays on sys.path through this file, so tests import ``scenes`` and
``train_fixtures`` from any subfolder."""

import nbf_ext
import pytest
import torch

CUDA = torch.cuda.is_available() and nbf_ext.has_cuda_kernels()
DEVICES = ("cpu", "cuda") if CUDA else ("cpu",)
DTYPES = (torch.float32, torch.float64)


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=DTYPES, ids=lambda d: str(d).removeprefix("torch."))
def dtype(request) -> torch.dtype:
    return request.param


@pytest.fixture(scope="module")
def one_thread():
    """torch single-threaded for a module: its tensors are small, and on a shared 2-core
    machine intra-op threads only add contention."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
