"""The static radiance field: an explicit voxel grid of density and color, trilinearly interpolated.

Chosen by measurement (docs/benchmarks.md, "Platform"): on CPU, a channels-last ``(R^3, C)`` grid read with
one concatenated 8-corner ``index_select`` is 1.4x faster than ``grid_sample`` and its backward is a
single ``index_add``. Color is RGB (``sh_degree=0``) or degree-1 spherical harmonics (``sh_degree=1``,
view-dependent, 4x the color channels). The grid grows coarse-to-fine with :meth:`GridField.upsample`.

A grid can be *sparse*: an ``index (R^3,)`` int32 maps each vertex to a row of compact ``(M + 1, C)``
tensors, row 0 being the empty vertex (density ``EMPTY_RAW``, color 0) that every vertex far from the
surface shares. Training allocates only the vertices near occupied space (lego-20: 40 % of the
shrunk box's), and Adam, the gradient buffers and TV cost what those cost (:meth:`GridField.resample`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

SH_C0 = 0.28209479177387814  # real spherical-harmonics constants (degree 0 and 1)
SH_C1 = 0.4886025119029199
SH_RATIO = SH_C1 / SH_C0  # a degree-1 coefficient's weight in the logit, relative to the DC one's
EMPTY_RAW = -30.0  # raw density of a sparse grid's unallocated vertices: softplus(-30 - 4) ~ 2e-15 / unit


@dataclass
class GridFieldConfig:
    resolution: int = 128  # voxels per axis at the end of coarse-to-fine growth
    sh_degree: int = 0  # 0: RGB, 1: view-dependent color (4 coefficients per channel)
    density_shift: float = -4.0  # softplus(x + shift): a fresh grid is nearly empty, smooth gradient

    @property
    def channels(self) -> int:
        return 1 + 3 * (self.sh_degree + 1) ** 2


def trilinear(grid: torch.Tensor, resolution: int, points01: torch.Tensor,
              index: torch.Tensor | None = None) -> torch.Tensor:
    """Interpolate ``grid: (R^3, C)`` (x-major: index = (x*R + y)*R + z) at ``points01: (P, 3)`` in [0, 1].

    Grid values sit at voxel corners spanning the unit cube, so 0 and 1 hit the outermost values.
    Returns ``(P, C)``. Points are clamped into the cube. A sparse grid: ``grid (M + 1, C)`` compact
    rows and ``index (R^3,)`` int32, the row of each vertex.
    """
    r = resolution
    pos = points01.clamp(0.0, 1.0) * (r - 1)
    base = pos.floor().clamp_(max=r - 2)
    frac = pos - base
    b = base.long()
    flat = (b[:, 0] * r + b[:, 1]) * r + b[:, 2]
    # the 8 corners (dz fastest), concatenated so that one gather (one index_add in backward) does all
    offsets = torch.tensor([0, 1, r, r + 1, r * r, r * r + 1, r * r + r, r * r + r + 1], device=flat.device)
    rows = (flat[None] + offsets[:, None]).reshape(-1)
    if index is not None:
        rows = index.index_select(0, rows)
    values = grid.index_select(0, rows).view(8, -1, grid.shape[1])
    fx, fy, fz = frac[:, 0:1], frac[:, 1:2], frac[:, 2:3]
    gz = 1 - fz
    c0 = (values[0] * gz + values[1] * fz) * (1 - fy) + (values[2] * gz + values[3] * fz) * fy
    c1 = (values[4] * gz + values[5] * fz) * (1 - fy) + (values[6] * gz + values[7] * fz) * fy
    return c0 * (1 - fx) + c1 * fx


def trilinear_reference(grid: torch.Tensor, resolution: int, points01: torch.Tensor) -> torch.Tensor:
    """The obviously-correct version of :func:`trilinear` via ``grid_sample`` (for tests)."""
    vol = grid.view(resolution, resolution, resolution, -1).permute(3, 0, 1, 2)[None]  # (1, C, X, Y, Z)
    # grid_sample's coordinate order is (W, H, D) = (z, y, x) for a (D, H, W) = (X, Y, Z) volume
    coords = (points01.clamp(0, 1) * 2 - 1).flip(-1).view(1, -1, 1, 1, 3)
    out = F.grid_sample(vol, coords, mode="bilinear", align_corners=True)
    return out.view(grid.shape[1], -1).T


def sh_to_rgb(coeffs: torch.Tensor, dirs: torch.Tensor | None, degree: int) -> torch.Tensor:
    """``coeffs: (P, 3 * (degree+1)^2)`` channel-major, unit ``dirs: (P, 3)`` -> RGB ``(P, 3)`` in (0, 1).

    Scaled so that the DC coefficient alone is the logit of the diffuse color.
    """
    if degree == 0:
        return torch.sigmoid(coeffs)
    c = coeffs.view(-1, 3, 4)
    x, y, z = dirs.unbind(-1)
    basis = torch.stack([torch.full_like(x, SH_C0), -SH_C1 * y, SH_C1 * z, -SH_C1 * x], -1)  # (P, 4)
    return torch.sigmoid((c * basis[:, None]).sum(-1) / SH_C0)


class GridField(torch.nn.Module):
    """Density and color on a dense grid over ``box: (2, 3)`` (scene units).

    Density and color are separate ``(R^3, C)`` tensors: sampling first reads density alone (no
    gradient) to find where rays terminate, then color only where it matters. A sparse grid's are
    ``(M + 1, C)`` rows behind ``index`` (see the module's docstring).
    """

    def __init__(self, config: GridFieldConfig, box, resolution: int | None = None):
        super().__init__()
        self.config = config
        self.register_buffer("box", torch.as_tensor(box, dtype=torch.float32).reshape(2, 3))
        self.resolution = resolution or config.resolution
        self.density = torch.nn.Parameter(torch.zeros(self.resolution ** 3, 1))
        self.color = torch.nn.Parameter(torch.zeros(self.resolution ** 3, config.channels - 1))
        self.index: torch.Tensor | None = None  # sparse: (R^3,) int32 rows of density and color
        self._vertices: torch.Tensor | None = None
        # vitrina.render.ndc.NDC, or None: the box, the grid and its densities are in NDC and every ray is
        # mapped there before it is marched (a forward-facing capture); None: world space
        self.ndc = None

    @classmethod
    def from_tensors(cls, config: GridFieldConfig, box, resolution: int, density: torch.Tensor,
                     color: torch.Tensor, index: torch.Tensor | None = None, ndc=None) -> "GridField":
        """A field holding these tensors (dense ``(R^3, C)``, or sparse rows with their ``index``)."""
        field = cls(config, box, resolution=1)  # resolution 1: no R^3 zeros made only to be replaced
        field.resolution = resolution
        field.density, field.color = torch.nn.Parameter(density), torch.nn.Parameter(color)
        field.index, field.ndc = index, ndc
        return field

    @property
    def vertices(self) -> torch.Tensor:
        """A sparse grid's allocated vertices, ``(M,)`` flat indices: row k + 1 holds vertex ``vertices[k]``."""
        if self._vertices is None or len(self._vertices) != len(self.density) - 1:
            self._vertices = self.index.nonzero()[:, 0]
        return self._vertices

    @property
    def sparse(self) -> bool:
        return self.index is not None

    @property
    def voxel_size(self) -> float:
        return float((self.box[1] - self.box[0]).max()) / (self.resolution - 1)

    def normalize(self, points: torch.Tensor) -> torch.Tensor:
        return (points - self.box[0]) / (self.box[1] - self.box[0])

    def density_from_raw(self, raw: torch.Tensor) -> torch.Tensor:
        return F.softplus(raw + self.config.density_shift)

    def query_density(self, points: torch.Tensor) -> torch.Tensor:
        """``points: (P, 3)`` world -> density ``(P,)`` per scene unit."""
        return self.density_from_raw(trilinear(self.density, self.resolution, self.normalize(points), self.index)[:, 0])

    def query_rgb(self, points: torch.Tensor, dirs: torch.Tensor | None = None) -> torch.Tensor:
        """``points: (P, 3)`` world, unit ``dirs: (P, 3)`` (None: diffuse color) -> rgb ``(P, 3)`` in (0, 1)."""
        degree = self.config.sh_degree
        if dirs is None and degree > 0:  # only the DC coefficients
            return sh_to_rgb(trilinear(self.color[:, ::4].contiguous(), self.resolution, self.normalize(points),
                                       self.index), None, 0)
        return sh_to_rgb(trilinear(self.color, self.resolution, self.normalize(points), self.index), dirs, degree)

    def query(self, points: torch.Tensor, dirs: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``points: (P, 3)`` world -> density ``(P,)`` per scene unit, rgb ``(P, 3)`` in (0, 1)."""
        return self.query_density(points), self.query_rgb(points, dirs)

    @torch.no_grad()
    def upsample(self, resolution: int) -> None:
        """Grow to ``resolution`` voxels per axis by trilinear resampling (same function, finer grid)."""
        if self.sparse:
            raise ValueError("upsample is for dense grids; a sparse one grows with resample")
        r = self.resolution
        for name in ("density", "color"):
            vol = getattr(self, name).view(r, r, r, -1).permute(3, 0, 1, 2)[None]
            vol = F.interpolate(vol, size=(resolution,) * 3, mode="trilinear", align_corners=True)
            setattr(self, name, torch.nn.Parameter(vol[0].permute(1, 2, 3, 0).reshape(-1, vol.shape[1]).contiguous()))
        self.resolution = resolution

    @torch.no_grad()
    def resample(self, box, resolution: int, keep: torch.Tensor | None = None):
        """Move the grid to ``box: (2, 3)`` (inside the current one) at ``resolution`` voxels per axis:
        the same function, sampled where the scene actually is. ``keep (resolution^3,)`` bool: make the
        new grid sparse, with only those vertices allocated (the others empty). Returns the map from
        per-vertex tensors of the old layout (``(R^3, C)``, or a sparse grid's rows) to the new one
        (e.g. for an optimiser's moments; ``carry(values, empty)``, ``empty`` the new row 0)."""
        box = torch.as_tensor(box, dtype=torch.float32).reshape(2, 3)
        ticks = torch.linspace(0, 1, resolution)
        unit = torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).view(-1, 3)
        vertices = None if keep is None else keep.reshape(-1).nonzero()[:, 0]
        if vertices is not None:
            unit = unit[vertices]
        points01 = self.normalize(box[0] + unit * (box[1] - box[0]))
        old, old_index = self.resolution, self.index

        def carry(values: torch.Tensor, empty: float = 0.0) -> torch.Tensor:
            # in chunks: trilinear's 8 corners of every vertex of a 256^3 grid at once are gigabytes
            new = torch.cat([trilinear(values, old, p, old_index) for p in points01.split(1 << 20)])
            if vertices is not None:
                new = torch.cat([torch.full_like(new[:1], empty), new])
            return new.contiguous()

        self.density = torch.nn.Parameter(carry(self.density, EMPTY_RAW))
        self.color = torch.nn.Parameter(carry(self.color))
        if vertices is None:
            self.index = None
        else:
            self.index = torch.zeros(resolution ** 3, dtype=torch.int32)
            self.index[vertices] = torch.arange(1, len(vertices) + 1, dtype=torch.int32)
        self._vertices = vertices
        self.box.copy_(box)
        self.resolution = resolution
        return carry

    def densified(self) -> "GridField":
        """This field on a dense grid (itself when it is dense): what checkpoints' readers get."""
        if not self.sparse:
            return self
        return GridField.from_tensors(self.config, self.box, self.resolution,
                                      self.density.detach().index_select(0, self.index),
                                      self.color.detach().index_select(0, self.index), ndc=self.ndc)

    def dense_density(self) -> torch.Tensor:
        """Density at every grid vertex, ``(R, R, R)``."""
        r = self.resolution
        raw = self.density[:, 0] if self.index is None else self.density[:, 0].index_select(0, self.index)
        return self.density_from_raw(raw).view(r, r, r)
