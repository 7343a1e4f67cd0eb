"""The schedule side of training: what changes with progress (the fraction of the budget used) and
the strategies the loop calls between steps (after gsplat's strategies and nerfacc's
``update_every_n_steps``):

- :class:`Schedule`: learning rate, loss weights of the two phases, growth stages, convergence;
- :class:`Growth`: a coarse-to-fine stage (shrink the box to the occupied cells, resample the grid,
  allocate only near the surface, carry Adam's moments over);
- :class:`Occupancy`: the occupancy grid re-derived from the density every few steps.

The dynamic trainer passes its own growth and occupancy (:mod:`vitrina.train.dynamic`).
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F

from vitrina.render import OccupancyGrid
from vitrina.train.config import TrainConfig

if TYPE_CHECKING:
    from vitrina.train.trainer import Trainer


class Schedule:
    def __init__(self, config: TrainConfig, stages: tuple):
        self.config, self.stages = config, stages  # stages: ((fraction of the budget, resolution), ...)
        self.stage = 1  # index of the next growth stage
        self.losses: list[float] = []  # total loss per step since the last growth, for the convergence test
        self.tail_end: int | None = None  # set when converged: the step at which training stops

    def learning_rate(self, progress: float) -> float:
        cfg = self.config
        lr = cfg.lr * cfg.lr_decay ** math.floor(progress * cfg.lr_decays)
        if cfg.anneal > 0 and progress > 1.0 - cfg.anneal:
            lr *= cfg.anneal_to ** ((progress - (1.0 - cfg.anneal)) / cfg.anneal)
        return lr * 0.1 if self.tail_end is not None else lr

    def loss_weights(self, progress: float) -> tuple[float, float, float]:
        """``(alpha, beta, gamma)`` of the phase that ``progress`` is in."""
        current = self.config.phases[0]
        for phase in self.config.phases:
            if progress >= phase[0]:
                current = phase
        return tuple(current[1:])

    def growth_due(self, progress: float) -> list[int]:
        """The resolutions of the stages ``progress`` has reached since the last call."""
        due = []
        while self.stage < len(self.stages) and progress >= self.stages[self.stage][0]:
            due.append(self.stages[self.stage][1])
            self.stage += 1
        return due

    def finished(self, step: int) -> bool:
        return self.tail_end is not None and step >= self.tail_end

    def check_convergence(self, step: int, loss: float) -> None:
        """The paper's test: the mean loss over a window changed by < converge_tol (relative); only at
        the last stage (a coarse grid's loss levels off at what it can hold)."""
        cfg, w = self.config, self.config.converge_window
        if self.stage < len(self.stages):
            self.losses.clear()
            return
        self.losses.append(loss)
        if self.tail_end is not None or w <= 0 or len(self.losses) < 2 * w or step % w:
            return
        last, before = np.mean(self.losses[-w:]), np.mean(self.losses[-2 * w:-w])
        if abs(last - before) <= cfg.converge_tol * abs(before):
            self.tail_end = step + cfg.converge_tail
        del self.losses[:-w]


class Growth:
    """One coarse-to-fine stage of the static grid."""

    @torch.no_grad()
    def grow(self, trainer: "Trainer", resolution: int) -> None:
        model, cfg = trainer.model, trainer.config
        box = model.field.box.clone()
        occupancy_known = self.occupancy_known(trainer)
        if cfg.shrink_box and occupancy_known:
            cells = model.occupancy.occupied.nonzero()
            g, m = model.occupancy.resolution, cfg.shrink_margin
            lo = (cells.min(0).values - m).clamp(min=0).float() / g
            hi = (cells.max(0).values + 1 + m).clamp(max=g).float() / g
            size = model.occupancy.box[1] - model.occupancy.box[0]
            box = torch.stack([model.occupancy.box[0] + lo * size, model.occupancy.box[0] + hi * size])
        optimizer = trainer.optimizer
        moments = {name: optimizer.state.get(getattr(model.field, name), {}) for name in ("density", "color")}
        envmap_state = {p: optimizer.state[p] for p in model.envmap.parameters()} if model.envmap else {}
        keep = self._vertices_near_occupied(model.occupancy, box, resolution, cfg.sparse_margin) \
            if cfg.sparse and occupancy_known else None
        if keep is not None and float(keep.float().mean()) > cfg.sparse_max_fraction:
            keep = None  # nearly everything is allocated: the index would cost a gather and save nothing
        carry = model.field.resample(box, resolution, keep)
        model.box = model.field.box.clone()
        trainer.data.drop_unreachable_depth(model.box)
        old = model.occupancy
        model.occupancy = OccupancyGrid(model.box, old.resolution)
        model.occupancy.occupied = old.lookup(model.occupancy.cell_centers()).view(model.occupancy.occupied.shape)
        trainer.optimizer = trainer.make_optimizer()
        # Adam's moments move with the grid: a fresh optimiser's first steps are ~lr on every touched
        # voxel whatever its gradient, which undid each stage's start
        for name, state in moments.items():
            if state:
                trainer.optimizer.state[getattr(model.field, name)] = {
                    "step": state["step"].clone(), "exp_avg": carry(state["exp_avg"]),
                    "exp_avg_sq": carry(state["exp_avg_sq"]).clamp_(min=0.0)}
        trainer.optimizer.state.update(envmap_state)

    @staticmethod
    def occupancy_known(trainer: "Trainer") -> bool:
        """Whether the occupancy says where the surface is (then the box shrinks and the grid is sparse)."""
        return trainer.step >= trainer.config.occupancy_warmup and bool(trainer.model.occupancy.occupied.any())

    @staticmethod
    def _vertices_near_occupied(occ: OccupancyGrid, box: torch.Tensor, resolution: int, margin: int) -> torch.Tensor:
        """``(resolution^3,)`` bool: the vertices of a ``resolution^3`` grid over ``box`` within ``margin``
        cells of an occupied cell of ``occ`` (outside it: none)."""
        near = F.max_pool3d(occ.occupied[None, None].float(), 2 * margin + 1, 1, margin)[0, 0] > 0
        g = occ.resolution
        ticks = torch.linspace(0, 1, resolution)
        cells = []  # per axis: the cell (or -1 outside the occupancy box) of each vertex coordinate
        for axis in range(3):
            world = box[0, axis] + ticks * (box[1, axis] - box[0, axis])
            rel = (world - occ.box[0, axis]) / (occ.box[1, axis] - occ.box[0, axis])
            cell = (rel * g).floor().long().clamp(0, g - 1)
            cells.append(torch.where((rel >= 0) & (rel <= 1), cell, -1))
        cx, cy, cz = cells
        inside = (cx[:, None, None] >= 0) & (cy[None, :, None] >= 0) & (cz[None, None, :] >= 0)
        keep = near[cx.clamp(min=0)][:, cy.clamp(min=0)][:, :, cz.clamp(min=0)] & inside
        return keep.reshape(-1)


class Occupancy:
    """Occupied cells: the largest per-step alpha of the density grid inside them, dilated by one cell
    so that surfaces growing across a cell border are not cut off."""

    def due(self, config: TrainConfig, step: int) -> bool:
        return step >= config.occupancy_warmup and step % config.occupancy_every == 0

    @torch.no_grad()
    def update(self, trainer: "Trainer") -> None:
        model = trainer.model
        g = model.occupancy.resolution
        alpha = 1.0 - torch.exp(-model.field.dense_density() * model.sample_step)
        pooled = F.adaptive_max_pool3d(alpha[None, None], g)
        occupied = F.max_pool3d((pooled > trainer.config.occupancy_alpha).float(), 3, 1, 1)[0, 0] > 0
        model.occupancy = OccupancyGrid(model.box, g, occupied)
