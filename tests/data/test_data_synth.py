"""The synthetic people engine: determinism, label consistency, workers, and the CLI."""


import cv2
import numpy as np
import pytest
import torch

from nbf.data import BodyDataset, PipelineConfig, SynthConfig, SynthPeople, load_spin_npz
from nbf.data.skeleton import SMPL_INDEX

body_pkg = pytest.importorskip("nbf.body")


@pytest.fixture(scope="module")
def body():
    return body_pkg.load_template()


@pytest.fixture(scope="module")
def synth(body):
    return SynthPeople(SynthConfig(num_samples=64, seed=11), body)


def test_same_seed_same_sample_other_seed_other_sample(body, synth):
    a = synth.render(5)
    b = SynthPeople(SynthConfig(num_samples=64, seed=11), body).render(5)
    c = SynthPeople(SynthConfig(num_samples=64, seed=12), body).render(5)
    for k in ("image", "pose", "betas", "keypoints2d", "silhouette"):
        assert np.array_equal(a[k], b[k]), k
    assert not np.array_equal(a["image"], c["image"])
    assert not np.array_equal(a["pose"], c["pose"])
    assert not np.array_equal(a["image"], synth.render(6)["image"])


def test_joints_without_rendering_are_the_rendered_ones(synth):
    people = SynthPeople(SynthConfig(num_samples=4, seed=3, population="test", crop_size=64))
    for data, i in ((synth, 7), (people, 2)):
        ref = data.render(i)
        joints, orient = data.skeleton(i)
        # the same float32 draw, the homogeneous column dropped: bit for bit
        np.testing.assert_array_equal(joints, ref["keypoints3d"][:, :3])
        np.testing.assert_array_equal(orient, ref["pose"][:3])
    assert not np.array_equal(people.skeleton(0)[0], people.skeleton(1)[0])
    with pytest.raises(IndexError):
        people.skeleton(4)


def test_labels_agree_with_each_other(body, synth):
    inside_frac = []
    for i in range(12):
        r = synth.render(i)
        K, sil = r["K"], r["silhouette"]
        assert K[0, 0] == pytest.approx(5000.0) and K[0, 2] == pytest.approx(159.5)
        # 2D joints are the projections of the 3D ones (float32: 1e-3 px)
        uv = r["smpl_joints3d"][:, :3] @ K.T
        assert np.allclose(uv[:, :2] / uv[:, 2:], r["smpl_joints2d"][:, :2], atol=1e-3)
        # docs/method.md §4: t_z = 2 f / (320 s); s was chosen so the body's larger side spans the
        # fill fraction of the crop (perspective changes it by the depth spread: < 3 %)
        s_wp = 2 * 5000.0 / (320 * r["transl"][2])
        side = max(r["bbox"][2] - r["bbox"][0], r["bbox"][3] - r["bbox"][1]) / 320
        assert 0.6 * 0.97 - 0.01 < side < 0.92 * 1.03 + 0.01
        assert 0.2 < s_wp < 3.0
        # re-posing the body model with the labels gives the 3D joints (float32 LBS: 1e-4 m)
        with torch.no_grad():
            out = body(betas=torch.from_numpy(r["betas"])[None],
                       global_orient=torch.from_numpy(r["pose"][:3])[None],
                       body_pose=torch.from_numpy(r["pose"][3:])[None],
                       transl=torch.from_numpy(r["transl"])[None])
        assert np.abs(out.joints[0].numpy() - r["smpl_joints3d"][:, :3]).max() < 1e-4
        # part map and silhouette cover the same pixels; the box bounds the silhouette
        assert np.array_equal(r["part_map"] > 0, sil > 0)
        ys, xs = np.nonzero(sil)
        assert list(r["bbox"]) == [xs.min(), ys.min(), xs.max(), ys.max()]
        # body parts sit where their joints are: the pelvis joint lands on the body
        x, y = np.round(r["smpl_joints2d"][SMPL_INDEX["pelvis"], :2]).astype(int)
        assert sil[np.clip(y, 0, 319), np.clip(x, 0, 319)] > 0
        # joints are inside the body: nearly all land on (a 2-px dilation of) the silhouette
        dil = cv2.dilate(sil, np.ones((5, 5), np.uint8))
        j = np.round(r["smpl_joints2d"][:, :2]).astype(int)
        ok = (j >= 0).all(1) & (j < 320).all(1)
        inside_frac.append(dil[j[ok, 1], j[ok, 0]].mean())
        # pose inside the limit table (it was sampled in Euler angles; just check it is finite)
        assert np.isfinite(r["pose"]).all() and r["pose"].shape == (72,)
    assert np.mean(inside_frac) > 0.97


def test_global_rotation_covers_the_circle(synth):
    yaws = np.array([synth.render(i)["yaw"] for i in range(24)])
    assert yaws.min() < -90 and yaws.max() > 90  # front and back views both present


def test_getitem_matches_the_dataset_layout_and_workers(synth):
    s = synth[3]
    assert s["image"].shape == (3, 320, 320) and s["keypoints2d"].shape == (14, 3)
    assert s["has_transl"] == 1 and s["has_camera"] == 1 and s["has_silhouette"] == 1
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(synth, [3, 4]), batch_size=2,
                                         num_workers=2)
    batch = next(iter(loader))
    assert torch.equal(batch["image"][0], s["image"])
    assert torch.equal(batch["pose"][1], synth[4]["pose"])


def test_occluders_hide_joints(body):
    ds = SynthPeople(SynthConfig(num_samples=8, seed=2, occluder_prob=1.0,
                                 occluder_size=(0.3, 0.5)), body)
    hidden = 0
    for i in range(8):
        r = ds.render(i)
        occ = r["occluder_mask"]
        assert occ.any()
        j = np.round(r["smpl_joints2d"][:, :2]).astype(int).clip(0, 319)
        under = occ[j[:, 1], j[:, 0]] > 0
        assert (r["smpl_joints2d"][under, 2] == 0).all()
        hidden += int(under.sum())
    assert hidden > 0
    assert np.array_equal(ds[3]["occlusion_mask"].numpy(), ds.render(3)["occluder_mask"])


def test_cli_writes_a_dataset_the_spin_loader_reads(tmp_path, body, monkeypatch):
    from nbf import cli
    monkeypatch.setattr(body_pkg, "load_template", lambda: body)
    out = tmp_path / "synth"
    assert cli.main(["data", "synth", "--out", str(out), "--num", "6", "--seed", "4",
                     "--population", "template",
                     "--preview", "4", "--quiet"]) == 0
    t = load_spin_npz(out / "annotations.npz")
    assert len(t) == 6 and t.mask_paths is not None
    ref = SynthPeople(SynthConfig(num_samples=6, seed=4), body).render(2)
    assert np.allclose(t.pose[2], ref["pose"]) and np.allclose(t.keypoints2d[2], ref["keypoints2d"])
    img = cv2.imread(t.image_paths[2])
    assert np.abs(img.astype(int) - ref["image"]).mean() < 3  # JPEG quality 95
    s = BodyDataset(t, PipelineConfig())[2]
    # real-format and on-the-fly samples share one layout: they batch together
    live = SynthPeople(SynthConfig(num_samples=6, seed=4), body)[2]
    assert set(s) == set(live)
    batch = torch.utils.data.default_collate([s, live])
    assert batch["image"].shape == (2, 3, 320, 320)
    assert np.allclose(s["keypoints2d"].numpy(), ref["keypoints2d"], atol=1e-3)
    assert np.array_equal(s["silhouette"].numpy(), ref["silhouette"])
    assert np.array_equal(s["occlusion_mask"].numpy(), ref["occluder_mask"])
    assert np.array_equal(s["part_map"].numpy(), ref["part_map"])
    sheet = cv2.imread(str(out / "preview.png"))
    assert sheet is not None and sheet.shape[0] >= 256
    bad = cli.main(["data", "preview", str(tmp_path / "missing.npz"), "--out",
                    str(tmp_path / "p.png")])
    assert bad == 2


def test_background_folder(tmp_path, body):
    for cat in ("banded", "dotted"):
        (tmp_path / cat).mkdir()
        img = np.zeros((64, 64, 3), np.uint8)
        img[:, :, 1] = 255  # pure green backgrounds
        cv2.imwrite(str(tmp_path / cat / "x.jpg"), img)
    ds = SynthPeople(SynthConfig(num_samples=2, seed=0, occluder_prob=0.0,
                                 background_dir=str(tmp_path)), body)
    r = ds.render(0)
    bg = r["image"][r["silhouette"] == 0].astype(int)
    # colour cast and desaturation keep green dominant; JPEG noise is small
    assert (bg[:, 1] > bg[:, 0] + 20).mean() > 0.95 and (bg[:, 1] > bg[:, 2] + 20).mean() > 0.95
