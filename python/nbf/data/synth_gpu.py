"""The synthetic people engine on the GPU: the CPU engine's samples, made in batches on a device.

:class:`SynthPeople` (``synth.py``) renders one sample at a time with NumPy and OpenCV. This
module makes the same samples for a batch of indices at once on any torch device, in two
stages:

* **plan** (host, cheap): every random draw of sample (seed, index) and of its augmentation
  (seed, epoch, index), in the CPU engine's order from the same generators — pose, person,
  rotation, framing, outfit, background and occluder texture windows, occluder outlines, crop
  parameters, colour gains — as a few small arrays (:meth:`SynthPeopleGPU.plan`). No pixels.
* **paint** (device, batched): posing, framing, projection, the z-buffer rasterization
  (the compiled ``nbf_ext.rasterize_mesh``, or :func:`nbf.data.raster.rasterize_batch`
  without it), shading, backgrounds, occluders, the labels,
  then the crop pipeline's warp, fill, colour and normalization
  (:meth:`SynthPeopleGPU.paint`), with OpenCV's calls replaced by their tensor twins
  (:mod:`nbf.data.imgops`).

For a (seed, index) the two engines differ only by float rounding: the mesh is posed and
projected on another device (a pixel whose centre lies on a triangle edge may change face),
and a few OpenCV calls round differently (:mod:`nbf.data.imgops` says which and by how much).
:func:`device_batches` feeds the trainer: plans from DataLoader workers, paint on a side CUDA
stream one batch ahead, batches handed over on the device.
"""

from __future__ import annotations

import copy
import functools
import queue
import threading
import warnings
from typing import Dict, Iterator, List, Optional, Sequence

import cv2
import numpy as np
import torch
import torch.nn.functional as F

import nbf_ext
from nbf.body.population import MeshPopulation

from . import imgops
from .appearance import (_ARM, _HEAD, _LEG, _TORSO, BOTTOM, HAIR, SHOES, SKIN, TOP,
                         cloth_pattern_mask, draw_outfit, outfit_arrays, vertex_normals)
from .geometry import axis_angle_to_matrix, euler_xyz_to_axis_angle, matrix_to_axis_angle
from .pipeline import (_NORM_LUT, _rot3, crop_camera, crop_matrix, normalize_batch,
                       sample_crop_params)
from .occlusion import LSP_HIPS, LSP_NECK, draw_patch
from .raster import rasterize_batch
from .streams import Generator, stream_states
from .skeleton import LSP_FLIP_PERM, SMPL_FLIP_PERM, SMPL_INDEX, flip_smpl_pose
from .synth import AUGMENT_STREAM, SynthConfig, SynthPeople, root_rotation, rotation_angles
from .textures import ProceduralTextures, crop_window

#: Most outline vertices of an occluder (cv2.ellipse2Poly at its finest step: 360 / 5 + 1).
MAX_OUTLINE = 73
MAX_OCCLUDERS = 2
_TEX_FIELDS = 6  # texture window: bank index, y, x, height, width, mirrored
_BLUR_SIGMA_MAX = 3.0  # the CPU engine's background blur: σ ~ U(1, 3)
_IDENTITY = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
_IDENTITY_TOL = 1e-8 + 1e-5 * np.abs(_IDENTITY)  # np.allclose's atol + rtol · |b|
# a sample's steps that do not run (the planner's defaults, read only)
_NO_TEX = (-1,) * _TEX_FIELDS
_NO_PATCH = (0, 0, 0)
_NO_TUV = (0.0, 0.0, 0.0)  # a "torso" patch's draws (occlusion.draw_patch); unused otherwise
_UNIT_GAIN = (1.0, 1.0, 1.0)
_NO_OUTLINE = np.zeros((MAX_OCCLUDERS, MAX_OUTLINE, 2), np.float32)
_NO_OCCLUDER = np.zeros(MAX_OCCLUDERS, np.int64)
_NO_OCCLUDER_TEX = np.zeros((MAX_OCCLUDERS, _TEX_FIELDS), np.int64)


def ellipse_outline(center, axes, angle: float) -> np.ndarray:
    """The polygon cv2.ellipse fills for a filled ellipse (integer centre and semi-axes, angle in
    degrees, rounded as OpenCV does): [N, 2] float vertices, every ``delta`` degrees."""
    r = max(axes)
    delta = 90 if r < 3 else 30 if r < 10 else 18 if r < 15 else 5
    a = np.deg2rad(int(np.rint(angle)) % 360)
    t = np.deg2rad(np.minimum(np.arange(0, 360 + delta, delta), 360))
    x, y = axes[0] * np.cos(t), axes[1] * np.sin(t)
    return np.stack([center[0] + x * np.cos(a) - y * np.sin(a),
                     center[1] + x * np.sin(a) + y * np.cos(a)], 1)


class _Draws:
    """What the planner reads besides the generators: the texture bank's size (the windows'
    draws, in the order the CPU engine makes them) and the people's labels, as arrays (a
    person is one draw, its labels gathered per batch)."""

    def __init__(self, bank_len: int, bank_hw, population: MeshPopulation):
        self.n, (self.h, self.w) = bank_len, bank_hw
        self.num_bodies = population.num_bodies
        self.betas = population.betas_fit.detach().cpu().numpy().astype(np.float32)
        self.sleeve = population.garment_sleeve.detach().cpu().numpy().astype(np.float32)
        self.leg = population.garment_leg.detach().cpu().numpy().astype(np.float32)

    def window(self, rng: np.random.Generator, height: int, width: int) -> tuple:
        """A texture window's draws: (bank index, y, x, height, width, mirrored)."""
        tex = int(rng.integers(0, self.n))  # ProceduralTextures._choose
        return (tex,) + crop_window(rng, self.h, self.w, height, width)

    def person(self, rng: np.random.Generator) -> int:
        """MeshPopulation.sample's one draw: the body's index."""
        return int(rng.integers(self.num_bodies))


def _recolour(crop: torch.Tensor, gain: torch.Tensor, augmented: torch.Tensor) -> torch.Tensor:
    """pipeline._color_and_fill's colour table per image: clip(v · gain) truncated, per channel,
    where ``augmented``. crop uint8 [B, S, S, 3], gain float64 [B, 3], augmented bool [B]."""
    lut = (torch.arange(256, dtype=torch.float64, device=crop.device)[None, :, None]
           * gain[:, None, :]).clamp(0, 255).to(torch.uint8)  # B x 256 x 3
    bidx = torch.arange(len(crop), device=crop.device)[:, None, None, None]
    cidx = torch.arange(3, device=crop.device)[None, None, None, :]
    return torch.where(augmented[:, None, None, None], lut[bidx, crop.long(), cidx], crop)


_THREAD = threading.local()  # .painter: this thread is a painting thread (device_batches)


def _run_only(compiled):
    """``compiled`` (a ``torch.compile``'d function or module) that runs the code compiled so
    far and never compiles: an input it has no code for runs eagerly."""
    if isinstance(compiled, torch.nn.Module):  # its compiled forward holds the code
        return torch._dynamo.run(compiled.forward)
    return torch._dynamo.run(compiled)


class _Kernels:
    """The engine's per-pixel functions, its posing and its keypoints, fused by
    ``torch.compile`` where it is on (CUDA): each image function becomes a few kernels that read
    and write the uint8 images once, instead of dozens of full-size int64 and float
    intermediates; posing (:class:`_Poser`: the population's forward, eagerly 23 chained
    [B, 4, 4] products, each its own cuBLAS launch, the skinning and the framing), the shading
    of the body pixels, the occluders' outlines and the keypoints' projection and crop a few
    kernels each instead of tens of launches. A function whose compile fails is reported once
    and runs eagerly from then on, the others stay compiled (the same arithmetic; compiled float
    steps may round a pixel one level apart, or a joint by ~1e-5 m). ``failed``: the functions
    that fell back, with their errors."""

    _NAMES = ("warp_affine", "warp_inside", "resize_crops", "transform3", "recolour", "normalize",
              "pose", "shade", "fill_convex", "to2d", "crop_keypoints")

    def __init__(self, enabled: bool, poser: torch.nn.Module):
        self.enabled = enabled
        self.failed: Dict[str, str] = {}
        self._eager = dict(warp_affine=imgops.warp_affine, warp_inside=imgops.warp_inside,
                           resize_crops=imgops.resize_crops, transform3=imgops.transform3,
                           recolour=_recolour, normalize=normalize_batch, pose=poser,
                           shade=_shade_pixels, fill_convex=imgops.fill_convex, to2d=_to2d,
                           crop_keypoints=_crop_keypoints)
        # the texture resize, the fill mask and the occluders' outlines run on row subsets of
        # every size, the shading on every batch's own number of body pixels: one dynamic graph
        # (automatic dynamic shapes recompile per size up to dynamo's limit, then run eagerly);
        # the rest run on whole batches
        self._compiled = {k: torch.compile(f, dynamic=k in ("resize_crops", "warp_inside",
                                                             "shade", "fill_convex"))
                          for k, f in self._eager.items()} if enabled else {}
        # on a painting thread (device_batches) the compiled code is only run, never made:
        # an input it was not compiled for runs eagerly. A trace there would turn FX tracing
        # on for the whole process, and the training thread's compiled network (or any module
        # call) would fail meanwhile ("Detected that you are using FX to symbolically trace a
        # dynamo-optimized function"); its first paint compiles (device_batches)
        self._run_only = {k: _run_only(f) for k, f in self._compiled.items()}

    def __getattr__(self, name):
        if name not in _Kernels._NAMES:
            raise AttributeError(name)
        eager = self._eager[name]
        if not self.enabled:
            return eager
        compiled = (self._run_only if getattr(_THREAD, "painter", False)
                    else self._compiled)[name]

        def call(*args, **kwargs):
            if name in self.failed:
                return eager(*args, **kwargs)
            try:
                return compiled(*args, **kwargs)
            except Exception as err:  # noqa: BLE001 - any compiler failure: this one eagerly
                if getattr(torch.fx._symbolic_trace, "_is_fx_tracing_flag", False):
                    # another thread is tracing (the training thread recompiling): not this
                    # function's failure, so this call alone runs eagerly
                    return eager(*args, **kwargs)
                first = (str(err).splitlines() or [""])[0][:200]
                self.failed[name] = f"{type(err).__name__}: {first}"
                warnings.warn(f"nbf.data: torch.compile of the GPU engine's {name} failed "
                              f"({self.failed[name]}); it runs eagerly", RuntimeWarning,
                              stacklevel=2)
                return eager(*args, **kwargs)
        return call


class _Poser(torch.nn.Module):
    """The engine's pose stage, one module for torch.compile: the population's people posed,
    then framed as SynthPeople._sample_body frames them (weak-perspective framing → a
    perspective translation)."""

    def __init__(self, population: MeshPopulation, focal: float, crop_size: int):
        super().__init__()
        self.population, self.focal, self.crop_size = population, focal, crop_size

    def forward(self, body, orient, body_pose, fill, offset) -> Dict[str, torch.Tensor]:
        """body [B] int64, orient [B, 3], body_pose [B, 69], fill [B] and offset [B, 2] (the
        plan's): posed vertices, joints and LSP joints (camera frame), the translation and the
        rest mesh and joints."""
        out = self.population(body, orient, body_pose)
        verts, joints, lsp = out.vertices, out.joints, out.joints_lsp
        lo, hi = verts[..., :2].amin(1), verts[..., :2].amax(1)
        s = 2.0 * fill / (hi - lo).amax(-1).double()
        txy = (-(lo + hi) / 2.0).double() + offset / s[:, None]
        tz = 2.0 * self.focal / (self.crop_size * s)
        transl = torch.cat([txy, tz[:, None]], 1).float()
        return dict(verts=verts + transl[:, None], joints=joints + transl[:, None],
                    lsp=lsp + transl[:, None], transl=transl, rest_verts=out.v_shaped,
                    rest_joints=out.rest_joints)


class SynthPeopleGPU:
    """The samples of ``SynthPeople(config)`` made in batches on ``device``.

    ``plan(indices)`` draws them on the host; ``paint(plan)`` returns the batch dict of
    ``collate([SynthPeople(config)[i] for i in indices])`` on the device (same keys, dtypes
    and shapes). Needs a population of people ("train" / "test") and procedural textures.
    """

    def __init__(self, config: SynthConfig = SynthConfig(), device="cpu",
                 compile: Optional[bool] = None):
        self.cpu = SynthPeople(config)
        if not isinstance(self.cpu.population, MeshPopulation):
            raise ValueError(f"the GPU engine renders a population of people (train / test), "
                             f"got population={config.population!r}")
        if not isinstance(self.cpu.textures, ProceduralTextures):
            raise ValueError("the GPU engine needs procedural textures (background_dir=None)")
        if config.pipeline.crop_size != config.crop_size:
            raise ValueError(f"the GPU engine needs pipeline.crop_size == crop_size, got "
                             f"{config.pipeline.crop_size} and {config.crop_size}")
        self.config = config
        self.device = torch.device(device)
        self.epoch = 0
        bank = np.stack(self.cpu.textures.bank)
        self._draws = _Draws(len(bank), bank.shape[1:3], self.cpu.population)
        self.bank = torch.from_numpy(bank).to(self.device)
        pop = self.cpu.population
        # a copy: the planner's population (host draws, DataLoader workers) stays on the CPU
        self.population = copy.deepcopy(pop).to(self.device)
        self.faces = self.population.faces
        self.vertex_parts = self.population.vertex_parts
        self.template_vertex = self.population.template_vertex
        self.mirror = torch.from_numpy(np.array(self.cpu.surface_mirror, np.int64)).to(
            self.device)
        self.K = torch.from_numpy(self.cpu.camera_matrix()).to(self.device)
        self._raster_op: Optional[bool] = None  # decided on the first batch (_use_raster_op)
        self._norm_lut = torch.from_numpy(_NORM_LUT).to(self.device)
        self._part_group = torch.from_numpy(_part_groups(self.population.weights.shape[1])).to(
            self.device)
        self.ops = _Kernels(self.device.type == "cuda" if compile is None else bool(compile),
                            _Poser(self.population, self.cpu.focal, config.crop_size))

    def __len__(self) -> int:
        return len(self.cpu)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    # ------------------------------------------------------------------ plan (host)

    def _plan_sample(self, rng: np.random.Generator) -> Dict:
        """Every draw of a sample from its generator (``default_rng([seed, index])``'s
        stream), raw: numbers and small arrays that :meth:`plan` turns into a batch's arrays
        (what follows from the draws by arithmetic alone is done there, once for the batch)."""
        cfg, ds = self.config, self.cpu
        S = cfg.crop_size
        _, euler = ds.sampler.sample_euler(rng)  # sampler.sample's draws; converted in plan()
        body = self._draws.person(rng)  # its labels: in plan(), per batch
        angles = rotation_angles(rng, cfg.tilt_deg)  # the matrix: in plan(), per batch
        fill = rng.uniform(*cfg.fill_range)
        offset = rng.uniform(-cfg.center_jitter, cfg.center_jitter, 2)
        outfit = draw_outfit(rng, cfg.light, ds.cloth_patterns)  # its arrays: in plan()
        # background (SynthPeople._background): its colour matrix in plan()
        keep = rng.uniform(0.3, 1.0)
        bg_tex = self._draws.window(rng, S, S)
        gains = rng.uniform(0.7, 1.3, 3)
        sigma = rng.uniform(1.0, 3.0) if rng.uniform() < 0.3 else 0.0
        # occluders (SynthPeople._occluders)
        outline, n_outline, occ_tex = _NO_OUTLINE, _NO_OCCLUDER, _NO_OCCLUDER_TEX
        if rng.uniform() < cfg.occluder_prob:
            outline = np.zeros((MAX_OCCLUDERS, MAX_OUTLINE, 2), np.float32)
            n_outline = np.zeros(MAX_OCCLUDERS, np.int64)
            occ_tex = np.zeros((MAX_OCCLUDERS, _TEX_FIELDS), np.int64)
            for k in range(int(rng.integers(1, 3))):
                w, h = (rng.uniform(*cfg.occluder_size, 2) * S).astype(int)
                cx, cy = rng.uniform(0, S, 2)
                if rng.uniform() < 0.5:
                    box = ((float(cx), float(cy)), (float(w), float(h)),
                           float(rng.uniform(0, 180)))
                    pts = cv2.boxPoints(box).astype(np.int32)
                else:
                    axes = (int(w // 2), int(h // 2))
                    angle = float(rng.uniform(0, 180))
                    pts = ellipse_outline((int(cx), int(cy)), axes, angle)
                outline[k, :len(pts)] = pts
                n_outline[k] = len(pts)
                occ_tex[k] = self._draws.window(rng, S, S)
        return dict(body=body, root_angles=angles, euler=euler, fill=fill, offset=offset,
                    outfit=outfit, bg_tex=bg_tex, keep=keep, gains=gains, sigma=sigma,
                    outline=outline, n_outline=n_outline, occ_tex=occ_tex)

    def _plan_augment(self, rng: np.random.Generator) -> Dict:
        """The crop pipeline's draws (``pipeline.process``) from a sample's augmentation
        generator (``augmentation_rng``'s stream) and what follows from them alone."""
        cfg = self.config
        pc, S = cfg.pipeline, cfg.crop_size
        aug = pc.augment
        centre = ((S - 1) / 2.0, (S - 1) / 2.0)
        params = sample_crop_params(rng, centre, float(S), aug)
        m = crop_matrix(params, S)
        identity = bool((np.abs(m - _IDENTITY) <= _IDENTITY_TOL).all())  # np.allclose
        fill_tex = _NO_TEX
        gain = _UNIT_GAIN
        if aug is not None:
            if not identity and rng.uniform() < aug.background_fill_prob:
                fill_tex = self._draws.window(rng, S, S)
            if aug.color_noise > 0:
                gain = rng.uniform(1 - aug.color_noise, 1 + aug.color_noise, size=3)
        patch = _NO_PATCH
        patch_tuv = _NO_TUV
        patch_tex = _NO_TEX
        if pc.occlusion.prob > 0 and rng.uniform() < pc.occlusion.prob:
            side, q = draw_patch(rng, S, pc.occlusion.size_range, pc.occlusion.placement)
            if pc.occlusion.placement == "torso":  # placed in paint, on the crop's joints
                patch, patch_tuv = (0, 0, side), tuple(q)
            else:
                patch = (int(round(q[0] - side / 2)), int(round(q[1] - side / 2)), side)
            patch_tex = self._draws.window(rng, side, side)
        # the affine's inverse, the crop camera and the 3D map: in plan(), per batch
        return dict(m=m, lut_gain=gain, fill_tex=fill_tex, patch=patch, patch_tuv=patch_tuv,
                    patch_tex=patch_tex,
                    rot_deg=params.rotation, flip=params.flip, box_size=params.box_size,
                    augmented=aug is not None)

    def plan(self, indices: Sequence[int], epoch: Optional[int] = None) -> Dict[str, np.ndarray]:
        """The plans of ``indices`` stacked: each key [B, ...], but ``rows_*`` (the indices of
        the rows a step paints: blur, each occluder, fill, patch). What follows from the draws
        by arithmetic alone is done here, once for the batch, with the operations the CPU
        engine applies to one sample, element by element (the same bits): the person's labels,
        the outfits, the background's colour matrix, the body pose to axis-angle as
        ``PoseSampler.sample`` does, the root rotation as ``SynthPeople`` does, and
        ``pipeline.transform_body``'s pose through the crop. With the "torso" placement
        ``patch`` holds (0, 0, side) and ``patch_tuv`` the draws: paint places the square on
        the crop's joints."""
        epoch = self.epoch if epoch is None else int(epoch)
        idx = np.array([int(i) for i in indices], np.int64)
        if not len(idx):
            raise ValueError("indices is empty: a plan needs at least one sample")
        bad = idx[(idx < 0) | (idx >= len(self))]
        if len(bad):
            raise IndexError(f"index {bad[0]} out of range for {len(self)} samples")
        # each sample's two generators (np.random.default_rng([seed, index]) and
        # augmentation_rng(seed, epoch, index)): their states seeded for the batch, one
        # generator drawing them in turn
        seed = self.config.seed
        states = zip(stream_states([seed, idx]),
                     stream_states([seed, idx, AUGMENT_STREAM, epoch]))
        rng = Generator(np.random.PCG64(0))
        draws = []
        for sample, augment in states:
            rng.bit_generator.state = sample
            d = self._plan_sample(rng)
            rng.bit_generator.state = augment
            d.update(self._plan_augment(rng))
            draws.append(d)
        B = len(draws)

        def col(key, dtype):
            return np.array([d[key] for d in draws], dtype)

        out = dict(index=idx, body=col("body", np.int64))
        people = self._draws
        # the outfits (sleeve and leg: the person's, as SynthPeople takes a mesh body's)
        o = outfit_arrays([d["outfit"] for d in draws], self.cpu.cloth_patterns)
        out.update(betas=people.betas[out["body"]], fill=col("fill", np.float64),
                   offset=col("offset", np.float64) * 2.0, sleeve=people.sleeve[out["body"]],
                   leg=people.leg[out["body"]], colors=o["colors"].astype(np.float32),
                   second=o["second"].astype(np.float32), pattern=o["pattern"].astype(np.int64),
                   period=o["period"].astype(np.float32),
                   light=o["light_dir"].astype(np.float32),
                   ambient=o["ambient"].astype(np.float32),
                   diffuse=o["diffuse"].astype(np.float32), bg_tex=col("bg_tex", np.int64))
        # SynthPeople._background's colour matrix: gain ∘ (keep · I + (1 − keep) / 3)
        keep = col("keep", np.float64)[:, None, None]
        out["bg_mat"] = col("gains", np.float64)[:, :, None] * (keep * np.eye(3)
                                                                + (1.0 - keep) / 3.0)
        out.update(sigma=col("sigma", np.float64), outline=col("outline", np.float32),
                   n_outline=col("n_outline", np.int64), occ_tex=col("occ_tex", np.int64),
                   m=col("m", np.float64), lut_gain=col("lut_gain", np.float64),
                   fill_tex=col("fill_tex", np.int64), patch=col("patch", np.int64),
                   patch_tuv=col("patch_tuv", np.float64), patch_tex=col("patch_tex", np.int64),
                   rot_deg=col("rot_deg", np.float64),
                   flip=col("flip", np.bool_), box_size=col("box_size", np.float32),
                   augmented=col("augmented", np.bool_))
        body_pose = euler_xyz_to_axis_angle(np.deg2rad(col("euler", np.float64)[:, 1:])) \
            .reshape(B, -1).astype(np.float32)
        orient = matrix_to_axis_angle(root_rotation(*col("root_angles", np.float64).T)) \
            .astype(np.float32)
        # transform_body's pose: the root turned by the crop's rotation, mirrored where flipped
        pose = np.concatenate([orient, body_pose], 1).astype(np.float64)
        M = axis_angle_to_matrix(pose[:, :3])
        QM = _rot3(out["rot_deg"], False) @ M
        pose[:, :3] = matrix_to_axis_angle(QM)
        flip = out["flip"]
        pose[flip] = flip_smpl_pose(pose[flip])
        out.update(orient=orient, body_pose=body_pose, pose_out=pose.astype(np.float32))
        # what follows from the crop's draws alone (pipeline.process, sample by sample)
        K = self.cpu.camera_matrix()
        out["m_inv"] = imgops.invert_affine(out["m"])
        out["L"] = _rot3(out["rot_deg"], flip)
        out["K_out"] = crop_camera(np.array([K[0, 0], K[1, 1]], np.float64),
                                   K[:2, 2].astype(np.float64), out["m"], out["L"])
        # the rows each optional step paints, found here: on the device each would be a
        # nonzero() that waits for the stream (these travel with the plan, pinned by the loader)
        out["rows_blur"] = np.flatnonzero(out["sigma"] > 0)
        for k in range(MAX_OCCLUDERS):
            out[f"rows_occluder{k}"] = np.flatnonzero(out["n_outline"][:, k] > 0)
        out["rows_fill"] = np.flatnonzero(out["fill_tex"][:, 0] >= 0)
        out["rows_patch"] = np.flatnonzero(out["patch"][:, 2] > 0)
        return out

    # ------------------------------------------------------------------ paint (device)

    @torch.no_grad()
    def paint(self, plan, normalize: Optional[bool] = None) -> Dict[str, torch.Tensor]:
        """The batch of ``plan`` (:meth:`plan`'s dict, or it packed: :class:`PackedPlan`) on
        this engine's device (see the class docstring)."""
        packed = plan if isinstance(plan, PackedPlan) else PackedPlan.pack(plan)
        p = packed.tensors(self.device)
        body = self._pose(p)
        frag = self._rasterize(body["verts"])
        image, labels = self._paint_people(p, body, frag)
        return self._crop(p, packed.arrays(), body, image, labels, normalize)

    def _pose(self, p) -> Dict[str, torch.Tensor]:
        return self.ops.pose(p["body"], p["orient"], p["body_pose"], p["fill"], p["offset"])

    def _rasterize(self, verts: torch.Tensor, chunk: int = 64):
        S = self.config.crop_size
        z = verts[..., 2:3]
        uv = (verts @ self.K.T)[..., :2] / z.clamp_min(1e-6)
        vpx = torch.cat([uv, z], -1)
        faces, ccw = self.faces, self.cpu.outward_ccw
        v0, v1, v2 = verts[:, faces[:, 0]], verts[:, faces[:, 1]], verts[:, faces[:, 2]]
        facing = (torch.linalg.cross(v1 - v0, v2 - v0) * v0).sum(-1) < 0  # raster.front_facing
        mask = facing if ccw else ~facing
        # The compiled z-buffer op gives the bits of rasterize_batch, in one pass over the batch.
        if self._use_raster_op(vpx, mask):
            return nbf_ext.rasterize_mesh(vpx, faces, S, S, mask)
        frags = [rasterize_batch(vpx[i:i + chunk], faces, S, S, mask[i:i + chunk])
                 for i in range(0, len(verts), chunk)]
        return tuple(torch.cat(t) for t in zip(*frags))  # face, bary [B, S, S(, 3)]

    def _use_raster_op(self, vpx: torch.Tensor, mask: torch.Tensor) -> bool:
        """Whether the compiled rasterizer draws this engine's batches. Built for the device, it
        is checked once, on the first two images of the first batch, against the PyTorch
        rasterizer it replaces: on a device where the two agree on fewer than 99.9 % of pixels
        the engine keeps PyTorch's and warns."""
        if self._raster_op is None:
            cuda = vpx.device.type == "cuda"
            ok = nbf_ext.has_extension() and (not cuda or nbf_ext.has_cuda_kernels())
            if ok:
                S = self.config.crop_size
                mine = nbf_ext.rasterize_mesh(vpx[:2], self.faces, S, S, mask[:2])[0]
                ref = rasterize_batch(vpx[:2], self.faces, S, S, mask[:2])[0]
                agree = float((mine == ref).float().mean())
                ok = agree >= 0.999
                if not ok:
                    warnings.warn(f"nbf.data: the compiled rasterizer agrees with PyTorch's on "
                                  f"{agree:.2%} of pixels on {vpx.device}; the GPU engine uses "
                                  f"PyTorch's", RuntimeWarning, stacklevel=3)
            self._raster_op = ok
        return self._raster_op

    def _textures(self, win: torch.Tensor, height: int, width: int) -> torch.Tensor:
        """Texture windows [B, 6] → uint8 [B, height, width, 3] (ProceduralTextures.sample)."""
        w = win.long()
        return self.ops.resize_crops(self.bank, w[:, 0], w[:, 1], w[:, 2], w[:, 3], w[:, 4],
                                   w[:, 5].bool(), height, width)

    def _background(self, p) -> torch.Tensor:
        S = self.config.crop_size
        img = self.ops.transform3(self._textures(p["bg_tex"], S, S), p["bg_mat"])
        blur = p["rows_blur"]
        if len(blur):
            size = imgops.gaussian_kernel_size(_BLUR_SIGMA_MAX)
            img[blur] = imgops.gaussian_blur(img[blur], p["sigma"][blur], size)
        return img

    def _paint_people(self, p, body, frag):
        S = self.config.crop_size
        face, bary, _ = frag
        B = face.shape[0]
        m = face >= 0
        # the body pixels' flat indices, once: every later read and write goes through them
        # (each boolean-mask index would wait for the device again)
        flat = m.view(-1).nonzero().squeeze(1)
        b = flat // (S * S)
        f = face.view(-1)[flat]
        tri = self.faces[f]  # P x 3
        w = bary.reshape(-1, 3)[flat]
        normals = vertex_normals(body["verts"], self.faces) * (1.0 if self.cpu.outward_ccw
                                                               else -1.0)
        color, near, part_px = self.ops.shade(
            tri, w, b, normals, body["rest_verts"], _region_joints(body["rest_joints"]),
            self.vertex_parts, self._part_group, p["sleeve"], p["leg"], p["colors"],
            p["second"], p["pattern"], p["period"], p["light"], p["ambient"], p["diffuse"])
        image = self._background(p).contiguous()
        image.view(-1, 3)[flat] = color
        occ = torch.zeros(B, S, S, dtype=torch.bool, device=self.device)
        for k in range(MAX_OCCLUDERS):
            rows = p[f"rows_occluder{k}"]
            if not len(rows):
                continue
            shape = self.ops.fill_convex(p["outline"][rows, k], p["n_outline"][rows, k], S, S)
            tex = self._textures(p["occ_tex"][rows, k], S, S)
            image[rows] = torch.where(shape[..., None], tex, image[rows])
            occ[rows] |= shape
        part_map = torch.zeros(B, S, S, dtype=torch.uint8, device=self.device)
        part_map.view(-1)[flat] = (part_px + 1).to(torch.uint8)
        surface = torch.full((B, S, S), -1, dtype=torch.int16, device=self.device)
        surface.view(-1)[flat] = self.template_vertex[near].to(torch.int16)
        labels = dict(silhouette=m.to(torch.uint8), part_map=part_map,
                      occlusion_mask=occ.to(torch.uint8), surface_map=surface,
                      keypoints2d=self.ops.to2d(body["lsp"], self.K, occ),
                      smpl_joints2d=self.ops.to2d(body["joints"], self.K, occ))
        return image, labels

    def _crop(self, p, plan, body, image, labels, normalize) -> Dict[str, torch.Tensor]:
        """pipeline.process for the batch: warp, fill, colour, patch, labels through the crop."""
        cfg = self.config
        S = cfg.crop_size
        inv = p["m_inv"]
        out: Dict[str, torch.Tensor] = {}
        crop = self.ops.warp_affine(image, None, S, inv=inv)
        keys = ("silhouette", "part_map", "occlusion_mask")  # one nearest warp for the three
        maps = self.ops.warp_affine(torch.stack([labels[k] for k in keys], -1), None, S,
                                  nearest=True, inv=inv)
        out.update({k: maps[..., i].contiguous() for i, k in enumerate(keys)})
        surface = self.ops.warp_affine(labels["surface_map"], None, S, nearest=True, border=-1,
                                     inv=inv)
        flip = p["flip"]
        mirrored = torch.where(surface >= 0, self.mirror[surface.long().clamp_min(0)].to(
            torch.int16), surface)
        out["surface_map"] = torch.where(flip[:, None, None], mirrored, surface)
        fill = p["rows_fill"]
        if len(fill):
            inside = self.ops.warp_inside(inv[fill], image.shape[1], image.shape[2], S)
            tex = self._textures(p["fill_tex"][fill], S, S)
            crop[fill] = torch.where(inside[..., None], crop[fill], tex)
        crop = self.ops.recolour(crop, p["lut_gain"].double(), p["augmented"])
        if cfg.pipeline.occlusion.placement == "torso" and len(p["rows_patch"]):
            p = dict(p, patch=_torso_corners(p["patch"], p["patch_tuv"],
                                             labels["keypoints2d"], p["m"], S))
        out["occlusion_mask"] = self._patches(p, plan, crop, out["occlusion_mask"])
        for key, perm in (("keypoints2d", LSP_FLIP_PERM), ("smpl_joints2d", SMPL_FLIP_PERM)):
            out[key] = self.ops.crop_keypoints(labels[key], p["m"], flip,
                                               _device_index(tuple(perm), flip.device),
                                               p["patch"], S)
        out.update(self._body_labels(p, body))
        out["K"] = p["K_out"].float()
        norm = cfg.pipeline.normalize if normalize is None else normalize
        out["image"] = self.ops.normalize(crop, self._norm_lut) if norm else crop
        one = torch.ones(len(crop), device=self.device)
        out["betas"] = p["betas"].float()
        for key in ("has_smpl", "has_keypoints3d", "has_smpl_joints", "has_transl",
                    "has_camera", "has_silhouette"):
            out[key] = one
        out["center"] = torch.full((len(crop), 2), (S - 1) / 2.0, device=self.device)
        out["box_size"] = p["box_size"].float()
        out["rotation"] = p["rot_deg"].float()
        out["flipped"] = flip.float()
        out["index"] = p["index"].long()
        return out

    def _patches(self, p, plan, crop, occ) -> torch.Tensor:
        """pipeline.process's occlusion patch (a textured square at (x, y), clipped to the
        crop) for every row that has one, in one pass: each row's texture resized to its own
        side, pasted where the crop's pixel falls inside its square. Writes ``crop``; returns
        the occlusion mask with the squares set."""
        rows = p["rows_patch"]
        if not len(rows):
            return occ
        S, dev = self.config.crop_size, self.device
        x, y, side = p["patch"][rows].long().unbind(1)
        L = int(np.asarray(plan["patch"])[:, 2].max())  # the host's copy: no device wait
        w = p["patch_tex"][rows].long()
        tex = self.ops.resize_crops(self.bank, w[:, 0], w[:, 1], w[:, 2], w[:, 3], w[:, 4],
                                    w[:, 5].bool(), side, side, L)  # R x L x L x 3
        r = torch.arange(S, device=dev)
        u = r[None, None, :] - x[:, None, None]  # R x 1 x S: column inside the square
        v = r[None, :, None] - y[:, None, None]  # R x S x 1: its row
        s = side[:, None, None]
        inside = (u >= 0) & (u < s) & (v >= 0) & (v < s)  # R x S x S
        flat = (torch.arange(len(rows), device=dev)[:, None, None] * L + v.clamp(0, L - 1)) * L \
            + u.clamp(0, L - 1)
        crop[rows] = torch.where(inside[..., None], tex.reshape(-1, 3)[flat], crop[rows])
        occ[rows] = torch.where(inside, torch.ones_like(occ[rows]), occ[rows])
        return occ

    def _body_labels(self, p, body) -> Dict[str, torch.Tensor]:
        """pipeline.transform_body: the pose from the plan, joints and translation through
        L = flip ∘ Q on the device."""
        flip, L = p["flip"], p["L"]
        out = dict(pose=p["pose_out"].float())
        for key, pts, perm in (("keypoints3d", body["lsp"], LSP_FLIP_PERM),
                               ("smpl_joints3d", body["joints"], SMPL_FLIP_PERM)):
            j = pts.double() @ L.transpose(1, 2)
            j = torch.where(flip[:, None, None], j[:, _device_index(tuple(perm), j.device)], j)
            out[key] = torch.cat([j, torch.ones_like(j[..., :1])], -1).float()
        root, t = body["joints"][:, 0].double(), body["transl"].double()
        out["transl"] = ((L @ root[..., None])[..., 0] - (root - t)).float()
        return out


def _to2d(pts: torch.Tensor, K: torch.Tensor, occ: torch.Tensor) -> torch.Tensor:
    """SynthPeople._labels' to2d: points [B, J, 3] in pixels of the camera K [3, 3], with their
    visibility (0 outside the [B, S, S] occlusion mask's image or occluded). [B, J, 3]"""
    S = occ.shape[1]
    uv = pts @ K.T
    xy = uv[..., :2] / uv[..., 2:3]
    ix = torch.round(xy).long().clamp(0, S - 1)
    inside = (xy[..., 0] >= -0.5) & (xy[..., 0] < S - 0.5) & (xy[..., 1] >= -0.5) \
        & (xy[..., 1] < S - 0.5)
    hit = occ[torch.arange(len(occ), device=occ.device)[:, None], ix[..., 1], ix[..., 0]]
    vis = (inside & ~hit).float()
    return torch.cat([xy, vis[..., None]], -1)


def _torso_corners(patch: torch.Tensor, tuv: torch.Tensor, kp: torch.Tensor, m: torch.Tensor,
                   S: int) -> torch.Tensor:
    """occlusion.torso_patch for a batch: the "torso" squares' corners from their draws tuv
    [B, 3] and the LSP-14 keypoints kp [B, 14, >=2] of the render, through the crop affines m
    [B, 2, 3] (float32 crop keypoints, as the CPU pipeline's). patch [B, 3] (x, y, side) with
    x, y replaced where a side is set. [B, 3] int64"""
    md = m.double()
    xy = kp[..., :2].double() @ md[:, :, :2].transpose(1, 2) + md[:, None, :, 2]
    xy = xy.float().double()  # rounded through float32, as the CPU pipeline's keypoints
    pelvis = (xy[:, LSP_HIPS[0]] + xy[:, LSP_HIPS[1]]) * 0.5
    d = xy[:, LSP_NECK] - pelvis
    length = torch.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    c = (pelvis + tuv[:, :1] * d + length[:, None] * tuv[:, 1:3]).clamp(0, S)
    side = patch[:, 2]
    corner = torch.round(c - side[:, None].double() / 2).long()
    return torch.where((side > 0)[:, None], torch.cat([corner, side[:, None]], 1), patch)


def _crop_keypoints(kp: torch.Tensor, m: torch.Tensor, flip: torch.Tensor, perm: torch.Tensor,
                    patch: torch.Tensor, S: int) -> torch.Tensor:
    """2D keypoints [B, J, 3] through the crop affines m [B, 2, 3] (float64, as the CPU
    pipeline), reordered by ``perm`` [J] where flipped [B], with their visibility after the
    crop and its occlusion patch [B, 3]. [B, J, 3]"""
    md = m.double()
    xy = (kp[..., :2].double() @ md[:, :, :2].transpose(1, 2) + md[:, None, :, 2]).float()
    kp = torch.cat([xy, kp[..., 2:]], -1)
    kp = torch.where(flip[:, None, None], kp[:, perm], kp)
    return _visibility(kp, S, patch)


def _visibility(kp: torch.Tensor, S: int, patch: torch.Tensor) -> torch.Tensor:
    """occlusion.visibility_after_occlusion for a batch; patch [B, 3] (x, y, side; side 0 =
    none)."""
    x, y = kp[..., 0], kp[..., 1]
    hidden = (x < -0.5) | (x >= S - 0.5) | (y < -0.5) | (y >= S - 0.5)
    px, py, size = (patch[:, i, None].float() for i in range(3))
    under = (size > 0) & (x >= px - 0.5) & (x < px + size - 0.5) & (y >= py - 0.5) \
        & (y < py + size - 0.5)
    return torch.cat([kp[..., :2], torch.where(hidden | under, 0.0, kp[..., 2])[..., None]], -1)


_ALIGN = 8  # bytes: every array of a packed plan starts at a multiple of its item size


@functools.lru_cache(maxsize=None)
def _torch_dtype(dtype: str) -> torch.dtype:
    return torch.from_numpy(np.empty(0, np.dtype(dtype))).dtype


class PackedPlan:
    """A plan's arrays in one byte buffer, each at an aligned offset: one tensor for a
    DataLoader worker to share, for its pin-memory thread to pin and for the engine to copy
    to the device, where a dict of ~40 arrays costs the main process one shared-memory file,
    one pinned block and one copy each. ``layout``: (key, dtype, shape, offset) per array."""

    __slots__ = ("layout", "buffer")

    def __init__(self, layout: tuple, buffer: torch.Tensor):
        self.layout, self.buffer = layout, buffer

    @classmethod
    def pack(cls, plan: Dict) -> "PackedPlan":
        arrays = [(k, np.ascontiguousarray(v)) for k, v in plan.items()]
        layout, offset = [], 0
        for k, a in arrays:
            layout.append((k, a.dtype.str, a.shape, offset))
            offset += -(-a.nbytes // _ALIGN) * _ALIGN
        buffer = np.empty(offset, np.uint8)
        for (k, a), (_, _, _, o) in zip(arrays, layout):
            buffer[o:o + a.nbytes] = a.reshape(-1).view(np.uint8)
        return cls(tuple(layout), torch.from_numpy(buffer))

    def pin_memory(self) -> "PackedPlan":  # called by the DataLoader's pin-memory thread
        return PackedPlan(self.layout, self.buffer.pin_memory())

    def arrays(self) -> Dict[str, np.ndarray]:
        """The plan's arrays on the host: views of the buffer."""
        raw = self.buffer.numpy()
        return {k: raw[o:o + int(np.prod(shape, dtype=np.int64)) * np.dtype(dt).itemsize]
                .view(dt).reshape(shape) for k, dt, shape, o in self.layout}

    def tensors(self, device: torch.device) -> Dict[str, torch.Tensor]:
        """The plan's arrays on ``device``: one copy of the buffer, without waiting for the
        stream (a pageable buffer is pinned first: a copy from pageable memory is
        synchronous), and views of it."""
        buf = self.buffer
        if device.type == "cuda" and not buf.is_pinned():
            buf = buf.pin_memory()
        buf = buf.to(device, non_blocking=True)
        out = {}
        for k, dt, shape, o in self.layout:
            t = _torch_dtype(dt)
            n = int(np.prod(shape, dtype=np.int64)) * t.itemsize
            out[k] = buf[o:o + n].view(t).view(shape)
        return out


@functools.lru_cache(maxsize=None)
def _device_index(values: tuple, device: torch.device) -> torch.Tensor:
    """An index list as an int64 tensor on ``device``, made once: indexing with a Python list,
    or a tensor built from one per call, copies it from the host and waits for the stream."""
    return torch.tensor(values, dtype=torch.int64, device=device)


def _part_groups(num_parts: int) -> np.ndarray:
    """[num_parts] int64: the garment group :func:`_surface_regions` reads of each body part
    (0 none, 1 torso or head, 2 arm, 3 leg), one gather per pixel instead of three isin."""
    groups = np.zeros(num_parts, np.int64)
    for g, names in ((1, _TORSO | _HEAD), (2, _ARM), (3, _LEG)):
        for n in names:
            assert groups[SMPL_INDEX[n]] == 0, n  # the groups are disjoint
            groups[SMPL_INDEX[n]] = g
    return groups


_REGION_JOINTS = ("neck", "spine1", "left_shoulder", "left_wrist", "left_hip", "left_ankle",
                  "head")


def _region_joints(rest_joints: torch.Tensor) -> torch.Tensor:
    """The rest joints [B, 7, 3] that :func:`_surface_regions` reads, of [B, 24, 3]: gathered per
    pixel they are 7 rows, not 24."""
    return rest_joints[:, _device_index(tuple(SMPL_INDEX[n] for n in _REGION_JOINTS),
                                        rest_joints.device)]


def _shade_pixels(tri, w, b, normals, rest_verts, region_joints, vertex_parts, part_group,
                  sleeve, leg, colors, second, pattern, period, light, ambient, diffuse):
    """The body pixels' colours: each pixel's normal and rest-pose point interpolated from its
    triangle's corners, its garment region, and its shade with its own sample's outfit.

    tri, w [P, 3] (corner vertices, barycentrics), b [P] (sample of each pixel); normals and
    rest_verts [B, V, 3]; region_joints [B, 7, 3] (:func:`_region_joints`); vertex_parts [V];
    part_group (:func:`_part_groups`); the outfit's arrays of the plan [B, ...].
    Returns uint8 colours [P, 3], the nearest corner [P] and its body part [P]."""
    n_px = F.normalize((normals[b[:, None], tri] * w[..., None]).sum(1), dim=1)
    rest_px = (rest_verts[b[:, None], tri] * w[..., None]).sum(1)
    near = tri.gather(1, w.argmax(1, keepdim=True)).squeeze(1)
    part_px = vertex_parts[near]
    region = _surface_regions(part_px, rest_px, region_joints[b], sleeve[b], leg[b], part_group)
    # appearance.shade with each point's own sample's outfit
    base, alt = colors[b, region], second[b, region]
    use_alt = cloth_pattern_mask(pattern[b, region], rest_px[:, 0] + rest_px[:, 2],
                                 rest_px[:, 1], period[b, region])
    albedo = torch.where(use_alt[:, None], alt, base)
    lambert = (n_px * light[b]).sum(1).clamp_min(0.0)
    color = (albedo * (ambient[b] + diffuse[b] * lambert)[:, None]).clamp(0, 255)
    return color.round().to(torch.uint8), near, part_px


def _surface_regions(parts, rest, joints, sleeve, leg, part_group) -> torch.Tensor:
    """appearance.surface_regions with per-point joints [P, 7, 3] (:func:`_region_joints`),
    sleeve and leg [P]."""
    J = lambda name: joints[:, _REGION_JOINTS.index(name)]  # noqa: E731
    x, y, z = rest[:, 0].abs(), rest[:, 1], rest[:, 2]
    region = torch.full_like(parts, SKIN)
    group = part_group[parts]
    torso, arm, leg_v = group == 1, group == 2, group == 3

    def paint(where, value):  # later rules override earlier ones, as the CPU engine's
        return torch.where(where, value, region)

    region = paint(torso & (y < J("neck")[:, 1] - 0.03), TOP)
    region = paint(torso & (y < J("spine1")[:, 1]), BOTTOM)
    sh, wr = J("left_shoulder")[:, 0].abs(), J("left_wrist")[:, 0].abs()
    region = paint(arm & (x < sh + sleeve * (wr - sh)), TOP)
    hip, ankle = J("left_hip")[:, 1], J("left_ankle")[:, 1]
    region = paint(leg_v & (y > hip - leg * (hip - ankle)), BOTTOM)
    region = paint(leg_v & (y < ankle + 0.03), SHOES)
    head = parts == SMPL_INDEX["head"]
    hj = J("head")
    return paint(head & ((y > hj[:, 1] + 0.08) | ((z < hj[:, 2]) & (y > hj[:, 1] - 0.04))), HAIR)


class _PlanSet(torch.utils.data.Dataset):
    """Plans of batches of indices, for DataLoader workers (the host half of the engine)."""

    def __init__(self, engine: SynthPeopleGPU, batches: List[List[int]], epoch: int):
        self.engine, self.batches, self.epoch = engine, batches, epoch

    def __len__(self) -> int:
        return len(self.batches)

    def __getitem__(self, i: int) -> PackedPlan:
        return PackedPlan.pack(self.engine.plan(self.batches[i], self.epoch))


def device_batches(engine: SynthPeopleGPU, batches: Iterator[List[int]], workers: int = 8,
                   prefetch: int = 2, paint_size: int = 512
                   ) -> Iterator[Dict[str, torch.Tensor]]:
    """Batches of ``engine`` for lists of indices, on its device: plans drawn by ``workers``
    DataLoader processes, painted on a side CUDA stream ahead of the consumer (on the CPU, in
    the calling thread). Consecutive batches are planned and painted together, up to
    ``paint_size`` crops a paint, and handed out one by one (views of the paint's tensors):
    a paint's host work (about a thousand kernel launches) does not grow with its size."""
    if paint_size < 1:
        raise ValueError(f"paint_size must be >= 1, got {paint_size}")
    groups = _group(list(batches), paint_size)
    # the workers need a CPU-only copy of the planner: the engine's device tensors stay here
    planner = _Planner(engine)
    loader = torch.utils.data.DataLoader(
        _PlanSet(planner, [sum(g, []) for g in groups], engine.epoch), batch_size=None,
        shuffle=False, num_workers=workers, prefetch_factor=prefetch if workers > 0 else None,
        pin_memory=engine.device.type == "cuda")
    if engine.device.type != "cuda":
        for plan, group in zip(loader, groups):
            yield from _split(engine.paint(plan), group)
        return
    plans = iter(loader)  # workers start here, in the calling thread
    stream = torch.cuda.Stream(engine.device)
    # ``prefetch`` paints ahead, each handing out its batches
    q: "queue.Queue" = queue.Queue(maxsize=max(prefetch, 1) * max(map(len, groups), default=1))
    done = object()

    def paint(plan, group):
        with torch.cuda.stream(stream):
            painted = engine.paint(plan)
            event = torch.cuda.Event()
            event.record(stream)
        for batch in _split(painted, group):
            q.put((batch, event))

    def produce():
        try:
            for n, (plan, group) in enumerate(zip(plans, groups)):
                # the first paint compiles the engine's functions on the thread that runs
                # them from then on, while the consumer waits for its first batch and traces
                # nothing; after it, this thread only runs the code compiled so far (_Kernels)
                _THREAD.painter = n > 0
                paint(plan, group)
        except BaseException as exc:  # handed to the consumer, which raises it
            q.put((exc, None))
            return
        q.put((done, None))

    thread = threading.Thread(target=produce, daemon=True)
    thread.start()
    current = torch.cuda.current_stream(engine.device)
    while True:
        batch, event = q.get()
        if batch is done:
            break
        if isinstance(batch, BaseException):
            raise batch
        current.wait_event(event)
        for v in batch.values():
            v.record_stream(current)
        yield batch
    thread.join()


def _group(batches: List[List[int]], size: int) -> List[List[List[int]]]:
    """Consecutive batches in groups of at most ``size`` indices (a batch larger than that
    alone)."""
    groups: List[List[List[int]]] = []
    n = 0
    for b in batches:
        b = [int(i) for i in b]
        if not groups or n + len(b) > size:
            groups.append([])
            n = 0
        groups[-1].append(b)
        n += len(b)
    return groups


def _split(painted: Dict[str, torch.Tensor], group: List[List[int]]
           ) -> Iterator[Dict[str, torch.Tensor]]:
    start = 0
    for b in group:
        yield {k: v[start:start + len(b)] for k, v in painted.items()}
        start += len(b)


class _Planner:
    """The host half of :class:`SynthPeopleGPU` (no device tensors, so it pickles cheaply to
    DataLoader workers)."""

    def __init__(self, engine: SynthPeopleGPU):
        self.config, self.cpu, self._draws = engine.config, engine.cpu, engine._draws
        self.epoch = engine.epoch

    _plan_sample = SynthPeopleGPU._plan_sample
    _plan_augment = SynthPeopleGPU._plan_augment
    plan = SynthPeopleGPU.plan

    def __len__(self) -> int:
        return len(self.cpu)
