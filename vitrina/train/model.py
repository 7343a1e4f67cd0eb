"""The model side of training: the grid field, its background (a constant color or a learned
environment map) and occupancy, the initialisation from the priors, and the two functions a step
needs, ``outputs(batch)`` and ``losses(batch, outputs, weights)`` (after nerfstudio's ``get_outputs``
/ ``get_loss_dict``). The dynamic model (:mod:`vitrina.train.dynamic`) overrides those two only.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from vitrina.fields.background import EnvironmentMap
from vitrina.fields.grid import GridField
from vitrina.priors import build_geometry_prior
from vitrina.render import OccupancyGrid
from vitrina.render.fused import GradientBuffers, render_rays_fused
from vitrina.render.views import render_image
from vitrina.train.config import TrainConfig
from vitrina.train.data import Batch, TrainData


class StaticModel:
    """Field + background + occupancy, built from :class:`TrainData`; ``resolved`` holds every "auto"
    setting with the value chosen and why."""

    def __init__(self, data: TrainData, config: TrainConfig, notes: list[str], generator: torch.Generator):
        self.data, self.config, self.notes, self.generator = data, config, notes, generator
        self.resolved: dict[str, dict] = {}
        self.envmap = EnvironmentMap(config.envmap_height) if data.background_kind == "envmap" else None
        self.background = torch.as_tensor(data.scene.background, dtype=torch.float32)
        self.box = data.box
        self.field = GridField(config.field, self.box, resolution=data.schedule[0][1])
        self.field.ndc = data.ndc
        self.occupancy = OccupancyGrid(self.box, config.occupancy_resolution)
        self.extent = float((self.box[1] - self.box[0]).max())  # scene units per unit of L_geo
        self.step_ratio = data.step_ratio
        rays = data.rays
        notes.append("semantic weights: " + ("per class from the label maps" if rays.weight is not None
                     else "off (no label maps)" if config.semantic_weights else "off"))
        notes.append("alpha loss: " + ("off" if config.alpha_weight <= 0 else "on" if rays.alpha is not None
                     else "off (the images have no alpha)"))
        self.prior = None
        self.initialised_from_points = self._initialise(data.points, data.colors)
        self.opacity_entropy = self._resolve("opacity_entropy", config.opacity_entropy, 0.05, [
            ("forward-facing capture", data.forward_facing), ("the box holds the whole scene", config.box == "points"),
            ("no initial surface", not self.initialised_from_points)])
        self.distortion = self._resolve("distortion", config.distortion, 0.1, [
            ("constant background", self.envmap is None), ("forward-facing capture", data.forward_facing),
            ("the box holds the whole scene", config.box == "points")])
        self.tv_color = self._color_setting("tv_color", "color TV", config.tv_color, 6e-4, 6e-3)
        self.color_lr = self._color_setting("color_lr", "color learning rate", config.color_lr, config.lr,
                                              0.25 * config.lr)
        self.gradient_buffers = GradientBuffers()

    # ---- initialisation -------------------------------------------------------------------------------

    def _initialise(self, points, colors) -> bool:
        """The geometry prior and the initialisation from points; True when the grid started from them."""
        cfg, notes = self.config, self.notes
        points = None if points is None else np.asarray(points, dtype=np.float32)
        has_points = points is not None and len(points) > 0
        if not (cfg.init_from_points or (cfg.geometry_prior and cfg.depth_prior)):
            notes.append("geometric init and depth prior: off")
        elif not has_points:
            notes.append("geometric init and depth prior: off (the scene has no sparse points)")
        if has_points:  # only what the field can represent: points outside its box would pull density
            inside = ((points >= self.box[0].numpy()) & (points <= self.box[1].numpy())).all(-1)
            points, colors = points[inside], None if colors is None else colors[inside]
        if has_points and cfg.geometry_prior and (cfg.init_from_points or cfg.depth_prior):
            self.prior = build_geometry_prior(points, colors, cfg.prior)
            notes.append(f"geometry prior: {self.prior.summary()}" if self.prior else
                         f"geometry prior: off (no surface from {len(points)} points)")
        initialised = False
        if has_points and cfg.init_from_points:
            if self.prior is not None:
                points, colors = self.prior.dense_points, self.prior.dense_colors
            initialised = self.init_from_points(points, colors)
            notes.append(f"init from {'dense' if self.prior is not None else 'sparse'} points: "
                         f"{'on' if initialised else 'off (fewer than 50 inside the box)'}")
        if self.prior is not None and cfg.depth_prior:
            if self.data.ndc is not None:
                notes.append("depth prior: off (the field is in NDC)")
            else:
                self.data.add_depth_prior(self.prior, self.extent)
        return initialised

    @torch.no_grad()
    def init_from_points(self, points, colors=None) -> bool:
        """Start occupied (and denser) only near ``points (P, 3)`` inside the box, with their colors
        (``colors (P, 3)`` uint8, optional). Returns False, and changes nothing, when fewer than 50
        points fall inside it."""
        pts = torch.as_tensor(np.asarray(points), dtype=torch.float32)
        rel = (pts - self.box[0]) / (self.box[1] - self.box[0])
        inside = ((rel >= 0) & (rel < 1)).all(-1)
        if int(inside.sum()) < 50:
            return False
        rel = rel[inside]
        g, r, k = self.occupancy.resolution, self.field.resolution, 2 * self.config.init_radius + 1
        idx = (rel * g).long()
        flat = (idx[:, 0] * g + idx[:, 1]) * g + idx[:, 2]
        count = torch.zeros(g ** 3).index_add_(0, flat, torch.ones(len(flat))).view(1, 1, g, g, g)
        near = F.max_pool3d((count > 0).float(), k, 1, self.config.init_radius)[0, 0]
        self.occupancy = OccupancyGrid(self.box, g, near > 0)
        # the same neighbourhood at field resolution raises the initial density there
        vertex = F.interpolate(near[None, None], size=(r, r, r), mode="trilinear", align_corners=True)[0, 0]
        self.field.density += self.config.init_density * vertex.reshape(-1, 1)
        if colors is not None:
            # mean color of the points in each neighbourhood, as the logit the field stores
            rgb = torch.as_tensor(np.asarray(colors), dtype=torch.float32)[inside] / 255.0
            sums = torch.zeros(g ** 3, 3).index_add_(0, flat, rgb).T.reshape(1, 3, g, g, g)
            sums, count = (F.avg_pool3d(x, k, 1, self.config.init_radius) for x in (sums, count))
            mean = (sums / count.clamp(min=1e-6)).clamp(0.02, 0.98)
            logit = F.interpolate(torch.log(mean / (1 - mean)), size=(r, r, r), mode="trilinear", align_corners=True)
            known = F.interpolate((count > 0).float(), size=(r, r, r), mode="trilinear", align_corners=True) > 0.5
            dc = (self.config.field.sh_degree + 1) ** 2  # channel-major coefficients: DC of channel c at c * dc
            for c in range(3):
                column = self.field.color[:, c * dc]
                column[known.reshape(-1)] = logit[0, c].reshape(-1)[known.reshape(-1)]
        return True

    # ---- the settings resolved at start ----------------------------------------------------------------

    def _resolve(self, name: str, configured: float | None, value: float, reasons: list[tuple[str, bool]]) -> float:
        """``configured``, or when None ``value`` unless the first of ``reasons`` (why, applies) that
        applies turns it off; the log and ``resolved`` say which."""
        if configured is not None:
            self.resolved[name] = {"value": configured, "why": "configured"}
            self.notes.append(f"{name.replace('_', ' ')}: {configured:g}")
            return configured
        why = next((why for why, applies in reasons if applies), None)
        self.notes.append(f"{name.replace('_', ' ')}: on" if why is None else f"{name.replace('_', ' ')}: off ({why})")
        chosen = value if why is None else 0.0
        self.resolved[name] = {"value": chosen, "why": why or "default"}
        return chosen

    def _color_setting(self, name: str, label: str, configured: float | None, rgb: float,
                        view_dependent: float) -> float:
        """``configured``, or when None the default for the field's color (RGB or view-dependent)."""
        if configured is not None:
            value, why = configured, "configured"
        elif self.config.field.sh_degree > 0:
            value, why = view_dependent, "view-dependent color"
        else:
            value, why = rgb, "RGB color"
        self.notes.append(f"{label}: {value:g}" + (" (view-dependent color)" if why == "view-dependent color" else ""))
        self.resolved[name] = {"value": value, "why": why}
        return value

    # ---- a step ---------------------------------------------------------------------------------------

    def parameter_groups(self) -> list[dict]:
        """Adam's groups: density, color and the environment map, each with its rate's scale of ``lr``."""
        cfg = self.config
        density_scale = 1.0 if cfg.density_lr is None else cfg.density_lr / cfg.lr
        groups = [{"params": [self.field.density], "lr_scale": density_scale},
                  {"params": [self.field.color], "lr_scale": self.color_lr / cfg.lr}]
        if self.envmap:
            groups.append({"params": list(self.envmap.parameters()), "lr_scale": 1.0})
        return groups

    def before_backward(self, lr: float) -> None:
        """Called after the main optimiser's gradients are cleared (a model with more parameters clears its own)."""

    def after_step(self) -> None:
        """Called after the main optimiser's step."""

    def extra_state(self) -> dict:
        """More of the trainer's state for ``trainer.pt`` (a model's own optimiser)."""
        return {}

    def load_extra_state(self, state: dict, extra: dict | None) -> None:
        """Restore :meth:`extra_state` and the checkpoint's model metadata ``extra``."""

    def saved_occupancy(self):
        """The occupancy a checkpoint keeps: where the run's renderers sample (world space)."""
        return self.occupancy

    def checkpoint_extra(self) -> dict:
        """More metadata for ``field.pt`` (a dynamic model's deformation)."""
        return {}

    def background_for(self, dirs: torch.Tensor) -> torch.Tensor:
        """``(3,)`` constant or ``(N, 3)`` per ray from the environment map."""
        return self.envmap(dirs) if self.envmap is not None else self.background

    @property
    def sample_step(self) -> float:
        return self.field.voxel_size * self.step_ratio

    def outputs(self, batch: Batch) -> dict:
        """The fused kernel's render of the batch: ``rgb``, ``depth``, ``opacity``, ``distortion``, ..."""
        return render_rays_fused(self.field, batch.origins, batch.dirs, self.sample_step, self.occupancy,
                                 self.background_for(batch.dirs), jitter=True, early_stop=self.config.early_stop,
                                 gradient_buffers=self.gradient_buffers)

    def losses(self, batch: Batch, out: dict, weights: tuple[float, float, float]) -> dict:
        """``loss`` (the total to back-propagate) and its parts, for ``weights`` (alpha, beta, gamma)."""
        cfg, rays, n = self.config, self.data.rays, batch.n
        alpha, beta, gamma = weights
        err = out["rgb"][:n] - batch.target
        mse = err.detach().pow(2).mean().item()
        error = (lambda e: e.pow(2)) if cfg.appearance_loss == "mse" else (lambda e: e.abs())
        per_ray = error(err).mean(-1)
        if rays.alpha is not None and cfg.alpha_weight > 0:
            per_ray = per_ray + cfg.alpha_weight * error(out["opacity"][:n] - rays.alpha[batch.idx])
        if rays.weight is not None:
            w = rays.weight[batch.idx]
            appearance = (w * per_ray).sum() / w.sum().clamp(min=1e-8)
        else:
            appearance = per_ray.mean()
        loss = beta * appearance + gamma * self.opacity_entropy_loss(out["opacity"])
        if self.distortion > 0:
            loss = loss + gamma * self.distortion * out["distortion"][:n].mean() / self.extent
        geometry = 0.0
        if batch.depth_idx is not None:
            c = rays.depth_confidence[batch.depth_idx]
            # rendered distance (opacity-weighted, so an empty ray is pulled to the surface too)
            geo = (c * (out["depth"][n:] - rays.depth[batch.depth_idx]).abs()).sum() / c.sum() / self.extent
            loss = loss + alpha * geo
            geometry = geo.item()
        return {"loss": loss, "mse": mse, "appearance": appearance.item(), "geometry": geometry}

    def opacity_entropy_loss(self, opacity: torch.Tensor) -> torch.Tensor | float:
        """``opacity_entropy`` x the mean binary entropy of the rays' ``opacity (N,)`` (0 when off)."""
        if self.opacity_entropy <= 0:
            return 0.0
        o = opacity.clamp(1e-5, 1 - 1e-5)
        return self.opacity_entropy * -(o * o.log() + (1 - o) * (1 - o).log()).mean()

    def render_frame(self, cameras, i: int) -> np.ndarray:
        """Frame i of ``cameras`` at its resolution, ``(H, W, 3)`` float32."""
        return render_image(self.field, cameras, i, self.sample_step, self.occupancy,
                            self.envmap if self.envmap is not None else self.background,
                            self.config.early_stop)["rgb"]
