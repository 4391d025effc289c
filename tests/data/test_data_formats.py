"""The real formats' readers on small files written here, and their errors on bad input."""

import json
import pickle

import cv2
import numpy as np
import pytest
import torch

from nbf.data import (BodyDataset, DataFormatError, PipelineConfig, load_3doh50k_json,
                      load_3dpw_pkl, load_humandata_npz, load_spin_npz, write_spin_npz)
from nbf.data.geometry import axis_angle_to_matrix
from nbf.data.skeleton import HUMAN_DATA_INDEX, HUMAN_DATA_LSP_NAMES, LSP_INDEX


def _image(path, h=240, w=320, value=128):
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.full((h, w, 3), value, np.uint8)
    cv2.circle(img, (w // 2, h // 2), 30, (0, 0, 255), -1)
    assert cv2.imwrite(str(path), img)


def _spin_file(tmp_path, n=3, **override):
    rng = np.random.default_rng(0)
    for i in range(n):
        _image(tmp_path / "images" / f"{i}.jpg")
    part = np.zeros((n, 24, 3), np.float32)
    part[:, :14, :2] = rng.uniform(100, 200, (n, 14, 2))
    part[:, :14, 2] = 1
    data = dict(imgname=np.array([f"images/{i}.jpg" for i in range(n)]),
                center=np.tile([160.0, 120.0], (n, 1)), scale=np.full(n, 1.0),
                part=part, S=np.concatenate([rng.normal(size=(n, 24, 3)), np.ones((n, 24, 1))], 2),
                pose=rng.normal(0, 0.2, (n, 72)), shape=rng.normal(size=(n, 10)),
                has_smpl=np.ones(n))
    data.update(override)
    data = {k: v for k, v in data.items() if v is not None}
    path = tmp_path / "spin.npz"
    np.savez(path, **data)
    return path, data


def test_spin_npz_reads_back_and_feeds_the_dataset(tmp_path):
    path, data = _spin_file(tmp_path)
    t = load_spin_npz(path)
    assert len(t) == 3 and t.box_size[0] == pytest.approx(200.0)
    assert np.allclose(t.keypoints2d, data["part"][:, :14])
    assert np.allclose(t.keypoints3d, data["S"][:, :14])
    assert np.allclose(t.pose, data["pose"]) and np.allclose(t.betas, data["shape"])
    ds = BodyDataset(t, PipelineConfig(crop_size=64))
    s = ds[1]
    assert s["image"].shape == (3, 64, 64) and s["image"].dtype == torch.float32
    assert s["has_smpl"] == 1 and s["has_keypoints3d"] == 1 and s["has_transl"] == 0
    # the box (side 200 around (160, 120)) maps onto the crop [-0.5, 63.5] at scale 64/200
    kp = data["part"][1, :14, :2]
    assert np.allclose(s["keypoints2d"][:, :2].numpy(), (kp - [160, 120]) * 0.32 + 31.5,
                       atol=1e-3)
    batch = torch.utils.data.default_collate([ds[0], ds[2]])
    assert batch["image"].shape == (2, 3, 64, 64)


def test_spin_writer_round_trip(tmp_path):
    path, _ = _spin_file(tmp_path)
    t = load_spin_npz(path)
    out = tmp_path / "again.npz"
    write_spin_npz(out, t, tmp_path, extra={"tag": np.arange(3)})
    t2 = load_spin_npz(out)
    assert t2.image_paths == t.image_paths
    for key in ("center", "box_size", "keypoints2d", "keypoints3d", "pose", "betas"):
        assert np.allclose(getattr(t2, key), getattr(t, key))
    assert np.array_equal(np.load(out)["tag"], np.arange(3))


@pytest.mark.parametrize("key,bad", [("pose", np.zeros((2, 72))), ("center", np.zeros((3, 3))),
                                     ("part", np.zeros((3, 17, 3))), ("scale", np.zeros(4))])
def test_spin_wrong_length_or_shape_names_the_key(tmp_path, key, bad):
    path, _ = _spin_file(tmp_path, **{key: bad})
    with pytest.raises(DataFormatError, match=f"'{key}'") as err:
        load_spin_npz(path)
    assert "spin.npz" in str(err.value)


def test_missing_files_and_keys_and_corrupt_images(tmp_path):
    with pytest.raises(DataFormatError, match="nope.npz"):
        load_spin_npz(tmp_path / "nope.npz")
    path, _ = _spin_file(tmp_path, center=None)
    with pytest.raises(DataFormatError, match="missing key 'center'"):
        load_spin_npz(path)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DataFormatError, match="junk.npz"):
        load_spin_npz(tmp_path / "junk.npz")
    path, _ = _spin_file(tmp_path)
    (tmp_path / "images" / "1.jpg").write_bytes(b"\xff\xd8 truncated")
    (tmp_path / "images" / "2.jpg").unlink()
    ds = BodyDataset(load_spin_npz(path))
    ds[0]
    with pytest.raises(DataFormatError, match=r"1\.jpg.*sample 1"):
        ds[1]
    with pytest.raises(DataFormatError, match=r"2\.jpg does not exist.*sample 2"):
        ds[2]
    assert len(ds) == 3  # nothing dropped


def _humandata(tmp_path, n=4, compressed=False):
    rng = np.random.default_rng(1)
    for i in range(n):
        _image(tmp_path / "imgs" / f"{i}.png")
    kp = np.zeros((n, 190, 3), np.float32)
    kp[..., :2] = rng.uniform(0, 300, (n, 190, 2))
    kp[..., 2] = 1
    mask = np.zeros(190, np.uint8)
    used = [HUMAN_DATA_INDEX[name] for name in HUMAN_DATA_LSP_NAMES] + list(range(22))
    mask[used] = 1
    smpl = dict(global_orient=rng.normal(size=(n, 3)), body_pose=rng.normal(size=(n, 23, 3)),
                betas=rng.normal(size=(n, 10)), transl=rng.normal(size=(n, 3)))
    data = dict(image_path=np.array([f"imgs/{i}.png" for i in range(n)]),
                bbox_xywh=np.tile([10.0, 20.0, 100.0, 150.0, 1.0], (n, 1)),
                keypoints2d=kp[:, mask.astype(bool)] if compressed else kp,
                keypoints2d_mask=mask, smpl=np.array(smpl, dtype=object),
                meta=np.array({"gender": np.array(["m", "f", "m", "f"][:n])}, dtype=object),
                __keypoints_compressed__=np.array(compressed), __data_len__=np.array(n),
                config=np.array("test"))
    path = tmp_path / "hd.npz"
    np.savez(path, **data)
    return path, kp, smpl


@pytest.mark.parametrize("compressed", [False, True])
def test_humandata_npz(tmp_path, compressed):
    path, kp, smpl = _humandata(tmp_path, compressed=compressed)
    t = load_humandata_npz(path)
    assert len(t) == 4 and t.gender == ["m", "f", "m", "f"]
    assert np.allclose(t.center[0], [60, 95]) and t.box_size[0] == 150
    i = LSP_INDEX["head_top"]
    assert np.allclose(t.keypoints2d[:, i], kp[:, HUMAN_DATA_INDEX["headtop"]])
    assert np.allclose(t.smpl_joints2d[:, 0], kp[:, 0])
    assert np.allclose(t.pose[:, 3:], smpl["body_pose"].reshape(4, 69))
    assert np.allclose(t.transl, smpl["transl"])
    BodyDataset(t)[3]


def test_humandata_bad_lengths(tmp_path):
    path, _, smpl = _humandata(tmp_path)
    d = dict(np.load(path, allow_pickle=True))
    d["bbox_xywh"] = d["bbox_xywh"][:3]
    np.savez(path, **d)
    with pytest.raises(DataFormatError, match="'bbox_xywh' has 3 rows, expected 4"):
        load_humandata_npz(path)
    path, _, smpl = _humandata(tmp_path)
    d = dict(np.load(path, allow_pickle=True))
    smpl["betas"] = smpl["betas"][:2]
    d["smpl"] = np.array(smpl, dtype=object)
    np.savez(path, **d)
    with pytest.raises(DataFormatError, match="'betas'"):
        load_humandata_npz(path)


def _pw3d(tmp_path, frames=3, actors=2):
    rng = np.random.default_rng(2)
    root = tmp_path / "3DPW"
    for f in range(frames):
        _image(root / "imageFiles" / "courtyard_test_00" / f"image_{f:05d}.jpg", 480, 270)
    cam = np.tile(np.eye(4), (frames, 1, 1))
    ang = rng.normal(0, 0.3, (frames, 3))
    cam[:, :3, :3] = axis_angle_to_matrix(ang)
    cam[:, :3, 3] = [0.1, 0.2, 4.0]
    poses2d = rng.uniform(50, 200, (frames, 3, 18))
    poses2d[:, 2] = 0.8
    data = {
        "sequence": "courtyard_test_00", "img_frame_ids": np.arange(frames),
        "poses": [rng.normal(0, 0.2, (frames, 72)) for _ in range(actors)],
        "betas": [rng.normal(size=10) for _ in range(actors)],
        "trans": [rng.normal(size=(frames, 3)) for _ in range(actors)],
        "cam_poses": cam, "cam_intrinsics": np.array([[1960, 0, 540], [0, 1969, 960], [0, 0, 1.0]]),
        "jointPositions": [rng.normal(0, 0.5, (frames, 72)) for _ in range(actors)],
        "poses2d": [poses2d.copy() for _ in range(actors)],
        "campose_valid": [np.array([1, 0, 1][:frames]) for _ in range(actors)],
        "genders": ["m", "f"][:actors],
    }
    path = root / "sequenceFiles" / "test" / "courtyard_test_00.pkl"
    path.parent.mkdir(parents=True)
    with open(path, "wb") as f:
        pickle.dump(data, f, protocol=2)
    return path, data


def test_3dpw_pkl_rows_camera_frame_and_no_silent_drops(tmp_path):
    path, data = _pw3d(tmp_path)
    t = load_3dpw_pkl(path)
    assert len(t) == 6 and t.extra["dropped"] == 0
    assert t.image_paths[1].endswith("imageFiles/courtyard_test_00/image_00001.jpg")
    assert list(t.has_smpl) == [1, 0, 1, 1, 0, 1] and t.gender[3] == "f"
    R, T = data["cam_poses"][2][:3, :3], data["cam_poses"][2][:3, 3]
    jw = data["jointPositions"][0][2].reshape(24, 3)
    assert np.allclose(t.smpl_joints3d[2, :, :3], jw @ R.T + T, atol=1e-5)
    go = axis_angle_to_matrix(t.pose[2, :3].astype(np.float64))
    assert np.allclose(go, R @ axis_angle_to_matrix(data["poses"][0][2, :3]), atol=1e-5)
    # COCO-18 → LSP: right ankle is COCO index 10; LSP head top is not in COCO-18
    assert np.allclose(t.keypoints2d[0, 0, :2], data["poses2d"][0][0, :2, 10])
    assert t.keypoints2d[0, 13, 2] == 0
    kept = load_3dpw_pkl(path, drop_invalid=True)
    assert len(kept) == 4 and kept.extra["dropped"] == 2
    BodyDataset(t, PipelineConfig(crop_size=32))[0]


def test_3dpw_bad_input(tmp_path):
    path, data = _pw3d(tmp_path)
    data["poses"][1] = data["poses"][1][:2]
    with open(path, "wb") as f:
        pickle.dump(data, f)
    with pytest.raises(DataFormatError, match=r"'poses'\[1\] has shape \(2, 72\)"):
        load_3dpw_pkl(path)
    del data["cam_poses"]
    with open(path, "wb") as f:
        pickle.dump(data, f)
    with pytest.raises(DataFormatError, match="missing key 'cam_poses'"):
        load_3dpw_pkl(path)


def _oh50k(tmp_path, n=2):
    rng = np.random.default_rng(3)
    split = tmp_path / "testset"
    annots = {}
    for i in range(n):
        _image(split / "images" / f"{i:05d}.jpg", 1080, 1920)
        annots[f"{i:05d}"] = {
            "img_path": f"images\\{i:05d}.jpg", "bbox": [[100.0, 200.0], [300.0, 600.0]],
            "pose": [rng.normal(0, 0.2, 72).tolist()], "betas": [rng.normal(size=10).tolist()],
            "trans": [[0.1, 0.2, 3.0]], "scale": [1.0],
            "intri": [[1000.0, 0, 960], [0, 1000.0, 540], [0, 0, 1]],
            "extri": np.eye(4).tolist(),
            "lsp_joints_2d": rng.uniform(100, 600, (14, 2)).tolist(),
            "smpl_joints_3d": (rng.normal(0, 0.4, (24, 3)) + [0, 0, 3]).tolist(),
        }
    path = split / "annots.json"
    path.write_text(json.dumps(annots))
    return path, annots


def test_3doh50k_json(tmp_path):
    path, annots = _oh50k(tmp_path)
    t = load_3doh50k_json(path)
    assert len(t) == 2 and t.image_paths[1].endswith("testset/images/00001.jpg")
    assert np.allclose(t.center[0], [200, 400]) and t.box_size[0] == pytest.approx(480)
    assert np.allclose(t.keypoints2d[1, :, :2], annots["00001"]["lsp_joints_2d"])
    assert np.allclose(t.smpl_joints3d[0, :, :3], annots["00000"]["smpl_joints_3d"], atol=1e-6)
    # identity extrinsic: the camera-frame translation is the world one
    assert np.allclose(t.transl[0], [0.1, 0.2, 3.0], atol=1e-6)
    assert np.allclose(t.smpl_joints2d[0, 0, 0],
                       1000 * t.smpl_joints3d[0, 0, 0] / t.smpl_joints3d[0, 0, 2] + 960, atol=1e-3)
    BodyDataset(t)[1]


def test_3doh50k_bad_input(tmp_path):
    path, annots = _oh50k(tmp_path)
    annots["00001"]["betas"] = [[0.0] * 9]
    path.write_text(json.dumps(annots))
    with pytest.raises(DataFormatError, match="'00001' key 'betas' has 9 values"):
        load_3doh50k_json(path)
    annots["00001"]["betas"] = [[0.0] * 10]
    del annots["00001"]["intri"]
    path.write_text(json.dumps(annots))
    with pytest.raises(DataFormatError, match="'00001' lacks key 'intri'"):
        load_3doh50k_json(path)
    path.write_text("{ not json")
    with pytest.raises(DataFormatError, match="annots.json"):
        load_3doh50k_json(path)
