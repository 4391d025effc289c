"""``nbf eval`` end to end on the CPU: a tiny random network (100-kernel NBV, 64 px crops),
3 synthetic test-population images, a 1 + 1-step fit, and an AdvOcc grid thinned to a few
positions."""

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch

import nbf.eval.runner as runner
from nbf.cli import main
from nbf.data.occlusion import Patch
from nbf.eval import evaluate_joints
from nbf.eval.evaluation import parse_checkpoints
from nbf.eval.report import FIG_JOINTS, FIG_OCCLUDER, FIG_WORST
from nbf.model import FeatureBank, NBFNet, NetConfig
from nbf.model.net import PRETRAINED_FORMAT

S, NUM = 64, 3
ARGS = ["--data", "synth:test", "--num", str(NUM), "--crop-size", str(S), "--fit-steps",
        "1,1", "--batch-size", "3", "--device", "cpu", "--seed", "5", "--quiet"]
GRID_STEP = 57  # keep every 57th AdvOcc position: 8 of 400 (advocc40), 5 of 256 (advocc80)


def _tiny_checkpoint(path, seed):
    """A pretrained-format file of a random small network and bank."""
    torch.manual_seed(seed)
    cfg = NetConfig(feature_dim=8, encoder_stages=3, head_hidden=64)
    bank = FeatureBank(100, 4, 8, queue_size=16)
    torch.save({"format": PRETRAINED_FORMAT, "net_config": dataclasses.asdict(cfg),
                "net": NBFNet(cfg).state_dict(), "bank": bank.state_dict(), "step": 0,
                "nbv": {"num_kernels": 100, "precision": "spacing",
                        "orientation_scheme": "paper", "num_orientations": 4}}, path)
    return path


@pytest.fixture(scope="module")
def thin_grid():
    mp = pytest.MonkeyPatch()
    full = runner.advocc_grid
    mp.setattr(runner, "advocc_grid",
               lambda setting, crop, device=None: (full(setting, crop, device)[0][::GRID_STEP],
                                                   full(setting, crop, device)[1]))
    yield
    mp.undo()


@pytest.fixture(scope="module")
def run(tmp_path_factory, thin_grid):
    d = tmp_path_factory.mktemp("eval")
    ck = _tiny_checkpoint(d / "tiny.pt", 0)
    other = _tiny_checkpoint(d / "other.pt", 1)
    out = d / "out"
    rc = main(["eval", "--checkpoint", str(ck), "--checkpoint", f"o1={other}",
               "--protocol", "clean", "advocc40", "--ablation", "plain", "--out", str(out)]
              + ARGS)
    assert rc == 0
    return out


def test_outputs_have_every_setting_method_and_count(run):
    res = json.loads((run / "results.json").read_text())
    assert set(res["settings"]) == {"clean", "advocc40"}
    for s, methods in res["settings"].items():
        assert set(methods) == {"init", "fit", "fit_plain", "o1:init", "o1:fit"}
        for m, v in methods.items():
            assert set(v) == {"mpjpe", "pa_mpjpe", "pckh", "n"} and v["n"] == NUM
            assert v["mpjpe"] > 0 and 0 <= v["pckh"] <= 100
    assert res["command"].startswith("nbf eval --checkpoint") and res["num_images"] == NUM
    md = (run / "report.md").read_text()
    for text in ("| regression init |", "| 3DNBF fitting |", "AdvOcc@40 MPJPE / PA-MPJPE / PCKh",
                 "## What the numbers say", res["command"], res["commit"]):
        assert text in md
    for fig in (FIG_OCCLUDER, FIG_JOINTS, FIG_WORST):
        img = cv2.imread(str(run / fig))
        assert img is not None and img.std() > 0, fig


def test_per_sample_mpjpe_matches_evaluate_joints(run):
    d = np.load(run / "samples.npz")
    for s in ("clean", "advocc40"):
        gt = d[f"{s}/gt3d"]
        assert sorted(d[f"{s}/index"]) == list(range(NUM))
        for m in ("init", "fit", "o1:fit"):
            pred = d[f"{s}/{m}/joints3d"].astype(np.float64)
            ref = evaluate_joints(torch.from_numpy(pred).double(), torch.from_numpy(gt).double())
            np.testing.assert_allclose(d[f"{s}/{m}/mpjpe"], ref.per_sample_mpjpe.numpy(),
                                       rtol=1e-9)
            # independent: root both at their mid-hip (LSP 2, 3), mean joint distance in mm
            root = lambda x: x - x[:, [2, 3]].mean(1, keepdims=True)  # noqa: E731
            mine = 1000 * np.linalg.norm(root(pred) - root(gt), axis=-1).mean(1)
            np.testing.assert_allclose(d[f"{s}/{m}/mpjpe"], mine, rtol=1e-6)
    js = json.loads((run / "results.json").read_text())["settings"]
    assert js["advocc40"]["fit"]["mpjpe"] == pytest.approx(d["advocc40/fit/mpjpe"].mean())


def test_advocc_patch_is_on_the_grid_and_hides_its_joints(run):
    d = np.load(run / "samples.npz")
    positions, size = runner.advocc_grid("advocc40", S)
    grid = {tuple(p) for p in positions.tolist()}
    assert (d["clean/corner"] == -1).all() and np.isnan(d["clean/search_error"]).all()
    for corner, kp, clean_kp, err in zip(d["advocc40/corner"], d["advocc40/gt2d"],
                                         d["clean/gt2d"], d["advocc40/search_error"]):
        assert tuple(corner) in grid and np.isfinite(err)
        under = Patch(int(corner[0]), int(corner[1]), size).covers(clean_kp)
        assert (kp[under, 2] == 0).all()
        np.testing.assert_array_equal(kp[~under, 2], clean_kp[~under, 2])
    assert (d["advocc40/occluded_fraction"] > 0).all()


def test_shards_and_batches_do_not_change_the_result(run, tmp_path, thin_grid):
    """Strided shards of 2 ranks, merged, and another batch size give the same per-sample
    arrays as the CLI run (AdvOcc textures depend on (seed, image) only)."""
    from nbf.eval.evaluation import fit_config
    from nbf.fit.pipeline import NBFPipeline

    cfg = dataclasses.replace(fit_config("1,1"), cuda_graph=False)
    model = runner.EvalModel("main", NBFPipeline.from_pretrained(
        _tiny_checkpoint(tmp_path / "t.pt", 0), "cpu", cfg))
    data = runner.synth_data("test", NUM, 5, S)
    ec = runner.EvalConfig(settings=("advocc40",), batch_size=1, seed=5, ablations=("init",),
                           show_progress=False)
    n = 2  # the first two images, one per rank, keep it fast
    parts = [runner.evaluate_setting([model], data, "advocc40", ec, range(r, n, 2), "cpu")
             for r in range(2)]
    merged = runner._merge_ranks(parts, ec.num_worst)["records"]
    d = np.load(run / "samples.npz")
    np.testing.assert_array_equal(merged["corner"], d["advocc40/corner"][:n])
    assert set(merged["methods"]) == {"init"}  # the ablation "init": no fitting
    # float32 network on batches of 1 vs 3: equal to rounding (µm on metres)
    np.testing.assert_allclose(merged["methods"]["init"]["joints3d"],
                               d["advocc40/init/joints3d"][:n], atol=1e-5)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="settings"):
        runner.EvalConfig(settings=("advocc60",))
    with pytest.raises(ValueError, match="ablations"):
        runner.EvalConfig(ablations=("O1",))
    with pytest.raises(ValueError, match="checkpoint names"):
        parse_checkpoints(["a=x.pt", "a=y.pt"])
    assert parse_checkpoints(["x.pt", "b=y.pt"]) == [("main", "x.pt"), ("b", "y.pt")]
    assert parse_checkpoints(None) == [("main", None)]
    from nbf import cli
    assert (cli.EVAL_SETTINGS, cli.EVAL_SEARCHES, cli.EVAL_ABLATIONS) == \
        (runner.SETTINGS, runner.SEARCHES, runner.ABLATIONS)


def test_fit_schedule_and_steps_make_the_stages():
    from nbf.eval.evaluation import fit_config
    from nbf.fit import RELEASE_STAGES, TRANSL_STAGES
    assert fit_config(None).stages == RELEASE_STAGES
    assert fit_config(None, "transl").stages == TRANSL_STAGES
    short = fit_config("3,5", "transl").stages
    assert [s.steps for s in short] == [3, 5]
    assert [s.params for s in short] == [s.params for s in TRANSL_STAGES]
    assert "transl" in short[1].params and "transl" not in fit_config("3,5").stages[1].params
    with pytest.raises(ValueError, match="fit_schedule"):
        fit_config(None, "vposer")
    with pytest.raises(ValueError, match="fit_steps"):
        fit_config("40", "transl")
    from nbf import cli
    from nbf.fit import FIT_SCHEDULES
    assert cli.FIT_SCHEDULES == tuple(FIT_SCHEDULES)


def test_the_options_defaults_are_the_commands():
    # EvalOptions spells out nbf eval's defaults (the library imports no argparse): they must
    # agree, and every flag of the command must reach an option
    from nbf import cli
    from nbf.cli.eval import eval_options
    from nbf.eval.evaluation import EvalOptions
    assert eval_options(cli.build_parser().parse_args(["eval", "--out", "o"])) == \
        EvalOptions(out="o")
    args = cli.build_parser().parse_args(["eval", "--out", "o", "--num", "7", "--baseline",
                                          "--fit-option", "lr=0.5", "--quiet"])
    opts = eval_options(args)
    assert (opts.num, opts.baseline, opts.fit_option, opts.show_progress) == \
        (7, True, (("lr", 0.5),), False)
    flags = {a.dest for a in cli._subparser(cli.build_parser(), args)._actions} - {"help"}
    fields = {f.name for f in dataclasses.fields(EvalOptions)}
    assert flags - fields == {"quiet"} and fields - flags == {"show_progress", "argv"}


def test_a_bad_fit_option_value_is_a_clean_error(tmp_path, capsys):
    from nbf import cli
    # caught before any data or network is loaded: exit 2 and a message naming the option
    assert cli.main(["eval", "--out", str(tmp_path / "e"), "--num", "1",
                     "--fit-option", "lr=-1"]) == 2
    assert "--fit-option: lr must be > 0" in capsys.readouterr().err
    assert not (tmp_path / "e").exists()


def test_fit_search_picks_the_position_the_fit_does_worst_on(tmp_path, thin_grid):
    """--search fit: the chosen corner is the argmax over positions of the fit's MPJPE on the
    joints left visible, recomputed here from fits of all the pasted crops."""
    from nbf.data.pipeline import normalize_batch
    from nbf.eval.evaluation import fit_config
    from nbf.fit.pipeline import NBFPipeline

    cfg = dataclasses.replace(fit_config("1,1"), cuda_graph=False)
    pipe = NBFPipeline.from_pretrained(_tiny_checkpoint(tmp_path / "t.pt", 0), "cpu", cfg)
    data = runner.synth_data("test", 1, 5, S)
    ec = runner.EvalConfig(settings=("advocc80",), search="fit", seed=5, show_progress=False,
                           ablations=("init",))
    res = runner.evaluate_setting([runner.EvalModel("m", pipe)], data, "advocc80", ec, [0],
                                  "cpu")
    sample = runner._WithTextures(data.dataset("advocc80"), data, "advocc80", 5)[0]
    positions, size = runner.advocc_grid("advocc80", S)
    tex = normalize_batch(sample["advocc_textures"])
    crops = runner.paste_patches(sample["image"][None], positions, tex)[0]
    K = runner.intrinsics_from_matrix(sample["K"][None].float()).expand(len(positions), 4)
    pred = pipe(crops, K).fit.joints_lsp.double().numpy()
    gt = sample["keypoints3d"][:, :3].double().numpy()
    root = lambda x: x - x[..., [2, 3], :].mean(-2, keepdims=True)  # noqa: E731
    err = np.linalg.norm(root(pred) - root(gt)[None], axis=-1)  # P x 14
    kp = sample["keypoints2d"].numpy()
    vis = np.stack([(kp[:, 2] > 0) & ~Patch(int(x), int(y), size).covers(kp)
                    for x, y in positions.tolist()])
    score = np.where(vis.any(1), (err * vis).sum(1) / np.maximum(vis.sum(1), 1), -np.inf)
    np.testing.assert_array_equal(res["records"]["corner"][0], positions[score.argmax()])
    # float32 fits in both: the recomputed error agrees to a few µm over metre-scale joints
    assert res["records"]["search_error"][0] == pytest.approx(1000 * score.max(), abs=0.05)


def test_a_report_is_written_after_each_setting(tmp_path, monkeypatch):
    """A long evaluation that is stopped keeps the settings it finished: the report is
    rewritten after each one, marked unfinished until the last."""
    import nbf.eval.report as report

    calls = []
    real = report.write_report

    def spy(out_dir, results, meta):
        paths = real(out_dir, results, meta)
        calls.append((list(results), meta.get("unfinished"),
                      "Unfinished run" in paths["report"].read_text()))
        return paths

    monkeypatch.setattr(report, "write_report", spy)
    ck = _tiny_checkpoint(tmp_path / "tiny.pt", 0)
    rc = main(["eval", "--checkpoint", str(ck), "--protocol", "clean", "random",
               "--ablation", "init", "--out", str(tmp_path / "out")] + ARGS)
    assert rc == 0
    assert calls == [(["clean"], ["random"], True), (["clean", "random"], None, False)], calls


def test_the_baselines_are_one_skeleton_each_the_occluder_cannot_move(tmp_path, thin_grid):
    from nbf.baseline import constant_pose, constant_skeleton

    ck = _tiny_checkpoint(tmp_path / "tiny.pt", 0)
    out = tmp_path / "out"
    rc = main(["eval", "--checkpoint", str(ck), "--protocol", "clean", "advocc40",
               "--baseline", "--out", str(out)] + ARGS)
    assert rc == 0
    d = np.load(out / "samples.npz")
    root = lambda x: x - x[:, [2, 3]].mean(1, keepdims=True)  # noqa: E731
    for name, skel in (("constant", constant_skeleton()), ("constant_pose", constant_pose())):
        for s in ("clean", "advocc40"):
            pred = d[f"{s}/{name}/joints3d"]
            # the float64 mean stored as float32 by the records: at the engine's 32 m depth
            # one float32 step is 3.8 µm
            np.testing.assert_allclose(pred, np.broadcast_to(skel.numpy(), pred.shape), rtol=0,
                                       atol=4e-6)
            gt = d[f"{s}/gt3d"].astype(np.float64)
            mine = 1000 * np.linalg.norm(root(pred.astype(np.float64)) - root(gt),
                                         axis=-1).mean(1)
            np.testing.assert_allclose(d[f"{s}/{name}/mpjpe"], mine, rtol=1e-6)
        # a constant ignores the image: the patch that moves every other method leaves it
        np.testing.assert_array_equal(d[f"advocc40/{name}/mpjpe"], d[f"clean/{name}/mpjpe"])
    md = (out / "report.md").read_text()
    assert "| constant skeleton (training mean) |" in md
    assert "| constant pose (body-frame mean) |" in md
    assert "MPJPE relative to constant skeleton (training mean)" in md
    assert "PA-MPJPE relative to constant pose (body-frame mean)" in md
    assert json.loads((out / "results.json").read_text())["baseline"] is True


def test_the_baselines_are_the_means_of_rendered_draws():
    from nbf.data import SynthConfig, SynthPeople
    from nbf.baseline import constant_pose, constant_skeleton

    n = 4
    data = SynthPeople(SynthConfig(num_samples=n, seed=21, population="train", crop_size=64,
                                   occluder_prob=0.0))
    draws = [data.render(i) for i in range(n)]
    cam = np.stack([r["keypoints3d"][:, :3] for r in draws]).astype(np.float64)
    # float32 joints averaged in float64 (both): sub-µm apart on 30 m
    np.testing.assert_allclose(constant_skeleton(n, 21).numpy(), cam.mean(0), rtol=0, atol=1e-6)
    # the body frame, independently: OpenCV's Rodrigues for the global orientation
    hip = lambda x: x[..., [2, 3], :].mean(-2, keepdims=True)  # noqa: E731
    body = np.mean([(j - hip(j)) @ cv2.Rodrigues(r["pose"][:3].astype(np.float64))[0]
                    for j, r in zip(cam, draws)], axis=0)
    pose = constant_pose(n, 21).numpy()
    # placed at the camera-frame mean's root, its shape the body-frame mean's: equal pairwise
    # joint distances (any rotation keeps them)
    np.testing.assert_allclose(hip(pose), hip(cam.mean(0)), rtol=0, atol=1e-6)
    dist = lambda x: np.linalg.norm(x[:, None] - x[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(dist(pose), dist(body), rtol=0, atol=1e-6)
    # and turned onto the camera-frame mean: closer to it than the unturned pose
    rel = cam.mean(0) - hip(cam.mean(0))
    assert np.linalg.norm(pose - hip(pose) - rel) < np.linalg.norm(body - rel)
    with pytest.raises(ValueError, match="num"):
        constant_skeleton(0)
