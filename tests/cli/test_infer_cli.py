"""``nbf fit`` and ``nbf demo`` end to end on a tiny random network (CPU, a few steps)."""

import dataclasses
import json
import re

import cv2
import numpy as np
import pytest
import torch

from nbf.cli import main
from nbf.data.demo_samples import load_samples
from nbf.baseline import constant_pose, constant_skeleton
from nbf.inference.images import InputError, load_boxes, make_crop
from nbf.model import FeatureBank, NBFNet, NetConfig
from nbf.model.net import PRETRAINED_FORMAT

STEPS = "0.02"  # one step per stage: the files and errors are under test, not the fit
TINY_NBV = {"num_kernels": 100, "orientation_scheme": "paper", "num_orientations": 4,
            "precision": "spacing"}


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A random network in export_pretrained's layout (bf16 floats, as exported)."""
    torch.manual_seed(0)
    cfg = NetConfig(feature_dim=8, encoder_stages=3, decoder_channels=(16, 16), head_hidden=32)
    net, bank = NBFNet(cfg), FeatureBank(TINY_NBV["num_kernels"], 4, 8, queue_size=16)
    cast = lambda sd: {k: v.to(torch.bfloat16) if v.is_floating_point() else v  # noqa: E731
                       for k, v in sd.items()}
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    torch.save({"format": PRETRAINED_FORMAT, "net_config": dataclasses.asdict(cfg),
                "net": cast(net.state_dict()), "bank": cast(bank.state_dict()), "step": 7,
                "nbv": TINY_NBV}, path)
    return path


@pytest.fixture()
def images(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    rng = np.random.default_rng(0)
    cv2.imwrite(str(d / "tall.jpg"), rng.integers(0, 255, (240, 180, 3), dtype=np.uint8))
    cv2.imwrite(str(d / "wide.png"), rng.integers(0, 255, (100, 300, 3), dtype=np.uint8))
    (d / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    return d


def _fit(*args):
    return main(["fit", *map(str, args), "--steps-scale", STEPS, "--quiet"])


def test_fit_one_image_writes_json_and_panel(checkpoint, images, tmp_path):
    out = tmp_path / "out"
    assert _fit(images / "tall.jpg", "--checkpoint", checkpoint, "--out", out) == 0
    rec = json.loads((out / "tall.json").read_text())
    for part in ("init", "fit"):
        assert np.array(rec[part]["joints24"]).shape == (24, 3)
        assert np.array(rec[part]["joints_lsp14"]).shape == (14, 3)
        assert np.array(rec[part]["pose_axis_angle"]).shape == (24, 3)
        assert np.isfinite(np.array(rec[part]["transl"])).all()
    assert rec["fit"]["hypothesis"] in (0, 1) and len(rec["fit"]["loss_trace"]) == 3  # 40, 80 x 0.02
    assert rec["crop_intrinsics"] == [5000.0, 5000.0, 159.5, 159.5]
    panel = cv2.imread(str(out / "tall.png"))
    assert panel.shape == (320, 4 * 320, 3)
    # the first column is the input, square-padded: the 180-px-wide image leaves black bars
    assert panel[40:, :20].max() == 0 and panel[40:, 100:200].std() > 20  # below the caption


def test_folder_with_boxes_skips_and_reports_the_corrupt_image(checkpoint, images, tmp_path,
                                                               capsys):
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps({"wide.png": [[10, 10, 60, 90], [200, 0, 300, 100]]}))
    out = tmp_path / "out"
    code = _fit(images, "--checkpoint", checkpoint, "--out", out, "--boxes", boxes,
                "--batch-size", 2)
    assert code == 1  # some skipped
    assert sorted(p.name for p in out.iterdir()) == [
        "tall.json", "tall.png", "wide_box0.json", "wide_box0.png", "wide_box1.json",
        "wide_box1.png"]
    assert json.loads((out / "wide_box1.json").read_text())["box"] == [200, 0, 300, 100]
    assert json.loads((out / "tall.json").read_text())["box"] is None  # no entry: whole image
    err = capsys.readouterr().err
    assert "broken.jpg" in err and "skipped" in err


def test_crop_geometry_maps_the_box_centre_to_the_crop_centre():
    img = np.zeros((200, 400, 3), np.uint8)
    img[90:110, 290:310] = 255  # a white square at the box centre (299.5, 99.5)
    c = make_crop(img, [250, 50, 350, 150])
    centre = c.affine @ np.array([299.5, 99.5, 1.0])
    np.testing.assert_allclose(centre, [159.5, 159.5], atol=1e-9)
    # side 1.3 × 100 px → 320 px: the 20 px square becomes ~49 px, centred
    ys, xs = np.nonzero(c.image[..., 0] > 127)
    assert abs(xs.mean() - 159.5) < 1 and abs(ys.mean() - 159.5) < 1
    assert abs((xs.max() - xs.min() + 1) - 20 * 320 / 130) < 2
    # a given focal length scales with the crop; the principal point is the image centre's
    c = make_crop(img, [250, 50, 350, 150], focal=1000.0)
    np.testing.assert_allclose(c.intrinsics[0], 1000.0 * 320 / 130)
    np.testing.assert_allclose(c.intrinsics[2:], c.affine @ np.array([199.5, 99.5, 1.0]))


@pytest.mark.parametrize("case, pattern", [
    ("missing_ckpt", "does not exist"),
    ("corrupt_ckpt", "not a usable nbf network file"),
    ("missing_image", "does not exist"),
    ("unreadable_image", "cannot be read"),
    ("box_outside", "outside the image"),
    ("tiny_image", "smaller than the 32 px"),
    ("bad_box", r"\[x0, y0, x1, y1\]"),
])
def test_bad_inputs_give_a_clear_error(case, pattern, checkpoint, images, tmp_path, capsys):
    ckpt, target, extra = checkpoint, images / "tall.jpg", []
    if case == "missing_ckpt":
        ckpt = tmp_path / "nope.pt"
    elif case == "corrupt_ckpt":
        ckpt = tmp_path / "bad.pt"
        ckpt.write_bytes(checkpoint.read_bytes()[:5000])
    elif case == "missing_image":
        target = images / "nope.jpg"
    elif case == "unreadable_image":
        target = images / "broken.jpg"
    elif case == "tiny_image":
        target = tmp_path / "dot.png"
        cv2.imwrite(str(target), np.zeros((1, 1, 3), np.uint8))
    elif case in ("box_outside", "bad_box"):
        box = [190, 100, 250, 300] if case == "box_outside" else [1, 2, 3]  # image 180 px wide
        (tmp_path / "b.json").write_text(json.dumps({"tall.jpg": box}))
        extra = ["--boxes", tmp_path / "b.json"]
    assert _fit(target, "--checkpoint", ckpt, "--out", tmp_path / "o", *extra) == 2
    err = capsys.readouterr().err
    assert err.startswith("nbf fit: ") and err.count("\n") == 1
    assert re.search(pattern, err), err
    assert not (tmp_path / "o").exists()  # refused before any output


def test_api_rejects_a_wrong_crop_size(checkpoint):
    from nbf.inference.images import load_pipeline

    pipe = load_pipeline(str(checkpoint), steps_scale=0.02)
    with pytest.raises(ValueError, match="multiple of 32"):
        pipe(torch.zeros(1, 3, 300, 300), torch.tensor([[5000.0, 5000.0, 149.5, 149.5]]))
    with pytest.raises(InputError, match="boxes file"):
        load_boxes("/nonexistent/boxes.json")


def test_fit_schedule_reaches_the_pipeline(checkpoint, images, tmp_path, monkeypatch):
    import nbf.inference.images as infer
    from nbf.fit import TRANSL_STAGES

    seen = []
    real = infer.load_pipeline

    def spy(*a, **kw):
        pipe = real(*a, **kw)
        seen.append(pipe.config.stages)
        return pipe

    monkeypatch.setattr(infer, "load_pipeline", spy)
    assert _fit(images / "tall.jpg", "--checkpoint", checkpoint, "--out", tmp_path / "o",
                "--fit-schedule", "transl") == 0
    # scaled to one step a stage, but the transl schedule's free parameters
    assert [s.params for s in seen[0]] == [s.params for s in TRANSL_STAGES]
    assert [s.steps for s in seen[0]] == [1, 2]
    with pytest.raises(InputError, match="^schedule must be one of"):  # the API's words
        infer.load_pipeline(str(checkpoint), schedule="vposer")


def test_fit_options_reach_the_pipeline(checkpoint, images, tmp_path, monkeypatch, capsys):
    import nbf.inference.images as infer

    seen = []
    real = infer.load_pipeline

    def spy(*a, **kw):
        pipe = real(*a, **kw)
        seen.append(pipe.config)
        return pipe

    monkeypatch.setattr(infer, "load_pipeline", spy)
    assert _fit(images / "tall.jpg", "--checkpoint", checkpoint, "--out", tmp_path / "o",
                "--fit-option", "anchor_orient_weight=0.25", "--fit-option",
                "flip_check=true") == 0
    assert seen[0].anchor_orient_weight == 0.25 and seen[0].flip_check is True
    with pytest.raises(SystemExit):  # argparse: a usage error naming the keys
        _fit(images / "tall.jpg", "--out", tmp_path / "o", "--fit-option", "stages=3")
    assert "anchor_pose_weight" in capsys.readouterr().err
    with pytest.raises(InputError, match="^options: .*lr"):  # FitConfig checks the value
        infer.load_pipeline(str(checkpoint), options=[("lr", -1.0)])


def test_gmm_file_reaches_the_fitter(checkpoint, images, tmp_path, monkeypatch):
    import pickle

    import nbf.inference.images as infer

    means = np.zeros((2, 69))
    means[1, 5] = 1.0
    path = tmp_path / "gmm_02.pkl"
    path.write_bytes(pickle.dumps({"means": means, "covars": np.stack([np.eye(69)] * 2),
                                   "weights": np.array([0.5, 0.5])}))
    seen = []
    real = infer.load_pipeline

    def spy(*a, **kw):
        pipe = real(*a, **kw)
        seen.append(pipe.fitter.gmm)
        return pipe

    monkeypatch.setattr(infer, "load_pipeline", spy)
    assert _fit(images / "tall.jpg", "--checkpoint", checkpoint, "--out", tmp_path / "o",
                "--gmm", path) == 0
    # the file's prior, not a default: its two means, at the zero pose the first one's value
    assert torch.equal(seen[0].means[1, 5], torch.tensor(1.0))
    assert torch.allclose(seen[0](torch.zeros(1, 69)), -seen[0].log_norm.max())
    with pytest.raises(InputError, match="^gmm .*missing.pkl"):
        infer.load_pipeline(str(checkpoint), gmm=str(tmp_path / "missing.pkl"))
    (tmp_path / "bad.pkl").write_bytes(b"not a pickle")
    with pytest.raises(InputError, match="^gmm .*bad.pkl"):
        infer.load_pipeline(str(checkpoint), gmm=str(tmp_path / "bad.pkl"))


def test_demo_with_a_checkpoint_runs_the_network(checkpoint, tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--checkpoint", str(checkpoint),
                 "--steps-scale", STEPS, "--num", "2"]) == 0
    text = capsys.readouterr().out
    assert "ORACLE" not in text and "mean" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "network" and len(summary["per_sample"]["fit_mpjpe"]) == 2
    assert all(np.isfinite(summary["per_sample"]["init_pa_mpjpe"]))
    # the image-free references on the same two people, printed and recorded
    gt = np.stack([s["keypoints3d"] for s in load_samples()[:2]]).astype(np.float64)
    root = lambda x: x - x[..., [2, 3], :].mean(-2, keepdims=True)  # noqa: E731
    skel = constant_skeleton().numpy()
    mine = 1000 * np.linalg.norm(root(skel)[None] - root(gt), axis=-1).mean()
    assert summary["baseline"]["constant_mpjpe"] == pytest.approx(mine, rel=1e-9)
    # PA-MPJPE by hand: Umeyama's similarity alignment of the rooted constant pose to each truth
    pose, pa = root(constant_pose().numpy()), []
    for t in root(gt):
        p0, t0 = pose - pose.mean(0), t - t.mean(0)
        u, sv, vt = np.linalg.svd(t0.T @ p0)
        d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
        R, k = u @ d @ vt, (sv * np.diag(d)).sum() / (p0 ** 2).sum()
        pa.append(1000 * np.linalg.norm(k * p0 @ R.T + t.mean(0) - t, axis=-1).mean())
    assert summary["baseline"]["constant_pose_pa_mpjpe"] == pytest.approx(np.mean(pa), rel=1e-6)
    assert "ignores the image" in text
    sheet = cv2.imread(str(out / "summary.png"))
    assert sheet.shape[1] == 4 * 320 and sheet.shape[0] > 2 * 320


def test_demo_leaves_the_painted_view_out_on_the_cpu_unless_asked(checkpoint, tmp_path,
                                                                   monkeypatch, capsys):
    import nbf.loading as loading

    seen = []
    real = loading.load_pipeline

    def spy(*args, **kwargs):
        pipe = real(*args, **kwargs)
        seen.append(pipe.config.fill_view)
        return pipe

    monkeypatch.setattr(loading, "load_pipeline", spy)
    for flag, want in ((), False), (("--painted-view", "on"), True), \
            (("--painted-view", "off"), False):
        out = tmp_path / f"demo{len(seen)}"
        assert main(["demo", "--out", str(out), "--checkpoint", str(checkpoint),
                     "--steps-scale", STEPS, "--num", "1", *flag]) == 0
        assert seen[-1] is want
        assert json.loads((out / "summary.json").read_text())["settings"]["painted_view"] is want
        assert ("painted-view search off" in capsys.readouterr().out) is not want


def test_demo_without_a_network_says_so_and_uses_oracle_features(tmp_path, monkeypatch, capsys):
    import nbf.model.net as net

    monkeypatch.setattr(net, "PRETRAINED_PATH", tmp_path / "none.pt")
    from nbf.inference.demo import run_demo

    res = run_demo(str(tmp_path / "demo"), steps_scale=0.05, num=2)
    text = capsys.readouterr().out
    assert "NO TRAINED NETWORK IS SHIPPED" in text and "ORACLE" in text
    assert res.mode == "oracle" and len(res.fit_mpjpe) == 2
    assert np.isfinite(res.fit_mpjpe).all() and (res.summary.parent / "sample_1.png").is_file()


def test_demo_oracle_mode_fits_the_full_schedule_on_the_cpu(tmp_path, monkeypatch):
    # the CPU's cut schedule is for the network mode's time; the oracle mode measures the
    # fitter, so it runs the release's 40 + 80 steps unless told otherwise
    import nbf.inference.demo as demo
    import nbf.model.net as net

    class Seen(Exception):
        pass

    def spy(samples, scale, log):
        raise Seen(scale)

    monkeypatch.setattr(demo, "_oracle_mode", spy)
    monkeypatch.setattr(net, "PRETRAINED_PATH", tmp_path / "none.pt")
    for given, want in ((None, 1.0), (0.25, 0.25)):
        with pytest.raises(Seen) as seen:
            demo.run_demo(str(tmp_path / "demo"), steps_scale=given, num=1, log=lambda *a: None)
        assert seen.value.args[0] == want


def test_demo_names_a_missing_checkpoint(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--checkpoint", str(tmp_path / "x.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err
