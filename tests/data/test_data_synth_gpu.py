"""The GPU data engine against the CPU engine: the same samples for the same (seed, index).

The engine's tensor code runs on CPU tensors here (CI) and on CUDA where there is one. The
per-pixel labels must agree on ≥ 99 % of pixels (a pixel centre on a triangle edge may change
face when the mesh is posed on another device), 2D keypoints within 1e-3 px, everything drawn
on the host exactly. Images: OpenCV's fixed-point steps (resize, blur) and the occluders'
scan conversion round differently from their tensor twins, by one level on a few pixels and
on the occluders' border pixels; the bounds below say how many.
"""

import cv2
import numpy as np
import pytest
import torch

from nbf.data import AugmentConfig, PipelineConfig, SynthConfig, SynthPeople, imgops
from nbf.data.pipeline import CropParams, crop_matrix
from nbf.data.raster import rasterize, rasterize_batch
from nbf.data.synth_gpu import PackedPlan, SynthPeopleGPU, device_batches, ellipse_outline
from nbf.train.data import collate

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
OPENCV_FLOAT_WARP = tuple(int(v) for v in cv2.__version__.split(".")[:2]) >= (4, 11)
S = 128  # a small crop keeps the CPU run short; the engine scales f with the crop


def _config(**kw):
    base = dict(num_samples=64, seed=3, crop_size=S, occluder_prob=0.6,
                pipeline=PipelineConfig(crop_size=S, augment=AugmentConfig(), normalize=False))
    base.update(kw)
    return SynthConfig(**base)


@pytest.fixture(scope="module")
def engines():
    cfg = _config()
    return SynthPeople(cfg), {d: SynthPeopleGPU(cfg, d) for d in DEVICES}


def _image(seed, n=2, size=96):
    rng = np.random.default_rng(seed)
    return np.stack([cv2.GaussianBlur(rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
                                      (0, 0), 1.5) for _ in range(n)])


def _affines(seed, n=2, size=96):
    rng = np.random.default_rng(seed)
    return np.stack([crop_matrix(CropParams(((size - 1) / 2, (size - 1) / 2),
                                            size * rng.uniform(0.75, 1.25),
                                            rng.normal(0, 30), bool(k % 2)), size)
                     for k in range(n)])


@pytest.mark.parametrize("nearest", [False, True])
def test_warp_affine_matches_opencv(nearest):
    img, m = _image(0), _affines(1)
    src = img if not nearest else img[..., 0].astype(np.int16) * 7 - 1
    out = imgops.warp_affine(torch.from_numpy(src), m, 96, nearest=nearest,
                             border=-1 if nearest else 0).numpy()
    ref = np.stack([cv2.warpAffine(s, a, (96, 96), flags=cv2.INTER_NEAREST if nearest else
                                   cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                   borderValue=-1 if nearest else 0) for s, a in zip(src, m)])
    d = np.abs(out.astype(np.int64) - ref)
    if OPENCV_FLOAT_WARP:  # the same float arithmetic: equal but for a rare rounding tie
        assert (d == 0).mean() > 0.999
    else:  # fixed point at 1/32 px (linear) or 1/1024 px (nearest)
        assert (d == 0).mean() > (0.95 if not nearest else 0.99)
    if not nearest:
        assert d.max() <= 1


def test_resize_crops_matches_opencv():
    bank = _image(2, n=3, size=64)
    tex, y, x = torch.tensor([0, 2]), torch.tensor([3, 0]), torch.tensor([1, 20])
    ch, cw, flip = torch.tensor([50, 40]), torch.tensor([50, 40]), torch.tensor([False, True])
    out = imgops.resize_crops(torch.from_numpy(bank), tex, y, x, ch, cw, flip, 80, 80).numpy()
    for k in range(2):
        c = bank[tex[k]][y[k]:y[k] + ch[k], x[k]:x[k] + cw[k]]
        c = c[:, ::-1] if flip[k] else c
        ref = cv2.resize(np.ascontiguousarray(c), (80, 80), interpolation=cv2.INTER_LINEAR)
        d = np.abs(out[k].astype(np.int64) - ref)
        # OpenCV's 11-bit coefficients, rounded by its vector path: one level on few pixels
        assert d.max() <= 1 and (d == 0).mean() > 0.99


def test_transform_and_blur_match_opencv():
    img = _image(3)
    mat = np.random.default_rng(4).uniform(0.2, 0.6, (2, 3, 3))
    out = imgops.transform3(torch.from_numpy(img), torch.from_numpy(mat)).numpy()
    ref = np.stack([cv2.transform(i, a) for i, a in zip(img, mat)])
    assert np.abs(out.astype(np.int64) - ref).max() <= 1
    sigma = np.array([1.2, 2.8])
    blur = imgops.gaussian_blur(torch.from_numpy(ref), torch.from_numpy(sigma), 19).numpy()
    rb = np.stack([cv2.GaussianBlur(i, (0, 0), s) for i, s in zip(ref, sigma)])
    d = np.abs(blur.astype(np.int64) - rb)
    # OpenCV blurs uint8 in 8.8 fixed point, the twin in float: at most one level apart
    assert d.max() <= 1 and (d == 0).mean() > 0.95


def test_fill_convex_matches_opencv_outlines():
    rng = np.random.default_rng(5)
    agree = []
    for k in range(6):
        w, h = rng.integers(20, 60, 2)
        cx, cy = rng.uniform(10, 86, 2)
        angle = rng.uniform(0, 180)
        ref = np.zeros((96, 96), np.uint8)
        if k % 2:
            pts = cv2.boxPoints(((cx, cy), (float(w), float(h)), angle)).astype(np.int32)
            cv2.fillPoly(ref, [pts], 1)
        else:
            axes = (int(w // 2), int(h // 2))
            cv2.ellipse(ref, (int(cx), int(cy)), axes, angle, 0, 360, 1, -1)
            pts = ellipse_outline((int(cx), int(cy)), axes, angle)
        poly = np.zeros((1, 73, 2), np.float32)
        poly[0, :len(pts)] = pts
        mine = imgops.fill_convex(torch.from_numpy(poly), torch.tensor([len(pts)]), 96, 96)[0]
        agree.append((mine.numpy() == ref.astype(bool)).mean())
    # only border pixels may differ (OpenCV's scan conversion of the outline)
    assert min(agree) > 0.99


def test_rasterize_batch_is_rasterize_per_image():
    rng = np.random.default_rng(6)
    verts = torch.from_numpy(rng.uniform([5, 5, 1], [40, 40, 3], (2, 30, 3)).astype(np.float32))
    faces = torch.from_numpy(rng.integers(0, 30, (40, 3)))
    mask = torch.from_numpy(rng.uniform(size=(2, 40)) < 0.8)
    face, bary, depth = rasterize_batch(verts, faces, 48, 48, mask)
    for b in range(2):
        ref = rasterize(verts[b], faces, 48, 48, mask[b])
        assert torch.equal(face[b], ref.face)
        assert torch.equal(bary[b], ref.bary) and torch.equal(depth[b], ref.depth)
    assert (face >= 0).any()


@pytest.mark.parametrize("device", DEVICES)
def test_gpu_engine_matches_cpu_engine(engines, device):
    cpu, gpu = engines
    idx = [0, 1, 2, 5, 9, 12]
    ref = collate([cpu[i] for i in idx])
    out = {k: v.cpu() for k, v in gpu[device].paint(gpu[device].plan(idx)).items()}
    assert set(out) == set(ref)
    for k in ref:
        assert out[k].dtype == ref[k].dtype and out[k].shape == ref[k].shape, k
    # drawn on the host: exact
    for k in ("pose", "betas", "K", "rotation", "flipped", "box_size", "index", "center"):
        assert torch.equal(out[k], ref[k]), k
    # posed on another device: float32 rounding of metres at ~10 m
    for k in ("keypoints3d", "smpl_joints3d", "transl"):
        torch.testing.assert_close(out[k], ref[k], rtol=0, atol=1e-4)
    for k in ("keypoints2d", "smpl_joints2d"):
        assert (out[k][..., :2] - ref[k][..., :2]).abs().max() < 1e-3
        assert (out[k][..., 2] == ref[k][..., 2]).float().mean() > 0.98
    for k in ("surface_map", "part_map", "silhouette"):
        assert (out[k] == ref[k]).float().mean() >= 0.99, k
    assert (out["occlusion_mask"] == ref["occlusion_mask"]).float().mean() >= 0.99
    d = (out["image"].long() - ref["image"].long()).abs()
    assert (d <= 1).float().mean() > 0.99  # one level: the fixed-point steps above
    assert (d == 0).float().mean() > 0.9
    assert out["silhouette"].float().mean() > 0.05  # there are people in the crops


def test_gpu_engine_normalized_and_stream(engines):
    cpu, gpu = engines
    eng = SynthPeopleGPU(_config(pipeline=PipelineConfig(crop_size=S, augment=AugmentConfig())),
                         "cpu")
    plan = eng.plan([4, 7])
    norm = eng.paint(plan)
    raw = gpu["cpu"].paint(plan, normalize=False)
    assert norm["image"].dtype == torch.float32 and norm["image"].shape == (2, 3, S, S)
    from nbf.data.pipeline import normalize_batch
    assert torch.equal(norm["image"], normalize_batch(raw["image"]))
    batches = list(device_batches(eng, [[4, 7], [1, 2]], workers=0))
    assert len(batches) == 2 and torch.equal(batches[0]["image"], norm["image"])
    assert torch.equal(batches[1]["index"], torch.tensor([1, 2]))


def test_a_packed_plan_is_the_plan():
    # the stream's workers send a plan as one buffer: after pickling (what a worker's queue
    # does) its arrays must be the plan's, dtype, shape and bits, and paint the same batch;
    # then the same through a real worker process
    import pickle

    eng = SynthPeopleGPU(_config(), "cpu")
    plan = eng.plan([0, 3, 8, 11])
    packed = pickle.loads(pickle.dumps(PackedPlan.pack(plan)))
    arrays, tensors = packed.arrays(), packed.tensors(torch.device("cpu"))
    assert list(arrays) == list(tensors) == list(plan)
    for k, v in plan.items():
        assert arrays[k].dtype == v.dtype and arrays[k].shape == v.shape, k
        assert arrays[k].tobytes() == v.tobytes(), k
        assert torch.equal(tensors[k], torch.from_numpy(v)), k
    assert len(plan["rows_patch"]) == 0  # an empty array packs too
    ref = eng.paint(plan)
    for out in (eng.paint(packed), next(iter(device_batches(eng, [[0, 3, 8, 11]], workers=1)))):
        assert list(out) == list(ref)
        for k in ref:
            assert out[k].dtype == ref[k].dtype and torch.equal(out[k], ref[k]), k


def test_the_stream_paints_batches_together_and_hands_them_out_alone():
    # consecutive batches share a paint (up to paint_size crops) and come out one by one,
    # each as its own paint would make it: every key, dtype and bit
    eng = SynthPeopleGPU(_config(), "cpu")
    lists = [[4, 7], [1, 2], [9], [30, 31, 32, 33], [5]]
    out = list(device_batches(eng, lists, workers=0, paint_size=3))
    assert len(out) == len(lists)
    for idx, got in zip(lists, out):
        ref = eng.paint(eng.plan(idx))
        assert list(got) == list(ref)
        for k in ref:
            assert got[k].dtype == ref[k].dtype and torch.equal(got[k], ref[k]), (idx, k)
    with pytest.raises(ValueError, match="paint_size"):
        next(device_batches(eng, lists, workers=0, paint_size=0))


def test_a_painting_thread_runs_compiled_code_and_compiles_nothing():
    # device_batches paints on a thread of its own, where a trace would turn FX tracing on for
    # the process and fail the training thread's compiled network (PyTorch's "FX to
    # symbolically trace a dynamo-optimized function"): there the engine's functions run the
    # code compiled so far, and an input without code runs eagerly, nothing traced
    import threading

    from nbf.data.synth_gpu import _THREAD, _Kernels, _run_only

    compiles, runs = [], []

    def backend(gm, example_inputs):
        compiles.append(1)

        def run(*args):
            runs.append(1)
            return gm.forward(*args)
        return run

    f = torch.compile(lambda x: x * 2 + 1, backend=backend, dynamic=False)
    m = torch.compile(torch.nn.Linear(3, 2), backend=backend, dynamic=False)
    x, y = torch.ones(4, 3), torch.ones(6, 3)
    f(x), m(x)
    assert len(compiles) == 2 and len(runs) == 2
    got = {}

    def painter():
        rf, rm = _run_only(f), _run_only(m)
        got["x"] = (rf(x), rm(x))  # the compiled code
        got["y"] = (rf(y), rm(y))  # no code for this shape: eager
    t = threading.Thread(target=painter)
    t.start()
    t.join()
    assert len(compiles) == 2 and len(runs) == 4
    assert torch.equal(got["x"][0], x * 2 + 1) and torch.equal(got["y"][0], y * 2 + 1)
    assert torch.equal(got["y"][1], m._orig_mod(y))
    # the engine picks the run-only twin on a painting thread, the compiled one elsewhere
    ops = _Kernels(False, torch.nn.Identity())
    ops.enabled = True
    ops._compiled, ops._run_only = {"recolour": lambda *a: "compiled"}, {"recolour": lambda *a: "run"}
    seen = []

    def paint():
        _THREAD.painter = True
        seen.append(ops.recolour(None))
    t = threading.Thread(target=paint)
    t.start()
    t.join()
    assert seen == ["run"] and ops.recolour(None) == "compiled"
    # while another thread traces, a compiled call fails; that call runs eagerly and the
    # function is not marked failed (the flag is PyTorch's process-wide one)
    import torch.fx._symbolic_trace as fx_trace

    def fails_while_tracing(*args):
        raise RuntimeError("Detected that you are using FX to symbolically trace a "
                           "dynamo-optimized function")
    ops._compiled = {"recolour": fails_while_tracing}
    crop = torch.zeros(1, 2, 2, 3, dtype=torch.uint8)
    gain, aug = torch.ones(1, 3, dtype=torch.float64), torch.tensor([False])
    fx_trace._is_fx_tracing_flag = True
    try:
        out = ops.recolour(crop, gain, aug)
    finally:
        fx_trace._is_fx_tracing_flag = False
    assert torch.equal(out, crop) and not ops.failed


def test_a_function_whose_compile_fails_runs_eagerly_alone():
    # one compiled function that raises falls back to its eager twin with one warning; the
    # other functions stay compiled (stand-ins here: compiling for real takes minutes on CPU)
    from nbf.data.synth_gpu import _Kernels

    ops = _Kernels(False, torch.nn.Identity())

    def broken(*args, **kwargs):
        raise RuntimeError("no kernel")

    ops.enabled, ops._compiled = True, {"transform3": broken, "recolour": lambda *a: "compiled"}
    img = torch.randint(0, 256, (1, 4, 4, 3), dtype=torch.uint8)
    mat = torch.eye(3, dtype=torch.float64)[None] * 0.5
    with pytest.warns(RuntimeWarning, match="transform3 failed.*no kernel"):
        out = ops.transform3(img, mat)
    assert torch.equal(out, imgops.transform3(img, mat)) and list(ops.failed) == ["transform3"]
    assert torch.equal(ops.transform3(img, mat), out)  # eager from then on, without a warning
    assert ops.recolour(None) == "compiled"


def test_the_planner_stays_on_the_host():
    # the workers draw from the CPU engine's population: moving the engine must not move it
    eng = SynthPeopleGPU(_config(), "meta")
    assert eng.population.rest_vertices.device.type == "meta"
    assert eng.cpu.population.rest_vertices.device.type == "cpu"
    assert eng.cpu.population.betas_fit.device.type == "cpu"


def test_cloth_colours_convert_as_one_pixel_images():
    # both engines convert a sample's cloth colours as one column image: on this machine's
    # OpenCV each row of one pixel must give the bytes of a one-pixel image (a row image's
    # vector path does not), over random colours of the draw's range
    # (experiments/hsv_column_check.py checks all 8.7 million)
    from nbf.data.appearance import _HSV_HIGH, _HSV_LOW

    hsv = np.random.default_rng(0).uniform(_HSV_LOW, _HSV_HIGH, (20000, 3)).astype(np.uint8)
    column = cv2.cvtColor(hsv[:, None], cv2.COLOR_HSV2BGR)[:, 0]
    one = np.stack([cv2.cvtColor(hsv[i:i + 1, None], cv2.COLOR_HSV2BGR)[0, 0]
                    for i in range(len(hsv))])
    assert np.array_equal(column, one)


def test_the_crop_draws_clip_as_numpy():
    # sample_crop_params clips its scale and rotation draws in Python: numpy's np.clip of a
    # float, bounds and signed zeros included
    from nbf.data.pipeline import _clip

    xs = np.concatenate([np.random.default_rng(1).normal(1, 0.3, 5000),
                         [0.75, 1.25, np.nextafter(0.75, 0), np.nextafter(1.25, 2), np.nan,
                          np.inf, -np.inf, -0.0, 0.0, -1.0]])
    for low, high in ((0.75, 1.25), (-60.0, 60.0), (0.0, 1.0), (-0.0, 1.0), (-1.0, -0.0)):
        for x in xs.tolist():
            assert repr(_clip(x, low, high)) == repr(float(np.clip(x, low, high))), (x, low)


def test_the_planner_draws_the_populations_people():
    # the planner draws a person's index and gathers its labels per batch: the same person,
    # β and garment as MeshPopulation.sample after the pose's draws
    eng = SynthPeopleGPU(_config(), "cpu")
    idx = list(range(24))
    plan = eng.plan(idx)
    for row, i in enumerate(idx):
        rng = np.random.default_rng([eng.config.seed, i])
        eng.cpu.sampler.sample_euler(rng)
        person = eng.cpu.population.sample(rng)
        assert plan["body"][row] == person.index
        assert np.array_equal(plan["betas"][row], person.betas)
        assert plan["sleeve"][row] == np.float32(person.sleeve)
        assert plan["leg"][row] == np.float32(person.leg)


def test_gpu_engine_rejects_what_it_cannot_make():
    with pytest.raises(ValueError, match="population"):
        SynthPeopleGPU(_config(population="template"))
    with pytest.raises(ValueError, match="crop_size"):
        SynthPeopleGPU(_config(pipeline=PipelineConfig(crop_size=64)))
    with pytest.raises(IndexError):
        SynthPeopleGPU(_config()).plan([64])
    with pytest.raises(ValueError, match="indices"):
        SynthPeopleGPU(_config()).plan([])


@pytest.mark.parametrize("device", DEVICES)
def test_trainer_reads_the_gpu_engine(tmp_path, device):
    import dataclasses
    import json

    from nbf.train import Trainer
    from train_fixtures import tiny_config

    cfg = tiny_config(crop=64, steps=2)
    cfg = dataclasses.replace(cfg, device=device, data=dataclasses.replace(
        cfg.data, engine="gpu", num_samples=32))
    tr = Trainer(cfg, tmp_path, show_progress=False)
    assert tr._gpu_engine() is not None and tr._gpu_engine().device.type == device
    batch = next(iter(tr._loader()))
    assert batch["image"].device.type == device and batch["image"].shape == (2, 3, 64, 64)
    ref = tr._gpu_engine().paint(tr._gpu_engine().plan([0, 1]))
    assert torch.equal(batch["surface_map"], ref["surface_map"])
    assert tr.run() == 2
    rec = [json.loads(r) for r in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert len(rec) == 2 and all(0 <= r["data_wait_share"] <= 1 for r in rec)


def test_the_gpu_engine_option_is_checked_with_the_config():
    from nbf.errors import ConfigError
    from train_fixtures import tiny_config
    import dataclasses

    cfg = tiny_config()
    for data in (dataclasses.replace(cfg.data, engine="gpu", population="template"),
                 dataclasses.replace(cfg.data, engine="gpu", source="spin", path="x.npz"),
                 dataclasses.replace(cfg.data, engine="fast")):
        with pytest.raises(ConfigError, match="data"):
            dataclasses.replace(cfg, data=data)


def test_the_engine_checks_the_compiled_rasterizer_once(monkeypatch):
    import nbf_ext

    if not nbf_ext.has_extension():
        pytest.skip("no compiled module")
    eng = SynthPeopleGPU(_config(), "cpu")
    plan = eng.plan([0, 1])
    ref = eng.paint(plan)
    assert eng._raster_op is True  # the CPU twin agrees bitwise
    # a kernel that disagrees is left for PyTorch's rasterizer, with a warning
    broken = SynthPeopleGPU(_config(), "cpu")
    real = nbf_ext.rasterize_mesh

    def off_by_one(vpx, faces, h, w, mask):
        face, bary, depth = real(vpx, faces, h, w, mask)
        return torch.where(face >= 0, face + 1, face), bary, depth

    monkeypatch.setattr(nbf_ext, "rasterize_mesh", off_by_one)
    with pytest.warns(RuntimeWarning, match="compiled rasterizer agrees"):
        out = broken.paint(plan)
    assert broken._raster_op is False
    assert torch.equal(out["surface_map"], ref["surface_map"])


@pytest.mark.parametrize("placement", ["uniform", "centre", "torso"])
def test_gpu_engine_pastes_the_occlusion_patches_as_the_cpu_engine(placement):
    # every crop gets a textured square (some cut by the border); the engine pastes them all
    # in one pass, each resized to its own side: the CPU engine's pipeline is the reference
    from nbf.data.occlusion import OcclusionConfig

    cfg = _config(occluder_prob=0.0, pipeline=PipelineConfig(
        crop_size=S, augment=AugmentConfig(), normalize=False,
        occlusion=OcclusionConfig(prob=1.0, size_range=(20, 60), placement=placement)))
    cpu, gpu = SynthPeople(cfg), SynthPeopleGPU(cfg, "cpu")
    idx = [0, 3, 8, 11]
    plan = gpu.plan(idx)
    assert (plan["patch"][:, 2] > 0).all() and len(set(plan["patch"][:, 2].tolist())) > 1
    ref = collate([cpu[i] for i in idx])
    out = gpu.paint(plan)
    occ, ref_occ = out["occlusion_mask"], ref["occlusion_mask"]
    assert (occ == ref_occ).float().mean() >= 0.99
    # the squares themselves, exactly: their pixels are texture copies in both engines
    x, y, side = (plan["patch"][:, k] for k in range(3))
    if placement == "torso":  # placed on the crop's joints: the CPU engine's keypoints
        from nbf.data.occlusion import torso_patch

        sq = [torso_patch(int(side[b]), plan["patch_tuv"][b], ref["keypoints2d"][b].numpy(), S)
              for b in range(len(idx))]
        x, y = (np.array([getattr(q, a) for q in sq]) for a in ("x", "y"))
        assert len(set(x.tolist())) > 1 and (np.abs(x + side / 2 - S / 2) < S / 3).all()
    for b in range(len(idx)):
        ys, xs = slice(max(y[b], 0), min(y[b] + side[b], S)), slice(max(x[b], 0), min(x[b] + side[b], S))
        assert occ[b, ys, xs].all()
        assert torch.equal(out["image"][b, ys, xs], ref["image"][b, ys, xs]), b
    for k in ("keypoints2d", "smpl_joints2d"):  # visibility after the patch
        assert (out[k][..., 2] == ref[k][..., 2]).float().mean() > 0.98


def test_paint_reads_nothing_back_but_the_body_pixels():
    # Every read of a device value on the host, or copy of a host list or scalar to the
    # device, waits for the stream and leaves the GPU idle while the host queues again. The
    # engine's paint may do that once, for the body pixels' flat indices. Recorded on CPU
    # tensors, where the same calls are made: nonzero / item / tolist / torch.tensor /
    # as_tensor, and indexing with a Python list or a bool mask, from the package's data
    # and body code, with the compiled rasterizer (nbf_ext checks the faces once per tensor
    # on CUDA, every call on the CPU: not counted).
    import os
    import traceback
    from collections import Counter
    from pathlib import Path

    from torch.overrides import TorchFunctionMode

    import nbf

    import nbf_ext

    if not nbf_ext.has_extension():
        pytest.skip("no compiled module: PyTorch's rasterizer reads back its own candidates")
    # with the separator: installed side by side, "…/nbf" is a prefix of "…/nbf_ext"
    pkg, ext = (str(Path(m.__file__).parent) + os.sep for m in (nbf, nbf_ext))
    waits = Counter()

    def bad(name, args):
        if name in ("nonzero", "item", "tolist", "tensor", "as_tensor", "masked_select"):
            return True
        if name == "__getitem__":
            idx = args[1] if isinstance(args[1], tuple) else (args[1],)
            return any(isinstance(i, list) or (isinstance(i, torch.Tensor)
                                               and i.dtype == torch.bool) for i in idx)
        return False

    class Record(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            name = getattr(func, "__name__", "")
            if bad(name, args):
                stack = traceback.extract_stack()[:-1]
                here = [f for f in stack if f.filename.startswith((pkg, ext))]
                if here and here[-1].filename.startswith(pkg):
                    waits[(name, Path(here[-1].filename).name, here[-1].line)] += 1
            return func(*args, **(kwargs or {}))

    from nbf.data.occlusion import OcclusionConfig

    eng = SynthPeopleGPU(_config(pipeline=PipelineConfig(
        crop_size=S, augment=AugmentConfig(),
        occlusion=OcclusionConfig(prob=1.0, size_range=(20, 60)))), "cpu")
    plan = eng.plan([0, 3, 8, 11])
    assert len(plan["rows_patch"]) == 4 and len(plan["rows_occluder0"]) > 0  # steps that run
    eng.paint(plan)  # the first call checks the compiled rasterizer once
    with Record():
        eng.paint(plan)
    assert list(waits) == [("nonzero", "synth_gpu.py", "flat = m.view(-1).nonzero().squeeze(1)")], waits
