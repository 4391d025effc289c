"""Small CUDA scenes for `compute-sanitizer --tool memcheck`: every family of the tests,
adversarial kernels, N = 0, tile lists that overflow, forward, backward (both modes) and splat.

    compute-sanitizer --tool memcheck --error-exitcode 1 python experiments/cuda_sanitize.py
"""

import os
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests"))

import nbf_ext  # noqa: E402
from scenes import FAMILIES, make_scene  # noqa: E402


def exercise(scene, k, deterministic=False):
    sc = scene.to(device="cuda", dtype=torch.float32)
    m, p, f = (t.clone().requires_grad_() for t in sc.args()[:3])
    torch.use_deterministic_algorithms(deterministic)
    out = nbf_ext.render(m, p, f, sc.intrinsics, sc.image_size, k)
    (out.features.square().sum() + out.weights.sum()).backward()
    nbf_ext.splat(out.indices, out.weights, torch.randn(*out.features.shape, device="cuda"), sc.means.shape[1])
    torch.use_deterministic_algorithms(False)
    torch.cuda.synchronize()


def main():
    for i, family in enumerate(FAMILIES):
        for k in (1, 10, 16, 32):
            exercise(make_scene(family, b=2, n=60, d=7 if k == 1 else 16, h=21, w=35, seed=i, shared=k != 10), k, k == 32)
    # The W-fit feature sizes (two and four float4 a lane in the gather and the dot products) on
    # partial tiles.
    for d in (64, 128):
        exercise(make_scene("body", b=2, n=300, d=d, h=37, w=45, seed=d), 10)
    exercise(make_scene("anisotropic", n=0), 4)
    # Tile lists forced, their capacity too small for all but the first tiles (the others scan).
    os.environ.update(NBF_CUDA_BINNING="lists", NBF_CUDA_LIST_CAPACITY="300")
    exercise(make_scene("overlapping", b=2, n=200, h=40, w=40, seed=1), 8)
    del os.environ["NBF_CUDA_LIST_CAPACITY"], os.environ["NBF_CUDA_BINNING"]
    print("sanitizer scenes ran")


if __name__ == "__main__":
    main()
