"""The fast dynamic renderer (vitrina.render.deformed) against the PyTorch joint renderer it replaces:
values, and gradients to the canonical grid, Δ's MLP, the appearance gain and the background."""
import numpy as np
import pytest
import torch

from vitrina.cameras import Cameras
from vitrina.fields.deformation import DeformationField, DeformationFieldConfig, DeformedField, DynamicRegion, TimeAppearance
from vitrina.fields.grid import GridField, GridFieldConfig
from vitrina.render.deformed import render_image_deformed, render_rays_deformed
from vitrina.render.joint import PlacedField, render_image_joint, render_rays_joint
from vitrina.render.sampling import OccupancyGrid

BOX = torch.tensor([[-1.0] * 3, [1.0] * 3])
REGION_BOX = torch.tensor([[-0.6, -0.5, -0.4], [0.5, 0.6, 0.55]])


def random_deformed(sh_degree=0, appearance=True, only_region=False, seed=0) -> DeformedField:
    """A small random object: a 16^3 canonical grid (a dense noisy ball in faint noise), a narrow Δ
    with large random weights (displacements of several voxels), a 4^3 region with holes."""
    torch.manual_seed(seed)
    canonical = GridField(GridFieldConfig(sh_degree=sh_degree), BOX, resolution=16)
    deformation = DeformationField(DeformationFieldConfig(hidden=32, position_frequencies=4, time_frequencies=3),
                                   REGION_BOX)
    with torch.no_grad():
        t = torch.linspace(-1, 1, 16)
        radius = torch.stack(torch.meshgrid(t, t, t, indexing="ij"), -1).norm(dim=-1).reshape(-1, 1)
        canonical.density.copy_(torch.randn_like(canonical.density) * 2 + torch.where(radius < 0.6, 14.0, 0.0))
        canonical.color.normal_()
        for p in deformation.parameters():
            p.normal_(0, 0.2)  # displacements up to ~4 voxels; 0.3 saturates the tanh
    region = DynamicRegion(REGION_BOX, 4, torch.rand(4, 4, 4) > 0.2)
    field = DeformedField(canonical, deformation, region, TimeAppearance(4) if appearance else None, only_region)
    if appearance:
        with torch.no_grad():
            field.appearance.logits.normal_()
    return field


def random_rays(n, seed=3):
    g = torch.Generator().manual_seed(seed)
    origins = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
    target = torch.rand(n, 3, generator=g) * 1.6 - 0.8
    dirs = torch.nn.functional.normalize(target - origins, dim=-1)
    return origins, dirs, torch.rand(n, generator=g)


def render_both(field, occupancy, background, early_stop, n=300):
    """Both renderers on the same rays and loss: (outputs, {parameter: grad}, background grad) each."""
    o, d, t = random_rays(n)
    results = []
    for fast in (False, True):
        field.zero_grad()
        if background.requires_grad:
            background.grad = None
        if fast:
            out = render_rays_deformed(field, o, d, t, 0.03, occupancy, background, early_stop=early_stop)
        else:
            out = render_rays_joint([PlacedField(field, occupancy)], o, d, t, 0.03, background, early_stop=early_stop)
        loss = (out["rgb"] * torch.tensor([0.3, -0.7, 0.2])).sum() + 0.1 * out["depth"].sum() + out["opacity"].sum()
        loss.backward()
        grads = {name: p.grad.clone() for name, p in field.named_parameters() if p.grad is not None}
        results.append((out, grads, None if background.grad is None else background.grad.clone()))
    return results


def assert_grads_close(fast: dict, slow: dict, rel=5e-5):
    """Every parameter's gradient within ``rel`` of its largest entry (measured: <= 7.3e-6; float32 sums
    in another order, and sample positions computed in float64 as fused.py does)."""
    assert fast.keys() == slow.keys()
    for name in slow:
        scale = float(slow[name].abs().max())
        err = float((fast[name] - slow[name]).abs().max())
        assert scale > 0, name
        assert err <= rel * scale + 1e-7, f"{name}: max |diff| {err:.3g} against max |grad| {scale:.3g}"


@pytest.mark.parametrize("sh_degree", [0, 1])
def test_fast_path_matches_joint_renderer_values_and_gradients(sh_degree):
    field = random_deformed(sh_degree)
    occupancy = OccupancyGrid(BOX, 8, torch.rand(8, 8, 8, generator=torch.Generator().manual_seed(1)) > 0.3)
    background = torch.rand(300, 3, requires_grad=True)  # per ray, e.g. from an environment map
    (slow, slow_grads, slow_bg), (fast, fast_grads, fast_bg) = render_both(field, occupancy, background, 1e-2)
    for key in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(fast[key].detach(), slow[key].detach(), atol=3e-5, rtol=1e-5)
    assert fast["samples_per_ray"] == pytest.approx(slow["samples_per_ray"]) and slow["samples_per_ray"] > 5
    assert {"canonical.density", "canonical.color", "deformation.mlp.0.weight", "appearance.logits"} <= set(slow_grads)
    assert_grads_close(fast_grads, slow_grads)
    torch.testing.assert_close(fast_bg, slow_bg, atol=2e-5, rtol=1e-4)
    opacity = slow["opacity"].detach()
    assert opacity.max() > 0.99 and opacity.min() < 0.1  # early termination and clear rays are exercised


def test_fast_path_matches_without_early_stop_appearance_or_outside_the_region():
    """only_region: the object is its region alone (the region decides where samples are); a constant
    background; no appearance gain; every sample composited."""
    field = random_deformed(appearance=False, only_region=True, seed=2)
    background = torch.tensor([1.0, 0.5, 0.0])
    (slow, slow_grads, _), (fast, fast_grads, _) = render_both(field, None, background, 0.0)
    for key in ("rgb", "depth", "opacity"):
        torch.testing.assert_close(fast[key].detach(), slow[key].detach(), atol=3e-5, rtol=1e-5)
    assert fast["samples_per_ray"] == pytest.approx(slow["samples_per_ray"]) and slow["samples_per_ray"] > 5
    assert_grads_close(fast_grads, slow_grads)


def test_image_render_matches_joint_renderer():
    field = random_deformed(seed=4)
    occupancy = OccupancyGrid(BOX, 8, torch.rand(8, 8, 8, generator=torch.Generator().manual_seed(5)) > 0.3)
    c2w = np.eye(4)[None].copy()
    c2w[0, 2, 3] = 3.0  # OpenGL camera at z = 3 looking down -z
    cams = Cameras(c2w=c2w, fx=np.array([30.0]), fy=np.array([30.0]), cx=np.array([16.0]), cy=np.array([12.0]),
                   width=np.array([32]), height=np.array([24]))
    envmap = lambda d: 0.5 + 0.5 * d  # noqa: E731  (a background function of the ray direction)
    slow = render_image_joint([PlacedField(field, occupancy)], cams, 0, 0.3, 0.03, envmap, 1e-3)
    fast = render_image_deformed(field, cams, 0, 0.3, 0.03, occupancy, envmap, 1e-3, chunk=200)
    np.testing.assert_allclose(fast["rgb"], slow["rgb"], atol=3e-5)
    np.testing.assert_allclose(fast["opacity"], slow["opacity"], atol=3e-5)
    assert slow["opacity"].max() > 0.99
