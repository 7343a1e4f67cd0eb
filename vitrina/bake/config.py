"""Bake settings, the device presets of the paper, and the LOD distance bands of eqs. 6-10."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from vitrina.asset import MAX_DIM
from vitrina.errors import VitrinaError


@dataclass
class LodConfig:
    """When level k hands over to k+1, by distance d from the eye (scene units).

    Eq. 6 gives the on-screen size of a level-0 voxel, ``v_vis = s_0 * tan(fov/2) * 2R / d`` pixels;
    eqs. 7-9 switch 0 -> 1 where ``v_vis`` falls to 2.2 px and 1 -> 2 where it falls to 0.88 px
    (the paper's 2 m and 5 m for its scene scale). Eq. 10 blends linearly inside bands of
    +-0.2 m around those, i.e. +-10% and +-4% of the switch distance.
    """

    fov_deg: float = 110.0  # headset field of view (eq. 6's alpha)
    eye_width_px: int = 1440  # horizontal pixels per eye (eq. 6's R)
    vvis_px: tuple[float, ...] = (2.2, 0.88)  # eqs. 7-9: one threshold per switch
    band: tuple[float, ...] = (0.1, 0.04)  # eq. 10: half-width of each band, relative to its distance
    distances: tuple[float, ...] | None = None  # explicit switch distances, scene units (overrides eq. 6)

    def bands(self, voxel_size: float, levels: int) -> list[tuple[float, float]]:
        """(start, end) of the band between level k and k+1, for k < levels - 1."""
        n = levels - 1
        if self.distances is not None:
            switch = list(self.distances)
        else:
            k = math.tan(math.radians(self.fov_deg) / 2) * 2 * self.eye_width_px
            switch = [voxel_size * k / v for v in self.vvis_px]
        if len(switch) < n or len(self.band) < n:
            raise VitrinaError(f"{levels} LOD levels need {n} switch distances and band widths")
        bands = [(d * (1 - w), d * (1 + w)) for d, w in zip(switch[:n], self.band[:n])]
        if any(b[0] < 0 or b[1] < b[0] for b in bands) or any(a[1] > b[0] for a, b in zip(bands, bands[1:])):
            raise VitrinaError(f"LOD bands {bands} must be non-negative, increasing and not overlap")
        return bands


@dataclass
class BakeConfig:
    resolution: int = 384  # level-0 voxels along the scene box's longest side; level k has resolution / 2^k
    levels: int = 3
    samples: int = 8  # Ns: jittered field samples averaged per voxel (eqs. 4-5)
    rgb_bits: tuple[int, int, int] = (5, 6, 5)  # eqs. 13-15
    density_gamma: float = 0.8  # eq. 16
    brick_size: int = 8  # voxels per brick side
    prune_k: float | None = 1.5  # sigma_th = mean + k * std of the baked densities; None: no pruning
    prune_sigma: float | None = None  # an explicit sigma_th (per scene unit), overriding prune_k
    prune_psnr: float | None = 35.0  # halve sigma_th while pruning costs more (PSNR vs unpruned); None: never
    psnr_target: float = 35.0  # bake error control: re-sample regions whose PSNR is below this
    adaptive_samples: int = 16  # Ns used there
    check_views: int = 8  # orbit views rendered for the error control
    check_size: int = 160  # their width and height, px
    step_ratio: float = 1.0  # ray-marching step of the check renders, level-0 voxels (as the player)
    lod: LodConfig = field(default_factory=LodConfig)
    # a field with view-dependent color (--sh-degree 1) keeps it in the asset: 9 uint8 coefficients a
    # voxel (the asset's color 2 bytes, density 1). False: its diffuse part only
    view_dependent: bool = True
    seed: int = 0
    chunk_points: int = 1 << 21  # field samples per evaluation batch (memory bound)
    max_memory: int | None = None  # bytes the bake may hold at its peak; None: half the machine's RAM

    def __post_init__(self):
        if self.resolution < self.brick_size or self.resolution % (1 << (self.levels - 1)):
            raise VitrinaError(f"resolution {self.resolution} must be >= the brick size and divisible by "
                               f"2^(levels-1) = {1 << (self.levels - 1)}")
        if not 1 <= self.levels <= 8 or self.samples < 1 or self.brick_size < 1:
            raise VitrinaError("levels must be 1..8, samples and brick size positive")
        if self.resolution > MAX_DIM or self.samples > 256 or self.adaptive_samples > 256:
            raise VitrinaError(f"resolution {self.resolution}, samples {self.samples}: at most {MAX_DIM} voxels a side "
                               "(the asset's limit) and 256 samples a voxel")
        if len(self.rgb_bits) != 3 or sum(self.rgb_bits) > 16 or min(self.rgb_bits) < 1:
            raise VitrinaError(f"rgb_bits {self.rgb_bits}: three channels of 1-8 bits, 16 bits in all")


# The paper's device presets (section 4.3.3): PC VR, Pico 4, Quest 2.
PRESETS = {
    "pc": {"resolution": 512, "samples": 16},
    "pico4": {"resolution": 384, "samples": 8},
    "quest2": {"resolution": 256, "samples": 4, "rgb_bits": (4, 5, 4)},
}


def preset(name: str, **overrides) -> BakeConfig:
    """The :class:`BakeConfig` of a device preset, with ``overrides`` (None values are ignored)."""
    if name not in PRESETS:
        raise VitrinaError(f"unknown preset '{name}'; choose one of: {', '.join(PRESETS)}")
    base = replace(BakeConfig(), **PRESETS[name])
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})
