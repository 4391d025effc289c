"""Shipped populations: people who are not the template, posed by their own skeletons."""

import numpy as np
import pytest
import torch

from nbf.body import constants as C, load_template
from nbf.body import population as P
from nbf.body.population import BUILD_COMMAND, load_population
from nbf.data.synth import SynthConfig, SynthPeople

# float32 positions of order 1 m through 24 chained 4x4 products: rounding stays under 1e-5 m,
# far below every effect looked for here (millimetres).
POS_TOL = 1e-5
# a body exactly in the template's space projects onto it with a residual of float32 rounding
# (~1e-6 m); the shipped test people measured 4.0-8.7 mm joint / 4.9-9.3 mm surface (rest fit).
MIN_FIT_ERROR_MM = 2.0
MIN_RESIDUAL_MM = 2.0


@pytest.fixture(scope="module")
def test_pop():
    return load_population("test")


@pytest.fixture(scope="module")
def train_pop():
    return load_population("train")


@pytest.fixture(scope="module")
def template():
    return load_template(num_betas=16)


def test_assets_load_with_their_shapes(test_pop, train_pop, template):
    for pop in (test_pop, train_pop):
        P_, V = pop.num_bodies, pop.num_vertices
        assert V > 2 * template.num_vertices  # full resolution, not the template's decimation
        assert pop.rest_vertices.shape == (P_, V, 3) and pop.rest_joints.shape == (P_, 24, 3)
        assert pop.faces.shape[1] == 3 and int(pop.faces.max()) == V - 1
        assert pop.weights.shape == (V, 24)
        assert torch.allclose(pop.weights.sum(1), torch.ones(V), atol=1e-5)
        assert pop.betas_fit.shape == (P_, 10)
        assert pop.garment_sleeve.shape == (P_,) and pop.garment_leg.shape == (P_,)
        assert pop.vertex_parts.shape == (V,) and pop.template_vertex.shape == (V,)
        assert 0 <= int(pop.template_vertex.min()) and \
            int(pop.template_vertex.max()) < template.num_vertices
        # the template vertices are Anny vertices: each maps to itself
        assert torch.equal(pop.template_vertex[pop.template_anchor],
                           torch.arange(template.num_vertices))
    assert (test_pop.num_bodies, train_pop.num_bodies) == (16, 48)


def test_zero_pose_reproduces_the_rest_body(test_pop):
    idx = torch.tensor([0, 5, 5, 15])
    out = test_pop(idx, torch.zeros(4, 3), torch.zeros(4, 69))
    assert torch.allclose(out.joints, test_pop.rest_joints[idx], atol=POS_TOL)
    assert torch.allclose(out.vertices, test_pop.rest_vertices[idx], atol=POS_TOL)
    assert torch.allclose(out.joints_h36m[:, C.H36M_PELVIS], out.joints[:, 0], atol=POS_TOL)
    assert out.joints_lsp.shape == (4, 14, 3) and out.joints_h36m.shape == (4, 17, 3)
    # the head top lies above the head joint, the nose in front of it
    head = out.joints[:, C.SMPL_JOINT_NAMES.index("head")]
    top = out.joints_h36m[:, C.H36M_JOINT_NAMES.index("head_top")]
    nose = out.joints_h36m[:, C.H36M_JOINT_NAMES.index("nose")]
    assert (top[:, 1] > head[:, 1] + 0.05).all() and (nose[:, 2] > head[:, 2] + 0.05).all()


def test_bodies_are_not_in_the_template_shape_space(test_pop, template):
    # stored: the residual of the best template fit (10 betas, pose, translation)
    assert (test_pop.fit_error_mm["fit_surface_error_mm"] > MIN_FIT_ERROR_MM).all()
    assert (test_pop.fit_error_mm["fit_joint_error_mm"] > MIN_FIT_ERROR_MM).all()
    # independent: least-squares projection of the rest body onto all 16 components and a
    # translation (both T-posed) leaves millimetres, while a template body leaves ~nothing
    basis = torch.cat([template.shapedirs.reshape(-1, 16).double(),
                       torch.eye(3).repeat(template.num_vertices, 1).double()], 1)
    dev = test_pop.rest_vertices[:, test_pop.template_anchor].double() - template.v_template
    own = (template.shapedirs.double() @ torch.randn(16).double()).reshape(1, -1)
    targets = torch.cat([dev.reshape(test_pop.num_bodies, -1), own])
    coef = torch.linalg.lstsq(basis, targets.T).solution
    rms = 1000 * (targets.T - basis @ coef).pow(2).reshape(-1, 3, targets.shape[0]) \
        .sum(1).mean(0).sqrt()
    assert (rms[:-1] > MIN_RESIDUAL_MM).all()
    assert rms[-1] < 1e-3


def test_train_and_test_bodies_are_disjoint(test_pop, train_pop):
    a = test_pop.rest_vertices.reshape(test_pop.num_bodies, -1)
    b = train_pop.rest_vertices.reshape(train_pop.num_bodies, -1)
    gap = (a[:, None] - b[None]).abs().amax(-1)  # worst vertex difference of each pair (m)
    assert gap.min() > 0.01
    within = (a[:, None] - a[None]).abs().amax(-1) + torch.eye(a.shape[0])
    assert within.min() > 0.01  # no body repeated inside a split either


def test_posing_is_batched_and_differentiable(test_pop):
    g = torch.Generator().manual_seed(0)
    idx = torch.tensor([3, 1, 3])
    orient = (0.5 * torch.randn(3, 3, generator=g)).requires_grad_(True)
    pose = (0.3 * torch.randn(3, 69, generator=g)).requires_grad_(True)
    transl = torch.randn(3, 3, generator=g)
    out = test_pop(idx, orient, pose, transl)
    for i in range(3):
        one = test_pop(idx[i:i + 1], orient[i:i + 1], pose[i:i + 1], transl[i:i + 1])
        assert torch.allclose(one.vertices[0], out.vertices[i], atol=POS_TOL)
    # different bodies in one pose differ; the same body in one batch twice does not mix
    other = test_pop(torch.tensor([1, 1, 1]), orient, pose, transl)
    assert (other.joints[0] - out.joints[0]).norm(dim=-1).max() > 0.005
    (out.vertices.square().sum() + out.joints_lsp.sum()).backward()
    assert orient.grad.abs().sum() > 0 and pose.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="body_index"):
        test_pop(torch.tensor([0.0]), orient[:1], pose[:1])


def test_template_population_keeps_the_engines_draw(template):
    pop = load_population("template")
    body = pop.sample(np.random.default_rng(3))
    ref = np.clip(np.random.default_rng(3).normal(0, 1.0, 10), -2.5, 2.5)
    assert body.index == -1 and body.sleeve is None
    assert np.allclose(body.betas, ref)
    assert torch.equal(pop.template_vertex, torch.arange(template.num_vertices))


def test_bad_names_and_missing_assets(monkeypatch, tmp_path):
    with pytest.raises(ValueError, match="population"):
        load_population("validation")
    with pytest.raises(ValueError, match="population"):
        SynthPeople(SynthConfig(population="tests"))
    monkeypatch.setattr(P, "ASSET_DIR", str(tmp_path))
    with pytest.raises(FileNotFoundError, match=BUILD_COMMAND):
        load_population("test")


def test_synth_test_people_render_with_their_own_joints():
    ds = SynthPeople(SynthConfig(num_samples=2, seed=1, population="test", occluder_prob=0.0))
    assert ds.population.num_bodies == 16
    for i in range(2):
        r = ds.render(i)
        sil = r["silhouette"] > 0
        kp = r["smpl_joints2d"]
        on = kp[:, 2] > 0
        assert on.sum() >= 20
        # joints lie inside the body, so they project onto its silhouette (1 px of rounding)
        grown = np.zeros_like(sil)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                grown |= np.roll(np.roll(sil, dy, 0), dx, 1)
        ix = np.round(kp[on, :2]).astype(int)
        assert grown[ix[:, 1], ix[:, 0]].all()
        # the β label is a fitted template β of one of the population's bodies
        assert any(np.allclose(r["betas"], b) for b in ds.population.betas_fit.numpy())
