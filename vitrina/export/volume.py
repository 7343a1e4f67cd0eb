"""A dense density + color volume read from an asset or a trained run: what the exporters mesh."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vitrina.errors import VitrinaError
from vitrina.memory import check_memory, default_limit


@dataclass
class DensityVolume:
    """Samples on a regular grid: sample ``(i, j, k)`` sits at world ``origin + (i, j, k) * spacing``.

    ``sigma: (X, Y, Z)`` density per scene unit; ``rgb: (X, Y, Z, 3)`` color in [0, 1];
    ``spacing: (3,)`` scene units between samples; ``box: (2, 3)`` the scene box (world).
    """

    sigma: np.ndarray
    rgb: np.ndarray
    origin: np.ndarray
    spacing: np.ndarray
    box: np.ndarray

    def points(self, index: np.ndarray) -> np.ndarray:
        """Grid coordinates ``(P, 3)`` (fractional allowed) -> world points ``(P, 3)``."""
        return self.origin + np.asarray(index, np.float64) * self.spacing

    def color_at(self, points: np.ndarray) -> np.ndarray:
        """Color ``(P, 3)`` at world ``points (P, 3)``, trilinear and density-weighted: the color a ray
        crossing there sees. Plain trilinear color would mix in the arbitrary color of empty
        voxels next to a surface, and surfaces are exactly where exports put their vertices."""
        from scipy.ndimage import map_coordinates

        coords = ((np.asarray(points, np.float64) - self.origin) / self.spacing).T
        weight = map_coordinates(self.sigma, coords, order=1, mode="nearest")
        rgb = np.stack([map_coordinates(self.sigma * self.rgb[..., c], coords, order=1, mode="nearest")
                        for c in range(3)], -1)
        return np.clip(rgb / np.maximum(weight, 1e-12)[:, None], 0.0, 1.0)


# peak bytes a sample of the dense volume costs: sigma and rgb (float32), the color lookup's weighted
# copies, the iso percentile's copy and marching cubes' work arrays; a run's grid adds the query points
ASSET_SAMPLE_BYTES = 48
RUN_SAMPLE_BYTES = 96


def volume_from_asset(path: Path, level: int = 0, max_memory: int | None = None) -> DensityVolume:
    """The voxels of LOD ``level`` of a ``.vitrina`` asset, cropped to its stored bricks (plus one empty
    voxel around them, so surfaces close there)."""
    from vitrina.asset import read_asset
    from vitrina.player import dequantize_level

    asset = read_asset(path)
    levels = asset.static.levels
    if not 0 <= level < len(levels):
        raise VitrinaError(f"--level {level}: this asset has levels 0 to {len(levels) - 1}")
    q = levels[level]
    b = q.brick_size
    stored = np.argwhere(q.indirection >= 0)
    if not len(stored):
        raise VitrinaError(f"{path}: level {level} stores no bricks; there is nothing to export")
    lo, hi = stored.min(0), stored.max(0) + 1  # brick range
    shape = tuple(int(n) for n in (hi - lo) * b + 2)
    check_memory(math.prod(shape) * ASSET_SAMPLE_BYTES, max_memory or default_limit(),
                 f"exporting level {level} ({'x'.join(map(str, shape))} voxels)", "export a coarser --level")
    lv = dequantize_level(q)
    sigma = np.zeros(shape, np.float32)
    rgb = np.zeros(shape + (3,), np.float32)
    for brick in stored:
        voxels = lv.rgba[lv.indirection[tuple(brick)]].reshape(b, b, b, 4)
        at = tuple(slice(1 + (c - o) * b, 1 + (c - o + 1) * b) for c, o in zip(brick, lo))
        sigma[at], rgb[at] = voxels[..., 3], voxels[..., :3]
    vs = lv.voxel_size
    # voxel values sit at voxel centres; index 0 of the crop is the padding voxel before brick lo
    origin = lv.origin + (lo * b - 1 + 0.5) * vs
    return DensityVolume(sigma, rgb, origin, np.full(3, vs), np.asarray(asset.box, np.float64))


@torch.no_grad()
def volume_from_run(run: Path, chunk: int = 1 << 20, max_memory: int | None = None) -> DensityVolume:
    """The field of a run folder (or a field ``.pt``) sampled at its own grid vertices."""
    from vitrina.checkpoint import load_field

    field, _, _ = load_field(run, world_space="be exported")
    r = field.resolution
    check_memory(r ** 3 * RUN_SAMPLE_BYTES, max_memory or default_limit(), f"exporting a {r}^3 field",
                 "bake it first and export a coarser --level of the asset")
    box = field.box.numpy().astype(np.float64)
    spacing = (box[1] - box[0]) / (r - 1)
    ticks = [np.arange(r) for _ in range(3)]
    index = np.stack(np.meshgrid(*ticks, indexing="ij"), -1).reshape(-1, 3)
    points = torch.from_numpy((box[0] + index * spacing).astype(np.float32))
    sigma = np.empty(len(points), np.float32)
    rgb = np.empty((len(points), 3), np.float32)
    for a in range(0, len(points), chunk):
        d, c = field.query(points[a:a + chunk])  # diffuse color: exports have no view direction
        sigma[a:a + chunk], rgb[a:a + chunk] = d.numpy(), c.numpy()
    return DensityVolume(sigma.reshape(r, r, r), rgb.reshape(r, r, r, 3), box[0], spacing, box)


def load_volume(source: Path, level: int = 0, max_memory: int | None = None) -> DensityVolume:
    """An asset (``.vitrina``) or a run folder / field ``.pt``; ``max_memory`` bytes (None: the default
    limit) bound the dense volume, checked before it is made."""
    source = Path(source)
    if not source.exists():
        raise VitrinaError(f"{source} does not exist: give a .vitrina asset or a run folder from vitrina train")
    if source.is_file() and source.suffix == ".vitrina":
        return volume_from_asset(source, level, max_memory)
    return volume_from_run(source, max_memory=max_memory)
