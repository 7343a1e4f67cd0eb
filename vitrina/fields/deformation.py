"""The dynamic product: a canonical grid field deformed by a small MLP, only inside its dynamic region.

F(x, t) = F_canonical(x + Δ(x, t)) (eq. 2 of the paper). Δ is a 3-layer MLP (128 hidden units) over
positional encodings of x (normalised to the region's box) and t, about 25 k parameters. It is
evaluated only on samples inside the dynamic region — a coarse boolean grid over the region's box —
and is zero elsewhere, so static parts of the scene cost nothing (docs/benchmarks.md, "Platform": an MLP on
every sample dominates a CPU step). A deformation cannot make a light flash, so an optional
time-dependent gain (per-keyframe RGB, linear in time) scales the color inside the region.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from vitrina.fields.grid import GridField
from vitrina.fields.occupancy import OccupancyGrid


@dataclass
class DeformationFieldConfig:
    hidden: int = 128  # units per hidden layer (3 linear layers: in -> hidden -> hidden -> 3)
    position_frequencies: int = 8  # sin/cos octaves of x (normalised to [-1, 1] over the region box)
    time_frequencies: int = 6  # sin/cos octaves of t in [0, 1]
    max_displacement: float = 1.0  # |Δ| per axis at most, in units of the region box's half size
    appearance_keyframes: int = 16  # keyframes of the time-dependent color gain; 0: no appearance term

    def input_dim(self) -> int:
        return 3 * (1 + 2 * self.position_frequencies) + 1 + 2 * self.time_frequencies


def positional_encoding(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """``x: (P, D)`` -> ``(P, D * (1 + 2 * frequencies))``: x, then sin and cos of 2^k pi x, k < frequencies."""
    scales = (2.0 ** torch.arange(frequencies, dtype=x.dtype)) * math.pi
    angles = (x[:, None, :] * scales[:, None]).reshape(len(x), -1)
    return torch.cat([x, torch.sin(angles), torch.cos(angles)], -1)


class _MLPRows(torch.autograd.Function):
    """``tanh(L3(relu(L2(relu(L1(features))))))`` (Δ's MLP, ``features`` needing no gradient) whose
    backward runs over the rows with a non-zero incoming gradient only, once they are few enough to
    pay for gathering them (measured: at 60-80 % of the rows, 1.1-1.3x faster than autograd over all
    and than a second forward on the rows; at 95 % all rows are as fast)."""

    GATHER_BELOW = 0.9  # fraction of rows with a gradient under which they are gathered

    @staticmethod
    def forward(ctx, features, w1, b1, w2, b2, w3, b3):
        h1 = torch.addmm(b1, features, w1.T).relu_()
        h2 = torch.addmm(b2, h1, w2.T).relu_()
        y = torch.addmm(b3, h2, w3.T).tanh_()
        ctx.save_for_backward(features, h1, h2, y, w2, w3)
        return y

    @staticmethod
    def backward(ctx, grad_y):
        features, h1, h2, y, w2, w3 = ctx.saved_tensors
        rows = grad_y.any(-1).nonzero()[:, 0]
        if len(rows) < _MLPRows.GATHER_BELOW * len(grad_y):
            grad_y, features, h1, h2, y = grad_y[rows], features[rows], h1[rows], h2[rows], y[rows]
        g3 = grad_y * (1 - y * y)
        g2 = (g3 @ w3).mul_(h2 > 0)
        g1 = (g2 @ w2).mul_(h1 > 0)
        return None, g1.T @ features, g1.sum(0), g2.T @ h1, g2.sum(0), g3.T @ h2, g3.sum(0)


class DeformationField(torch.nn.Module):
    """Δ(x, t): world points ``(P, 3)`` and times ``(P,)`` in [0, 1] -> displacements ``(P, 3)``, world units.

    The last layer starts at zero, so training starts from Δ = 0 (canonical = observed) and the
    canonical grid first fits the time average of the clip.
    """

    def __init__(self, config: DeformationFieldConfig, box, rigid: torch.nn.Module | None = None):
        super().__init__()
        self.config = config
        # the rigid part (a :class:`~vitrina.fields.motion.Turntable`), added to the MLP's residual
        self.rigid = rigid
        self.register_buffer("box", torch.as_tensor(box, dtype=torch.float32).reshape(2, 3))
        h = config.hidden
        self.mlp = torch.nn.Sequential(torch.nn.Linear(config.input_dim(), h), torch.nn.ReLU(),
                                       torch.nn.Linear(h, h), torch.nn.ReLU(), torch.nn.Linear(h, 3))
        torch.nn.init.zeros_(self.mlp[-1].weight)
        torch.nn.init.zeros_(self.mlp[-1].bias)

    @property
    def half_size(self) -> torch.Tensor:
        return 0.5 * (self.box[1] - self.box[0])

    def features(self, points: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
        """The MLP's input ``(P, input_dim)``: encodings of the points normalised to the region box, and of the times."""
        cfg = self.config
        x = (points - self.box.mean(0)) / self.half_size  # [-1, 1] inside the region box
        return torch.cat([positional_encoding(x, cfg.position_frequencies),
                          positional_encoding(times[:, None].to(x.dtype), cfg.time_frequencies)], -1)

    @classmethod
    def from_state(cls, config: DeformationFieldConfig, state: dict) -> "DeformationField":
        """The field a checkpoint's ``state_dict`` describes (its rigid part too, when it has one)."""
        from vitrina.fields.motion import Turntable

        field = cls(config, torch.zeros(2, 3), Turntable() if "rigid.turns" in state else None)
        field.load_state_dict(state)
        return field

    def forward(self, points: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
        # tanh bounds the residual: no sample can be sent arbitrarily far into the canonical grid
        delta = self.config.max_displacement * torch.tanh(self.mlp(self.features(points, times))) * self.half_size
        return delta if self.rigid is None else delta + self.rigid(points, times)

    def displace(self, points: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
        """:meth:`forward`'s values, with a backward for the renderer: it differentiates only the rows
        whose incoming gradient is non-zero (the samples before a ray stopped; with early termination
        often far fewer than were evaluated) and never with respect to ``points``."""
        first, second, last = self.mlp[0], self.mlp[2], self.mlp[4]
        y = _MLPRows.apply(self.features(points, times), first.weight, first.bias, second.weight, second.bias,
                           last.weight, last.bias)
        delta = self.config.max_displacement * y * self.half_size
        return delta if self.rigid is None else delta + self.rigid(points, times)

    @property
    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.parameters())


class TimeAppearance(torch.nn.Module):
    """A color gain ``(P, 3)`` in (0, 2) per time: ``keyframes`` learned RGB logits, linear in time."""

    def __init__(self, keyframes: int):
        super().__init__()
        self.logits = torch.nn.Parameter(torch.zeros(keyframes, 3))

    def forward(self, times: torch.Tensor) -> torch.Tensor:
        k = self.logits.shape[0]
        pos = times.clamp(0, 1) * (k - 1)
        lo = pos.floor().clamp(max=k - 2).long() if k > 1 else torch.zeros_like(pos).long()
        w = (pos - lo)[:, None] if k > 1 else torch.zeros_like(pos)[:, None]
        hi = (lo + 1).clamp(max=k - 1)
        return 2.0 * torch.sigmoid((1 - w) * self.logits[lo] + w * self.logits[hi])


class DynamicRegion:
    """Where the product moves: an occupancy-style boolean grid over a box (world units).

    ``mask.lookup(points)`` is the one test every sample goes through; outside it Δ is zero.
    """

    def __init__(self, box, resolution: int = 32, occupied: torch.Tensor | None = None):
        self.mask = OccupancyGrid(box, resolution, occupied)

    @property
    def box(self) -> torch.Tensor:
        return self.mask.box

    def contains(self, points: torch.Tensor) -> torch.Tensor:
        """bool ``(P,)``."""
        return self.mask.lookup(points)

    def state(self) -> dict:
        return {"box": self.mask.box.clone(), "occupied": self.mask.occupied.clone()}

    @classmethod
    def from_state(cls, state: dict) -> "DynamicRegion":
        return cls(state["box"], state["occupied"].shape[0], state["occupied"])


class DeformedField(torch.nn.Module):
    """The dynamic object: ``canonical`` grid field, ``deformation`` Δ and optional ``appearance`` gain,
    restricted to ``region``. Same query contract as :class:`GridField`, with per-point times."""

    def __init__(self, canonical: GridField, deformation: DeformationField, region: DynamicRegion,
                 appearance: TimeAppearance | None = None, only_region: bool = False):
        super().__init__()
        self.canonical, self.deformation, self.appearance = canonical, deformation, appearance
        self.region = region
        # True: the object is its region alone (composition: the rest of its capture is not placed)
        self.only_region = only_region

    @property
    def box(self) -> torch.Tensor:
        return self.canonical.box

    def canonical_points(self, points: torch.Tensor, times: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x + Δ(x, t)`` for points inside the region, ``x`` elsewhere; and the region's sample indices."""
        inside = self.region.contains(points).nonzero()[:, 0]
        if len(inside) == 0:
            return points, inside
        delta = self.deformation(points[inside], times[inside])
        return points.index_add(0, inside, delta), inside

    def query(self, points: torch.Tensor, times: torch.Tensor, dirs: torch.Tensor | None = None,
              with_rgb: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``points: (P, 3)`` world, ``times: (P,)`` -> density ``(P,)`` per scene unit, rgb ``(P, 3)``."""
        canon, inside = self.canonical_points(points, times)
        density = self.canonical.query_density(canon)
        if self.only_region:
            density = torch.zeros_like(density).index_copy(0, inside, density[inside])
        if not with_rgb:
            return density, None
        rgb = self.canonical.query_rgb(canon, dirs)
        if self.appearance is not None and len(inside):
            gain = torch.ones_like(rgb).index_copy(0, inside, self.appearance(times[inside]))
            rgb = rgb * gain
        return density, rgb

    def may_be_occupied(self, occupancy: OccupancyGrid | None, points: torch.Tensor) -> torch.Tensor:
        """Samples worth evaluating. The trainer's (and a run's saved) occupancy already holds the
        region (observed positions of the product change with time), so it alone decides; with
        ``only_region`` the region does."""
        if self.only_region:
            return self.region.contains(points)
        if occupancy is not None:
            return occupancy.lookup(points)
        return ((points >= self.box[0]) & (points < self.box[1])).all(-1)

    @property
    def parameter_count(self) -> dict:
        grid = sum(p.numel() for p in self.canonical.parameters())
        deformation = self.deformation.parameter_count
        appearance = 0 if self.appearance is None else self.appearance.logits.numel()
        return {"deformation": deformation, "canonical": grid, "appearance": appearance,
                "total": grid + deformation + appearance}


def temporal_loss(field: DeformedField, points: torch.Tensor, times: torch.Tensor, dt: float,
                  step: float) -> torch.Tensor:
    """L_time (eq. 3): mean over ``points: (P, 3)`` of ``|F(x, t + dt) - F(x, t)|_1``.

    F is (rgb, alpha) with alpha = 1 - exp(-sigma * step): density enters through the opacity of one
    ray step, so both terms live in [0, 1] and weigh alike whatever the density scale.
    """
    def f(t):
        density, rgb = field.query(points, t)
        return torch.cat([rgb, (1 - torch.exp(-density * step))[:, None]], -1)

    return (f((times + dt).clamp(max=1.0)) - f(times)).abs().sum(-1).mean()


@torch.no_grad()
def region_from_masks(scene, frames, box, dynamic_labels, resolution: int = 32, window: int | None = None,
                      dilate_px: int = 2, max_size: int = 200) -> DynamicRegion | None:
    """The dynamic region from label maps: a windowed visual hull over time.

    A D-NeRF-style clip has one camera per time, so a plain visual hull of the moving object would
    carve away its path. Within a short window of ``window`` frames close in time the object barely
    moves; its hull there is the cells that project inside the (dilated) dynamic-label pixels of every
    window frame that sees them. The region is the union of these hulls over all windows, dilated by
    one cell. ``window`` defaults to an eighth of the clip (at least 6 frames): longer windows carve
    more but cut what moves fast. Returns None when no frame has dynamic labels.
    """
    import cv2

    window = window or max(6, len(frames) // 8)

    box = np.asarray(box, np.float64).reshape(2, 3)
    ticks = (np.arange(resolution) + 0.5) / resolution
    centres = box[0] + np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).reshape(-1, 3) * (box[1] - box[0])
    frames = np.asarray(frames)
    frames = frames[np.argsort(scene.times[frames])] if scene.times is not None else frames
    inside, seen = [], []
    kernel = np.ones((2 * dilate_px + 1,) * 2, np.uint8)
    for i in frames:
        labels = scene.load_mask(int(i))
        if labels is None:
            return None
        scale = min(1.0, max_size / max(labels.shape))
        small = cv2.resize(np.isin(labels, dynamic_labels).astype(np.uint8), None, fx=scale, fy=scale,
                           interpolation=cv2.INTER_NEAREST)
        small = cv2.dilate(small, kernel)
        uv, z = scene.cameras.project(centres, int(i))
        px = np.floor(uv * scale).astype(np.int64)
        h, w = small.shape
        visible = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        hit = np.zeros(len(centres), bool)
        hit[visible] = small[px[visible, 1], px[visible, 0]] > 0
        inside.append(hit)
        seen.append(visible)
    inside, seen = np.stack(inside), np.stack(seen)
    if not inside.any():
        return None
    region = np.zeros(len(centres), bool)
    for a in range(0, len(frames), max(window // 2, 1)):
        sl = slice(a, a + window)
        # inside every frame of the window that sees the cell, and inside at least one
        region |= ((inside[sl] | ~seen[sl]).all(0) & inside[sl].any(0))
    occupied = torch.from_numpy(region.reshape((resolution,) * 3))
    occupied = torch.nn.functional.max_pool3d(occupied[None, None].float(), 3, 1, 1)[0, 0] > 0
    return DynamicRegion(torch.as_tensor(box, dtype=torch.float32), resolution, occupied)
