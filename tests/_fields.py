"""Analytic grid fields for the bake, asset and player tests: a textured ball and a block, with sharp
(a few voxels) density edges like a trained field's."""
import numpy as np
import torch

from vitrina.fields.grid import GridField, GridFieldConfig

BOX = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]


def textured_field(resolution: int = 40, sh_degree: int = 0) -> GridField:
    """A ball of radius 0.55 and a block, color logits a smooth 3-D pattern. Density per scene unit
    is 60 inside (opaque within two level-0 voxels of the tests' bakes) and ~0 outside."""
    field = GridField(GridFieldConfig(resolution=resolution, sh_degree=sh_degree), BOX)
    t = torch.linspace(-1, 1, resolution)
    x, y, z = torch.meshgrid(t, t, t, indexing="ij")
    voxel = 2 / (resolution - 1)
    ball = (0.55 - (x ** 2 + y ** 2 + z ** 2).sqrt()) / voxel
    block = torch.minimum(torch.minimum(0.25 - (x - 0.55).abs(), 0.2 - (y + 0.45).abs()), 0.3 - (z - 0.4).abs()) / voxel
    raw = torch.maximum(ball, block).clamp(-3, 3) * 20 + 4  # density softplus(raw - 4): ~0 outside, 60 inside
    logits = torch.stack([torch.sin(5 * x + 1), torch.cos(4 * y - z), torch.sin(3 * z + 2 * x)], -1) * 2.0
    with torch.no_grad():
        field.density.copy_(raw.reshape(-1, 1))
        color = torch.zeros(resolution ** 3, field.config.channels - 1)
        ncoef = (sh_degree + 1) ** 2
        color[:, ::ncoef] = logits.reshape(-1, 3)
        field.color.copy_(color)
    return field


def dense_density(field: GridField, origin, voxel_size: float, dims) -> np.ndarray:
    """Density at every voxel centre of a level, ``dims`` array (for checking the sparse bake)."""
    ticks = [origin[a] + (np.arange(dims[a]) + 0.5) * voxel_size for a in range(3)]
    pts = np.stack(np.meshgrid(*ticks, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        return field.query_density(torch.from_numpy(pts).float()).numpy().reshape(dims)


def glossy_field(resolution: int = 40) -> GridField:
    """:func:`textured_field` with view-dependent color (degree-1 SH): per channel a smooth pattern
    of degree-1 coefficients, up to ~1.5 logit units of change with the direction (highlights)."""
    field = textured_field(resolution, sh_degree=1)
    t = torch.linspace(-1, 1, resolution)
    x, y, z = torch.meshgrid(t, t, t, indexing="ij")
    with torch.no_grad():
        view = field.color.view(resolution, resolution, resolution, 3, 4)
        for ch in range(3):
            view[..., ch, 1] = 2.0 * torch.cos(2 * x + ch)
            view[..., ch, 2] = 2.0 * torch.sin(3 * y - ch)
            view[..., ch, 3] = 2.0 * torch.cos(2 * z + 2 * ch)
    return field


def sparse_and_masked_dense(r: int = 12, sh_degree: int = 0, seed: int = 0):
    """A random dense field, a sparse copy keeping a ball of its vertices, and the dense field with the
    other vertices set to what a sparse grid's empty vertex holds: the function the sparse one must be."""
    from vitrina.fields.grid import EMPTY_RAW

    torch.manual_seed(seed)
    dense = GridField(GridFieldConfig(resolution=r, sh_degree=sh_degree), [[-1.0] * 3, [1.0] * 3])
    with torch.no_grad():
        dense.density.copy_(torch.randn_like(dense.density) * 3 + 2)
        dense.color.copy_(torch.randn_like(dense.color))
    t = torch.linspace(-1, 1, r)
    xyz = torch.stack(torch.meshgrid(t, t, t, indexing="ij"), -1).view(-1, 3)
    keep = xyz.norm(dim=-1) < 0.8
    sparse = GridField(dense.config, dense.box, resolution=r)
    with torch.no_grad():
        sparse.density.copy_(dense.density)
        sparse.color.copy_(dense.color)
        sparse.resample(dense.box, r, keep)  # same box and resolution: the kept vertices' values exactly
        dense.density[~keep] = EMPTY_RAW
        dense.color[~keep] = 0.0
    return sparse, dense, keep

