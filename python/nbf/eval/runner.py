"""``nbf eval``'s engine: a test set through one or more trained pipelines, per setting.

Settings: ``clean``; ``random`` (the data source's own random occluders on every image);
``advocc40`` / ``advocc80`` (per image, the worst AdvOcc patch position, found on the device
with the regression head or the full fit, then the full method runs on that crop).

Methods: for every model, ``init`` (the regression) and ``fit`` (3DNBF fitting from it), both
from one ``NBFPipeline`` call; ablations add ``fit_plain`` (the plain instead of the robust
likelihood) or drop fitting (``init`` only); ``baseline`` adds ``constant`` and
``constant_pose``, one skeleton for every image (``baseline``). The first model is the
reference: the AdvOcc positions are searched with it once, so every model is scored on the
same occluded crops.

Sharding: under ``torchrun`` each rank takes a strided shard of the images and rank 0 gathers
the per-sample arrays (gloo, CPU objects) before the metrics, so the numbers do not depend on
the number of ranks.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, replace
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Subset

from ..camera import feature_map_intrinsics, intrinsics_from_matrix
from ..data.pipeline import denormalize_image, normalize_batch
from ..data.progress import progress
from ..fit.priors import project
from ..model.unet import OUTPUT_STRIDE
from .advocc import ADVOCC_SETTINGS, advocc_grid, paste_patches, patch_masks, \
    visible_under_patches, worst_positions
from ..metrics import M_TO_MM, PROTOCOLS, evaluate_joints, joint_errors, mid_hip

SETTINGS = ("clean", "random") + tuple(ADVOCC_SETTINGS)
SEARCHES = ("regression", "fit")
ABLATIONS = ("init", "plain")
#: Occluder side at the 224-pixel reference crop of each setting (0: none; random: varies).
OCCLUDER_REF_SIZE = {"clean": 0, "advocc40": 40, "advocc80": 80}
#: Stream tags of the AdvOcc texture generator: one draw per (seed, image, setting).
_TEXTURE_STREAM = {"advocc40": 40, "advocc80": 80}
NUM_WORST = 8
#: The method names of the baselines (``EvalConfig.baseline``): the mean camera-frame
#: skeleton and the mean body-frame pose (``nbf.baseline.constant_skeleton`` / ``constant_pose``).
CONSTANT, CONSTANT_POSE = "constant", "constant_pose"
BASELINES = (CONSTANT, CONSTANT_POSE)


@dataclass(frozen=True)
class EvalConfig:
    """What one evaluation run does.

    settings: from ``SETTINGS``; metric_protocol: "standard" | "release" (``metrics``);
    search: how the AdvOcc position is chosen ("regression": the release's; "fit": the full
    fit per position, ~120 fitter steps × positions, slow); search_chunk: positions per
    forward pass; ablations: from ``ABLATIONS``; seed: the AdvOcc texture draws;
    num_worst: worst cases per setting kept for the report's grid; baseline: add the methods
    ``constant`` and ``constant_pose``, one skeleton each for every image (``baseline``).
    """

    settings: tuple = ("clean",)
    metric_protocol: str = "standard"
    batch_size: int = 16
    search: str = "regression"
    search_chunk: int = 64
    ablations: tuple = ()
    seed: int = 0
    num_workers: int = 0
    num_worst: int = NUM_WORST
    show_progress: bool = True
    baseline: bool = False
    keypoints: str = "none"  # "none", "mediapipe" or a keypoint file's path
    keypoint_weight: float = 1.0  # nbf.detect.KEYPOINT_WEIGHT
    keypoint_file: Optional[object] = None  # its keypoints.KeypointFile, when a path

    def __post_init__(self):
        bad = [s for s in self.settings if s not in SETTINGS]
        if bad or not self.settings:
            raise ValueError(f"settings must be a non-empty subset of {SETTINGS}, got "
                             f"{self.settings}")
        if self.metric_protocol not in PROTOCOLS:
            raise ValueError(f"metric_protocol must be one of {PROTOCOLS}, got "
                             f"{self.metric_protocol!r}")
        if self.search not in SEARCHES:
            raise ValueError(f"search must be one of {SEARCHES}, got {self.search!r}")
        bad = [a for a in self.ablations if a not in ABLATIONS]
        if bad:
            raise ValueError(f"ablations must be from {ABLATIONS}, got {self.ablations}")
        for name in ("batch_size", "search_chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def fits(self) -> bool:
        return "init" not in self.ablations


@dataclass(frozen=True)
class EvalModel:
    """One trained pipeline under a report name (``nbf.fit.pipeline.NBFPipeline``)."""

    name: str
    pipeline: object


class EvalData:
    """A test set in the settings' variants: ``dataset(setting)`` is a torch Dataset of the
    samples ``BodyDataset`` / ``SynthPeople`` return (no augmentation); ``textures`` the
    AdvOcc patch source (``sample(rng, h, w)`` → uint8 BGR)."""

    def __init__(self, name: str, datasets: Dict[str, Dataset], textures, crop_size: int):
        self.name, self._datasets, self.textures = name, datasets, textures
        self.crop_size = crop_size
        sizes = {len(d) for d in datasets.values()}
        if len(sizes) != 1:
            raise ValueError(f"the variants of {name} differ in length: {sizes}")
        self.num_samples = sizes.pop()

    def dataset(self, setting: str) -> Dataset:
        key = "random" if setting == "random" else "clean"
        return self._datasets[key]


def synth_data(population: str = "test", num: int = 500, seed: int = 1000,
               crop_size: int = 320, textures_root: Optional[str] = None) -> EvalData:
    """The synthetic people of ``population`` (seeded; test texture families for "test"),
    clean, and with the engine's random occluders on every image."""
    from ..data.pipeline import PipelineConfig
    from ..data.synth import SynthConfig, SynthPeople
    from ..data.textures import dtd_textures, split_of_population, textures_for_split

    base = SynthConfig(num_samples=num, seed=seed, population=population, crop_size=crop_size,
                       pipeline=PipelineConfig(crop_size=crop_size))
    sets = {"clean": SynthPeople(replace(base, occluder_prob=0.0)),
            "random": SynthPeople(replace(base, occluder_prob=1.0))}
    split = split_of_population(population)
    tex = dtd_textures(textures_root, split) if textures_root else \
        textures_for_split(split, None, seed)
    return EvalData(f"synth:{population}", sets, tex, crop_size)


def table_data(path: str, num: Optional[int] = None, seed: int = 1000, crop_size: int = 320,
               textures_root: Optional[str] = None) -> EvalData:
    """An mmhuman3d (HumanData) or SPIN-format ``.npz`` test table through ``BodyDataset``
    (evaluation pipeline); ``random`` pastes one random textured patch per image."""
    from ..data import BodyDataset, DataFormatError, load_humandata_npz, load_spin_npz
    from ..data.occlusion import OcclusionConfig
    from ..data.pipeline import PipelineConfig
    from ..data.textures import dtd_textures, textures_for_split

    try:
        table = load_humandata_npz(path)
    except DataFormatError:
        table = load_spin_npz(path)
    tex = dtd_textures(textures_root, "test") if textures_root else \
        textures_for_split("test", None, seed)
    occ = OcclusionConfig(prob=1.0, size_range=(round(40 * crop_size / 224),
                                                round(120 * crop_size / 224)))
    sets = {"clean": BodyDataset(table, PipelineConfig(crop_size=crop_size), tex, seed),
            "random": BodyDataset(table, PipelineConfig(crop_size=crop_size, occlusion=occ),
                                  tex, seed)}
    if num is not None and num < len(table):
        sets = {k: Subset(d, range(num)) for k, d in sets.items()}
    return EvalData(str(path), sets, tex, crop_size)


def advocc_textures(textures, seed: int, index: int, setting: str, count: int,
                    size: int) -> np.ndarray:
    """The AdvOcc patch textures of image ``index``: a new crop per position, from a
    generator of (seed, index, setting) alone, so shards and batch sizes do not change them.
    → uint8 [count, size, size, 3] BGR (``normalize_batch`` makes network input of them)."""
    rng = np.random.default_rng([seed, index, _TEXTURE_STREAM[setting]])
    return np.stack([textures.sample(rng, size, size) for _ in range(count)])


class _WithTextures(Dataset):
    """A dataset whose samples also carry their AdvOcc textures (``advocc_textures``), so the
    CPU work of drawing them runs in the loader's workers, beside the device's search."""

    def __init__(self, base: Dataset, data: "EvalData", setting: str, seed: int):
        self.base, self.data, self.setting, self.seed = base, data, setting, seed
        positions, self.size = advocc_grid(setting, data.crop_size)
        self.count = positions.shape[0]

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> dict:
        sample = self.base[i]
        sample["advocc_textures"] = torch.from_numpy(advocc_textures(
            self.data.textures, self.seed, int(sample["index"]), self.setting, self.count,
            self.size))
        return sample


def _to(batch: dict, device) -> dict:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


@dataclass
class _Batch:
    """One batch after its setting is applied: network crops, cameras and the truth."""

    images: torch.Tensor  # B x 3 x S x S
    intrinsics: torch.Tensor  # B x 4
    index: torch.Tensor  # B
    gt3d: torch.Tensor  # B x 14 x 3
    gt2d: torch.Tensor  # B x 14 x 3 (x, y, visibility after the setting's occluder)
    pelvis: torch.Tensor  # B x 3 (NaN where the source has no SMPL joints)
    occlusion: torch.Tensor  # B x S x S bool
    corner: torch.Tensor  # B x 2 AdvOcc corner (−1 when none)
    search_error: torch.Tensor  # B: the search's MPJPE at the chosen position (NaN: none)


def _prepare(raw: dict, device) -> _Batch:
    b = _to(raw, device)
    B = b["image"].shape[0]
    missing = (b["has_keypoints3d"] <= 0).nonzero()[:, 0]
    if len(missing):
        raise ValueError(f"samples {b['index'][missing].tolist()} have no 3D joints "
                         "(has_keypoints3d = 0): MPJPE needs them")
    has_j = b["has_smpl_joints"].bool()[:, None]
    pelvis = torch.where(has_j, b["smpl_joints3d"][:, 0, :3].float(),
                         torch.full((B, 3), torch.nan, device=device))
    return _Batch(images=b["image"].float(), intrinsics=intrinsics_from_matrix(b["K"].float()),
                  index=b["index"].long(), gt3d=b["keypoints3d"][..., :3].float(),
                  gt2d=b["keypoints2d"].float().clone(), pelvis=pelvis,
                  occlusion=b["occlusion_mask"] > 0,
                  corner=torch.full((B, 2), -1, dtype=torch.long, device=device),
                  search_error=torch.full((B,), torch.nan, device=device))


def _search_predictor(model: EvalModel, search: str, intrinsics: torch.Tensor
                      ) -> Callable[[torch.Tensor], torch.Tensor]:
    """Occluded crops [n, 3, S, S] of one image → LSP-14 joints [n, 14, 3]."""
    pipe = model.pipeline

    def predict(crops: torch.Tensor) -> torch.Tensor:
        K = intrinsics.expand(crops.shape[0], 4)
        if search == "regression":
            return pipe.regress(crops, K)[0].joints_lsp
        return pipe(crops, K).fit.joints_lsp
    return predict


def apply_advocc(batch: _Batch, textures: torch.Tensor, model: EvalModel, setting: str,
                 config: EvalConfig) -> _Batch:
    """Each image of ``batch`` with the patch at its worst position pasted in (the search
    batched over ``config.search_chunk`` positions per forward pass), visibility and the
    occlusion mask updated. textures: uint8 [B, P, s, s, 3] (``advocc_textures``)."""
    S = batch.images.shape[-1]
    positions, size = advocc_grid(setting, S, device=batch.images.device)
    masks = patch_masks(positions, size, S, S)
    for b in range(batch.images.shape[0]):
        tex = normalize_batch(textures[b].to(batch.images.device))  # P x 3 x s x s
        gt_root = batch.pelvis[b:b + 1] if config.metric_protocol == "release" and \
            not bool(batch.pelvis[b].isnan().any()) else None
        wp = worst_positions(_search_predictor(model, config.search, batch.intrinsics[b:b + 1]),
                             batch.images[b:b + 1], batch.gt3d[b:b + 1], batch.gt2d[b:b + 1],
                             positions, tex, chunk=config.search_chunk, target_pelvis=gt_root)
        i = int(wp.index[0])
        batch.images[b] = paste_patches(batch.images[b:b + 1], positions[i:i + 1],
                                        tex[i:i + 1])[0, 0]
        vis = visible_under_patches(batch.gt2d[b:b + 1], positions[i:i + 1], size, S, S)[0, 0]
        batch.gt2d[b, :, 2] = vis.to(batch.gt2d.dtype)
        batch.occlusion[b] |= masks[i]
        batch.corner[b] = positions[i]
        batch.search_error[b] = wp.error[0]
    return batch


def run_methods(batch: _Batch, models: Sequence[EvalModel], config: EvalConfig,
                constants: Optional[Dict[str, torch.Tensor]] = None,
                setting: str = "clean") -> Dict[str, dict]:
    """Every method's prediction on the batch: name → {joints3d [B, 14, 3], joints2d
    [B, 14, 2], occlusion [B, h, w] (fits only)}. Names: ``init``, ``fit``, ``fit_plain`` for
    the reference model, ``<model>:init`` / ``<model>:fit`` for the others, and each of
    ``constants`` (name → one skeleton [14, 3] for every image)."""
    out: Dict[str, dict] = {}
    for k, model in enumerate(models):
        pipe = model.pipeline
        prefix = "" if k == 0 else f"{model.name}:"
        res = pipe(batch.images, batch.intrinsics, fit=config.fits)
        out[prefix + "init"] = dict(joints3d=res.init.joints_lsp)
        if res.fit is not None:
            out[prefix + "fit"] = dict(joints3d=res.fit.joints_lsp, occlusion=res.fit.occlusion)
        if "plain" in config.ablations and config.fits and k == 0:  # the paper's ablation
            plain = _plain_fitter(pipe)
            Kf = feature_map_intrinsics(batch.intrinsics, stride=OUTPUT_STRIDE)
            r = res.init
            fp = plain.fit(res.features, Kf, r.global_orient, r.body_pose, r.betas, r.transl,
                           second=res.second)  # the fit's starts, the plain likelihood
            out[prefix + "fit_plain"] = dict(joints3d=fp.joints_lsp, occlusion=fp.occlusion)
        if config.keypoints != "none" and config.fits and k == 0:  # nbf.eval.keypoints
            from .keypoints import LIFT_METHOD, METHOD, fit_with_keypoints
            kp = fit_with_keypoints(pipe, batch.images, batch.intrinsics, res,
                                    config.keypoint_weight, config.keypoint_file, setting,
                                    batch.index.cpu().numpy(), batch.corner.cpu().numpy())
            out[prefix + METHOD] = kp[METHOD]
            out[prefix + LIFT_METHOD] = kp[LIFT_METHOD]
    B = batch.images.shape[0]
    for name, joints in (constants or {}).items():
        out[name] = dict(joints3d=joints.to(batch.gt3d).expand(B, -1, -1).contiguous())
    for v in out.values():
        v["joints2d"] = project(v["joints3d"], batch.intrinsics)
    return out


def _plain_fitter(pipe):
    """The pipeline's fitter with the plain likelihood (built once per pipeline)."""
    cached = getattr(pipe, "_plain_fitter", None)
    if cached is None:
        from ..fit.fitter import Fitter
        cfg = replace(pipe.config, robust=False)
        cached = Fitter(pipe.nbv, pipe.bank.features.float(),
                        pipe.bank.background_feature().float(), cfg, body_model=pipe.body_model)
        pipe._plain_fitter = cached
    return cached


def _quick_mpjpe(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Per-sample MPJPE (mm), both rooted at their mid-hip: for ranking worst cases only."""
    p, t = pred - mid_hip(pred)[:, None], gt - mid_hip(gt)[:, None]
    return joint_errors(p, t).mean(1) * M_TO_MM


def _worst_cases(batch: _Batch, preds: Dict[str, dict], method: str, count: int) -> List[dict]:
    """The batch's ``count`` largest-error images of ``method`` as small CPU records."""
    err = _quick_mpjpe(preds[method]["joints3d"], batch.gt3d)
    out = []
    for b in err.argsort(descending=True)[:count].tolist():
        occ = preds[method].get("occlusion")
        out.append(dict(
            index=int(batch.index[b]), error=float(err[b]),
            image=denormalize_image(batch.images[b].cpu().numpy()),
            occluder=batch.occlusion[b].cpu().numpy(),
            posterior=None if occ is None else occ[b].float().cpu().numpy(),
            gt2d=batch.gt2d[b].cpu().numpy(),
            pred2d={m: v["joints2d"][b].cpu().numpy() for m, v in preds.items()
                    if ":" not in m and m not in BASELINES},
            errors={m: float(e) for m, e in
                    ((m, _quick_mpjpe(v["joints3d"][b:b + 1], batch.gt3d[b:b + 1])[0])
                     for m, v in preds.items() if ":" not in m and m not in BASELINES)}))
    return out


def _collate_records(parts: List[dict]) -> dict:
    """Per-batch CPU arrays → one dict of arrays per key (nested per method)."""
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0] if k != "methods"}
    out["methods"] = {m: {k: np.concatenate([p["methods"][m][k] for p in parts])
                          for k in parts[0]["methods"][m]} for m in parts[0]["methods"]}
    return out


def _record(batch: _Batch, preds: Dict[str, dict]) -> dict:
    c = lambda t: t.detach().cpu().numpy()  # noqa: E731
    return dict(index=c(batch.index), gt3d=c(batch.gt3d), gt2d=c(batch.gt2d),
                pelvis=c(batch.pelvis), corner=c(batch.corner),
                search_error=c(batch.search_error),
                occluded_fraction=c(batch.occlusion.float().mean((1, 2))),
                methods={m: dict(joints3d=c(v["joints3d"]), joints2d=c(v["joints2d"]))
                         for m, v in preds.items()})


def _sync(device) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def evaluate_setting(models: Sequence[EvalModel], data: EvalData, setting: str,
                     config: EvalConfig, indices: Sequence[int], device,
                     constants: Optional[Dict[str, torch.Tensor]] = None) -> dict:
    """One setting on this rank's ``indices``: records (per-sample arrays), worst cases and
    seconds spent (data, search, methods); ``constants``: the baselines' skeletons [14, 3]."""
    base = data.dataset(setting)
    if setting in ADVOCC_SETTINGS:
        base = _WithTextures(base, data, setting, config.seed)
    ds = Subset(base, list(indices))
    loader = DataLoader(ds, batch_size=config.batch_size, num_workers=config.num_workers,
                        shuffle=False)
    parts, worst = [], []
    times = dict(data=0.0, search=0.0, methods=0.0)
    ref = "fit" if config.fits else "init"
    t0 = time.perf_counter()
    # the bar counts images: a batch of a slow setting can take minutes
    for raw in progress(loader, total=len(ds), desc=f"{setting} (images)",
                        enabled=config.show_progress, count=lambda raw: len(raw["index"])):
        batch = _prepare(raw, device)
        _sync(device)
        t1 = time.perf_counter()
        times["data"] += t1 - t0
        if setting in ADVOCC_SETTINGS:
            batch = apply_advocc(batch, raw["advocc_textures"], models[0], setting, config)
        _sync(device)
        t2 = time.perf_counter()
        times["search"] += t2 - t1
        preds = run_methods(batch, models, config, constants, setting)
        _sync(device)
        t0 = time.perf_counter()
        times["methods"] += t0 - t2
        parts.append(_record(batch, preds))
        worst = sorted(worst + _worst_cases(batch, preds, ref, config.num_worst),
                       key=lambda w: -w["error"])[:config.num_worst]
    records = _collate_records(parts) if parts else None
    return dict(records=records, worst=worst, seconds=times)


def setting_metrics(records: dict, protocol: str) -> Dict[str, dict]:
    """Per method: the dataset metrics (``evaluate_joints``), per-sample MPJPE / PA-MPJPE
    [n] and per-joint errors [n, 14] (mm, both rooted at their mid-hip)."""
    gt3d = torch.from_numpy(records["gt3d"]).double()
    gt2d = torch.from_numpy(records["gt2d"]).double()
    visible = gt2d[..., 2] > 0
    pelvis = torch.from_numpy(records["pelvis"]).double()
    target_pelvis = None
    if protocol == "release" and not bool(pelvis.isnan().any()):
        target_pelvis = pelvis
    out = {}
    for m, r in records["methods"].items():
        pred = torch.from_numpy(r["joints3d"]).double()
        jm = evaluate_joints(pred, gt3d, protocol, visible=visible, target_pelvis=target_pelvis,
                             pred_2d=torch.from_numpy(r["joints2d"]).double(),
                             target_2d=gt2d[..., :2])
        per_joint = joint_errors(pred - mid_hip(pred)[:, None], gt3d - mid_hip(gt3d)[:, None])
        out[m] = dict(summary=jm.as_dict(), mpjpe=jm.per_sample_mpjpe.numpy(),
                      pa_mpjpe=jm.per_sample_pa_mpjpe.numpy(),
                      per_joint=(per_joint * M_TO_MM).numpy())
    return out


# ----------------------------------------------------------------------------- distribution

def dist_info() -> tuple:
    """(rank, world size), starting a gloo process group under torchrun (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist
    if not dist.is_initialized():
        dist.init_process_group("gloo")
    return dist.get_rank(), dist.get_world_size()


def _gather(obj, rank: int, world: int) -> Optional[list]:
    if world == 1:
        return [obj]
    import torch.distributed as dist
    got = [None] * world if rank == 0 else None
    dist.gather_object(obj, got, dst=0)
    return got


def _merge_ranks(results: List[dict], num_worst: int) -> dict:
    parts = [r["records"] for r in results if r["records"] is not None]
    records = _collate_records(parts)
    order = np.argsort(records["index"], kind="stable")
    records = {k: v[order] for k, v in records.items() if k != "methods"} | {
        "methods": {m: {k: v[order] for k, v in d.items()}
                    for m, d in records["methods"].items()}}
    worst = sorted((w for r in results for w in r["worst"]), key=lambda w: -w["error"])
    seconds = {k: max(r["seconds"][k] for r in results) for k in results[0]["seconds"]}
    return dict(records=records, worst=worst[:num_worst], seconds=seconds)


def run_evaluation(models: Sequence[EvalModel], data: EvalData, config: EvalConfig,
                   device="cpu", rank: int = 0, world: int = 1,
                   on_setting: Optional[Callable[[dict], None]] = None) -> Optional[dict]:
    """Every setting of ``config`` on ``data`` with ``models`` (this rank's strided shard);
    on rank 0 → {setting: {records, worst, seconds, metrics}}, elsewhere None.
    ``on_setting`` (rank 0) gets the results so far after each setting, so a long run that is
    stopped keeps the settings it finished."""
    if not models:
        raise ValueError("models must hold at least one EvalModel")
    indices = list(range(rank, data.num_samples, world))
    constants = None
    if config.baseline:
        from ..baseline import constant_pose, constant_skeleton
        constants = {CONSTANT: constant_skeleton(), CONSTANT_POSE: constant_pose()}
    out = {}
    for setting in config.settings:
        res = evaluate_setting(models, data, setting, config, indices, device, constants)
        got = _gather(res, rank, world)
        if rank == 0:
            merged = _merge_ranks(got, config.num_worst)
            merged["metrics"] = setting_metrics(merged["records"], config.metric_protocol)
            out[setting] = merged
            if on_setting is not None:
                on_setting(out)
    return out if rank == 0 else None
