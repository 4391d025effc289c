"""The synthetic people engine: random bodies rendered with a z-buffer, with full labels.

Per sample i (generator ``np.random.default_rng([seed, i])``, so any worker reproduces it):

1. pose from :class:`~nbf.data.pose_sampler.PoseSampler`; a person from the population
   ``SynthConfig.population`` (``nbf.body.population``: "train" / "test" people who are not the
   template, with their own mesh and skeleton, β label = the template's β fitted to them; or
   "template": the body model with β ~ N(0, σ²) clipped); global rotation: yaw uniform over
   the full circle (front, side and back views) and a small tilt;
2. the person's own skeleton and skinning pose its mesh; the camera is docs/method.md §4's:
   f = 5000 px at a 320 px crop (f scales with the crop), principal point at the crop
   centre, and the body placed at
   t_z = 2 f / (S · s) for a weak-perspective scale s chosen so the body fills a random
   fraction of the crop;
3. z-buffer rasterization (``raster.py``), Lambertian shading of clothing / skin / hair
   (``appearance.py``) over a random background texture, optional textured occluders;
4. labels: pose, β, translation, K, 24 SMPL and 14 LSP joints in 3D (camera frame) and 2D
   (visibility 0 when outside the crop or under an occluder), silhouette, part map (SMPL joint
   index + 1, 0 = background), surface map (template vertex seen per pixel, occluders
   ignored, −1 = background), box.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Dict, Iterator, Optional, Tuple

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from nbf.body.population import POPULATION_NAMES, TemplatePopulation, load_population

from .appearance import (CLOTH_TEST_PATTERNS, CLOTH_TRAIN_PATTERNS, LightConfig, sample_outfit,
                         shade, surface_regions, vertex_normals)
from .dataset import to_tensors
from .geometry import matrix_to_axis_angle, rot_x, rot_y, rot_z
from .pipeline import REFERENCE_CROP, REFERENCE_FOCAL, PipelineConfig, make_raw_sample, process
from .pose_sampler import PoseSampler, PoseSamplerConfig
from .raster import front_facing, project, rasterize
from .skeleton import LSP_JOINTS, SMPL_INDEX
from .textures import split_of_population, textures_for_split

#: Stream tag of the augmentation generator (the render stream is [seed, index]).
AUGMENT_STREAM = 1


def augmentation_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The augmentation generator of sample ``index`` in ``epoch``: a sample depends only on
    (seed, epoch, index), the same whether rendered on the fly or read from a shard."""
    return np.random.default_rng([seed, index, AUGMENT_STREAM, epoch])


@dataclass(frozen=True)
class SynthConfig:
    num_samples: int = 10000
    seed: int = 0
    population: str = "train"
    crop_size: int = REFERENCE_CROP
    focal_at_reference: float = REFERENCE_FOCAL  # px at a 320-px crop; scaled with crop_size
    fill_range: Tuple[float, float] = (0.6, 0.92)  # body's larger side / crop side
    center_jitter: float = 0.06  # body centre offset, fraction of the crop
    betas_std: float = 1.0
    betas_clip: float = 2.5
    tilt_deg: float = 7.0  # pitch / roll of the whole body ~ N(0, σ), clipped at 2σ
    occluder_prob: float = 0.25
    occluder_size: Tuple[float, float] = (0.12, 0.4)  # fraction of the crop
    background_dir: Optional[str] = None  # folder of images; None: procedural textures
    pose: PoseSamplerConfig = field(default_factory=PoseSamplerConfig)
    light: LightConfig = field(default_factory=LightConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)


def lsp_from_smpl(joints: np.ndarray, vertices: np.ndarray, parts: np.ndarray) -> np.ndarray:
    """LSP-14 [14, 3] for a body model without an evaluation regressor: SMPL joints where
    LSP has the same joint; the head top as the highest head vertex along the neck→head
    direction. Used only when ``BodyOutput.joints_lsp`` is None."""
    out = np.zeros((len(LSP_JOINTS), 3), np.float32)
    for i, name in enumerate(LSP_JOINTS):
        if name in SMPL_INDEX:
            out[i] = joints[SMPL_INDEX[name]]
    up = joints[SMPL_INDEX["head"]] - joints[SMPL_INDEX["neck"]]
    up /= max(np.linalg.norm(up), 1e-8)
    head = vertices[parts == SMPL_INDEX["head"]]
    if len(head):
        out[LSP_JOINTS.index("head_top")] = head[np.argmax(head @ up)]
    return out


def global_rotation(rng: np.random.Generator, tilt_deg: float) -> Tuple[np.ndarray, float]:
    """Root rotation taking SMPL's rest frame (y up, facing +z) to the OpenCV camera frame
    (y down, looking along +z): Rx(π) turns the body upright and towards the camera, then
    yaw (full circle) about its vertical axis and a small tilt. Returns (matrix, yaw°)."""
    yaw, pitch, roll = rotation_angles(rng, tilt_deg)
    return root_rotation(yaw, pitch, roll), float(np.rad2deg(yaw))


def rotation_angles(rng: np.random.Generator, tilt_deg: float) -> np.ndarray:
    """:func:`global_rotation`'s draws: (yaw, pitch, roll) radians [3]."""
    yaw = rng.uniform(-np.pi, np.pi)
    pitch, roll = np.deg2rad(np.clip(rng.normal(0, tilt_deg, 2), -2 * tilt_deg, 2 * tilt_deg))
    return np.array([yaw, pitch, roll])


def root_rotation(yaw, pitch, roll) -> np.ndarray:
    """:func:`global_rotation`'s matrix of its angles (radians, [...]). [..., 3, 3]"""
    return rot_x(np.pi) @ rot_x(pitch) @ rot_z(roll) @ rot_y(yaw)


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """Run torch ops on one thread, then restore the setting. The renderer's tensors are
    ~10⁵ elements: intra-op threads buy little and, on a busy 2-core machine, contend so
    badly that a 0.04 ms op takes 7 ms (measured). DataLoader workers are single-threaded
    already; this makes the main process match."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


class SynthPeople(Dataset):
    """Synthetic people, rendered on the fly. ``__getitem__`` returns the same dict as
    :class:`~nbf.data.dataset.BodyDataset` (plus ``family``); :meth:`render` returns the raw
    sample (uint8 image and labels at crop resolution) used by the writer and the tests."""

    def __init__(self, config: SynthConfig = SynthConfig(), body_model=None):
        """``body_model``: a BodyModel to render instead of ``config.population`` (β drawn per
        sample, like the "template" population)."""
        if config.population not in POPULATION_NAMES:
            raise ValueError(f"SynthConfig.population must be one of {POPULATION_NAMES}, "
                             f"got {config.population!r}")
        self.config = config
        if body_model is not None or config.population == "template":
            if body_model is None:
                from nbf.body import load_template
                body_model = load_template()
            self.population = TemplatePopulation(body_model.eval(), config.betas_std,
                                                 config.betas_clip)
            self.body = body_model  # a BodyModel (v_template, forward(betas, ...))
        else:
            self.population = load_population(config.population).eval()
            self.body = self.population  # a MeshPopulation (template_vertex, forward(index, ...))
        self.sampler = PoseSampler(config.pose)
        self.faces = self.population.faces.to(torch.int64)
        self.parts = self.population.vertex_parts.cpu().numpy()
        self.vertex_parts = torch.from_numpy(self.parts)
        # one topology per population, so the winding found on one rest body holds for all
        self.outward_ccw = _outward_ccw(self.population.rest(self.population.sample(
            np.random.default_rng(0)))[0].float(), self.faces)
        self.split = split_of_population(config.population)
        self.textures = synth_textures(config)
        self.cloth_patterns = CLOTH_TEST_PATTERNS if self.split == "test" else CLOTH_TRAIN_PATTERNS
        self.epoch = 0

    def __len__(self) -> int:
        return self.config.num_samples

    def set_epoch(self, epoch: int) -> None:
        """Augmentation draws depend on the epoch (the rendered people do not)."""
        self.epoch = int(epoch)

    @property
    def focal(self) -> float:
        return self.config.focal_at_reference * self.config.crop_size / REFERENCE_CROP

    def camera_matrix(self) -> np.ndarray:
        S, f = self.config.crop_size, self.focal
        c = (S - 1) / 2.0
        return np.array([[f, 0, c], [0, f, c], [0, 0, 1]], np.float32)

    def _sample_body(self, rng: np.random.Generator):
        cfg = self.config
        family, body_pose = self.sampler.sample(rng)
        person = self.population.sample(rng)
        R, yaw = global_rotation(rng, cfg.tilt_deg)
        orient = matrix_to_axis_angle(R).astype(np.float32)
        with torch.no_grad():
            out = self.population.pose(person, torch.from_numpy(orient)[None],
                                       torch.from_numpy(body_pose)[None])
            rest_verts, rest_joints = self.population.rest(person)
        verts = out.vertices[0].numpy()
        joints = out.joints[0].numpy()
        lsp = (out.joints_lsp[0].numpy() if out.joints_lsp is not None
               else lsp_from_smpl(joints, verts, self.parts))
        # weak-perspective framing → perspective translation (docs/method.md §4)
        lo, hi = verts[:, :2].min(0), verts[:, :2].max(0)
        s = 2.0 * rng.uniform(*cfg.fill_range) / float((hi - lo).max())
        offset = rng.uniform(-cfg.center_jitter, cfg.center_jitter, 2) * 2.0
        txy = -(lo + hi) / 2.0 + offset / s
        tz = 2.0 * self.focal / (cfg.crop_size * s)
        transl = np.array([txy[0], txy[1], tz], np.float32)
        pose = np.concatenate([orient, body_pose]).astype(np.float32)
        return dict(family=family, yaw=yaw, pose=pose, betas=person.betas, transl=transl,
                    verts=verts + transl, joints=joints + transl, lsp=lsp + transl,
                    body_index=person.index, sleeve=person.sleeve, leg=person.leg,
                    rest_verts=rest_verts.float(), rest_joints=rest_joints.numpy(),
                    template_vertex=self.population.template_vertex)

    def _background(self, rng: np.random.Generator) -> np.ndarray:
        """A texture with a random colour cast, partial desaturation and, sometimes, blur (out
        of focus behind the person): the bank's textures look different on every draw."""
        S = self.config.crop_size
        keep = rng.uniform(0.3, 1.0)  # saturation kept
        # one 3 x 3 colour matrix: per-channel gain ∘ (keep · I + (1 − keep) · grey average)
        mix = keep * np.eye(3) + (1.0 - keep) / 3.0
        image = cv2.transform(self.textures.sample(rng, S, S),
                              rng.uniform(0.7, 1.3, 3)[:, None] * mix)
        if rng.uniform() < 0.3:
            image = cv2.GaussianBlur(image, (0, 0), rng.uniform(1.0, 3.0))
        return image

    def _occluders(self, rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
        """Paste 1–2 textured shapes with probability ``occluder_prob``; returns the mask."""
        S = self.config.crop_size
        mask = np.zeros((S, S), np.uint8)
        if rng.uniform() >= self.config.occluder_prob:
            return mask
        for _ in range(int(rng.integers(1, 3))):
            w, h = (rng.uniform(*self.config.occluder_size, 2) * S).astype(int)
            cx, cy = rng.uniform(0, S, 2)
            shape = np.zeros_like(mask)
            if rng.uniform() < 0.5:
                box = ((float(cx), float(cy)), (float(w), float(h)), float(rng.uniform(0, 180)))
                cv2.fillPoly(shape, [cv2.boxPoints(box).astype(np.int32)], 1)
            else:
                cv2.ellipse(shape, (int(cx), int(cy)), (int(w // 2), int(h // 2)),
                            float(rng.uniform(0, 180)), 0, 360, 1, -1)
            tex = self.textures.sample(rng, S, S)
            image[shape > 0] = tex[shape > 0]
            mask |= shape
        return mask

    def render(self, index: int) -> Dict[str, np.ndarray]:
        """Raw sample ``index``: image uint8 [S, S, 3] BGR and its labels (crop frame)."""
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        with single_threaded(), torch.no_grad():
            return self._render(index)

    def skeleton(self, index: int) -> Tuple[np.ndarray, np.ndarray]:
        """LSP-14 joints [14, 3] (camera frame, m) and global orientation [3] (axis-angle) of
        sample ``index`` without rendering it: the same draw as ``render(index)``'s
        ``keypoints3d`` and ``pose[:3]`` (the body is drawn first from the sample's
        generator), at a small fraction of the cost."""
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        with torch.no_grad():
            body = self._sample_body(np.random.default_rng([self.config.seed, index]))
        return body["lsp"], body["pose"][:3]

    def _render(self, index: int) -> Dict[str, np.ndarray]:
        rng = np.random.default_rng([self.config.seed, index])
        S = self.config.crop_size
        body = self._sample_body(rng)
        K = self.camera_matrix()
        verts = torch.from_numpy(body["verts"])
        vpx = project(verts, torch.from_numpy(K))
        frag = rasterize(vpx, self.faces, S, S,
                         front_facing(verts, self.faces, self.outward_ccw))
        outfit = sample_outfit(rng, self.config.light, self.cloth_patterns)
        if body["sleeve"] is not None:  # the body's garments are geometry: colours follow them
            outfit = dataclasses.replace(outfit, sleeve=body["sleeve"], leg=body["leg"])
        image = self._background(rng)
        m = frag.mask
        f = frag.face[m]
        tri = self.faces[f]  # P x 3
        bary = frag.bary[m]
        normals = vertex_normals(verts, self.faces) * (1.0 if self.outward_ccw else -1.0)
        n_px = torch.nn.functional.normalize((normals[tri] * bary[..., None]).sum(1), dim=1)
        rest_px = (body["rest_verts"][tri] * bary[..., None]).sum(1)
        # labels per pixel from the face's vertex nearest to it (largest weight): region and
        # part borders then follow the mesh's edges midway, not a sawtooth of whole faces
        near = tri.gather(1, bary.argmax(1, keepdim=True)).squeeze(1)
        # garment edges cut the interpolated rest-pose point, so hems are smooth within faces
        part_px = self.vertex_parts[near]
        regions = torch.from_numpy(surface_regions(part_px.numpy(), rest_px.numpy(),
                                                   body["rest_joints"], outfit.sleeve,
                                                   outfit.leg))
        color = shade(regions, rest_px, n_px, outfit)
        mnp = m.numpy()
        image[mnp] = color.round().to(torch.uint8).numpy()
        occ = self._occluders(rng, image)
        part_map = np.zeros((S, S), np.uint8)
        part_map[mnp] = (part_px + 1).numpy().astype(np.uint8)
        surface_map = np.full((S, S), -1, np.int16)
        surface_map[mnp] = self._template_ids(body, near.numpy())
        return self._labels(body, K, image, mnp.astype(np.uint8), part_map, occ, surface_map)

    def _template_ids(self, body, vertex: np.ndarray) -> np.ndarray:
        """Template vertex [P] of body vertices [P]: through the body's ``template_vertex``
        map when it has one (people who are not the template), else the ids themselves."""
        tv = body.get("template_vertex", getattr(self.body, "template_vertex", None))
        if tv is None:
            return vertex
        tv = tv.cpu().numpy() if isinstance(tv, torch.Tensor) else np.asarray(tv)
        return tv[vertex]

    @functools.cached_property
    def surface_mirror(self) -> np.ndarray:
        """Mirror permutation [V] of the vertex ids in ``surface_map`` (for flips)."""
        from nbf.body.symmetry import template_mirror_permutation, vertex_mirror_permutation

        if getattr(self.body, "template_vertex", None) is not None:
            return template_mirror_permutation()
        return vertex_mirror_permutation(self.body.v_template.double().cpu().numpy())

    def _labels(self, body, K, image, silhouette, part_map, occ,
                surface_map) -> Dict[str, np.ndarray]:
        S = self.config.crop_size

        def to2d(pts: np.ndarray) -> np.ndarray:
            uv = pts @ K.T
            xy = uv[:, :2] / uv[:, 2:3]
            kp = np.concatenate([xy, np.ones((len(xy), 1))], 1).astype(np.float32)
            ix = np.clip(np.round(xy).astype(int), 0, S - 1)
            inside = (xy[:, 0] >= -0.5) & (xy[:, 0] < S - 0.5) & (xy[:, 1] >= -0.5) & \
                (xy[:, 1] < S - 0.5)
            kp[~inside | (occ[ix[:, 1], ix[:, 0]] > 0), 2] = 0.0
            return kp

        ys, xs = np.nonzero(silhouette)
        bbox = (np.array([xs.min(), ys.min(), xs.max(), ys.max()], np.float32) if len(xs)
                else np.zeros(4, np.float32))
        homog = lambda p: np.concatenate([p, np.ones((len(p), 1))], 1).astype(np.float32)  # noqa
        return dict(image=image, silhouette=silhouette, part_map=part_map, occluder_mask=occ,
                    surface_map=surface_map,
                    pose=body["pose"], betas=body["betas"], transl=body["transl"], K=K,
                    keypoints2d=to2d(body["lsp"]), smpl_joints2d=to2d(body["joints"]),
                    keypoints3d=homog(body["lsp"]), smpl_joints3d=homog(body["joints"]),
                    bbox=bbox, family=body["family"], yaw=np.float32(body["yaw"]))

    def raw_sample(self, index: int) -> Dict[str, np.ndarray]:
        return raw_from_render(self.render(index))

    def __getitem__(self, index: int) -> Dict[str, torch.Tensor]:
        return process_rendered(self.render(index), index, self.config, self.epoch,
                                self.textures, self.surface_mirror)


def synth_textures(config: SynthConfig):
    """The texture source of a config: its population's split of the procedural families
    (bank seeded from ``config.seed``) or of ``config.background_dir``'s categories."""
    tex_seed = int(np.random.default_rng([config.seed, 7]).integers(2**31))
    return textures_for_split(split_of_population(config.population), config.background_dir,
                              tex_seed)


def raw_from_render(r: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
    """The pipeline's raw sample (:func:`make_raw_sample`) of a rendered sample (crop frame:
    the box is the whole image)."""
    S = r["image"].shape[0]
    K = r["K"]
    return make_raw_sample(
        r["image"], ((S - 1) / 2.0, (S - 1) / 2.0), float(S), keypoints2d=r["keypoints2d"],
        pose=r["pose"], betas=r["betas"], keypoints3d=r["keypoints3d"],
        smpl_joints2d=r["smpl_joints2d"], smpl_joints3d=r["smpl_joints3d"],
        transl=r["transl"], focal=np.array([K[0, 0], K[1, 1]]),
        principal_point=K[:2, 2], silhouette=r["silhouette"], part_map=r["part_map"],
        occlusion_mask=r["occluder_mask"], surface_map=r.get("surface_map"))


def process_rendered(r: Dict[str, np.ndarray], index: int, config: SynthConfig, epoch: int,
                     textures, surface_mirror: Optional[np.ndarray] = None
                     ) -> Dict[str, torch.Tensor]:
    """The training sample of rendered sample ``index``: crop pipeline with the augmentation
    stream of (seed, epoch, index). Shared by :class:`SynthPeople` and the shard loader, so
    both give the same sample for the same raw one. ``surface_mirror``: the mirror
    permutation of the surface map's vertex ids (needed when a flip meets a surface map)."""
    rng = augmentation_rng(config.seed, epoch, index)
    out = process(raw_from_render(r), config.pipeline, rng, textures,
                  surface_mirror=surface_mirror)
    out["index"] = np.int64(index)
    return to_tensors(out)


def _outward_ccw(verts: torch.Tensor, faces: torch.Tensor) -> bool:
    """Whether counter-clockwise faces point out of the (closed-ish) mesh: the signed volume
    of a consistently outward-wound mesh is positive."""
    v0, v1, v2 = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    vol = (v0 * torch.linalg.cross(v1, v2)).sum()
    return bool(vol > 0)
