"""What a ray sees after it leaves the scene box: a constant color, or a learned environment map."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F


class EnvironmentMap(torch.nn.Module):
    """An equirectangular ``(3, H, 2H)`` texture of color logits, looked up by unit ray direction.

    Real captures (a product on a stand in a room) have no constant background: whatever lies
    beyond the scene box is modelled as infinitely far away, which is exact for distant walls and a
    cheap, smooth approximation for nearer ones. World up is +z.
    """

    def __init__(self, height: int = 64):
        super().__init__()
        self.logits = torch.nn.Parameter(torch.zeros(1, 3, height, 2 * height))

    def forward(self, dirs: torch.Tensor) -> torch.Tensor:
        """``dirs: (N, 3)`` unit -> rgb ``(N, 3)`` in (0, 1)."""
        azimuth = torch.atan2(dirs[:, 1], dirs[:, 0]) / math.pi  # [-1, 1]
        elevation = -torch.asin(dirs[:, 2].clamp(-1, 1)) / (math.pi / 2)  # up = top row
        coords = torch.stack([azimuth, elevation], -1).view(1, -1, 1, 2)
        rgb = F.grid_sample(self.logits, coords, mode="bilinear", padding_mode="border", align_corners=False)
        return torch.sigmoid(rgb.view(3, -1).T)

    @torch.no_grad()
    def mean_seen(self, dirs: torch.Tensor, rays: int = 1 << 16) -> torch.Tensor:
        """The map's mean color ``(3,)`` over (up to ``rays``, evenly spaced) ray directions ``dirs: (N, 3)``:
        one color for an asset that cannot carry the map. Over the training rays it is the map as the
        cameras saw it (directions they never saw would pull a sphere average towards the untrained 0.5)."""
        step = max(1, len(dirs) // rays)
        return self(dirs[::step]).mean(0)
