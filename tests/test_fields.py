"""The grid field's fast gather against grid_sample (the slow reference): values and gradients."""
import numpy as np
import torch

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
        field.colour.copy_(torch.randn_like(field.colour))
    pts = torch.rand(300, 3) * 2 - 1
    dirs = torch.nn.functional.normalize(torch.randn(300, 3), dim=-1)
    before = field.query(pts, dirs)
    field.upsample(15)  # 8 -> 15 vertices: every old vertex survives, new ones interpolate linearly
    after = field.query(pts, dirs)
    assert field.colour.shape == (15 ** 3, 12) and field.density.shape == (15 ** 3, 1)
    torch.testing.assert_close(before[0], after[0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(before[1], after[1], atol=1e-4, rtol=1e-4)


def test_checkpoint_round_trip_is_exact(tmp_path):
    from vitrina.render import OccupancyGrid
    from vitrina.train.checkpoint import load_field, save_field

    field = GridField(GridFieldConfig(resolution=10, sh_degree=1), [[-1.0, -2, -1], [1.0, 2, 1]])
    with torch.no_grad():
        field.density.normal_()
        field.colour.normal_()
    occ = OccupancyGrid(field.box, 4, torch.rand(4, 4, 4) > 0.5)
    save_field(tmp_path / "run" / "checkpoints" / "field.pt", field, occ, {"step": 7})
    loaded, occ2, extra = load_field(tmp_path / "run")
    assert extra == {"step": 7} and loaded.config == field.config and loaded.resolution == 10
    assert torch.equal(loaded.density, field.density) and torch.equal(loaded.colour, field.colour)
    assert torch.equal(occ2.occupied, occ.occupied) and torch.equal(loaded.box, field.box)


def test_resample_into_a_smaller_box_keeps_the_function():
    field = GridField(GridFieldConfig(resolution=9), [[-1.0] * 3, [1.0] * 3])
    with torch.no_grad():  # a trilinear function of position is reproduced exactly by any grid
        x = torch.linspace(-1, 1, 9)
        xyz = torch.stack(torch.meshgrid(x, x, x, indexing="ij"), -1).view(-1, 3)
        field.density.copy_((xyz @ torch.tensor([[0.5], [-1.0], [2.0]])) + 1.0)
        field.colour.copy_(xyz * torch.tensor([1.0, 2.0, -1.5]))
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
