"""Training the dynamic product: the static grid field as canonical space, Δ(x, t) inside the dynamic
region, the temporal consistency loss L_time (eq. 3) and an optional time-dependent colour gain.

The loop, schedules, occupancy carving and coarse-to-fine growth are :class:`Trainer`'s; this
subclass changes what a training step renders (:func:`~vitrina.render.deformed.render_rays_deformed`:
Numba march and compositing around Δ in PyTorch, per-ray times), keeps the dynamic region always
sampled, and adds Δ's optimiser.

A run folder is the static one (DESIGN.md, Formats) plus ``checkpoints/field.pt``'s ``extra["dynamic"]``:
the deformation's config and weights, the appearance gain and the region grid.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from vitrina.datasets import Scene, load
from vitrina.errors import VitrinaError
from vitrina.fields.background import EnvironmentMap
from vitrina.fields.deformation import (DeformationField, DeformationFieldConfig, DeformedField, DynamicRegion,
                                        TimeAppearance, region_from_masks, temporal_loss)
from vitrina.fields.grid import GridFieldConfig
from vitrina.priors import GeometryPriorConfig
from vitrina.fields.regularizers import add_tv_grad
from vitrina.render.deformed import render_image_deformed, render_rays_deformed
from vitrina.render.joint import PlacedField
from vitrina.outputs import atomic_text, make_folder
from vitrina.train.checkpoint import load_checkpoint, load_field
from vitrina.train.run import choose_views, evaluate_frames, interrupted, open_run, save_run_checkpoint
from vitrina.train.trainer import TrainConfig, Trainer


@dataclass
class DynamicTrainConfig(TrainConfig):
    # a step's cost is nearly all per ray (Δ's MLP on the region's samples), so the batch trades steps for
    # gradient noise: at equal rays (1200 x 2048 vs 600 x 4096, lr 0.1) held-out PSNR 24.57 vs 24.77 dB on
    # dnerf_collision, 24.51 vs 22.90 on dnerf_deformation
    rays_per_step: int = 2048
    # not the static default (0.3, 3 decays, measured on static scenes). 1200 steps of 2048 rays, held-out
    # PSNR / SSIM on collision and deformation: lr 0.1 / 22 decays 24.57 / 0.965, 24.51 / 0.938;
    # 0.2 / 22: 24.88 / 0.962, 25.76 / 0.941; 0.3 / 22: 23.75 / 0.957, 26.53 / 0.945; 0.3 / 3: 22.97 / 0.938
    # (Δ learns no motion), 26.14 / 0.913
    lr: float = 0.2
    lr_decays: int = 22
    # the static loop's separate density lr pays here too: 1200 steps, held-out PSNR / SSIM with 1.0 vs
    # lr: deformation 26.70 / 0.946 vs 25.81 / 0.941, collision 26.34 / 0.959 vs 25.60 / 0.962
    density_lr: float | None = 1.0
    opacity_entropy: float = 0.0  # the static default (0.05) is not measured on dynamic scenes
    ndc: bool = False  # the deformed kernel marches world space
    distortion: float = 0.0  # nor is the distortion (and the deformed kernel does not compute it)
    # nor are the static defaults' lighter TV and final anneal: the dynamic figures were measured with these
    tv_density: float = 6e-4
    tv_colour: float = 6e-3
    anneal: float = 0.0
    # the deformed kernel (render.deformed) reads dense canonical grids; at 104^3 they are small anyway
    sparse: bool = False
    # a coarser end than the static default: 104^3 x 4 channels keeps the whole object (grid + Δ) under
    # 5 M parameters (the paper's 5 M against DyNeRF's 100 M+); 160^3 would be 16.4 M. Growing sooner
    # ((0.1, 72), (0.25, 104)) measured worse: collision 24.21 vs 24.57 dB at 1200 steps, lr 0.1
    resolution_schedule: tuple = ((0.0, 48), (0.2, 72), (0.45, 104))
    # the static priors do not hold for a moving product: its label maps are object ids, not the
    # product / stand / background classes; SfM points and their depth see only what stands still
    semantic_weights: tuple | None = None
    points: str = "scene"
    depth_prior: bool = False
    deformation: DeformationFieldConfig = field(default_factory=DeformationFieldConfig)
    deformation_lr: float = 2e-3  # Adam; decays with the grid's learning rate
    time_weight: float = 0.05  # weight of L_time; 0: the ablation without it
    time_points: int = 2048  # points of the region per step on which L_time is evaluated
    # the region Δ acts in: "auto" (from the label maps when the scene has them, else the whole box),
    # "masks", "box" (region_box), or "scene" (the whole box: the ablation "deformation everywhere")
    region: str = "auto"
    region_box: tuple | None = None  # ((x0, y0, z0), (x1, y1, z1)) world units, for region="box"
    region_resolution: int = 32
    occupancy_times: int = 6  # times at which the deformed density is probed for the region's occupancy
    # the static default's 300 / 100 measured no better (1200 steps, lr 0.1: collision 24.90 vs 24.57 dB,
    # deformation 24.27 vs 24.51); an update costs ~0.3 s (Δ at occupancy_times times on the region's cells)
    occupancy_warmup: int = 150
    occupancy_every: int = 50
    dynamic_labels: tuple | None = None  # label values that move (None: "product" if named, else all but 0)
    image_scale: float = 1.0  # resize the images (and intrinsics) on load, e.g. 0.5 for D-NeRF's 800 px
    # train on the product alone: pixels outside its labels become one constant colour (the background),
    # chosen far from the product's own colours unless given. For a product that vitrina compose places
    # in another scene: only the product is wanted, and the rest of its clip (its room, its stand) is
    # otherwise explained by fog in the box. Synth composition's clip, the watch's held-out frames:
    # 16.96 dB after 20 minutes without (the box 99.7 % occupied, 0.39 s a step); with, 5 minutes: 24.79
    # (on the matted frames; 0.12 s a step)
    matte: bool = False
    matte_colour: tuple | None = None
    # with the matte, the label maps are the product's alpha too: + matte_alpha x the mean squared error
    # of each ray's opacity against its pixel's (1 on the product, 0 elsewhere). Without it the product
    # comes out translucent, its colours tinted to cancel the matte behind (a white dial on magenta turns
    # green), which shows as soon as another scene is behind it
    matte_alpha: float = 0.5


def config_from_dict(d: dict) -> DynamicTrainConfig:
    known = {f.name for f in fields(DynamicTrainConfig)}
    unknown = set(d) - known
    if unknown:
        raise VitrinaError(f"unknown training settings: {', '.join(sorted(unknown))}")
    d = dict(d)
    d["field"] = GridFieldConfig(**d.get("field", {}))
    d["deformation"] = DeformationFieldConfig(**d.get("deformation", {}))
    if isinstance(d.get("prior"), dict):
        d["prior"] = GeometryPriorConfig(**d["prior"])
    for key in ("resolution_schedule", "phases", "region_box", "dynamic_labels", "matte_colour"):
        if d.get(key) is not None:
            d[key] = tuple(tuple(x) if isinstance(x, list) else x for x in d[key])
    return DynamicTrainConfig(**d)


def resize_scene(scene: Scene, factor: float) -> Scene:
    """The scene with images, label maps and intrinsics scaled by ``factor`` (area filter; labels nearest),
    held in memory."""
    if factor == 1.0:
        return scene
    import cv2

    cams = scene.cameras.scaled(factor)
    size = lambda i: (int(cams.width[i]), int(cams.height[i]))  # noqa: E731
    images = np.stack([cv2.resize(scene.load_image(i), size(i), interpolation=cv2.INTER_AREA) for i in range(len(scene))])
    masks = None
    if scene.has_masks:
        masks = np.stack([cv2.resize(m, size(i), interpolation=cv2.INTER_NEAREST) if (m := scene.load_mask(i)) is not None
                          else np.zeros(size(i)[::-1], np.uint8) for i in range(len(scene))])
    return Scene(cameras=cams, image_paths=scene.image_paths, images=images, masks=masks, mask_classes=dict(scene.mask_classes), times=scene.times,
                 points=scene.points, point_colors=scene.point_colors, splits=dict(scene.splits),
                 scene_box=scene.scene_box.copy(), background=scene.background.copy(), format=scene.format,
                 root=scene.root, metadata=dict(scene.metadata))


def dynamic_labels(scene: Scene, configured) -> list[int]:
    if configured:
        return [int(v) for v in configured]
    named = [k for k, v in scene.mask_classes.items() if v == "product"]
    return named or [k for k in scene.mask_classes if k != 0]


def choose_region(scene: Scene, frames, box: torch.Tensor, config: DynamicTrainConfig, log=print) -> DynamicRegion:
    """The dynamic region for ``config.region`` (see :class:`DynamicTrainConfig`)."""
    kind = config.region
    if kind == "box" or (kind == "auto" and config.region_box is not None):
        if config.region_box is None:
            raise VitrinaError("region 'box' needs a region box: pass --dynamic-box x0,y0,z0,x1,y1,z1")
        region_box = torch.tensor(config.region_box, dtype=torch.float32).reshape(2, 3)
        if not bool((region_box[1] > region_box[0]).all()):
            raise VitrinaError("the dynamic box's max corner must exceed its min corner on every axis")
        return DynamicRegion(region_box, 1)
    if kind in ("auto", "masks") and scene.has_masks:
        region = region_from_masks(scene, frames, box.numpy(), dynamic_labels(scene, config.dynamic_labels),
                                   config.region_resolution)
        if region is not None and not bool(region.mask.occupied.any()):
            labels = ", ".join(map(str, dynamic_labels(scene, config.dynamic_labels)))
            raise VitrinaError(f"the dynamic region from the label maps is empty (label {labels} agrees in no part of "
                               "the box between nearby frames): check that the label maps belong to these images, "
                               "or give the region with --dynamic-box x0,y0,z0,x1,y1,z1")
        if region is not None:
            log(f"dynamic region from the label maps: {region.mask.fraction:.1%} of the box")
            return region
        if kind == "masks":
            raise VitrinaError("no frame's label maps show a moving object; give --dynamic-box instead")
    elif kind == "masks":
        raise VitrinaError("the scene has no label maps; run vitrina segment, or give --dynamic-box")
    elif kind not in ("auto", "scene"):
        raise VitrinaError(f"unknown dynamic region '{kind}': use auto, masks, box or scene")
    if kind == "auto":
        log("no label maps: the deformation acts in the whole scene box")
    return DynamicRegion(box, 1)


def occupied_box(region: DynamicRegion) -> torch.Tensor:
    """``(2, 3)`` box around the region's occupied cells (the frame Δ's inputs are normalised to)."""
    cells = region.mask.occupied.nonzero()
    g, box = region.mask.resolution, region.box
    lo, hi = cells.min(0).values.float() / g, (cells.max(0).values + 1).float() / g
    return torch.stack([box[0] + lo * (box[1] - box[0]), box[0] + hi * (box[1] - box[0])])


class DynamicTrainer(Trainer):
    def __init__(self, scene: Scene, config: DynamicTrainConfig, train_frames=None, log=print):
        if scene.times is None:
            raise VitrinaError("--dynamic needs per-frame times (D-NeRF 'time' in transforms, or a synth clip)")
        super().__init__(scene, config, train_frames, log)
        self.region = choose_region(scene, self.train_frames, self.box, config, log)
        self.deformation = DeformationField(config.deformation, occupied_box(self.region))
        k = config.deformation.appearance_keyframes
        self.appearance = TimeAppearance(k) if k else None
        self.deform_optimizer = self._make_deform_optimizer()
        counts = torch.as_tensor([int(scene.cameras.width[i] * scene.cameras.height[i]) for i in self.train_frames])
        times = torch.as_tensor(scene.times[self.train_frames], dtype=torch.float32)
        self.ray_times = torch.repeat_interleave(times, counts)  # (N,) the time of every bank ray
        unique = np.unique(scene.times[self.train_frames])
        self.frame_dt = float(np.median(np.diff(unique))) if len(unique) > 1 else 0.0  # "t + 1" of eq. 3
        self.ray_alpha = None  # (N,) the matte's alpha of every bank ray (1: the product)
        if config.matte and config.matte_alpha > 0:
            labels = dynamic_labels(scene, config.dynamic_labels)
            self.ray_alpha = torch.cat([torch.from_numpy(np.isin(scene.load_mask(int(i)), labels).reshape(-1))
                                        for i in self.train_frames]).float()
        if self.region.mask.resolution > 1 and not self.initialised_from_points:
            # a region from the label maps holds everything labelled; with no points to say where the
            # rest is, start with the region alone occupied (D-NeRF: 5x fewer samples than the whole box)
            self.occupancy.occupied[:] = False
        self._include_region()

    def _make_deform_optimizer(self):
        params = list(self.deformation.parameters()) + (list(self.appearance.parameters()) if self.appearance else [])
        return torch.optim.Adam(params, lr=self.config.deformation_lr)

    @property
    def dynamic_field(self) -> DeformedField:
        return DeformedField(self.field, self.deformation, self.region, self.appearance)

    def _include_region(self) -> None:
        """Observed positions of the moving product change with time: its region is always sampled."""
        centres = self.occupancy.cell_centers()
        self.occupancy.occupied |= self.region.contains(centres).view(self.occupancy.occupied.shape)

    def grow(self, resolution: int) -> None:
        """The box shrinks to the occupied cells: first mark the whole region, so that it keeps every
        place the product goes (the next occupancy update carves the region again)."""
        self._include_region()
        super().grow(resolution)

    @torch.no_grad()
    def update_occupancy(self) -> None:
        """Outside the region: the canonical density (static parts do not move). Inside: the cells the
        deformed density occupies at some time (``occupancy_times`` times, a jittered point per
        cell), dilated by one cell, so that Δ is evaluated only where the product can be."""
        super().update_occupancy()
        occ, cfg = self.occupancy, self.config
        centres = occ.cell_centers()
        in_region = self.region.contains(centres)
        points = centres[in_region]
        cell = (occ.box[1] - occ.box[0]) / occ.resolution
        observed = torch.zeros(len(points), dtype=torch.bool)
        dynamic = self.dynamic_field
        for t in np.linspace(0.0, 1.0, cfg.occupancy_times):
            p = points + (torch.rand(points.shape, generator=self.generator) - 0.5) * cell
            density, _ = dynamic.query(p, torch.full((len(p),), float(t)), with_rgb=False)
            observed |= (1.0 - torch.exp(-density * self.sample_step)) > cfg.occupancy_alpha
        grid = torch.zeros(occ.resolution ** 3)
        grid[in_region] = observed.float()
        grid = F.max_pool3d(grid.view((1, 1) + occ.occupied.shape), 3, 1, 1).view(occ.occupied.shape) > 0
        region = in_region.view(occ.occupied.shape)
        occ.occupied = (occ.occupied & ~region) | (region & grid)

    def region_points(self, n: int) -> torch.Tensor:
        """``(n, 3)`` uniform random points in the region's cells."""
        mask = self.region.mask
        cells = mask.occupied.view(-1).nonzero()[:, 0]
        pick = cells[torch.randint(0, len(cells), (n,), generator=self.generator)]
        g = mask.resolution
        ijk = torch.stack([pick // (g * g), (pick // g) % g, pick % g], -1).float()
        rel = (ijk + torch.rand(n, 3, generator=self.generator)) / g
        return mask.box[0] + rel * (mask.box[1] - mask.box[0])

    def _train_step(self, lr: float, progress: float = 0.0) -> dict:
        cfg = self.config
        gamma = self.loss_weights(progress)[2]
        self._set_learning_rate(lr)
        for group in self.deform_optimizer.param_groups:
            group["lr"] = cfg.deformation_lr * lr / cfg.lr
        idx = torch.randint(0, len(self.rays), (cfg.rays_per_step,), generator=self.generator)
        origins, dirs, target, times = self.rays.origins[idx], self.rays.dirs[idx], self.rays.rgb[idx], self.ray_times[idx]
        dynamic = self.dynamic_field
        out = render_rays_deformed(dynamic, origins, dirs, times, self.sample_step, self.occupancy,
                                   self.background_for(dirs), jitter=True, early_stop=cfg.early_stop)
        loss = F.mse_loss(out["rgb"], target)
        total = loss + gamma * self._opacity_entropy(out["opacity"])
        if self.ray_alpha is not None:
            total = total + cfg.matte_alpha * F.mse_loss(out["opacity"], self.ray_alpha[idx])
        l_time = 0.0
        if cfg.time_weight > 0 and self.frame_dt > 0:
            pts = self.region_points(cfg.time_points)
            ts = self.ray_times[torch.randint(0, len(self.ray_times), (cfg.time_points,), generator=self.generator)]
            l_time_t = temporal_loss(dynamic, pts, ts, self.frame_dt, self.sample_step)
            total = total + cfg.time_weight * l_time_t
            l_time = l_time_t.item()
        if self.step == 0:
            self.initial_loss = loss.item()
        self.optimizer.zero_grad(set_to_none=True)  # the kernel's gradient becomes .grad, no copy
        self.deform_optimizer.zero_grad(set_to_none=False)
        total.backward()
        r = self.field.resolution
        tv = add_tv_grad(self.field.density, r, cfg.tv_voxels, gamma * cfg.tv_density, self.generator)
        tv += add_tv_grad(self.field.colour, r, cfg.tv_voxels, gamma * cfg.tv_colour, self.generator)
        self.optimizer.step()
        self.deform_optimizer.step()
        self.step += 1
        if self.step >= cfg.occupancy_warmup and self.step % cfg.occupancy_every == 0:
            self.update_occupancy()
        return {"loss": total.item() + tv, "mse": loss.item(), "l_time": l_time, "tv": tv, "psnr": -10 * math.log10(max(loss.item(), 1e-10)),
                "resolution": r, "samples_per_ray": out["samples_per_ray"], "occupied": self.occupancy.fraction,
                "lr": lr}

    def state_dict(self) -> dict:
        return super().state_dict() | {"deform_optimizer": self.deform_optimizer.state_dict()}

    def load_state(self, field, occupancy, state: dict, dynamic: dict | None = None) -> None:
        super().load_state(field, occupancy, state)
        if dynamic is not None:
            self.deformation.load_state_dict(dynamic["deformation"])
            if self.appearance is not None and dynamic.get("appearance") is not None:
                self.appearance.load_state_dict(dynamic["appearance"])
            self.region = DynamicRegion.from_state(dynamic["region"])
        self.deform_optimizer = self._make_deform_optimizer()
        self.deform_optimizer.load_state_dict(state["deform_optimizer"])

    def render_frame(self, i: int, time: float | None = None) -> np.ndarray:
        """Frame i at its own time (or ``time``), ``(H, W, 3)``."""
        t = float(self.scene.times[i]) if time is None else time
        return render_image_deformed(self.dynamic_field, self.scene.cameras, i, t, self.sample_step, self.occupancy,
                                     self.envmap if self.envmap is not None else self.background,
                                     self.config.early_stop)["rgb"]

    def dynamic_state(self) -> dict:
        return {"deformation_config": asdict(self.config.deformation), "deformation": self.deformation.state_dict(),
                "appearance": None if self.appearance is None else self.appearance.state_dict(),
                "region": self.region.state(), "frame_dt": self.frame_dt,
                "parameters": self.dynamic_field.parameter_count}


def train_dynamic(scene: Scene, config: DynamicTrainConfig, train_frames=None, log=print) -> DynamicTrainer:
    trainer = DynamicTrainer(scene, config, train_frames, log)
    trainer.fit()
    return trainer


# ---- run folders -----------------------------------------------------------------------------------------


def save_dynamic_checkpoint(out: Path, trainer: DynamicTrainer) -> int:
    return save_run_checkpoint(out, trainer, {"dynamic": trainer.dynamic_state()})


def is_dynamic_run(run: Path) -> bool:
    config = Path(run) / "config.json"
    return config.exists() and json.loads(config.read_text()).get("kind") == "dynamic"


def load_dynamic(run: Path) -> tuple[PlacedField, dict]:
    """The dynamic object of a run folder (placed at identity) and the checkpoint's extra dict."""
    field_, occupancy, extra = load_field(run)
    state = extra.get("dynamic")
    if state is None:
        raise VitrinaError(f"{run} holds a static field; train it with --dynamic")
    deformation = DeformationField(DeformationFieldConfig(**state["deformation_config"]), torch.zeros(2, 3))
    deformation.load_state_dict(state["deformation"])
    appearance = None
    if state["appearance"] is not None:
        appearance = TimeAppearance(state["appearance"]["logits"].shape[0])
        appearance.load_state_dict(state["appearance"])
    dynamic = DeformedField(field_, deformation, DynamicRegion.from_state(state["region"]), appearance)
    return PlacedField(dynamic, occupancy), extra


def background_of(extra: dict):
    """The run's background: its environment map (a module of ray directions) or its colour ``(3,)``."""
    if extra.get("envmap") is None:
        return extra["background"]
    envmap = EnvironmentMap(extra["envmap"].shape[2])
    with torch.no_grad():
        envmap.logits.copy_(extra["envmap"])
    return envmap


def dynamic_renderer(run: Path):
    """``(cameras, i, time) -> rgb (H, W, 3)`` for the dynamic object of a run folder."""
    placed, extra = load_dynamic(run)
    background = background_of(extra)
    step = placed.field.canonical.voxel_size * extra.get("step_ratio", 0.5)
    return lambda cameras, i, time: render_image_deformed(placed.field, cameras, i, time, step, placed.occupancy,
                                                          background, extra.get("early_stop", 1e-3))["rgb"]


MATTE_CANDIDATES = np.array([[0, 0, 0], [1, 1, 1], [1, 0, 1], [0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 1, 1], [1, 1, 0]],
                            np.float32)  # black, white and the six primaries / secondaries


def matte_colour_for(scene: Scene, labels, frames) -> np.ndarray:
    """The candidate colour farthest from the product's pixels in ``frames`` (by the 2nd percentile of
    the distance): a matte the product's own colours do not blend into (a white dial on white would vanish)."""
    rng = np.random.default_rng(0)
    pixels = np.concatenate([scene.load_image(int(i))[np.isin(scene.load_mask(int(i)), labels)] for i in frames])
    pixels = pixels[rng.choice(len(pixels), min(len(pixels), 20_000), replace=False)] if len(pixels) else pixels
    if not len(pixels):
        return MATTE_CANDIDATES[2].copy()
    distance = np.linalg.norm(pixels[:, None] - MATTE_CANDIDATES[None], axis=-1)  # (P, K)
    return MATTE_CANDIDATES[int(np.argmax(np.percentile(distance, 2, axis=0)))].copy()


def matte_scene(scene: Scene, labels, colour, data, frames=None) -> Scene:
    """The clip with every pixel outside ``labels`` set to ``colour (3,)`` (None: chosen by
    :func:`matte_colour_for` on ``frames``), which is also its background; no sparse points (they are
    the room's and the stand's, which the matte removes)."""
    masks = [scene.load_mask(i) for i in range(len(scene))] if scene.has_masks else [None]
    if any(m is None for m in masks):
        raise VitrinaError(f"{data}: --matte needs label maps on every frame to tell the product from the rest; "
                           f"segment the clip first (vitrina segment)")
    if colour is None:
        colour = matte_colour_for(scene, labels, range(len(scene)) if frames is None else frames)
    colour = np.asarray(colour, np.float32)
    images = np.stack([np.where(np.isin(m, labels)[..., None], scene.load_image(i), colour) for i, m in enumerate(masks)])
    return Scene(cameras=scene.cameras, image_paths=scene.image_paths, images=images, masks=np.stack(masks),
                 mask_classes=dict(scene.mask_classes), times=scene.times, points=None, point_colors=None,
                 splits=dict(scene.splits), scene_box=scene.scene_box.copy(), background=colour, format=scene.format,
                 root=scene.root, metadata=dict(scene.metadata))


def load_dynamic_scene(data: Path, image_scale: float, matte_colour=None, labels=None) -> Scene:
    """The clip at ``data``, resized; matted onto ``matte_colour`` (see :func:`matte_scene`) when given."""
    scene = resize_scene(load(data), image_scale)
    if scene.times is None:
        raise VitrinaError(f"{data} has no per-frame times; a dynamic run needs a D-NeRF style clip")
    return scene if matte_colour is None else matte_scene(scene, dynamic_labels(scene, labels), matte_colour, data)


def train_dynamic_run(data: Path, out: Path, config: DynamicTrainConfig, train_views: str | None = None,
                      holdout_views: str | None = None, resume: bool = False, overwrite: bool = False,
                      checkpoint_every: int = 500, max_renders: int = 8, log=print) -> dict:
    """``vitrina train --dynamic``: train on the clip at ``data`` into the run folder ``out``."""
    out = Path(out)
    saved = open_run(out, data, resume, overwrite, kind_flag=" --dynamic")
    if saved is not None:
        if saved.get("kind") != "dynamic":
            raise VitrinaError(f"{out} is a static run; resume it without --dynamic")
        data, config = Path(saved["data"]), config_from_dict(saved["train"])
        train_views, holdout_views = saved.get("train_views_spec"), saved.get("holdout_views_spec")
    resume_cmd = f"vitrina train {data} --dynamic -o {out} --resume"
    restart_cmd = f"vitrina train {data} --dynamic -o {out} --overwrite"
    scene = load_dynamic_scene(data, config.image_scale)
    train, holdout = choose_views(scene, train_views, holdout_views)
    if config.matte:
        scene = matte_scene(scene, dynamic_labels(scene, config.dynamic_labels), config.matte_colour, data, train)
        config = replace(config, matte_colour=tuple(float(c) for c in scene.background), background="constant")
        log(f"matted onto {list(config.matte_colour)}: the product alone, on a constant background")
    if not resume:
        make_folder(out, "run", replace=True)  # the inputs are good: only now may an old run go
        (out / "checkpoints").mkdir()
        atomic_text(out / "config.json", json.dumps({
            "kind": "dynamic", "data": str(Path(data).resolve()), "format": scene.format,
            "train_views_spec": train_views, "holdout_views_spec": holdout_views, "train_frames": train.tolist(),
            "holdout_frames": holdout.tolist(), "train": asdict(config)}, indent=2))
    log(f"{scene.format} clip: {len(train)} training frames, {len(holdout)} held out; "
        f"budget {config.budget_minutes:g} min / {config.max_steps} steps")
    trainer = DynamicTrainer(scene, config, train, log=log)
    saved_step = None
    if resume:
        field_, occupancy, extra, state = load_checkpoint(out, restart_cmd)
        if extra.get("dynamic") is None:
            raise VitrinaError(f"{out}'s checkpoint holds no deformation field; start again with {restart_cmd}")
        trainer.load_state(field_.densified(), occupancy, state, extra["dynamic"])
        saved_step = trainer.step
        log(f"resumed at step {trainer.step} ({trainer.elapsed:.0f} s trained)")

    def on_checkpoint(t: DynamicTrainer):
        nonlocal saved_step
        saved_step = save_dynamic_checkpoint(out, t)

    with open(out / "metrics.jsonl", "a") as metrics:
        def on_log(record):
            metrics.write(json.dumps(record) + "\n")
            metrics.flush()

        try:
            trainer.fit(on_log=on_log, on_checkpoint=on_checkpoint, checkpoint_every=checkpoint_every)
        except KeyboardInterrupt:
            raise interrupted(trainer.step, saved_step, resume_cmd, restart_cmd) from None
    summary = {"steps": trainer.step, "seconds": round(trainer.elapsed, 1), "parameters": trainer.dynamic_field.parameter_count}
    if len(holdout):
        summary |= evaluate_frames(lambda cameras, i: trainer.render_frame(int(i)), scene, holdout[:max_renders],
                                   out / "renders")
    atomic_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary


def eval_dynamic_run(run: Path, data: Path | None, split: str, every: int, out: Path) -> dict:
    """``vitrina eval`` of a dynamic run: every ``every``-th frame of ``split``, each at its own camera and time."""
    run = Path(run)
    saved = json.loads((run / "config.json").read_text())
    train = saved["train"]
    scene = load_dynamic_scene(Path(data or saved["data"]), train.get("image_scale", 1.0),
                               train.get("matte_colour") if train.get("matte") else None, train.get("dynamic_labels"))
    if split not in scene.splits:
        raise VitrinaError(f"no split '{split}' in {data or saved['data']}; it has: {', '.join(scene.splits)}")
    render = dynamic_renderer(run)
    frames = scene.splits[split][::max(every, 1)]
    return evaluate_frames(lambda cameras, i: render(cameras, i, float(scene.times[i])), scene, frames, out)
