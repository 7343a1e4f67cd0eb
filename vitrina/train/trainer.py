"""The optimisation loop for the static grid field.

Per step: a batch of random training rays is rendered by the fused kernel (occupancy-skipped samples,
early termination), the appearance loss is back-propagated through it, total variation is added to
the gradient directly, and Adam updates the grid. The grid grows coarse to fine on a schedule of the
wall-clock budget, and the occupancy grid is re-derived from the density grid every few steps.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from vitrina.datasets import Scene
from vitrina.fields.background import EnvironmentMap
from vitrina.fields.grid import GridField, GridFieldConfig
from vitrina.fields.regularizers import add_tv_grad
from vitrina.render import OccupancyGrid
from vitrina.render.fused import render_rays_fused
from vitrina.render.views import render_image
from vitrina.train.rays import build_ray_bank


@dataclass
class TrainConfig:
    budget_minutes: float = 10.0  # wall-clock training time (data loading not included)
    max_steps: int = 100_000  # the other budget; schedules run on whichever is used up first
    rays_per_step: int = 4096
    # (fraction of the budget, grid resolution): coarse-to-fine growth
    resolution_schedule: tuple = ((0.0, 64), (0.15, 96), (0.35, 128), (0.55, 160))
    field: GridFieldConfig = field(default_factory=GridFieldConfig)
    lr: float = 0.1
    lr_final: float = 0.01  # exponential decay from lr to lr_final over the budget
    tv_density: float = 1e-4
    tv_colour: float = 1e-3
    tv_voxels: int = 20_000
    step_ratio: float = 0.5  # ray-marching step, in voxels of the current grid
    occupancy_resolution: int = 64
    occupancy_every: int = 100  # steps between occupancy updates
    occupancy_warmup: int = 300  # first update: density needs time to grow where the images need it
    occupancy_alpha: float = 1e-3  # a cell whose largest per-step alpha is below this is empty
    early_stop: float = 1e-3  # transmittance below which a ray stops
    log_every: int = 100
    # "constant": the scene's background colour (RGBA datasets); "envmap": a learned environment map
    # (real captures); "auto": constant for Blender / D-NeRF style data, envmap otherwise
    background: str = "auto"
    envmap_height: int = 64
    # the field's box is the scene box scaled about its centre: real captures have a stand and a table
    # reaching out of the product box, which an environment map at infinity cannot explain
    # (None: 1.0 with a constant background, 1.5 with an environment map; measured on synth: +1.6 dB)
    box_scale: float | None = None
    # geometric initialisation from the scene's sparse points: cells within `init_radius` cells of a
    # point start occupied and denser, the rest start empty (off when the scene has no points)
    init_from_points: bool = True
    init_radius: int = 2
    init_density: float = 2.0  # raw density added around the points (softplus(2 - 4) ~ 0.13 / unit)
    shrink_box: bool = True  # at each growth stage, fit the box to the occupied cells
    shrink_margin: int = 2  # cells of margin around them
    seed: int = 0


class Trainer:
    def __init__(self, scene: Scene, config: TrainConfig, train_frames=None, log=print):
        self.scene, self.config, self.log = scene, config, log
        self.train_frames = np.asarray(train_frames if train_frames is not None else scene.splits["train"])
        self.generator = torch.Generator().manual_seed(config.seed)
        torch.manual_seed(config.seed)
        kind = config.background
        if kind == "auto":
            kind = "constant" if scene.format in ("blender", "dnerf", "dnerf-npz") else "envmap"
        self.envmap = EnvironmentMap(config.envmap_height) if kind == "envmap" else None
        scale = config.box_scale if config.box_scale is not None else (1.5 if self.envmap else 1.0)
        box = torch.as_tensor(scene.scene_box, dtype=torch.float32)
        centre, half = box.mean(0), 0.5 * (box[1] - box[0]) * scale
        self.box = torch.stack([centre - half, centre + half])
        self.background = torch.as_tensor(scene.background, dtype=torch.float32)
        self.rays = build_ray_bank(scene, self.train_frames)
        first_res = config.resolution_schedule[0][1]
        self.field = GridField(config.field, self.box, resolution=first_res)
        self.occupancy = OccupancyGrid(self.box, config.occupancy_resolution)
        self.initialised_from_points = False
        if config.init_from_points and scene.points is not None and len(scene.points):
            self.initialised_from_points = self.init_from_points(scene.points)
        self.optimizer = self._make_optimizer()
        self.step = 0
        self.elapsed = 0.0  # training seconds so far (survives a resume)
        self.stage = 1  # index of the next resolution_schedule entry
        self.history: list[dict] = []
        self.initial_loss: float | None = None

    @torch.no_grad()
    def init_from_points(self, points) -> bool:
        """Start occupied (and denser) only near the sparse points inside the box. Returns False, and
        changes nothing, when fewer than 50 points fall inside it."""
        pts = torch.as_tensor(points, dtype=torch.float32)
        rel = (pts - self.box[0]) / (self.box[1] - self.box[0])
        rel = rel[((rel >= 0) & (rel < 1)).all(-1)]
        if len(rel) < 50:
            return False
        g, r = self.occupancy.resolution, self.field.resolution
        near = torch.zeros(g, g, g)
        idx = (rel * g).long()
        near[idx[:, 0], idx[:, 1], idx[:, 2]] = 1.0
        k = 2 * self.config.init_radius + 1
        near = F.max_pool3d(near[None, None], k, 1, self.config.init_radius)[0, 0]
        self.occupancy = OccupancyGrid(self.box, g, near > 0)
        # the same neighbourhood at field resolution raises the initial density there
        vertex = F.interpolate(near[None, None], size=(r, r, r), mode="trilinear", align_corners=True)[0, 0]
        self.field.density += self.config.init_density * vertex.reshape(-1, 1)
        return True

    @torch.no_grad()
    def grow(self, resolution: int) -> None:
        """Next coarse-to-fine stage: shrink the box to the occupied cells (plus a margin of
        ``shrink_margin`` cells) once occupancy is known, and resample the grid finer inside it."""
        box = self.field.box.clone()
        if self.config.shrink_box and self.step >= self.config.occupancy_warmup and self.occupancy.occupied.any():
            cells = self.occupancy.occupied.nonzero()
            g, m = self.occupancy.resolution, self.config.shrink_margin
            lo = (cells.min(0).values - m).clamp(min=0).float() / g
            hi = (cells.max(0).values + 1 + m).clamp(max=g).float() / g
            size = self.occupancy.box[1] - self.occupancy.box[0]
            box = torch.stack([self.occupancy.box[0] + lo * size, self.occupancy.box[0] + hi * size])
        self.field.resample(box, resolution)
        self.box = self.field.box.clone()
        old = self.occupancy
        self.occupancy = OccupancyGrid(self.box, old.resolution)
        centres = self.occupancy.cell_centers()
        self.occupancy.occupied = old.lookup(centres).view(self.occupancy.occupied.shape)
        self.optimizer = self._make_optimizer()

    def _make_optimizer(self):
        params = list(self.field.parameters()) + (list(self.envmap.parameters()) if self.envmap else [])
        return torch.optim.Adam(params, lr=self.config.lr, betas=(0.9, 0.99), fused=True)

    def background_for(self, dirs: torch.Tensor) -> torch.Tensor:
        """``(3,)`` constant or ``(N, 3)`` per ray from the environment map."""
        return self.envmap(dirs) if self.envmap is not None else self.background

    @property
    def sample_step(self) -> float:
        return self.field.voxel_size * self.config.step_ratio

    @torch.no_grad()
    def update_occupancy(self) -> None:
        """Occupied cells: the largest per-step alpha of the density grid inside them (dilated by one
        cell so that surfaces growing across a cell border are not cut off)."""
        g = self.occupancy.resolution
        alpha = 1.0 - torch.exp(-self.field.dense_density() * self.sample_step)
        pooled = F.adaptive_max_pool3d(alpha[None, None], g)
        occupied = F.max_pool3d((pooled > self.config.occupancy_alpha).float(), 3, 1, 1)[0, 0] > 0
        self.occupancy = OccupancyGrid(self.box, g, occupied)

    def fit(self, on_log=None, on_checkpoint=None, checkpoint_every: int = 0) -> dict:
        """Train until the time or step budget is used up.

        ``on_log(record)`` gets every log record; ``on_checkpoint(trainer)`` is called every
        ``checkpoint_every`` steps and, if the run is interrupted (Ctrl-C), once more before the
        ``KeyboardInterrupt`` propagates, so no more than a few seconds of work are ever lost.
        """
        cfg = self.config
        budget = cfg.budget_minutes * 60.0
        start = time.perf_counter() - self.elapsed
        try:
            while True:
                self.elapsed = time.perf_counter() - start
                # schedules follow whichever budget, time or steps, runs out first
                progress = max(self.elapsed / budget, self.step / cfg.max_steps)
                if progress >= 1.0:
                    break
                while self.stage < len(cfg.resolution_schedule) and progress >= cfg.resolution_schedule[self.stage][0]:
                    self.grow(cfg.resolution_schedule[self.stage][1])
                    self.stage += 1
                record = self._train_step(cfg.lr * (cfg.lr_final / cfg.lr) ** progress)
                if self.step % cfg.log_every == 0:
                    record |= {"step": self.step, "time": round(time.perf_counter() - start, 2), "progress": progress}
                    self.history.append(record)
                    self.log(record)
                    if on_log:
                        on_log(record)
                if on_checkpoint and checkpoint_every and self.step % checkpoint_every == 0:
                    on_checkpoint(self)
        except KeyboardInterrupt:
            self.elapsed = time.perf_counter() - start
            if on_checkpoint:
                on_checkpoint(self)
            raise
        self.update_occupancy()
        if on_checkpoint:
            on_checkpoint(self)
        return {"steps": self.step, "seconds": self.elapsed}

    def _train_step(self, lr: float) -> dict:
        cfg = self.config
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        origins, dirs, target = self.rays.batch(cfg.rays_per_step, self.generator)
        out = render_rays_fused(self.field, origins, dirs, self.sample_step, self.occupancy,
                                self.background_for(dirs), jitter=True, early_stop=cfg.early_stop)
        loss = F.mse_loss(out["rgb"], target)
        if self.step == 0:
            self.initial_loss = loss.item()  # the ablation's "loss at step 0", with or without init
        self.optimizer.zero_grad(set_to_none=False)
        loss.backward()
        r = self.field.resolution
        tv = add_tv_grad(self.field.density, r, cfg.tv_voxels, cfg.tv_density, self.generator)
        tv += add_tv_grad(self.field.colour, r, cfg.tv_voxels, cfg.tv_colour, self.generator)
        self.optimizer.step()
        self.step += 1
        if self.step >= cfg.occupancy_warmup and self.step % cfg.occupancy_every == 0:
            self.update_occupancy()
        return {"loss": loss.item(), "tv": tv, "psnr": -10 * math.log10(max(loss.item(), 1e-10)), "resolution": r,
                "samples_per_ray": out["samples_per_ray"], "occupied": self.occupancy.fraction, "lr": lr}

    def state_dict(self) -> dict:
        """Everything but the field itself that a resumed run needs."""
        return {"step": self.step, "elapsed": self.elapsed, "stage": self.stage,
                "optimizer": self.optimizer.state_dict(), "generator": self.generator.get_state(),
                "envmap": None if self.envmap is None else self.envmap.state_dict()}

    def load_state(self, field: GridField, occupancy: OccupancyGrid | None, state: dict) -> None:
        self.field = field
        if occupancy is not None:
            self.occupancy = occupancy
        if self.envmap is not None and state.get("envmap") is not None:
            self.envmap.load_state_dict(state["envmap"])
        self.optimizer = self._make_optimizer()
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.elapsed, self.stage = state["step"], state["elapsed"], state["stage"]
        self.generator.set_state(state["generator"])

    def render_frame(self, i: int) -> np.ndarray:
        """Frame i of the scene rendered at its resolution, ``(H, W, 3)`` float32."""
        return render_image(self.field, self.scene.cameras, i, self.sample_step, self.occupancy,
                            self.envmap if self.envmap is not None else self.background,
                            self.config.early_stop)["rgb"]


def train(scene: Scene, config: TrainConfig, train_frames=None, log=print) -> Trainer:
    trainer = Trainer(scene, config, train_frames, log)
    trainer.fit()
    return trainer
