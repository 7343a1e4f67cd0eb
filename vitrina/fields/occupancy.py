"""The occupancy grid: which cells of a field's box can hold matter. Sampling skips the rest (empty-space
skipping); training re-derives it from the density, baking reads it to find the bricks worth sampling."""
from __future__ import annotations

import torch


class OccupancyGrid:
    """A boolean ``(G, G, G)`` grid over ``box``: False cells are known empty and never sampled."""

    def __init__(self, box: torch.Tensor, resolution: int = 64, occupied: torch.Tensor | None = None):
        self.box = torch.as_tensor(box, dtype=torch.float32).reshape(2, 3)
        self.resolution = resolution
        self.occupied = (torch.ones((resolution,) * 3, dtype=torch.bool) if occupied is None
                         else occupied.reshape((resolution,) * 3).bool())

    def cell_centers(self) -> torch.Tensor:
        """World positions of all cell centres, ``(G^3, 3)`` in x-major order."""
        g = self.resolution
        ticks = (torch.arange(g, dtype=torch.float32) + 0.5) / g
        grid = torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).view(-1, 3)
        return self.box[0] + grid * (self.box[1] - self.box[0])

    def lookup(self, points: torch.Tensor) -> torch.Tensor:
        """Occupancy at world ``points: (P, 3)`` -> bool ``(P,)``; outside the box is empty."""
        rel = (points - self.box[0]) / (self.box[1] - self.box[0])
        inside = ((rel >= 0) & (rel < 1)).all(-1)
        idx = (rel.clamp(0, 1 - 1e-6) * self.resolution).long()
        g = self.resolution
        return inside & self.occupied.view(-1)[(idx[:, 0] * g + idx[:, 1]) * g + idx[:, 2]]

    @property
    def fraction(self) -> float:
        return float(self.occupied.float().mean())
