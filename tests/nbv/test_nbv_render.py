"""Rendering the NBV through nbf_ext: gradients reach pose and shape; previews and exports."""

import dataclasses
import warnings

import numpy as np
import pytest
import torch

from nbf.body import load_template
from nbf.body.export import export_mesh
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.export import export_kernels, limb_colors, preview_camera, save_preview

SIZE = (24, 16)  # tiny image: the pure-PyTorch fallback must stay fast too


@pytest.fixture(scope="module")
def nbv():
    return NeuralBodyVolume.from_body_model(load_template(), num_kernels=120)


def _render(nbv, betas, go, bp):
    out = nbv(betas=betas, global_orient=go, body_pose=bp)
    # one camera for every pose (framed on the rest body): a camera that followed the body
    # would make the loss depend on the pose through a path the gradient does not see
    with torch.no_grad():
        R, t, K = preview_camera(nbv().means[0], SIZE)
    cam = dataclasses.replace(out, means=out.means @ R.T + t, precisions=R @ out.precisions @ R.T)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # fallback-to-reference notice
        return nbv.render(cam, limb_colors(nbv.kernel_limb), K[None], SIZE)


def test_gradients_flow_from_the_render_to_pose_and_shape(nbv):
    betas = torch.zeros(1, 10, requires_grad=True)
    go = torch.zeros(1, 3, requires_grad=True)
    bp = torch.full((1, 69), 0.1, requires_grad=True)
    img = _render(nbv, betas, go, bp)
    assert (img.indices[..., 0] >= 0).any()
    g = torch.Generator().manual_seed(0)
    loss = (img.features * torch.rand(img.features.shape, generator=g)).sum() + \
        (img.weights * torch.rand(img.weights.shape, generator=g)).sum()
    loss.backward()
    for name, p in (("betas", betas), ("global_orient", go), ("body_pose", bp)):
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().max() > 1e-6, name


def test_the_gradient_points_downhill(nbv):
    """A step along −grad of a silhouette loss lowers it: the gradient is a real one."""
    target = _render(nbv, torch.zeros(1, 10), torch.zeros(1, 3), torch.zeros(1, 69))
    target = target.weights.sum(-1).detach()
    bp = torch.zeros(1, 69)
    bp[0, 3 * 15 + 2] = 0.4  # left shoulder raised
    bp.requires_grad_(True)

    def loss_of(pose):
        return ((_render(nbv, torch.zeros(1, 10), torch.zeros(1, 3), pose).weights.sum(-1)
                 - target) ** 2).sum()

    loss = loss_of(bp)
    loss.backward()
    step = bp.detach() - 1e-3 * bp.grad / bp.grad.norm()
    assert loss_of(step) < loss.detach()


def test_preview_png_and_exports(tmp_path, nbv):
    import cv2
    import trimesh

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rgb = save_preview(tmp_path / "p.png", nbv, image_size=(40, 32))
    back = cv2.imread(str(tmp_path / "p.png"))
    assert back.shape == (40, 32, 3) and np.array_equal(back[..., ::-1], rgb)
    assert rgb.std() > 5  # something was drawn
    out = nbv(body_pose=torch.full((1, 69), 0.1))
    export_kernels(tmp_path / "k.ply", out.means[0], out.precisions[0],
                   limb_colors(nbv.kernel_limb))
    glyphs = trimesh.load(tmp_path / "k.ply", process=False)
    assert glyphs.vertices.shape[0] == 120 * 42  # an icosphere of subdivision 1 has 42 vertices
    bm = load_template()
    body = bm(body_pose=torch.full((1, 69), 0.1))
    export_mesh(tmp_path / "m.obj", body.vertices[0], bm.faces)
    mesh = trimesh.load(tmp_path / "m.obj", process=False)
    assert mesh.vertices.shape == (bm.num_vertices, 3)
    np.testing.assert_allclose(mesh.vertices, body.vertices[0].detach().numpy(), atol=1e-5)
