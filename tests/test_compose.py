"""Composition: marker alignment (Umeyama in RANSAC, triangulated clicks, re-projection error), the
joint rendering rule, and a synth room + separately captured turning watch composed against the
ground-truth clip."""
import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from vitrina.cli import main
from vitrina.compose import compose_runs, eval_composition, fit_similarity, reprojection_error, triangulate
from vitrina.compose.synth import make_synth_composition
from vitrina.errors import VitrinaError
from vitrina.fields.grid import GridField, GridFieldConfig
from vitrina.render.joint import PlacedField, mix, render_rays_joint
from vitrina.synth import SynthConfig, capture_cameras


def test_ransac_recovers_a_similarity_despite_outliers():
    rng = np.random.default_rng(3)
    source = rng.uniform(-1, 1, (12, 3))
    rotation = Rotation.from_euler("zyx", [40, -15, 70], degrees=True).as_matrix()
    target = 1.7 * source @ rotation.T + np.array([0.5, -2.0, 1.0])
    target[[2, 7, 9]] += rng.normal(0, 0.5, (3, 3))  # three mis-clicked pairs
    sim, inliers = fit_similarity(source, target)
    assert inliers.tolist() == [i not in (2, 7, 9) for i in range(12)]
    assert abs(sim.scale - 1.7) < 1e-3
    assert np.abs(sim.rotation - rotation).max() < 1e-3
    assert np.abs(sim.translation - [0.5, -2.0, 1.0]).max() < 1e-3
    with pytest.raises(VitrinaError, match="at least 4"):
        fit_similarity(source[:3], target[:3])


def test_clicks_triangulate_and_reproject_to_zero_pixels():
    cams, _ = capture_cameras(SynthConfig(width=320, height=240, jitter=0.0))
    points = np.random.default_rng(1).uniform(-0.3, 0.3, (5, 3))
    uv = [cams.project(points, i)[0] for i in (0, 5)]
    assert np.abs(triangulate(cams, (0, 5), uv[0], uv[1]) - points).max() < 1e-6
    error = reprojection_error(cams, points + [0.001, 0, 0], points)  # 1 mm off, seen from 2.2 m
    assert 0.05 < error["mean_px"] < 0.3 and error["measurements"] == 5 * len(cams)


def test_joint_rendering_adds_densities_and_weights_colors():
    """Where one field is empty the other renders exactly as alone; two media mix by density."""
    a, b = torch.tensor([0.0, 2.0, 3.0]), torch.tensor([1.0, 0.0, 1.0])
    ca, cb = torch.tensor([[1.0, 0, 0]] * 3), torch.tensor([[0, 0, 1.0]] * 3)
    density, rgb = mix([a, b], [ca, cb])
    assert torch.equal(density, a + b)
    assert torch.allclose(rgb, torch.tensor([[0, 0, 1.0], [1.0, 0, 0], [0.75, 0, 0.25]]))
    _, blended = mix([a, b], [ca, cb], blend=0.95)
    assert torch.allclose(blended[2], torch.tensor([0.05, 0, 0.95]))
    torch.manual_seed(0)
    field = GridField(GridFieldConfig(), torch.tensor([[-1.0] * 3, [1.0] * 3]), resolution=16)
    with torch.no_grad():
        field.density.normal_(2, 2)
        field.color.normal_()
    empty = GridField(GridFieldConfig(), torch.tensor([[0.5] * 3, [2.0] * 3]), resolution=8)
    empty.density.data.fill_(-30.0)  # softplus(-34): no density at all
    origins = torch.tensor([[0.0, 0.0, -3.0]]).repeat(64, 1) + torch.randn(64, 3) * 0.1
    dirs = torch.nn.functional.normalize(torch.tensor([[0.0, 0.0, 1.0]]) + torch.randn(64, 3) * 0.2, dim=-1)
    times = torch.zeros(64)
    alone = render_rays_joint([PlacedField(field)], origins, dirs, times, 0.02, torch.ones(3), early_stop=0)
    joint = render_rays_joint([PlacedField(field), PlacedField(empty)], origins, dirs, times, 0.02, torch.ones(3),
                              early_stop=0)
    assert (alone["rgb"] - joint["rgb"]).abs().max() < 1e-5


@pytest.fixture(scope="module")
def composition(tmp_path_factory):
    """Tiny synth room and watch runs (a few seconds each; the watch matted), composed from 4 markers + 2
    outliers. The room keeps the scene box: at 48x36 and 150 steps a box around the room is too coarse
    (composite 18.5 vs 20.0 dB; the bench's 200x150 room gains 8.5 dB from it)."""
    from vitrina.train.dynamic import DynamicTrainConfig
    from vitrina.train.run import train_run
    from vitrina.train.trainer import TrainConfig

    from vitrina.fields.deformation import DeformationFieldConfig

    tmp = tmp_path_factory.mktemp("compose")
    inputs = make_synth_composition(tmp / "data", SynthConfig(product="watch", width=48, height=36, n_views=12),
                                    n_frames=16)
    schedule = ((0.0, 32), (0.5, 48))
    train_run(inputs.static, tmp / "room", TrainConfig(budget_minutes=10, max_steps=150, resolution_schedule=schedule),
              max_renders=0, log=lambda r: None)
    tiny = DeformationFieldConfig(hidden=32, position_frequencies=4, time_frequencies=3)  # the mechanism, small
    train_run(inputs.dynamic, tmp / "watch", DynamicTrainConfig(
        budget_minutes=10, max_steps=60, resolution_schedule=schedule, rays_per_step=512, deformation=tiny,
        occupancy_warmup=30, occupancy_every=30, occupancy_times=4, matte=True), holdout_views="::5", max_renders=0,
        log=lambda r: None)
    return tmp, inputs


def test_composition_aligns_markers_and_matches_the_ground_truth_clip(composition):
    tmp, inputs = composition
    report = compose_runs(tmp / "room", tmp / "watch", inputs.markers, tmp / "composition")
    assert report["inliers"] == [True] * 4 + [False] * 2
    assert report["alignment"]["reprojection"]["max_px"] < 1.0
    assert abs(report["similarity"]["scale"] * inputs.similarity.scale - 1) < 1e-6
    result = eval_composition(tmp / "composition", inputs.truth, "train", 5, tmp / "eval")
    assert result["psnr"] > 20.0
    assert len(list((tmp / "eval").glob("*.png"))) == 4  # frames 0, 5, 10, 15 of the clip


def test_compose_cli_refuses_bad_markers_in_one_line(composition, tmp_path, capsys):
    tmp, _ = composition
    (tmp_path / "three.json").write_text(json.dumps({"static": [[0, 0, 0]] * 3, "dynamic": [[0, 0, 0]] * 3}))
    code = main(["compose", str(tmp / "room"), str(tmp / "watch"), "--markers", str(tmp_path / "three.json"),
                 "-o", str(tmp_path / "c")])
    err = capsys.readouterr().err.strip()
    assert code == 1 and "at least 4" in err and "\n" not in err
    code = main(["compose", str(tmp / "watch"), str(tmp / "room"), "--markers", str(tmp_path / "three.json"),
                 "-o", str(tmp_path / "c")])
    assert code == 1 and "not a static run" in capsys.readouterr().err


def test_baked_composition_places_the_product_by_the_similarity(composition, tmp_path):
    """vitrina bake COMPOSITION: the static run + the product as a dynamic object whose transform is the
    similarity; the player's render matches the joint field render at a camera and time of the clip."""
    from vitrina.asset import read_asset
    from vitrina.bake import BakeConfig
    from vitrina.bake.dynamic import bake_composition
    from vitrina.compose.composition import load_composition
    from vitrina.datasets import load
    from vitrina.render.joint import render_image_joint
    from vitrina.evaluate import psnr
    from vitrina.player import RenderConfig
    from vitrina.player.dynamic import AnimatedScene

    tmp, inputs = composition
    compose_runs(tmp / "room", tmp / "watch", inputs.markers, tmp / "composition_bake")
    config = BakeConfig(resolution=64, samples=2, levels=1, check_views=2, check_size=16, prune_k=None, prune_psnr=None,
                        adaptive_samples=2)
    report = bake_composition(tmp / "composition_bake", tmp_path / "scene.vitrina", config, keyframes=8, log=lambda m: None)
    asset = read_asset(tmp_path / "scene.vitrina")
    assert report["dynamic"]["keyframes"] == 8 and len(asset.dynamic) == 1
    m = np.reshape(asset.dynamic[0].transform, (4, 4))
    assert abs(np.cbrt(np.linalg.det(m[:3, :3])) * inputs.similarity.scale - 1) < 1e-6  # the inverse of the capture's
    truth = load(inputs.truth)
    frame = 5
    # the asset has the room run's constant background, not its environment map: so does the field render
    objects, _, step, early_stop, _ = load_composition(tmp / "composition_bake")
    field_render = render_image_joint(objects, truth.cameras, frame, float(truth.times[frame]), step,
                                      torch.tensor(asset.background, dtype=torch.float32), early_stop)["rgb"]
    played = AnimatedScene(asset).render(truth.cameras, frame, RenderConfig(step_ratio=0.5, early_stop=1e-3, lod=False),
                                         clip=float(truth.times[frame]))["rgb"]
    assert psnr(played, field_render) > 30.0  # measured 43.0 dB; 16.4 with the transform left at identity
