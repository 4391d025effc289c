"""Pre-rendered shards of the synthetic engine: write / read round trip, the loader against the
engine, crash safety, clear errors; and batch collation of every sample key."""

import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from nbf.data import BodyDataset, PipelineConfig, SynthConfig, SynthPeople, load_spin_npz
from nbf.data.export import write_synthetic_dataset

body_pkg = pytest.importorskip("nbf.body")

CROP = 64
#: keys that hold one number per sample: they must batch to [B]
SCALAR_KEYS = ("has_smpl", "has_keypoints3d", "has_smpl_joints", "has_transl", "has_camera",
               "has_silhouette", "box_size", "rotation", "flipped", "index")


@pytest.fixture(scope="module")
def body():
    return body_pkg.load_template()


def _config(**kw):
    kw.setdefault("pipeline", PipelineConfig(crop_size=CROP))
    return SynthConfig(num_samples=6, seed=3, crop_size=CROP, **kw)


def _assert_collates_per_key(samples):
    batch = default_collate(samples)
    assert set(batch) == set(samples[0])
    for key, value in batch.items():
        assert value.shape == (len(samples),) + samples[0][key].shape, key
    for key in SCALAR_KEYS:
        assert samples[0][key].shape == () and batch[key].shape == (len(samples),), key


def test_every_key_collates_to_batch_by_sample_shape(tmp_path, body):
    synth = SynthPeople(_config(), body)
    _assert_collates_per_key([synth[0], synth[1]])
    ann = write_synthetic_dataset(tmp_path / "spin", 2, 0, _config(), body_model=body,
                                  preview_count=0, show_progress=False)
    real = BodyDataset(load_spin_npz(ann), PipelineConfig(crop_size=CROP))
    _assert_collates_per_key([real[0], real[1]])
    _assert_collates_per_key([real[0], synth[1]])  # the two sources batch together


# --------------------------------------------------------------------------- shards

from nbf.data import AugmentConfig, DataFormatError, OcclusionConfig, ShardDataset  # noqa: E402
from nbf.data import shards as shards_mod  # noqa: E402
from nbf.data.shards import INDEX_FILE, write_shards  # noqa: E402

SHARD_SIZE = 4  # 6 samples: a full shard and a partial one


def _augmented():
    return PipelineConfig(crop_size=CROP, augment=AugmentConfig(),
                          occlusion=OcclusionConfig(prob=0.5, size_range=(8, 20)))


class _WithSurfaceMap(SynthPeople):
    """The engine plus a label it does not make yet (``surface_map`` int16 [S, S], as another
    helper adds it): the writer must carry it without knowing its name."""

    def render(self, index):
        r = super().render(index)
        r["surface_map"] = (r["part_map"].astype(np.int16) * 100 - 1)
        return r


@pytest.fixture(scope="module")
def engine(body):
    return _WithSurfaceMap(_config(population="test", pipeline=_augmented()), body)


@pytest.fixture(scope="module")
def written(tmp_path_factory, engine):
    root = tmp_path_factory.mktemp("shards")
    write_shards(root, 6, engine.config, shard_size=SHARD_SIZE, show_progress=False,
                 engine=engine)
    return root


def test_round_trip_equals_the_engine_bit_for_bit(written, engine):
    ds = ShardDataset(written)
    assert len(ds) == 6 and sorted(p.name for p in written.glob("shard_*")) == \
        ["shard_00000", "shard_00001"]
    assert ds.config == engine.config  # the index restores the full config
    for i in range(6):
        stored, ref = ds.raw(i), engine.render(i)
        assert set(stored) == set(ref) and "surface_map" in stored
        for key, value in ref.items():
            got = stored[key]
            if isinstance(value, str):
                assert got == value, key
            else:
                assert np.asarray(got).dtype == np.asarray(value).dtype, key
                assert np.array_equal(got, value), key
    assert isinstance(np.load(written / "shard_00000" / "image.npy", mmap_mode="r"), np.memmap)


def test_loader_samples_equal_the_engine_samples(written, engine):
    ds = ShardDataset(written)
    for epoch in (0, 1):
        ds.set_epoch(epoch)
        engine.set_epoch(epoch)
        for i in (0, 5):
            a, b = ds[i], engine[i]
            assert set(a) == set(b)
            for key in a:
                assert torch.equal(a[key], b[key]), (epoch, i, key)
    assert not torch.equal(ds[5]["image"], (ds.set_epoch(0), ds[5])[1]["image"])
    loader = torch.utils.data.DataLoader(ds, batch_size=3, num_workers=2)
    batch = next(iter(loader))
    assert torch.equal(batch["image"][2], ds[2]["image"])
    _assert_collates_per_key([ds[0], ds[1]])


def test_a_crashed_write_leaves_no_half_shard_and_resumes(tmp_path, engine, monkeypatch):
    calls = []
    render = engine.render

    def crash_at_5(index):
        calls.append(index)
        if index == 5:
            raise RuntimeError("simulated crash")
        return render(index)

    monkeypatch.setattr(engine, "render", crash_at_5)
    with pytest.raises(RuntimeError, match="simulated"):
        write_shards(tmp_path, 6, engine.config, shard_size=SHARD_SIZE, show_progress=False,
                     engine=engine)
    assert (tmp_path / "shard_00000" / "meta.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [INDEX_FILE, "shard_00000"]
    with pytest.raises(DataFormatError, match="incomplete"):
        ShardDataset(tmp_path)
    (tmp_path / "shard_00001.tmp-99999").mkdir()  # what a killed process leaves
    (tmp_path / "shard_00001.tmp-99999" / "image.npy").write_bytes(b"half")
    monkeypatch.setattr(engine, "render", render)
    calls.clear()
    monkeypatch.setattr(engine, "render", lambda i: (calls.append(i), render(i))[1])
    write_shards(tmp_path, 6, engine.config, shard_size=SHARD_SIZE, show_progress=False,
                 engine=engine)
    assert calls == [4, 5]  # only the missing shard was rendered
    assert sorted(p.name for p in tmp_path.iterdir()) == [INDEX_FILE, "shard_00000",
                                                          "shard_00001"]
    ds = ShardDataset(tmp_path)
    assert np.array_equal(ds.raw(5)["image"], render(5)["image"])
    with pytest.raises(DataFormatError, match="another shard set"):
        write_shards(tmp_path, 6, engine.config, shard_size=3, show_progress=False,
                     engine=engine)


def _copy(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst


def test_a_missing_or_corrupt_file_names_itself(tmp_path, written):
    missing = _copy(written, tmp_path / "missing")
    (missing / "shard_00001" / "part_map.npy").unlink()
    with pytest.raises(DataFormatError, match="shard_00001/part_map.npy"):
        ShardDataset(missing)
    truncated = _copy(written, tmp_path / "truncated")
    path = truncated / "shard_00000" / "image.npy"
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(DataFormatError, match="shard_00000/image.npy"):
        ShardDataset(truncated)
    garbled = _copy(written, tmp_path / "garbled")
    path = garbled / "shard_00000" / "silhouette.npy"
    path.write_bytes(b"\0" * path.stat().st_size)  # right size, no npy header
    with pytest.raises(DataFormatError, match="shard_00000/silhouette.npy"):
        ShardDataset(garbled)
    bad_index = _copy(written, tmp_path / "bad_index")
    (bad_index / INDEX_FILE).write_text("{not json")
    with pytest.raises(DataFormatError, match="index.json"):
        ShardDataset(bad_index)
    with pytest.raises(DataFormatError, match="does not exist"):
        ShardDataset(tmp_path / "nowhere")


def test_the_cli_writes_shards(tmp_path, body, monkeypatch):
    from nbf import cli
    monkeypatch.setattr(body_pkg, "load_template", lambda: body)
    out = tmp_path / "cli"
    assert cli.main(["data", "synth", "--shards", str(out), "--num", "3", "--seed", "4",
                     "--crop-size", str(CROP), "--shard-size", "2", "--population", "test",
                     "--quiet"]) == 0
    ds = ShardDataset(out, pipeline=PipelineConfig(crop_size=CROP))
    assert len(ds) == 3 and ds.config.population == "test" and ds.config.seed == 4
    ref = SynthPeople(ds.config)  # the test population's own people, as the CLI rendered them
    assert np.array_equal(ds.raw(2)["image"], ref.render(2)["image"])
    assert shards_mod.read_index(out)["population"] == "test"


def test_normalize_batch_matches_the_per_sample_normalization():
    from nbf.data.pipeline import normalize_batch, normalize_image
    img = np.random.default_rng(0).integers(0, 256, (2, 5, 7, 3), dtype=np.uint8)
    got = normalize_batch(torch.from_numpy(img)).numpy()
    assert got.shape == (2, 3, 5, 7) and got.dtype == np.float32
    assert np.array_equal(got[1], normalize_image(img[1]))  # the same table: exact
    with pytest.raises(ValueError, match="uint8"):
        normalize_batch(torch.zeros(1, 5, 7, 3))
