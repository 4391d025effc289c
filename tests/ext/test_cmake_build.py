"""The CMake build (CMakeLists.txt) produces the same ops as the setup.py build.

CI builds it and sets NBF_CMAKE_LIBRARY to the built libnbf_ops.so; without it this is skipped.
"""

import os
import subprocess
import sys

import pytest
import torch

import nbf_ext
from scenes import make_scene

LIB = os.environ.get("NBF_CMAKE_LIBRARY")


@pytest.mark.skipif(not LIB, reason="NBF_CMAKE_LIBRARY not set (CI sets it after the CMake build)")
def test_cmake_library_renders_like_the_setup_py_build(tmp_path):
    assert os.path.isfile(LIB), LIB
    scene = make_scene("anisotropic", seed=4, dtype=torch.float32)
    path = tmp_path / "scene.pt"
    torch.save(scene.args(), path)
    code = (
        "import sys, torch, nbf_ext\n"
        "assert nbf_ext.has_extension(), nbf_ext._EXT_ERROR\n"
        f"m, p, f, k, size = torch.load({str(path)!r})\n"
        "m.requires_grad_()\n"
        "out = nbf_ext.render(m, p, f, k, size, 5)\n"
        "out.features.sum().backward()\n"
        f"torch.save((tuple(out), m.grad), {str(tmp_path / 'out.pt')!r})\n"
    )
    env = dict(os.environ, NBF_EXT_LIBRARY=LIB)
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    (feats, weights, idx), grad = torch.load(tmp_path / "out.pt")
    m = scene.means.clone().requires_grad_()
    ours = nbf_ext.render(m, scene.precisions, scene.features, scene.intrinsics, scene.image_size, 5)
    ours.features.sum().backward()
    # Same sources and flags, so the same arithmetic: bitwise equal.
    assert torch.equal(idx, ours.indices) and torch.equal(weights, ours.weights) and torch.equal(feats, ours.features)
    assert torch.equal(grad, m.grad)
