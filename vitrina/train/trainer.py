"""The training loop: data → model → loss → optimiser, one way (after nerfstudio's pipeline / trainer).

Per step a batch of random training rays (:class:`~vitrina.train.data.TrainData`) is rendered by the
model (:class:`~vitrina.train.model.StaticModel`: the fused kernel, occupancy-skipped samples, early
termination) and the paper's ``L = alpha * L_geo + beta * L_app + gamma * L_reg`` is back-propagated
through it; total variation is added to the gradient directly. The :class:`~vitrina.train.schedule`
says the rate, the phase's weights and when to grow; its strategies grow the grid and update the
occupancy between steps. A dynamic clip swaps in its model and strategies (:mod:`vitrina.train.dynamic`).
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from vitrina.datasets import Scene
from vitrina.errors import VitrinaError
from vitrina.fields.regularizers import add_tv_grad
from vitrina.interrupts import deferred
from vitrina.train.config import SEMANTIC_WEIGHTS, TrainConfig
from vitrina.train.data import TrainData
from vitrina.train.model import StaticModel
from vitrina.train.schedule import Growth, Occupancy, Schedule

__all__ = ["SEMANTIC_WEIGHTS", "TrainConfig", "Trainer", "train"]


class Trainer:
    """``Trainer(scene, config, train_frames).fit()``; the field, occupancy and background are the
    model's (``trainer.field`` etc. are shorthands)."""

    model_class = StaticModel

    def __init__(self, scene: Scene, config: TrainConfig, train_frames=None, log=print,
                 growth: Growth | None = None, occupancy: Occupancy | None = None):
        self.scene, self.config, self.log = scene, config, log
        self.generator = torch.Generator().manual_seed(config.seed)
        torch.manual_seed(config.seed)
        self.notes: list[str] = []  # what the priors and the "auto" settings did, for the log
        self.data = TrainData(scene, config, train_frames, self.notes)
        self.model = self.model_class(self.data, config, self.notes, self.generator)
        self.schedule = Schedule(config, self.data.schedule)
        self.growth, self.occupancy_strategy = growth or Growth(), occupancy or Occupancy()
        self.optimizer = self.make_optimizer()
        self.step = 0
        self.elapsed = 0.0  # training seconds so far (survives a resume)
        self.history: list[dict] = []
        self.initial_loss: float | None = None  # photometric MSE at step 0 (the priors ablation's figure)

    # shorthands for what callers read most
    field = property(lambda self: self.model.field)
    occupancy = property(lambda self: self.model.occupancy)
    envmap = property(lambda self: self.model.envmap)
    background = property(lambda self: self.model.background)
    box = property(lambda self: self.model.box)
    rays = property(lambda self: self.data.rays)
    train_frames = property(lambda self: self.data.train_frames)
    sample_step = property(lambda self: self.model.sample_step)
    step_ratio = property(lambda self: self.model.step_ratio)
    ndc = property(lambda self: self.data.ndc)
    forward_facing = property(lambda self: self.data.forward_facing)
    distortion = property(lambda self: self.model.distortion)
    opacity_entropy = property(lambda self: self.model.opacity_entropy)
    resolved = property(lambda self: self.model.resolved)

    def learning_rate(self, progress: float) -> float:
        return self.schedule.learning_rate(progress)

    def loss_weights(self, progress: float) -> tuple[float, float, float]:
        return self.schedule.loss_weights(progress)

    def make_optimizer(self) -> torch.optim.Optimizer:
        return torch.optim.Adam(self.model.parameter_groups(), lr=self.config.lr, betas=(0.9, 0.99), fused=True)

    def grow(self, resolution: int) -> None:
        self.growth.grow(self, resolution)

    def update_occupancy(self) -> None:
        self.occupancy_strategy.update(self)

    def fit(self, on_log=None, on_checkpoint=None, checkpoint_every: int = 0) -> dict:
        """Train until the time or step budget is used up (or the loss converged).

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
                progress = max(self.elapsed / budget, self.step / cfg.max_steps)  # whichever budget runs out first
                if progress >= 1.0 or self.schedule.finished(self.step):
                    break
                for resolution in self.schedule.growth_due(progress):
                    with deferred():  # a Ctrl-C mid-growth would checkpoint a half-resampled grid
                        self.grow(resolution)
                record = self.train_step(self.learning_rate(progress), progress)
                self.schedule.check_convergence(self.step, record["loss"])
                if self.step % cfg.log_every == 0:
                    record |= {"step": self.step, "time": round(time.perf_counter() - start, 2), "progress": progress,
                               "converged": self.schedule.tail_end is not None}
                    self.history.append(record)
                    paused = time.perf_counter()  # callbacks (logging, probes, checkpoints) are not training time
                    self.log(record)
                    if on_log:
                        on_log(record)
                    start += time.perf_counter() - paused
                if on_checkpoint and checkpoint_every and self.step % checkpoint_every == 0:
                    paused = time.perf_counter()
                    on_checkpoint(self)
                    start += time.perf_counter() - paused
        except KeyboardInterrupt:
            self.elapsed = time.perf_counter() - start
            if on_checkpoint:
                on_checkpoint(self)
            raise
        self.update_occupancy()
        if on_checkpoint:
            on_checkpoint(self)
        tail_end = self.schedule.tail_end
        return {"steps": self.step, "seconds": self.elapsed,
                "converged_at": None if tail_end is None else tail_end - cfg.converge_tail}

    def train_step(self, lr: float, progress: float = 0.0) -> dict:
        """One step at learning rate ``lr``: sample, render, losses, backward (+ TV), optimiser, occupancy."""
        cfg, model = self.config, self.model
        weights = self.loss_weights(progress)
        for group in self.optimizer.param_groups:
            group["lr"] = lr * group["lr_scale"]
        batch = self.data.sample(self.generator, with_depth=weights[0] > 0)
        out = model.outputs(batch)
        parts = model.losses(batch, out, weights)
        if self.step == 0:
            self.initial_loss = parts["mse"]
        self.optimizer.zero_grad(set_to_none=True)  # the kernel's gradient becomes .grad, no copy
        model.before_backward(lr)
        parts["loss"].backward()
        field, r, gamma = model.field, model.field.resolution, weights[2]
        sparse = (field.index, field.vertices) if field.sparse else (None, None)
        tv = add_tv_grad(field.density, r, cfg.tv_voxels, gamma * cfg.tv_density, self.generator, *sparse)
        tv += add_tv_grad(field.color, r, cfg.tv_voxels, gamma * model.tv_color, self.generator, *sparse)
        self.optimizer.step()
        model.after_step()
        self.step += 1
        if self.occupancy_strategy.due(cfg, self.step):
            self.update_occupancy()
        record = {k: v for k, v in parts.items() if k != "loss"}
        return {"loss": parts["loss"].item() + tv, **record, "tv": tv,
                "psnr": -10 * math.log10(max(parts["mse"], 1e-10)), "resolution": r,
                "samples_per_ray": out["samples_per_ray"], "occupied": model.occupancy.fraction, "lr": lr,
                "allocated": (len(field.density) - 1) / r ** 3 if field.sparse else 1.0}

    def state_dict(self) -> dict:
        """Everything but the field itself that a resumed run needs."""
        return {"step": self.step, "elapsed": self.elapsed, "stage": self.schedule.stage,
                "tail_end": self.schedule.tail_end, "optimizer": self.optimizer.state_dict(),
                "generator": self.generator.get_state(),
                "envmap": None if self.envmap is None else self.envmap.state_dict()} | self.model.extra_state()

    def load_state(self, field, occupancy, state: dict, extra: dict | None = None) -> None:
        """Resume: the checkpoint's field and occupancy, this state (:meth:`state_dict`) and the
        checkpoint's model metadata ``extra`` (a dynamic run's deformation)."""
        model = self.model
        model.field = field
        model.box = field.box.clone()
        if occupancy is not None:
            model.occupancy = occupancy
        if model.envmap is not None and state.get("envmap") is not None:
            model.envmap.load_state_dict(state["envmap"])
        self.optimizer = self.make_optimizer()
        if len(state["optimizer"]["param_groups"]) != len(self.optimizer.param_groups):
            raise VitrinaError("this checkpoint's optimiser state is from an older vitrina (its parameter groups "
                               "differ): resume it with the version that wrote it, or train afresh")
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.elapsed, self.schedule.stage = state["step"], state["elapsed"], state["stage"]
        self.schedule.tail_end = state.get("tail_end")
        self.generator.set_state(state["generator"])
        model.load_extra_state(state, extra)

    def render_frame(self, i: int) -> np.ndarray:
        """Frame i of the scene rendered at its resolution, ``(H, W, 3)`` float32."""
        return self.model.render_frame(self.scene.cameras, i)


def train(scene: Scene, config: TrainConfig, train_frames=None, log=print) -> Trainer:
    trainer = Trainer(scene, config, train_frames, log)
    trainer.fit()
    return trainer
