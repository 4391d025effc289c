"""Looking at a Neural Body Volume: kernels as ellipsoid glyph meshes (trimesh) and a PNG
preview rendered through ``nbf_ext.render`` with one colour per limb (written with cv2)."""

from __future__ import annotations

import os

import numpy as np
import torch

from .limbs import LIMB_COLORS
from .volume import RENDER_CUTOFF

# OpenCV camera (x right, y down, z forward) looking at the body's front from +z in the body
# frame (y up, facing +z): a half turn about x, then the body is pushed away along the optical
# axis. This is only for previews; the fitter owns its own world-to-camera transform.
PREVIEW_ROTATION = ((1.0, 0.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0))
PREVIEW_DISTANCE = 3.0   # m from the camera to the body centre
PREVIEW_FILL = 0.85      # fraction of the image height the body spans
GLYPH_SIGMAS = 1.0       # glyph radius in standard deviations of each kernel's density


def limb_colors(kernel_limb: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] per kernel [N, 3] from the kernel-to-limb assignment [N]."""
    table = torch.tensor(LIMB_COLORS, dtype=torch.float32, device=kernel_limb.device) / 255.0
    return table[kernel_limb]


def kernel_glyphs(means: torch.Tensor, precisions: torch.Tensor, colors=None,
                  num_sigmas: float = GLYPH_SIGMAS, subdivisions: int = 1):
    """One ellipsoid per kernel at ``num_sigmas`` standard deviations, as a single trimesh.

    means [N, 3], precisions [N, 3, 3] (density exp(−(x−μ)ᵀA(x−μ)), so the covariance is
    A⁻¹ / 2), colors [N, 3] in [0, 1] (optional).
    """
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    unit = torch.as_tensor(sphere.vertices, dtype=torch.float64)  # S x 3
    cov = torch.linalg.inv(precisions.detach().double().cpu()) / 2.0
    L = torch.linalg.cholesky(0.5 * (cov + cov.transpose(-1, -2)))  # N x 3 x 3
    pts = means.detach().double().cpu()[:, None] + num_sigmas * torch.einsum("nij,sj->nsi", L, unit)
    N, S = pts.shape[:2]
    faces = (np.asarray(sphere.faces)[None] + S * np.arange(N)[:, None, None]).reshape(-1, 3)
    vc = None
    if colors is not None:
        rgb = (np.asarray(torch.as_tensor(colors).detach().cpu()) * 255).clip(0, 255)
        vc = np.repeat(rgb.astype(np.uint8), S, axis=0)
    return trimesh.Trimesh(pts.reshape(-1, 3).numpy(), faces, vertex_colors=vc, process=False)


def export_kernels(path: str | os.PathLike, means, precisions, colors=None,
                   num_sigmas: float = GLYPH_SIGMAS) -> None:
    """Write the kernels of one body (e.g. ``out.means[0]``, ``out.precisions[0]``) as glyphs."""
    kernel_glyphs(means, precisions, colors, num_sigmas).export(str(path))


def preview_camera(means: torch.Tensor, image_size: tuple[int, int]):
    """World-to-camera (R [3, 3], t [3]) and intrinsics [4] framing one body's means [N, 3]."""
    R = torch.tensor(PREVIEW_ROTATION, dtype=means.dtype, device=means.device)
    cam = means @ R.T
    centre = 0.5 * (cam.max(0).values + cam.min(0).values)
    t = torch.tensor([0.0, 0.0, PREVIEW_DISTANCE], dtype=means.dtype, device=means.device) - centre
    extent = (cam.max(0).values - cam.min(0).values)[:2].max().clamp(min=1e-3)
    H, W = image_size
    f = PREVIEW_FILL * min(H, W) * PREVIEW_DISTANCE / float(extent)
    K = torch.tensor([f, f, (W - 1) / 2.0, (H - 1) / 2.0], dtype=means.dtype, device=means.device)
    return R, t, K


def render_limbs(means: torch.Tensor, precisions: torch.Tensor, kernel_limb: torch.Tensor,
                 image_size: tuple[int, int] = (320, 320), background: float = 0.1,
                 cutoff: float = RENDER_CUTOFF, absorptivity: float = 1.0):
    """Render one body's kernels [N, 3], [N, 3, 3] (body frame) in limb colours.
    → RGB image [H, W, 3] in [0, 1] (float tensor) composited over a grey level."""
    import nbf_ext

    R, t, K = preview_camera(means, image_size)
    mu = (means @ R.T + t)[None]
    A = (R @ precisions @ R.T)[None]
    out = nbf_ext.render(mu, A, limb_colors(kernel_limb).to(means.dtype), K[None], image_size,
                         cutoff=cutoff, absorptivity=absorptivity)
    alpha = out.weights.sum(-1, keepdim=True).clamp(max=1.0)
    return (out.features + (1.0 - alpha) * background)[0].clamp(0.0, 1.0)


def save_preview(path: str | os.PathLike, nbv, output=None,
                 image_size: tuple[int, int] = (320, 320)) -> np.ndarray:
    """Render ``output`` (an ``NBVOutput``, default: the rest pose) of ``nbv`` and write a PNG
    with cv2. Returns the uint8 RGB image."""
    import cv2

    if output is None:
        with torch.no_grad():
            output = nbv()
    with torch.no_grad():
        st = nbv.render_settings
        img = render_limbs(output.means[0], output.precisions[0], nbv.kernel_limb, image_size,
                           cutoff=st.cutoff, absorptivity=st.absorptivity)
    rgb = (img.cpu().numpy() * 255.0 + 0.5).astype(np.uint8)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cv2 could not write {path}")
    return rgb


def main(argv: list[str] | None = None) -> None:
    """``python -m nbf.nbv.export --out DIR``: the template's NBV at rest as preview.png,
    kernels.ply (glyphs) and body.obj."""
    import argparse

    from ..body import load_template
    from ..body.export import export_mesh
    from .volume import NeuralBodyVolume

    p = argparse.ArgumentParser(description=main.__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--num-kernels", type=int, default=858)
    p.add_argument("--size", type=int, default=320, help="preview height and width in pixels")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    bm = load_template()
    nbv = NeuralBodyVolume.from_body_model(bm, num_kernels=args.num_kernels)
    with torch.no_grad():
        out, body = nbv(), bm()
    save_preview(os.path.join(args.out, "preview.png"), nbv, out, (args.size, args.size))
    export_kernels(os.path.join(args.out, "kernels.ply"), out.means[0], out.precisions[0],
                   limb_colors(nbv.kernel_limb))
    export_mesh(os.path.join(args.out, "body.obj"), body.vertices[0], bm.faces)
    print(f"wrote preview.png, kernels.ply and body.obj to {args.out}")


if __name__ == "__main__":
    main()
