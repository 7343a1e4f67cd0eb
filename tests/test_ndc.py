"""Normalised device coordinates (vitrina.render.ndc) for forward-facing captures: the map of rays and
points, the depth it reports back in world units, and a field trained in it (fern)."""
import numpy as np
import pytest
import torch

from vitrina.errors import VitrinaError
from vitrina.evaluate.metrics import psnr
from vitrina.fields.grid import GridField, GridFieldConfig
from vitrina.render import render_rays
from vitrina.render.fused import render_rays_fused
from vitrina.render.ndc import NDC
from vitrina.render.views import camera_rays
from vitrina.train import TrainConfig, Trainer
from vitrina.checkpoint import load_field, save_field


@pytest.fixture(scope="module")
def fern(data_dir):
    from vitrina.datasets import load

    return load(data_dir / "llff_fern")


@pytest.fixture(scope="module")
def ndc(fern):
    return NDC.for_cameras(fern.cameras[fern.splits["train"]], near=2.0)


def _rays(fern, ndc, frame=3, every=997):
    origins, dirs, _ = camera_rays(fern.cameras, frame)
    return origins[::every], dirs[::every]


def test_world_points_along_a_ray_lie_on_its_ndc_ray_in_order(fern, ndc):
    origins, dirs = _rays(fern, ndc)
    o_ndc, d_ndc = ndc.rays(origins, dirs)
    assert torch.allclose(o_ndc[:, 2], torch.full_like(o_ndc[:, 2], -1.0), atol=1e-5)  # on the near plane
    assert torch.allclose(d_ndc.norm(dim=-1), torch.ones(len(d_ndc)), atol=1e-5)
    # world points from beyond the near plane to far away: on the NDC line, further along it in order
    start = ((ndc.near + ((origins - ndc.centre) @ ndc.rotation)[:, 2]) / -(dirs @ ndc.rotation)[:, 2])
    distances = []
    for s in (1.05, 1.5, 3.0, 10.0, 1e4):
        world = origins + (start * s)[:, None] * dirs
        p = ndc.points(world)
        t = ((p - o_ndc) * d_ndc).sum(-1)
        assert (p - (o_ndc + t[:, None] * d_ndc)).norm(dim=-1).max() < 1e-4
        distances.append(t)
        if s < 100:  # and world_distance maps the NDC distance back (near z = 1 float32 runs out)
            assert torch.allclose(ndc.world_distance(origins, dirs, t), start * s, rtol=1e-4)
    assert (torch.diff(torch.stack(distances), dim=0) > 0).all()
    assert (ndc.points(origins + (start * 1e4)[:, None] * dirs)[:, 2] > 0.999).all()  # infinity: z -> 1


def test_the_reference_view_spans_the_unit_square(fern, ndc):
    """A point seen at the corner of an image with the reference camera's intrinsics maps to x, y = +-1."""
    fx, w = float(fern.cameras.fx[0]), float(fern.cameras.width[0])
    fy, h = float(fern.cameras.fy[0]), float(fern.cameras.height[0])
    for depth in (3.0, 30.0):
        corner_ref = torch.tensor([[w / 2 / fx * depth, h / 2 / fy * depth, -depth]])
        world = ndc.centre + corner_ref @ ndc.rotation.T
        assert torch.allclose(ndc.points(world)[0, :2], torch.tensor([1.0, 1.0]), atol=1e-4)


def _ndc_field(ndc, seed=0):
    gen = torch.Generator().manual_seed(seed)
    field = GridField(GridFieldConfig(), torch.tensor([[-1.2, -1.2, -1.0], [1.2, 1.2, 1.0]]), resolution=24)
    with torch.no_grad():
        field.density.copy_(torch.rand(field.density.shape, generator=gen) * 8)
        field.color.copy_(torch.randn(field.color.shape, generator=gen))
    field.ndc = ndc
    return field


def test_fused_kernel_and_reference_render_an_ndc_field_alike(fern, ndc):
    origins, dirs = _rays(fern, ndc, every=211)
    field = _ndc_field(ndc)
    step = field.voxel_size * 0.5
    fast = render_rays_fused(field, origins, dirs, step, background=torch.ones(3))
    slow = render_rays(field, origins, dirs, step, background=torch.ones(3))
    assert torch.allclose(fast["rgb"], slow["rgb"], atol=1e-4)
    assert torch.allclose(fast["opacity"], slow["opacity"], atol=1e-4)
    # depth comes back in world units: opacity x distance along the world ray, beyond the near plane
    assert torch.allclose(fast["depth"], slow["depth"], rtol=1e-3, atol=1e-3)
    hit = fast["opacity"] > 0.5
    assert hit.sum() > 10 and (fast["depth"][hit] / fast["opacity"][hit] > ndc.near).all()


def test_checkpoint_keeps_the_ndc_and_world_space_readers_refuse_it(fern, ndc, tmp_path):
    origins, dirs = _rays(fern, ndc, every=211)
    field = _ndc_field(ndc)
    save_field(tmp_path / "field.pt", field)
    loaded, _, _ = load_field(tmp_path / "field.pt")
    assert loaded.ndc.state_dict() == ndc.state_dict()
    step = field.voxel_size * 0.5
    a, b = (render_rays_fused(f, origins, dirs, step)["rgb"] for f in (field, loaded))
    assert torch.equal(a, b)
    with pytest.raises(VitrinaError, match="cannot be baked.*--no-ndc"):
        load_field(tmp_path / "field.pt", world_space="be baked")


def test_fern_in_ndc_beats_world_space_at_equal_steps(fern):
    """fern at 252x189, 17 views, 600 steps (up to 128^3 in NDC, 96^3 in world space): held-out PSNR
    24.80 in NDC vs 23.27 in world space, whose voxels near the cameras span tens of pixels."""
    scene = fern.downscaled(2)
    scores = {}
    for ndc in (True, False):
        config = TrainConfig(budget_minutes=5, max_steps=600, rays_per_step=2048, log_every=10_000, ndc=ndc,
                             resolution_schedule=((0.0, 48), (0.3, 96)), ndc_resolution_schedule=((0.0, 48), (0.3, 128)))
        trainer = Trainer(scene, config, scene.splits["train"], log=lambda record: None)
        assert (trainer.field.ndc is not None) == ndc
        trainer.fit()
        scores[ndc] = np.mean([psnr(trainer.render_frame(int(i)), scene.load_image(int(i))) for i in scene.splits["test"]])
    assert scores[True] >= 24.3 and scores[True] >= scores[False] + 1.0, scores
