"""Disjoint appearance: train and test draw textures and garment patterns from disjoint
families (the procedural bank's families, DTD / folder categories, cloth patterns)."""

import cv2
import numpy as np
import pytest
import torch

from nbf.data import AugmentConfig, OcclusionConfig, PipelineConfig, SynthConfig, SynthPeople
from nbf.data import appearance, synth as synth_mod
from nbf.data.appearance import (CLOTH_PATTERNS, CLOTH_PLAIN, CLOTH_TEST_PATTERNS,
                                 CLOTH_TRAIN_PATTERNS, cloth_pattern_mask, sample_outfit)
from nbf.data.textures import (DTD_TEST_CATEGORIES, DTD_TRAIN_CATEGORIES, PROCEDURAL_FAMILIES,
                               PROCEDURAL_TEST_FAMILIES, PROCEDURAL_TRAIN_FAMILIES,
                               ImageFolderTextures, ProceduralTextureConfig, ProceduralTextures,
                               category_split, procedural_texture)

body_pkg = pytest.importorskip("nbf.body")
CROP = 64


@pytest.fixture(scope="module")
def body():
    return body_pkg.load_template()


def test_the_splits_share_no_family():
    assert not set(PROCEDURAL_TRAIN_FAMILIES) & set(PROCEDURAL_TEST_FAMILIES)
    assert len(set(PROCEDURAL_FAMILIES)) == len(PROCEDURAL_FAMILIES) == 16
    assert min(len(PROCEDURAL_TRAIN_FAMILIES), len(PROCEDURAL_TEST_FAMILIES)) >= 6
    assert not set(CLOTH_TRAIN_PATTERNS) & set(CLOTH_TEST_PATTERNS)
    assert CLOTH_PLAIN not in CLOTH_TRAIN_PATTERNS + CLOTH_TEST_PATTERNS
    assert not set(DTD_TRAIN_CATEGORIES) & set(DTD_TEST_CATEGORIES)
    assert all(category_split(c) == "test" for c in DTD_TEST_CATEGORIES)
    assert all(category_split(c) == "train" for c in DTD_TRAIN_CATEGORIES)


def test_every_family_and_pattern_has_structure():
    for fam in PROCEDURAL_FAMILIES:  # two colours blended: not a flat image
        tex = procedural_texture(np.random.default_rng(0), 96, fam)
        assert tex.shape == (96, 96, 3) and tex.std() > 10, fam
    with pytest.raises(ValueError, match="family"):
        procedural_texture(np.random.default_rng(0), 32, "paisley")
    u, v = torch.meshgrid(torch.linspace(0, 1, 50), torch.linspace(0, 1, 50), indexing="ij")
    for name in CLOTH_TRAIN_PATTERNS + CLOTH_TEST_PATTERNS:
        pid = torch.full((u.numel(),), CLOTH_PATTERNS.index(name))
        m = cloth_pattern_mask(pid, u.reshape(-1), v.reshape(-1),
                               torch.full((u.numel(),), 0.1))
        assert 0.15 < m.float().mean() < 0.85, name
    plain = cloth_pattern_mask(torch.zeros(u.numel(), dtype=torch.long), u.reshape(-1),
                               v.reshape(-1), torch.full((u.numel(),), 0.1))
    assert not plain.any()


def _instrument(monkeypatch, ds):
    """Record the family / category of every texture draw and the patterns of every outfit."""
    drawn, worn = [], []
    names = getattr(ds.textures, "families", None) or ds.textures.categories
    choose = ds.textures._choose

    def recording_choose(rng):
        i = choose(rng)
        drawn.append(names[i])
        return i

    def recording_outfit(*args, **kwargs):
        out = sample_outfit(*args, **kwargs)
        worn.extend(CLOTH_PATTERNS[p] for p in out.pattern)
        return out

    monkeypatch.setattr(ds.textures, "_choose", recording_choose)
    monkeypatch.setattr(synth_mod, "sample_outfit", recording_outfit)
    return drawn, worn


def _config(population, **kw):
    # every texture consumer on: background, occluders, augmentation fill, occlusion patch
    pipe = PipelineConfig(crop_size=CROP, augment=AugmentConfig(),
                          occlusion=OcclusionConfig(prob=1.0, size_range=(10, 20)))
    return SynthConfig(num_samples=6, seed=5, crop_size=CROP, occluder_prob=1.0,
                       population=population, pipeline=pipe, **kw)


@pytest.mark.parametrize("population,families", [
    ("test", PROCEDURAL_TEST_FAMILIES), ("train", PROCEDURAL_TRAIN_FAMILIES),
    ("template", PROCEDURAL_TRAIN_FAMILIES)])
def test_a_population_draws_only_its_split(monkeypatch, body, population, families):
    ds = SynthPeople(_config(population), body)
    assert set(ds.textures.families) == set(families)  # the bank holds the split only
    drawn, worn = _instrument(monkeypatch, ds)
    for i in range(len(ds)):
        ds[i]
    # per sample: background, 1-2 occluders, fill, patch
    assert len(drawn) >= 4 * len(ds) and set(drawn) <= set(families)
    patterns = CLOTH_TEST_PATTERNS if population == "test" else CLOTH_TRAIN_PATTERNS
    assert worn and set(worn) <= set(patterns) | {CLOTH_PLAIN}
    rng = np.random.default_rng(0)  # over many outfits every pattern of the split is worn
    many = {CLOTH_PATTERNS[p] for _ in range(100)
            for p in sample_outfit(rng, patterns=patterns).pattern}
    assert many == set(patterns) | {CLOTH_PLAIN}


def test_a_background_folder_splits_by_category(monkeypatch, tmp_path, body):
    own = [c for c in ("beach", "city", "forest", "indoor", "kitchen", "office", "park")]
    cats = ["banded", "dotted"] + own
    for k, cat in enumerate(cats):
        (tmp_path / cat).mkdir()
        cv2.imwrite(str(tmp_path / cat / "a.png"), np.full((32, 32, 3), 10 * k, np.uint8))
    cv2.imwrite(str(tmp_path / "loose.png"), np.zeros((32, 32, 3), np.uint8))
    every = ImageFolderTextures(tmp_path)
    assert set(every.categories) == set(cats) | {"loose"}
    test, train = (ImageFolderTextures(tmp_path, split=s) for s in ("test", "train"))
    assert "banded" in test.categories and "dotted" in train.categories
    assert not set(test.categories) & set(train.categories)
    assert set(test.categories) | set(train.categories) == set(every.categories)
    ds = SynthPeople(_config("test", background_dir=str(tmp_path)), body)
    assert ds.textures.categories == test.categories
    drawn, _ = _instrument(monkeypatch, ds)
    for i in range(3):
        ds[i]
    assert drawn and set(drawn) <= set(test.categories)


def test_bank_spreads_over_its_families():
    bank = ProceduralTextures(ProceduralTextureConfig(num_textures=16, size=32,
                                                      families=("dots", "rings")))
    assert bank.families.count("dots") == bank.families.count("rings") == 8
    with pytest.raises(ValueError, match="families"):
        ProceduralTextures(ProceduralTextureConfig(families=("dots", "nope")))
    with pytest.raises(ValueError, match="patterns"):
        sample_outfit(np.random.default_rng(0), patterns=("hstripes", "tartan"))
    assert appearance.CLOTH_PATTERNS[0] == CLOTH_PLAIN
