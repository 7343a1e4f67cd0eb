"""The turntable (vitrina/fields/motion.py): the rigid turn against explicit rotations, its gradients,
the estimate from a synthetic clip's label maps against the generator's truth, and the turn inside Δ."""
import numpy as np
import pytest
import torch

from vitrina.fields.deformation import DeformationField, DeformationFieldConfig
from vitrina.fields.motion import Turntable, estimate_turntable, rotation_matrices, turned_back
from vitrina.synth import SynthConfig, product_yaw, render_dynamic
from vitrina.synth.geometry import rotation_z


def test_turntable_maps_world_points_back_to_the_object_at_time_zero():
    pivot = np.array([0.2, -0.1, 0.3])
    turn = Turntable((0.0, 0.0, 2.0), pivot, turns=0.75)  # the axis's length does not matter
    rng = np.random.default_rng(0)
    canonical = rng.normal(size=(50, 3))
    for t in (0.0, 0.3, 1.0):
        angle = 2 * np.pi * 0.75 * t
        world = (canonical - pivot) @ rotation_z(angle).T + pivot  # the object turned counter-clockwise
        back = turn.canonical(torch.as_tensor(world, dtype=torch.float32), torch.full((50,), t))
        np.testing.assert_allclose(back.detach().numpy(), canonical, atol=2e-5)
        np.testing.assert_allclose(turn.object_to_world(t)[:3, :3] @ canonical[0] + turn.object_to_world(t)[:3, 3],
                                   world[0], atol=1e-5)
    # Rodrigues about any axis is a rotation
    rot = rotation_matrices(torch.tensor([1.0, 2.0, -0.5], dtype=torch.float64), torch.tensor([0.4, 2.0], dtype=torch.float64))
    np.testing.assert_allclose((rot @ rot.transpose(1, 2)).numpy(), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-12)


def test_turntable_gradients_match_finite_differences():
    points = torch.randn(20, 3, dtype=torch.float64)
    times = torch.rand(20, dtype=torch.float64)
    inputs = (torch.tensor([0.1, -0.2, 1.0], dtype=torch.float64, requires_grad=True),
              torch.tensor([0.1, 0.0, -0.2], dtype=torch.float64, requires_grad=True),
              torch.tensor(0.4, dtype=torch.float64, requires_grad=True))
    assert torch.autograd.gradcheck(lambda a, p, s: turned_back(points, times, a, p, s), inputs)


def test_deformation_with_a_turn_round_trips_through_its_state():
    turn = Turntable((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), turns=0.5)
    field = DeformationField(DeformationFieldConfig(hidden=16), torch.tensor([[-1.0] * 3, [1.0] * 3]), turn)
    points, times = torch.randn(30, 3), torch.rand(30)
    # the residual starts at zero: Δ is the turn alone
    torch.testing.assert_close(field(points, times), turn.canonical(points, times) - points)
    again = DeformationField.from_state(DeformationFieldConfig(hidden=16), field.state_dict())
    assert isinstance(again.rigid, Turntable)
    torch.testing.assert_close(again(points, times), field(points, times))
    torch.testing.assert_close(field.displace(points, times), field(points, times))


@pytest.mark.parametrize("rotation_hz", [0.5, -0.75])
def test_turntable_estimated_from_the_label_maps(rotation_hz):
    """The demo's clip (a handheld sweep against the turn, one camera per time) at a small size: the
    speed within 2 % of the generator's, the axis through the product's centre."""
    cfg = SynthConfig(product="watch", width=160, height=120, rotation_hz=rotation_hz)
    clip = render_dynamic(cfg, n_frames=30)
    truth = float(product_yaw(cfg, 1.0)) / (2 * np.pi)  # turns over the clip
    turn, (radius, z0, z1) = estimate_turntable(clip, np.arange(30), [2], log=lambda msg: None)
    assert abs(float(turn.turns) - truth) <= 0.02 * abs(truth)
    assert float(turn.pivot[:2].norm()) < 0.03  # the watch turns about the world's z axis
    assert 0.29 < radius < 0.45 and z0 < -0.35 and z1 > 0.3  # the case (0.29) and the strap on the plinth


@pytest.fixture(scope="module")
def turntable_run(tmp_path_factory):
    """A tiny turntable clip (the studio set, steady light), trained with --motion turntable for a few
    hundred steps; every 4th frame held out."""
    from vitrina.datasets import write_scene
    from vitrina.train.config import DynamicTrainConfig
    from vitrina.train.run import train_run

    root = tmp_path_factory.mktemp("turntable")
    cfg = SynthConfig(product="watch", set="studio", width=96, height=72, pulse_amount=0.0)
    write_scene(render_dynamic(cfg, n_frames=24), root / "clip")
    config = DynamicTrainConfig(motion="turntable", max_steps=300, budget_minutes=5, rays_per_step=1024,
                                resolution_schedule=((0.0, 32), (0.4, 64)))
    summary = train_run(root / "clip", root / "run", config, holdout_views="::4", log=lambda r: None)
    return root, cfg, summary


def _held_out_inside(root, run_name) -> float:
    """Mean PSNR at the run's held-out frames inside the product's label maps less their edge pixels
    (which the matted render mixes with the matte and the picture with the set)."""
    import json

    import cv2

    from vitrina import runs
    from vitrina.datasets import load

    clip, saved = load(root / "clip"), json.loads((root / run_name / "config.json").read_text())
    render = runs.open(root / run_name).renderer()
    inside = []
    for i in saved["holdout_frames"]:
        mask = cv2.erode((clip.load_mask(i) == 2).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        error = ((render(clip.cameras, i, float(clip.times[i])) - clip.load_image(i)) ** 2)[mask].mean()
        inside.append(-10 * np.log10(error))
    return float(np.mean(inside))


def test_turntable_run_is_a_dynamic_run_that_turns(turntable_run):
    import json

    from vitrina import runs

    root, cfg, summary = turntable_run
    saved = json.loads((root / "run" / "config.json").read_text())
    turn = saved["resolved"]["turntable"]["value"]
    truth = float(product_yaw(cfg, 1.0)) / (2 * np.pi)
    # 96x72 label maps: coarser than the estimate's own test (2 % at 160x120)
    assert abs(turn["turns"] - truth) <= 0.05 * truth and abs(turn["axis"][2]) > np.cos(np.radians(2.0))
    run = runs.open(root / "run")
    assert isinstance(run, runs.DynamicRun)
    placed, _ = run.placed()
    assert isinstance(placed.field.deformation.rigid, Turntable)
    assert _held_out_inside(root, "run") > 20.0  # measured 21.0


def test_turntable_beats_the_deformation_field_on_a_turn(turntable_run):
    """The same clip, steps and matte with Δ alone (--motion free): the turn generalises to held-out times."""
    from vitrina.train.config import DynamicTrainConfig
    from vitrina.train.run import train_run

    root, _, summary = turntable_run
    config = DynamicTrainConfig(max_steps=300, budget_minutes=5, rays_per_step=1024, matte=True,
                                resolution_schedule=((0.0, 32), (0.4, 64)))
    train_run(root / "clip", root / "free", config, holdout_views="::4", log=lambda r: None)
    assert _held_out_inside(root, "run") > _held_out_inside(root, "free") + 4.0  # measured 21.0 against 15.1
    assert summary["steps"] == 300


def test_a_turn_is_baked_everywhere_in_its_displacement_grids():
    """Zero beyond the region would blend into the turn across the region's edge (streaks along the
    swept cylinder's wall): a rigid turn's grids hold the turn at every vertex, exactly (it is affine)."""
    from vitrina.bake.dynamic import displacement_grids, keyframes_for
    from vitrina.fields.deformation import DeformedField, DynamicRegion
    from vitrina.fields.grid import GridField, GridFieldConfig

    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    turn = Turntable((0.0, 0.0, 1.0), (0.1, 0.0, 0.0), turns=1.0)
    occupied = torch.zeros(4, 4, 4, dtype=torch.bool)
    occupied[1:3, 1:3, :] = True  # a column in the middle: most vertices lie outside it
    field = DeformedField(GridField(GridFieldConfig(), box, resolution=8),
                          DeformationField(DeformationFieldConfig(hidden=8), box, turn), DynamicRegion(box, 4, occupied))
    assert keyframes_for(field) == 37  # one every 10 degrees of the turn
    grids, _, _ = displacement_grids(field, 5, 6)
    ticks = torch.linspace(0, 1, 6)
    vertices = box[0] + torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).view(-1, 3) * 2
    for k, t in enumerate(np.linspace(0, 1, 5)):
        expected = turn(vertices, torch.full((len(vertices),), float(t))).detach().numpy().reshape(6, 6, 6, 3)
        np.testing.assert_allclose(grids[k], expected, atol=1e-5)
