"""Feature-map training labels from the engine's z-buffer: a hand case, the engine, and the
surface map through flip / rotation augmentation."""

import types

import numpy as np
import pytest
import torch

from nbf.body import load_template
from nbf.body.symmetry import template_mirror_permutation, vertex_mirror_permutation
from nbf.camera import feature_map_intrinsics, intrinsics_from_matrix
from nbf.data import PipelineConfig, SynthConfig, SynthPeople
from nbf.data.pipeline import AugmentConfig, process
from nbf.nbv import NeuralBodyVolume
from nbf.nbv.labels import block_majority, feature_labels


@pytest.fixture(scope="module")
def bm():
    return load_template()


@pytest.fixture(scope="module")
def nbv(bm):
    return NeuralBodyVolume.from_body_model(bm)


@pytest.fixture(scope="module")
def synth(bm):
    return SynthPeople(SynthConfig(num_samples=8, seed=3, occluder_prob=1.0), bm)


def _stub_nbv():
    """Five vertices in four kernels (kernel 3 holds none), fixed orientation bins."""
    return types.SimpleNamespace(
        vertex_kernel=torch.tensor([0, 1, 1, 2, 2]), num_kernels=4,
        rest_means=torch.zeros(4, 3),
        orientation_labels=lambda joints: torch.tensor([[3, 1, 2, 0]]).expand(len(joints), -1))


def test_hand_constructed_case():
    surface = torch.tensor([[0, 1, -1, -1],
                            [2, 3, -1, 4],
                            [3, 3, 4, 4],
                            [-1, 3, 0, 0]], dtype=torch.int16)
    occ = torch.tensor([[1, 1, 1, 1],
                        [0, 0, 1, 0],
                        [1, 1, 0, 0],
                        [1, 1, 0, 0]], dtype=torch.uint8)
    # sample 2: all background, half occluded (exactly half is not a majority)
    surface = torch.stack([surface, torch.full_like(surface, -1)])
    occ = torch.stack([occ, torch.tensor([[1, 0, 1, 0], [0, 1, 0, 1]] * 2, dtype=torch.uint8)])
    lab = feature_labels(_stub_nbv(), surface, occ, torch.zeros(2, 24, 3), stride=2)
    # block (0,0): kernels 0,1,1,2 → 1; (0,1): 1 of 4 foreground → background;
    # (1,0): 2,2,2 of 4 → 2; (1,1): kernels 2,2,0,0 tie → the smaller, 0
    assert lab.kernel_map.tolist() == [[[1, -1], [2, 0]], [[-1, -1], [-1, -1]]]
    assert lab.orientation_map.tolist() == [[[1, -1], [2, 3]], [[-1, -1], [-1, -1]]]
    # occluded: 2 of 4 (no), 3 of 4 (yes), 4 of 4 (yes), 0 of 4 (no)
    assert lab.occluded_map.tolist() == [[[False, True], [True, False]],
                                         [[False, False], [False, False]]]
    # kernel 2 is labelled only under an occluder; kernel 3 nowhere
    assert lab.kernel_visible.tolist() == [[True, True, False, False], [False] * 4]
    assert lab.orientation_labels.tolist() == [[3, 1, 2, 0]] * 2


def test_bad_arguments_raise():
    s = torch.full((1, 8, 8), -1, dtype=torch.int16)
    with pytest.raises(ValueError, match="stride"):
        feature_labels(_stub_nbv(), s, torch.zeros(1, 8, 8), torch.zeros(1, 24, 3), stride=3)
    with pytest.raises(ValueError, match="occlusion_mask"):
        feature_labels(_stub_nbv(), s, torch.zeros(1, 8, 4), torch.zeros(1, 24, 3))
    with pytest.raises(ValueError, match="vertex"):
        feature_labels(_stub_nbv(), s + 6, torch.zeros(1, 8, 8), torch.zeros(1, 24, 3))


def _batch(synth, n):
    rs = [synth.render(i) for i in range(n)]
    t = lambda k: torch.from_numpy(np.stack([r[k] for r in rs]))  # noqa: E731
    return rs, t


def test_engine_labels_agree_with_the_mesh(nbv, synth):
    rs, t = _batch(synth, 4)
    sil, occ = t("silhouette"), t("occluder_mask")
    surface = t("surface_map")
    assert surface.dtype == torch.int16
    assert torch.equal(surface >= 0, sil > 0)  # the map covers exactly the silhouette
    joints = t("smpl_joints3d")[..., :3]
    lab = feature_labels(nbv, surface, occ, joints)
    assert lab.kernel_map.shape == (4, 80, 80)
    # the label foreground is the 320 silhouette by the block rule, so inside it
    assert torch.equal(lab.foreground, block_majority(sil, 4))
    assert torch.equal(lab.occluded_map, block_majority(occ, 4))
    assert torch.equal(lab.orientation_map[lab.foreground],
                       nbv.orientation_labels(joints).gather(1, lab.kernel_map.clamp_min(0)
                                                             .flatten(1)).view_as(lab.kernel_map)
                       [lab.foreground])
    assert (lab.orientation_map[~lab.foreground] == -1).all()
    # independent geometry: the labelled kernel's posed centre projects near its feature pixel
    # (a kernel cell is ~5 cm across, about 2 feature pixels at these scales)
    pose, betas, transl = t("pose"), t("betas"), t("transl")
    with torch.no_grad():
        out = nbv(betas=betas, global_orient=pose[:, :3], body_pose=pose[:, 3:], transl=transl)
    intr = feature_map_intrinsics(intrinsics_from_matrix(t("K")))
    b, i, j = torch.nonzero(lab.foreground, as_tuple=True)
    mu = out.means[b, lab.kernel_map[b, i, j]]
    u = intr[b, 0] * mu[:, 0] / mu[:, 2] + intr[b, 2]
    v = intr[b, 1] * mu[:, 1] / mu[:, 2] + intr[b, 3]
    dist = torch.hypot(u - j, v - i)
    assert dist.median() < 1.0 and torch.quantile(dist, 0.99) < 3.0, dist.median()
    # visible kernels: labelled somewhere unoccluded; and some kernels are hidden by occluders
    seen = lab.foreground & ~lab.occluded_map
    for s in range(4):
        ks = torch.unique(lab.kernel_map[s][seen[s]])
        assert torch.equal(torch.nonzero(lab.kernel_visible[s]).squeeze(1), ks)
    assert (lab.foreground & lab.occluded_map).any()


def test_mirror_permutation_is_an_involution(bm):
    perm = template_mirror_permutation()
    v = bm.v_template.double().numpy()
    assert np.array_equal(perm[perm], np.arange(len(perm)))
    np.testing.assert_allclose(v[perm], v * [-1, 1, 1], atol=1e-6)  # exact mirror, float32
    assert np.array_equal(vertex_mirror_permutation(v), perm)
    assert (perm != np.arange(len(perm))).mean() > 0.9  # most vertices are off the mid-plane


def _augmented(synth, i, flip, rotation, seed=0):
    aug = AugmentConfig(flip_prob=float(flip), rotation_deg=abs(rotation) or 0.0,
                        rotation_prob=1.0 if rotation else 0.0, scale_jitter=0.0,
                        color_noise=0.0, background_fill_prob=0.0)
    cfg = PipelineConfig(augment=aug, normalize=False)
    return process(synth.raw_sample(i), cfg, np.random.default_rng(seed), synth.textures,
                   surface_mirror=synth.surface_mirror)


def test_surface_map_survives_flip(synth):
    for i in range(2):
        plain = _augmented(synth, i, False, 0.0)["surface_map"]
        flipped = _augmented(synth, i, True, 0.0)["surface_map"]
        assert np.array_equal(plain, synth.render(i)["surface_map"])  # identity crop
        mirror = synth.surface_mirror
        want = np.where(plain >= 0, mirror[np.maximum(plain, 0)], -1)[:, ::-1]
        assert np.array_equal(flipped, want)


def _projection_error(bm, s, surface):
    """Median distance (px) from each pixel to the projection of the vertex ``surface`` names
    there, the body posed with the sample's (augmented) labels and camera."""
    with torch.no_grad():
        verts = bm(betas=torch.from_numpy(s["betas"])[None],
                   global_orient=torch.from_numpy(s["pose"][:3])[None],
                   body_pose=torch.from_numpy(s["pose"][3:])[None],
                   transl=torch.from_numpy(s["transl"])[None]).vertices[0].numpy()
    ys, xs = np.nonzero(surface >= 0)
    uvw = verts[surface[ys, xs]] @ s["K"].T
    return float(np.median(np.hypot(uvw[:, 0] / uvw[:, 2] - xs, uvw[:, 1] / uvw[:, 2] - ys)))


@pytest.mark.parametrize("flip", [False, True])
def test_surface_map_follows_the_augmented_geometry(bm, synth, flip):
    """After rotation (and flip) the vertex named at a pixel, posed with the augmented labels
    and projected with the augmented camera, lands where it did before augmentation."""
    before = _projection_error(bm, _augmented(synth, 1, False, 0.0), synth.render(1)["surface_map"])
    # the visible face's nearest vertex is up to a face's size away (measured median 1.7 px)
    assert before < 2.5
    s = _augmented(synth, 1, flip, 25.0, seed=3)  # this stream draws a 50° rotation
    assert abs(float(s["rotation"])) > 40 and bool(s["flipped"]) == flip
    assert abs(_projection_error(bm, s, s["surface_map"]) - before) < 0.3
    if flip:  # ids not mirrored: the left arm's vertices named on the right arm
        unmirrored = s["surface_map"].copy()
        fg = unmirrored >= 0
        unmirrored[fg] = synth.surface_mirror[unmirrored[fg]]
        assert _projection_error(bm, s, unmirrored) > 5 * before


def test_sources_without_a_map_give_minus_one():
    from nbf.data.pipeline import make_raw_sample

    raw = make_raw_sample(np.zeros((64, 64, 3), np.uint8), (31.5, 31.5), 64.0,
                          keypoints2d=np.zeros((14, 3), np.float32))
    out = process(raw, PipelineConfig(crop_size=32, augment=AugmentConfig(flip_prob=1.0)),
                  np.random.default_rng(0))
    assert out["surface_map"].shape == (32, 32) and (out["surface_map"] == -1).all()
    assert out["surface_map"].dtype == np.int16


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_labels_on_cuda_match_cpu(nbv, synth):
    _, t = _batch(synth, 2)
    args = (t("surface_map"), t("occluder_mask"), t("smpl_joints3d")[..., :3])
    cpu = feature_labels(nbv, *args)
    gpu = feature_labels(nbv.cuda(), *(a.cuda() for a in args))
    nbv.cpu()
    for name in ("kernel_map", "orientation_map", "occluded_map", "kernel_visible",
                 "orientation_labels"):
        assert torch.equal(getattr(gpu, name).cpu(), getattr(cpu, name)), name
