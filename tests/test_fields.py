"""The grid field's fast gather against grid_sample (the slow reference): values and gradients."""
import numpy as np
import torch

from _fields import sparse_and_masked_dense
from vitrina.fields.grid import GridField, GridFieldConfig, trilinear, trilinear_reference


def test_trilinear_matches_grid_sample_values_and_gradients():
    r, c = 9, 4
    g = torch.Generator().manual_seed(0)
    grid = torch.randn(r ** 3, c, generator=g, requires_grad=True)
    pts = torch.rand(500, 3, generator=g)
    pts[:5] = torch.tensor([[0.0, 0, 0], [1, 1, 1], [1, 0, 0.5], [0.999, 0.001, 1], [0.5, 0.5, 0.5]])
    fast, slow = trilinear(grid, r, pts), trilinear_reference(grid, r, pts)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)
    w = torch.randn(500, c, generator=g)
    ga = torch.autograd.grad((fast * w).sum(), grid)[0]
    gb = torch.autograd.grad((trilinear_reference(grid, r, pts) * w).sum(), grid)[0]
    torch.testing.assert_close(ga, gb, atol=1e-5, rtol=1e-5)


def test_upsample_keeps_the_function():
    field = GridField(GridFieldConfig(resolution=8, sh_degree=1), [[-1.0] * 3, [1.0] * 3])
    with torch.no_grad():
        field.density.copy_(torch.randn_like(field.density))
        field.color.copy_(torch.randn_like(field.color))
    pts = torch.rand(300, 3) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.randn(300, 3), dim=-1)
    before = field.query(pts, dirs)
    field.upsample(15)  # 8 -> 15 vertices: every old vertex survives, new ones interpolate linearly
    after = field.query(pts, dirs)
    assert field.color.shape == (15 ** 3, 12) and field.density.shape == (15 ** 3, 1)
    torch.testing.assert_close(before[0], after[0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(before[1], after[1], atol=1e-4, rtol=1e-4)


def test_checkpoint_round_trip_is_exact(tmp_path):
    from vitrina.render import OccupancyGrid
    from vitrina.checkpoint import load_field, save_field

    field = GridField(GridFieldConfig(resolution=10, sh_degree=1), [[-1.0, -2, -1], [1.0, 2, 1]])
    with torch.no_grad():
        field.density.normal_()
        field.color.normal_()
    occ = OccupancyGrid(field.box, 4, torch.rand(4, 4, 4) > 0.5)
    save_field(tmp_path / "run" / "checkpoints" / "field.pt", field, occ, {"step": 7})
    loaded, occ2, extra = load_field(tmp_path / "run")
    assert extra == {"step": 7} and loaded.config == field.config and loaded.resolution == 10
    assert torch.equal(loaded.density, field.density) and torch.equal(loaded.color, field.color)
    assert torch.equal(occ2.occupied, occ.occupied) and torch.equal(loaded.box, field.box)


def test_resample_into_a_smaller_box_keeps_the_function():
    field = GridField(GridFieldConfig(resolution=9), [[-1.0] * 3, [1.0] * 3])
    with torch.no_grad():  # a trilinear function of position is reproduced exactly by any grid
        x = torch.linspace(-1, 1, 9)
        xyz = torch.stack(torch.meshgrid(x, x, x, indexing="ij"), -1).view(-1, 3)
        field.density.copy_((xyz @ torch.tensor([[0.5], [-1.0], [2.0]])) + 1.0)
        field.color.copy_(xyz * torch.tensor([1.0, 2.0, -1.5]))
    inner = torch.tensor([[-0.3, -0.5, 0.0], [0.6, 0.2, 0.9]])
    pts = inner[0] + torch.rand(400, 3) * (inner[1] - inner[0])
    before = field.query(pts)
    field.resample(inner, 17)
    after = field.query(pts)
    assert field.resolution == 17 and torch.equal(field.box, inner)
    torch.testing.assert_close(before[0], after[0], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(before[1], after[1], atol=1e-5, rtol=1e-5)


def _full_tv(grid: torch.Tensor, r: int) -> torch.Tensor:
    """Mean over the voxels with all +1 neighbours of the summed squared differences to them."""
    v = grid.view(r, r, r, -1)
    core = v[:-1, :-1, :-1]
    neighbours = (v[1:, :-1, :-1], v[:-1, 1:, :-1], v[:-1, :-1, 1:])
    return sum((n - core) ** 2 for n in neighbours).sum(-1).mean()


def test_tv_on_random_blocks_is_the_full_tv_in_expectation_and_its_gradient_exact():
    from vitrina.fields.regularizers import add_tv_grad

    r, weight = 20, 0.5
    grid = torch.nn.Parameter(torch.randn(r ** 3, 3))
    generator = torch.Generator().manual_seed(0)
    losses = [add_tv_grad(grid, r, 2000, weight, generator) for _ in range(300)]
    full = float(_full_tv(grid.detach(), r)) * weight
    assert abs(np.mean(losses) - full) < 0.02 * full  # each sample is unbiased
    # the accumulated gradient of 300 calls, divided by 300, is the full TV's gradient within noise
    reference = torch.nn.Parameter(grid.detach().clone())
    (weight * _full_tv(reference, r)).backward()
    mean_grad = grid.grad / 300
    rel = (mean_grad - reference.grad).norm() / reference.grad.norm()
    assert rel < 0.15, rel  # sampling noise ~0.10; blocks that under-cover the ends of z gave 0.31


def test_sparse_grid_is_the_dense_grid_with_empty_vertices_and_checkpoints_round_trip(tmp_path):
    from vitrina.checkpoint import load_field, save_field

    sparse, dense, keep = sparse_and_masked_dense(sh_degree=1)
    assert sparse.sparse and len(sparse.density) == int(keep.sum()) + 1 < 0.4 * len(dense.density)
    torch.testing.assert_close(sparse.densified().density, dense.density, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(sparse.densified().color, dense.color, atol=1e-5, rtol=1e-5)
    pts = torch.rand(2000, 3) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.randn(2000, 3), dim=-1)
    for a, b in zip(sparse.query(pts, dirs), dense.query(pts, dirs)):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(sparse.dense_density(), dense.dense_density(), atol=1e-5, rtol=1e-4)
    save_field(tmp_path / "field.pt", sparse)
    again = load_field(tmp_path / "field.pt", sparse=True)[0]
    assert torch.equal(again.index, sparse.index) and torch.equal(again.density, sparse.density)
    assert torch.equal(again.color, sparse.color) and torch.equal(again.vertices, keep.nonzero()[:, 0])
    as_dense = load_field(tmp_path / "field.pt")[0]  # what bake, export and eval read
    assert not as_dense.sparse and torch.equal(as_dense.density, sparse.densified().density)


def test_sparse_resample_keeps_the_function_where_it_keeps_vertices():
    field = GridField(GridFieldConfig(resolution=9), [[-1.0] * 3, [1.0] * 3])
    with torch.no_grad():
        x = torch.linspace(-1, 1, 9)
        xyz = torch.stack(torch.meshgrid(x, x, x, indexing="ij"), -1).view(-1, 3)
        field.density.copy_((xyz @ torch.tensor([[0.5], [-1.0], [2.0]])) + 1.0)
        field.color.copy_(xyz * torch.tensor([1.0, 2.0, -1.5]))
    ticks = torch.linspace(-1, 1, 17)
    fine = torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).view(-1, 3)
    keep = fine[:, 0] > -0.2
    pts = torch.rand(400, 3) * torch.tensor([0.7, 2.0, 2.0]) + torch.tensor([0.05, -1.0, -1.0])  # x > 0.05
    before = field.query(pts)
    field.resample(field.box, 17, keep)
    field.resample(field.box, 17, keep)  # sparse to sparse too
    after = field.query(pts)
    assert field.sparse and len(field.density) == int(keep.sum()) + 1
    for a, b in zip(before, after):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def _masked_full_tv(grid: torch.Tensor, keep: torch.Tensor, r: int) -> torch.Tensor:
    """:func:`_full_tv` counting only the pairs of two kept vertices."""
    v, k = grid.view(r, r, r, -1), keep.view(r, r, r, 1).float()
    core, kc = v[:-1, :-1, :-1], k[:-1, :-1, :-1]
    pairs = ((v[1:, :-1, :-1], k[1:, :-1, :-1]), (v[:-1, 1:, :-1], k[:-1, 1:, :-1]), (v[:-1, :-1, 1:], k[:-1, :-1, 1:]))
    return sum(((n - core) ** 2 * kn * kc) for n, kn in pairs).sum(-1).mean()


def test_sparse_tv_is_the_dense_tv_of_the_allocated_pairs_in_expectation():
    from vitrina.fields.regularizers import add_tv_grad

    r, weight = 20, 0.5
    t = torch.linspace(-1, 1, r)
    xyz = torch.stack(torch.meshgrid(t, t, t, indexing="ij"), -1).view(-1, 3)
    keep = xyz.norm(dim=-1) < 0.9
    dense = torch.randn(r ** 3, 3)
    field = GridField(GridFieldConfig(resolution=r), [[-1.0] * 3, [1.0] * 3])
    with torch.no_grad():
        field.color = torch.nn.Parameter(dense.clone())
        field.resample(field.box, r, keep)
    rows = field.color
    generator = torch.Generator().manual_seed(0)
    losses = [add_tv_grad(rows, r, 2000, weight, generator, field.index, field.vertices) for _ in range(300)]
    reference = torch.nn.Parameter(dense.clone())
    full = weight * _masked_full_tv(reference, keep, r)
    target = float(full.detach())
    assert abs(np.mean(losses) - target) < 0.02 * target
    full.backward()
    assert torch.all(rows.grad[0] == 0)  # the empty vertex is a constant
    mean_grad, expected = rows.grad[1:] / 300, reference.grad[field.vertices]
    rel = (mean_grad - expected).norm() / expected.norm()
    assert rel < 0.15, rel
