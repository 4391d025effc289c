"""nbf_ext: Gaussian-volume feature rendering (the renderer of 3D-aware Neural Body Fitting).

Public functions:

* :func:`render` / :func:`render_reference` -- the function of ``docs/renderer.md``: B images of N
  Gaussian ellipsoids that emit D-dimensional features, composited front to back along each
  pixel's ray with closed-form (erf) transmittance over the K nearest kernels.
* :func:`splat` / :func:`splat_reference` -- its transpose: per-kernel weighted sums of an
  image feature map, for maximum-likelihood kernel features.
* :func:`feature_moments` / :func:`feature_moments_reference` -- <Phi, f> and |Phi|^2 of
  rendered feature blocks Phi against a target map, from the render's slots.
* :func:`rasterize_mesh` / :func:`rasterize_mesh_reference` -- a z-buffer rasterizer of B
  triangle meshes of one topology (forward only): per pixel the face seen, its barycentrics, depth.

Layering: this package knows nothing about bodies. ``_backend`` loads the compiled ops
``torch.ops.nbf.*`` (CPU and CUDA kernels, ``csrc/``); ``_checks`` validates inputs; ``ops``
holds the ``torch.autograd.Function`` wrappers and the public functions, which fall back to the
pure-PyTorch ``_reference`` with a warning when the compiled module is missing; ``_fake``
registers the ops' meta implementations for ``torch.compile`` and ``torch.library.opcheck``.
"""

from ._backend import EXT_ERROR as _EXT_ERROR  # noqa: F401  (why loading failed, for diagnostics)
from ._backend import has_cuda_kernels, has_extension
from ._checks import MAX_KERNELS_PER_PIXEL
from ._reference import feature_moments_reference, render_reference, splat_reference
from .ops import DEFAULT_CUTOFF, DEFAULT_TILE_SIZE, RenderOutput, feature_moments, render, splat
from .raster import rasterize_mesh, rasterize_mesh_reference

if has_extension():
    from . import _fake  # noqa: F401  (meta kernels for torch.compile / opcheck)

__version__ = "0.1.0"

__all__ = [
    "RenderOutput",
    "render",
    "render_reference",
    "splat",
    "splat_reference",
    "feature_moments",
    "feature_moments_reference",
    "rasterize_mesh",
    "rasterize_mesh_reference",
    "has_extension",
    "has_cuda_kernels",
    "DEFAULT_CUTOFF",
    "DEFAULT_TILE_SIZE",
    "MAX_KERNELS_PER_PIXEL",
]
