"""Packed sampling and compositing against slow, obviously-correct references: values and gradients."""
import pytest
import torch

from _fields import sparse_and_masked_dense
from vitrina.fields.grid import GridField, GridFieldConfig
from vitrina.render import OccupancyGrid, composite, composite_reference, ray_box, render_rays, sample_rays
from vitrina.render.fused import render_rays_fused


def random_rays(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    origins = torch.randn(n, 3, generator=g) * 0.2 + torch.tensor([0.0, 0.0, 3.0])
    target = torch.rand(n, 3, generator=g) - 0.5
    dirs = torch.nn.functional.normalize(target - origins, dim=-1)
    return origins, dirs


def test_ray_box_hits_and_misses():
    box = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])
    o = torch.tensor([[0.0, 0, 3], [0, 0, 3], [0.2, 0.1, 0]])
    d = torch.tensor([[0.0, 0, -1], [0, 1, 0], [0, 0, 1]])
    near, far = ray_box(o, d, box)
    assert torch.allclose(near[0], torch.tensor(2.0)) and torch.allclose(far[0], torch.tensor(4.0))
    assert far[1] < near[1]  # parallel to the box, outside: a miss
    assert near[2] == 0 and torch.allclose(far[2], torch.tensor(1.0))  # starts inside


def test_samples_cover_the_box_chord_and_skip_empty_cells():
    box = torch.tensor([[-0.5] * 3, [0.5] * 3])
    o, d = random_rays(64)
    s = sample_rays(o, d, box, step=0.01)
    near, far = ray_box(o, d, box)
    length = torch.zeros(64).index_add_(0, s.ray_indices, s.t_ends - s.t_starts)
    hit = far > near
    assert torch.allclose(length[hit], (far - near)[hit], atol=0.011)
    occ = torch.zeros(8, 8, 8, dtype=torch.bool)
    occ[2:6, 2:6, 2:6] = True
    grid = OccupancyGrid(box, 8, occ)
    s2 = sample_rays(o, d, box, step=0.01, occupancy=grid)
    pts = s2.midpoints(o, d)
    assert len(s2) < 0.6 * len(s) and bool((pts.abs() <= 0.25 + 1e-6).all())


def test_composite_matches_reference_values_and_gradients():
    o, d = random_rays(40, seed=1)
    box = torch.tensor([[-0.5] * 3, [0.5] * 3])
    s = sample_rays(o, d, box, step=0.02, jitter=True)
    g = torch.Generator().manual_seed(2)
    density = (torch.rand(len(s), generator=g) * 20).requires_grad_()
    rgb = torch.rand(len(s), 3, generator=g).requires_grad_()
    bg = torch.tensor([1.0, 0.5, 0.0])
    fast = composite(density, rgb, s, 40, bg)
    slow = composite_reference(density, rgb, s, 40, bg)
    weights = torch.rand(3, generator=g)
    grads = []
    for out in (fast, slow):
        loss = (out["rgb"] * weights).sum() + out["opacity"].sum() + 0.1 * out["depth"].sum() + out["distortion"].sum()
        grads.append(torch.autograd.grad(loss, (density, rgb)))
    assert fast["distortion"].max() > 0.01  # the ray's weights are spread: the distortion is exercised
    for key in ("rgb", "opacity", "depth", "distortion"):
        torch.testing.assert_close(fast[key], slow[key], atol=1e-5, rtol=1e-5)
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)
    assert fast["opacity"].max() > 0.9  # the test exercises saturated rays too


@pytest.mark.parametrize("sh_degree,saved_samples", [(0, 128), (1, 128), (1, 6)])
def test_fused_kernel_matches_pytorch_path_values_and_gradients(sh_degree, saved_samples, monkeypatch):
    """saved_samples 6: most rays have more samples than recorded, so both backward paths (replay of
    the recorded samples, and re-marching) are held to the reference."""
    import vitrina.render.fused

    monkeypatch.setattr(vitrina.render.fused, "SAVED_SAMPLES", saved_samples)
    torch.manual_seed(0)
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    field = GridField(GridFieldConfig(resolution=24, sh_degree=sh_degree), box)
    with torch.no_grad():
        field.density.copy_(torch.randn_like(field.density) * 3 + 2)
        field.color.copy_(torch.randn_like(field.color))
    occupancy = OccupancyGrid(box, 8, torch.rand(8, 8, 8) > 0.3)
    o, d = random_rays(300, seed=3)
    o = o * 1.5
    background = torch.rand(300, 3, requires_grad=True)  # per ray, e.g. from an environment map
    results = []
    for render in (render_rays, render_rays_fused):
        field.zero_grad()
        background.grad = None
        out = render(field, o, d, 0.03, occupancy, background, early_stop=1e-2)
        loss = (out["rgb"] * torch.tensor([0.3, -0.7, 0.2])).sum() + 0.1 * out["depth"].sum() + out["opacity"].sum()
        loss = loss + 2.0 * out["distortion"].sum()
        loss.backward()
        results.append((out["rgb"], out["depth"], out["opacity"], out["distortion"], field.density.grad.clone(),
                        field.color.grad.clone(), background.grad.clone(), out["samples_per_ray"]))
    slow, fast = results
    assert slow[3].max() > 0.01
    for a, b in zip(slow[:7], fast[:7]):
        torch.testing.assert_close(b.detach(), a.detach(), atol=2e-5, rtol=1e-4)
    assert slow[7] == pytest.approx(fast[7]) and slow[7] > 5  # same samples, and enough of them
    assert slow[2].max() > 0.5 and slow[2].min() < 0.1  # both opaque and clear rays are exercised


def test_kept_gradient_buffers_give_each_backward_its_own_gradient():
    """GradientBuffers reused over steps (and after a backward that failed half-way) must not carry one
    step's gradient into the next: every backward equals one with fresh buffers."""
    from vitrina.render.fused import GradientBuffers

    torch.manual_seed(0)
    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    field = GridField(GridFieldConfig(resolution=24), box)
    with torch.no_grad():
        field.density.copy_(torch.randn_like(field.density) * 3 + 2)
        field.color.copy_(torch.randn_like(field.color))
    kept = GradientBuffers()

    def gradients(seed, buffers):
        field.zero_grad(set_to_none=True)
        o, d = random_rays(200, seed=seed)
        out = render_rays_fused(field, o * 1.5, d, 0.03, None, torch.ones(3), gradient_buffers=buffers)
        (out["rgb"].sum() + out["opacity"].sum()).backward()
        return field.density.grad.clone(), field.color.grad.clone()

    for seed in (1, 2, 3):
        if seed == 3:
            kept.dirty = True  # as if the last backward had been interrupted
            kept.density[-1] += 1.0
        fresh, reused = gradients(seed, None), gradients(seed, kept)
        for a, b in zip(fresh, reused):
            assert a.abs().max() > 0
            torch.testing.assert_close(b, a, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("sh_degree,saved_samples", [(0, 128), (1, 6)])
def test_fused_kernel_on_a_sparse_grid_is_the_dense_one_with_empty_vertices(sh_degree, saved_samples, monkeypatch):
    """Values equal the dense grid whose unallocated vertices hold the empty vertex's values; each
    allocated row's gradient is its vertex's; the empty row (a constant) gets none."""
    import vitrina.render.fused

    monkeypatch.setattr(vitrina.render.fused, "SAVED_SAMPLES", saved_samples)
    sparse, dense, keep = sparse_and_masked_dense(r=16, sh_degree=sh_degree)
    occupancy = OccupancyGrid(dense.box, 8, torch.rand(8, 8, 8, generator=torch.Generator().manual_seed(1)) > 0.2)
    o, d = random_rays(300, seed=4)
    results = []
    for field in (sparse, dense):
        out = render_rays_fused(field, o * 1.5, d, 0.03, occupancy, torch.tensor([0.2, 0.5, 0.9]), early_stop=1e-2)
        loss = (out["rgb"] * torch.tensor([0.3, -0.7, 0.2])).sum() + 0.1 * out["depth"].sum() + out["opacity"].sum()
        (loss + out["distortion"].sum()).backward()
        results.append(out)
    for key in ("rgb", "depth", "opacity", "distortion"):
        torch.testing.assert_close(results[0][key], results[1][key], atol=2e-5, rtol=1e-4)
    assert results[1]["opacity"].max() > 0.5 and results[1]["opacity"].min() < 0.1
    rows = sparse.vertices
    for a, b in ((sparse.density.grad, dense.density.grad), (sparse.color.grad, dense.color.grad)):
        assert torch.all(a[0] == 0) and b[rows].abs().max() > 0
        torch.testing.assert_close(a[1:], b[rows], atol=2e-5, rtol=1e-4)
    # and the PyTorch path (trilinear through the index) renders the sparse grid the same
    with torch.no_grad():
        slow = render_rays(sparse, o * 1.5, d, 0.03, occupancy, torch.tensor([0.2, 0.5, 0.9]), early_stop=1e-2)
    torch.testing.assert_close(slow["rgb"], results[0]["rgb"].detach(), atol=2e-5, rtol=1e-4)
