"""Real photographs: nbf.infer_people's geometry everywhere; the detector and ``nbf fit`` on
real images where mediapipe is installed (``pip install ".[real]"``), skipped otherwise."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from nbf import detect
from nbf.inference import people as IP
from nbf.inference.images import make_crop

ASSETS = Path(__file__).parents[1] / "assets"
needs_mediapipe = pytest.mark.skipif(not detect.available(),
                                     reason="mediapipe is not installed (nbf[real])")


def test_crop_image_round_trip_and_feature_frame():
    img = np.zeros((300, 200, 3), np.uint8)
    crop = make_crop(img, (40, 30, 140, 280))
    pts = np.array([[40.0, 30.0], [140.0, 280.0], [90.0, 155.0]])
    back = IP.crop_to_image(IP.image_to_crop(pts, crop.affine), crop.affine)
    assert np.allclose(back, pts, atol=1e-9)
    # the box's centre (edges at 40 and 140: pixel-centre coordinate 89.5, nbf.camera's
    # convention) lands on the crop's centre, (S - 1) / 2
    pts[2] = (89.5, 154.5)
    assert np.allclose(IP.image_to_crop(pts[2:], crop.affine), 159.5, atol=1e-9)
    kp = np.concatenate([pts, np.ones((3, 1))], 1)
    f = IP.feature_keypoints(kp, crop.affine, stride=4)
    assert np.allclose(f[2, :2], (159.5 + 0.5) / 4 - 0.5)
    assert np.all(f[:, 2] == 1)


def test_project_to_image_matches_a_pinhole_in_image_pixels():
    """A crop with the image's own camera (``focal``): projecting through the crop and
    mapping back equals projecting with the image's intrinsics directly."""
    img = np.zeros((480, 640, 3), np.uint8)
    crop = make_crop(img, (200, 100, 400, 460), focal=800.0)
    X = torch.tensor([[0.1, -0.2, 3.0], [-0.3, 0.4, 4.0]])
    uv = IP.project_to_image(X, crop)
    want = X[:, :2].double() / X[:, 2:].double() * 800.0 + torch.tensor([319.5, 239.5],
                                                                          dtype=torch.float64)
    assert np.allclose(uv, want.numpy(), atol=1e-6)


def test_track_affinity_prefers_overlap_then_near_centres():
    a = (100, 100, 150, 300)
    near = (105, 100, 155, 300)
    assert IP.track_affinity(a, near) == pytest.approx(IP.box_iou(a, near))
    moved = (160, 100, 210, 300)  # no overlap, centre 60 px (0.3 heights) away
    assert 0 < IP.track_affinity(a, moved) < IP.TRACK_IOU
    assert IP.track_affinity(a, (400, 100, 450, 300)) == 0.0  # too far
    assert IP.track_affinity(a, (160, 150, 185, 250)) == 0.0  # half the height: another person


def test_box_iou_and_smoothing():
    assert IP.box_iou((0, 0, 2, 2), (1, 1, 3, 3)) == pytest.approx(1 / 7)
    assert IP.box_iou((0, 0, 1, 1), (2, 2, 3, 3)) == 0.0
    x = np.array([0.0, 0.0, 10.0, 0.0, 0.0])
    s = IP.smooth(x, 3)
    assert s.tolist() == pytest.approx([0.0, 10 / 3, 10 / 3, 10 / 3, 0.0])
    assert IP.smooth(np.arange(5.0), 5).tolist() == pytest.approx([1.0, 1.5, 2.0, 2.5, 3.0])


def test_person_checks_keypoint_error_and_angle_excess():
    img = np.zeros((400, 400, 3), np.uint8)
    crop = make_crop(img, (100, 50, 300, 350), focal=500.0)
    J = torch.zeros(24, 3)
    J[:, 2] = 5.0
    J[:, 0] = torch.linspace(-0.5, 0.5, 24)
    uv = IP.project_to_image(J, crop)
    kp = np.concatenate([uv + [6.0, 0.0], np.ones((24, 1))], 1)
    kp[:3, 2] = 0.2  # below 0.5: not counted
    kp[:3, :2] += 1000
    p = IP.PersonCrop(crop, None, kp)
    eye = torch.eye(3).expand(23, 3, 3)
    c = IP.person_checks(p, J, eye)
    assert c["keypoint_error"] == pytest.approx(6.0, abs=1e-6)
    assert c["keypoint_error_box"] == pytest.approx(6.0 / 300, abs=1e-6)
    assert c["keypoints_used"] == 21 and c["angle_excess_deg"] == 0.0
    from nbf.body.rotations import axis_angle_to_matrix
    bent = eye.clone()
    bent[3] = axis_angle_to_matrix(torch.tensor([[-0.5, 0.0, 0.0]]))[0]  # left knee −29°
    assert IP.person_checks(p, J, bent)["angle_excess_deg"] == pytest.approx(28.65, abs=0.1)


def test_keypoints_mediapipe_without_it_names_the_extra(monkeypatch):
    from nbf.inference.images import InputError

    monkeypatch.setattr(detect, "available", lambda: False)
    with pytest.raises(InputError, match=r"nbf\[real\]"):
        IP.use_detector("mediapipe")
    said = []
    monkeypatch.setattr(detect, "_hinted", [])
    assert IP.use_detector("auto") is None and IP.use_detector("none") is None
    IP.hint_missing(said.append)
    IP.hint_missing(said.append)
    assert len(said) == 1


@needs_mediapipe
def test_detector_finds_each_person():
    import cv2

    det = detect.load_detector()
    one = det(cv2.imread(str(ASSETS / "astronaut_256.jpg")))
    assert len(one) == 1
    x0, y0, x1, y1 = one[0].box
    nose = one[0].landmarks2d[0]
    assert x0 < nose[0] < x1 and y0 < nose[1] < y1 and nose[2] > 0.9
    assert 90 < nose[0] < 150 and 40 < nose[1] < 90  # her face in the 256 px image
    two = det(cv2.imread(str(ASSETS / "two_people_640.jpg")))
    assert len(two) == 2
    assert two[0].box[0] < two[1].box[0]  # left to right
    for p in two:
        assert p.landmarks3d.shape == (33, 3) and np.abs(p.landmarks3d).max() < 2.0  # metres


@needs_mediapipe
def test_nbf_fit_image_and_video_write_every_person(tmp_path):
    """End to end on a short schedule: one JSON and panel per person with its box and 2D
    keypoints, the whole-image overlay, and for a 3-frame video the trajectory and overlay."""
    import cv2

    from nbf.cli import main

    src = tmp_path / "in"
    src.mkdir()
    img = cv2.imread(str(ASSETS / "two_people_640.jpg"))
    cv2.imwrite(str(src / "two.jpg"), img)
    out = tmp_path / "out"
    assert main(["fit", str(src / "two.jpg"), "--out", str(out), "--steps-scale", "0.05",
                 "--quiet"]) == 0
    recs = [json.loads((out / f"two_person{k}.json").read_text()) for k in (0, 1)]
    for r in recs:
        assert len(r["box"]) == 4 and np.array(r["keypoints2d"]).shape == (24, 3)
        assert r["fit"]["start"] == "lift" and "init_lift" in r
        assert r["checks"]["keypoints_used"] >= 4
    assert (out / "two.png").is_file() and (out / "two_person1.png").is_file()
    video = tmp_path / "clip.mp4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10, img.shape[1::-1])
    for dx in (0, 4, 8):
        w.write(np.roll(img, dx, axis=1))
    w.release()
    assert main(["fit", str(video), "--out", str(out), "--steps-scale", "0.05", "--quiet"]) == 0
    traj = json.loads((out / "clip_trajectory.json").read_text())
    assert traj["frames_fitted"] == 3
    longest = max(traj["tracks"].values(), key=lambda t: len(t["frames"]))
    assert longest["frames"] == [0, 1, 2]
    assert np.array(longest["joints2d_smoothed"]).shape == (3, 24, 2)
    assert [f["fit"]["start"] for f in longest["fits"]][1:] == ["previous", "previous"]
    cap = cv2.VideoCapture(str(out / "clip_overlay.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 3


def test_cli_spells_the_people_options_as_the_module_does():
    from nbf import cli
    from nbf.eval import keypoints as EK

    assert cli.FIT_STARTS == IP.START_MODES
    assert set(cli.FIT_KEYPOINTS) == {"auto", *IP.KEYPOINT_SOURCES}
    assert EK.KEYPOINT_SOURCES == IP.KEYPOINT_SOURCES
    args = cli.build_parser().parse_args(["fit", "x.jpg", "--out", "o"])
    assert args.keypoints == "auto" and args.start is None and args.every == 1


def test_windows_cover_the_frame_with_half_overlap():
    from nbf.detect.mediapipe_pose import fine_tiles, tiles

    assert tiles(512, 512) == []  # square: the whole image is the window
    t = tiles(1088, 1920)
    assert [w[1] for w in t] == [0, 544, 832] and all(w[0] == 0 and w[2] == 1088 for w in t)
    f = fine_tiles(1088, 1920)
    assert {w[2] for w in f} == {544} and (0, 0, 544) in f and (544, 1376, 544) in f
    assert len(f) == 3 * 6
    assert {w[2] for w in fine_tiles(544, 960)} == {272}
    assert fine_tiles(500, 900) == []  # windows would be under 256 px


def test_grey_out_paints_each_mask_dilated_and_nothing_else():
    from nbf.detect.mediapipe_pose import GREY, MASK_DILATE, Person, _grey_out

    img = np.full((200, 100, 3), 10, np.uint8)
    mask = np.zeros((200, 100), np.float32)
    mask[50:150, 40:60] = 0.9
    p = Person((40.0, 50.0, 60.0, 150.0), np.zeros((33, 3)), np.zeros((33, 3)), 1.0, mask)
    out = _grey_out(img, [p, Person(p.box, p.landmarks2d, p.landmarks3d, 1.0, None)])
    grey = (out == GREY).all(2)
    k = max(3, int(MASK_DILATE * 100)) | 1  # the 3 x 3 dilation: one pixel each way
    want = np.zeros_like(grey)
    want[50 - k // 2:150 + k // 2, 40 - k // 2:60 + k // 2] = True
    assert np.array_equal(grey, want)
    assert (out[~grey] == 10).all() and (img == 10).all()  # the input is left as it was


@needs_mediapipe
def test_photographs_find_the_person_behind_and_the_small_one():
    """The photo search (fine windows, a greyed-out round, each person confirmed): the
    background woman at the left edge of the test image (a quarter of its height), whom the
    video search misses, is found, and nobody else."""
    import cv2

    img = cv2.imread(str(ASSETS / "two_people_640.jpg"))
    video = detect.load_detector()(img)
    photo = detect.load_detector(fine=True)(img)
    assert len(video) == 2 and len(photo) == 3
    x0, y0, x1, y1 = photo[0].box
    assert x1 < 60 and 80 < y0 < y1 < 270  # her box, left of the man
    for a, b in zip(photo[1:], video):
        assert np.allclose(a.box, b.box, atol=8)


def _keypoint_entries(data, todo):
    """File entries for (setting, index, corner) of ``data``: the truth's 24 joints
    projected into the crop as keypoints (confidence 1) and, on the even images, 3D
    landmarks on the truth's rooted joints (found 1); the odd images found 0."""
    from nbf.detect import landmarks as L
    from nbf.eval import keypoints as EK

    out = []
    for setting, i, corner in todo:
        s = data.dataset("clean")[i]
        kp = s["smpl_joints2d"].numpy().astype(np.float64)
        kp[:, 2] = 1.0
        l3 = np.zeros((33, 3))
        j3 = s["smpl_joints3d"][:, :3].numpy()
        for j, idx in L.JOINT_MAP:
            l3[list(idx)] = j3[j] - j3[0]
        out.append(dict(setting=setting, index=i, corner=corner, keypoints=kp,
                        crop=EK.eval_crop(data, i, setting, corner, seed=5),
                        found=float(i % 2 == 0), landmarks3d=l3))
    return out


def test_eval_reads_keypoints_from_a_file_made_for_its_draw(tmp_path, monkeypatch, capsys):
    """``nbf eval --keypoints FILE.npz``: fit_kp and fit_kp_lift from the file's detections on
    the crops the run draws (clean, and AdvOcc at the corners its search picks, rebuilt by
    ``eval_crop``), the file's found flags counted; a file of another draw, a crop it has no
    entry for and a crop that differs from the file's each stop the run with one line."""
    import re

    import nbf.eval.runner as runner
    from nbf.cli import main
    from nbf.errors import InputError
    from nbf.eval import keypoints as EK
    from nbf.model import FeatureBank, NBFNet, NetConfig
    from nbf.model.net import PRETRAINED_FORMAT

    torch.manual_seed(0)  # a random small network and bank (tests/test_eval_runner.py's)
    cfg = NetConfig(feature_dim=8, encoder_stages=3, head_hidden=64)
    ck = tmp_path / "tiny.pt"
    torch.save({"format": PRETRAINED_FORMAT, "net_config": dataclasses.asdict(cfg),
                "net": NBFNet(cfg).state_dict(),
                "bank": FeatureBank(100, 4, 8, queue_size=16).state_dict(), "step": 0,
                "nbv": {"num_kernels": 100, "precision": "spacing",
                        "orientation_scheme": "paper", "num_orientations": 4}}, ck)
    ARGS = ["--data", "synth:test", "--num", "3", "--crop-size", "64", "--fit-steps", "1,1",
            "--batch-size", "3", "--device", "cpu", "--seed", "5", "--quiet"]
    full = runner.advocc_grid
    monkeypatch.setattr(runner, "advocc_grid", lambda s, c, device=None: (
        full(s, c, device)[0][::57], full(s, c, device)[1]))  # 5 of 256 positions
    first = tmp_path / "corners"
    assert main(["eval", "--checkpoint", str(ck), "--protocol", "advocc80", "--ablation",
                 "init", "--out", str(first)] + ARGS) == 0
    z = np.load(first / "samples.npz")
    todo = [("clean", i, (-1, -1)) for i in range(3)] + [
        ("advocc80", int(i), tuple(int(v) for v in c))
        for i, c in zip(z["advocc80/index"], z["advocc80/corner"])]
    data = runner.synth_data("test", 3, 5, 64)
    meta = dict(data="synth:test", seed=5, crop_size=64)
    entries = _keypoint_entries(data, todo)
    path = tmp_path / "kp.npz"
    EK.write_keypoint_file(path, entries, meta)
    monkeypatch.setattr(EK, "COUNTS", {"crops": 0, "found": 0})
    out = tmp_path / "out"
    assert main(["eval", "--checkpoint", str(ck), "--protocol", "clean", "advocc80",
                 "--keypoints", str(path), "--out", str(out)] + ARGS) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["keypoints_found"] == {"crops": 6, "found": 4}  # images 0 and 2, twice
    for s in ("clean", "advocc80"):
        assert {"init", "fit", "fit_kp", "fit_kp_lift"} <= set(res["settings"][s])

    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    for junk in (tmp_path / "junk.npz", first / "samples.npz"):  # not a file, another file
        with pytest.raises(InputError, match=r"not a keypoint file of nbf eval"):
            EK.KeypointFile(junk)
    for name, ents, m, match in (
            ("seed.npz", entries, dict(meta, seed=6), r"another draw: seed 6 \(this run: 5\)"),
            ("short.npz", entries[:-1], meta,
             r"has no detection for the advocc80 crop of image 2 with the patch at"),
            ("moved.npz", [dict(e, crop=np.roll(e["crop"], 16, 1)) if e["index"] == 1 else e
                           for e in entries], meta, r"the clean crop of image 1 differs")):
        EK.write_keypoint_file(tmp_path / name, ents, m)
        capsys.readouterr()
        assert main(["eval", "--checkpoint", str(ck), "--protocol", "clean", "advocc80",
                     "--keypoints", str(tmp_path / name), "--out", str(tmp_path / name[:-4])]
                    + ARGS) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and re.search(match, err), err


def test_mask_features_sets_the_background_outside_the_person_only():
    """A person whose mask is the left half of the image: in the crop (the image scaled by
    0.77 into its middle), feature columns well inside the mask keep their features, those
    right of it and on the padding beyond the image's left edge get the background feature;
    a person without a mask is unchanged."""
    from nbf.detect.mediapipe_pose import Person

    img = np.zeros((320, 320, 3), np.uint8)
    crop = make_crop(img, (0, 0, 320, 320))
    mask = np.zeros((320, 320), np.float32)
    mask[:, :160] = 1.0
    p = Person((0.0, 0.0, 320.0, 320.0), np.zeros((33, 3)), np.zeros((33, 3)), 1.0, mask)
    people = [IP.PersonCrop(crop, p, None), IP.PersonCrop(crop, None, None)]
    torch.manual_seed(0)
    f = torch.randn(2, 8, 80, 80)
    bg = torch.nn.functional.normalize(torch.randn(8), dim=0)
    out = IP.mask_features(f, bg, people)
    # feature pixel j ↔ image x (or y) = ((j + 0.5) · 4 − 0.5 − a02) / a00: the mask, x in
    # [0, 160) and y in [0, 320), is columns 9.2–39.4 and rows 9.2–79; one feature pixel on
    # each side is left to the resize and the dilation
    a00, a02 = crop.affine[0, 0], crop.affine[0, 2]
    x = ((np.arange(80) + 0.5) * IP.FEATURE_STRIDE - 0.5 - a02) / a00
    m = 8 / a00  # two feature pixels in image pixels
    band = lambda lo, hi: (x > lo + m) & (x < hi - m)  # noqa: E731
    far = lambda lo, hi: (x < lo - m) | (x > hi + m)  # noqa: E731
    inside = torch.from_numpy(band(0, 320)[:, None] & band(0, 160)[None])
    outside = torch.from_numpy(far(0, 320)[:, None] | far(0, 160)[None])
    assert inside.sum() > 1000 and outside.sum() > 3000
    assert torch.equal(out[0][:, inside], f[0][:, inside])
    assert torch.equal(out[0][:, outside], bg[:, None].expand(8, int(outside.sum())))
    assert torch.equal(out[1], f[1])
