"""Baking: field sampling, the sparse candidate set, pruning, quantization bounds, LOD bands, presets."""
import math

import numpy as np
import pytest
import torch

from _fields import dense_density, glossy_field, textured_field
from vitrina.asset import asset_bytes, parse_asset
from vitrina.bake import BakeConfig, LodConfig, bake, preset, render_field
from vitrina.bake.bake import level_grid
from vitrina.bake.sampling import candidate_bricks, halton, probe_occupancy, sample_bricks
from vitrina.errors import VitrinaError
from vitrina.evaluate import psnr
from vitrina.fields.grid import GridField, GridFieldConfig, trilinear
from vitrina.player import PlayerScene, RenderConfig, orbit_cameras
from vitrina.player.kernel import _level_at
from vitrina.quantize import dequantize_density, dequantize_rgb, quantize_density, quantize_rgb
from vitrina.render import OccupancyGrid

FAST = dict(resolution=64, samples=4, check_views=4, check_size=48)


@pytest.fixture(scope="module")
def field():
    return textured_field(40)


@pytest.fixture(scope="module")
def baked(field):
    return bake(field, BakeConfig(**FAST), log=lambda *_: None)


@pytest.mark.parametrize("sh_degree", [0, 1])
def test_grid_kernel_matches_the_field_query_path(sh_degree):
    """The Numba sampler of a GridField gives what query_density / query_rgb(dirs=None) give."""
    f = textured_field(24, sh_degree)
    with torch.no_grad():
        f.color.add_(torch.randn_like(f.color) * 0.5)  # view-dependent terms must be ignored

    class Generic:  # the same field seen through the generic query interface only
        box = f.box
        query_density = staticmethod(f.query_density)
        query_rgb = staticmethod(f.query_rgb)

    vs, origin, _, _ = level_grid(f.box.numpy().astype(np.float64), 32, 0, 8)
    positions = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 1], [1, 2, 3]])
    fast = sample_bricks(f, origin, vs, 8, positions, 5, np.random.default_rng(3))
    slow = sample_bricks(Generic(), origin, vs, 8, positions, 5, np.random.default_rng(3))
    np.testing.assert_allclose(fast, slow, rtol=2e-4, atol=2e-5)
    assert fast[..., 3].max() > 30  # the test covers dense voxels too


def test_sparse_bake_misses_no_density(field):
    """Every level-0 voxel whose centre is more than barely non-empty lies in a sampled brick, with
    and without a given occupancy grid."""
    vs, origin, dims, bricks = level_grid(field.box.numpy().astype(np.float64), 64, 0, 8)
    dense = dense_density(field, origin, vs, dims)
    needed = np.argwhere(dense * vs > 1e-3) // 8
    probed = candidate_bricks(probe_occupancy(field, origin, vs, bricks, 8), origin, vs, bricks, 8)
    occ = OccupancyGrid(field.box, 16, torch.from_numpy(dense.reshape(16, 4, 16, 4, 16, 4).max((1, 3, 5)) > 1e-3))
    given = candidate_bricks(occ, origin, vs, bricks, 8)
    for mask in (probed, given):
        assert mask[tuple(needed.T)].all()
        assert mask.mean() < 0.5  # and it is sparse: most of the box is never evaluated


def test_pruning_follows_the_rule_and_reports_the_fraction(field, baked):
    raw = baked.raw[0].rgba[..., 3]
    plain = bake(field, BakeConfig(**FAST, prune_psnr=None), log=lambda *_: None)
    rule = plain.report["pruning"]
    assert rule["sigma_th"] == pytest.approx(raw.mean() + 1.5 * raw.std(), rel=1e-4)
    expected = float((raw < rule["sigma_th"]).mean())
    assert plain.report["levels"][0]["pruned_fraction"] == pytest.approx(expected, abs=1e-4)
    stored = plain.pruned[0].rgba[..., 3]
    assert stored.min() == 0 and stored[stored > 0].min() >= rule["sigma_th"]
    assert (stored > 0).any(1).all()  # no stored brick is empty
    # the cost control lowered the rule's threshold until pruning costs less than 35 dB
    control = baked.report["pruning"]
    assert control["sigma_rule"] == pytest.approx(rule["sigma_th"], rel=1e-6)
    assert control["sigma_th"] < control["sigma_rule"] and control["psnr_vs_unpruned"] >= 35
    assert 0.3 < baked.report["levels"][0]["pruned_fraction"] < expected
    assert baked.pruned[0].rgba.shape[0] < baked.raw[0].rgba.shape[0]


def test_error_control_resamples_bricks_below_target(field):
    result = bake(field, BakeConfig(**{**FAST, "samples": 1}, psnr_target=60.0, levels=1), log=lambda *_: None)
    control = result.report["error_control"]
    assert control["bricks_resampled"] > 10
    assert control["psnr_after"] > control["psnr_before"] + 0.1  # 16 samples beat 1 on this texture


@pytest.mark.parametrize("bits", [(5, 6, 5), (4, 5, 4)])
def test_rgb_quantization_error_is_half_a_step_per_channel(bits):
    rng = np.random.default_rng(0)
    rgb = rng.random((5000, 3)) * [0.5, 0.9, 0.3] + [0.2, 0.05, 0.6]
    packed, (lo, hi) = quantize_rgb(rgb, bits)
    assert packed.dtype == np.uint16 and packed.max() < 2 ** sum(bits)
    back = dequantize_rgb(packed, bits, lo, hi)
    step = (np.array(hi) - np.array(lo)) / ((1 << np.array(bits)) - 1)
    err = np.abs(back - rgb).max(0)
    assert np.all(err <= step / 2 + 1e-6) and np.all(err > step / 4)  # the bound is tight
    np.testing.assert_allclose(lo, rgb.min(0)) and np.testing.assert_allclose(hi, rgb.max(0))


def test_density_quantization_gamma_bound_and_zero_is_exact():
    rng = np.random.default_rng(1)
    sigma = np.concatenate([np.zeros(100), rng.random(5000) ** 3 * 80])
    q, (lo, hi) = quantize_density(sigma, 0.8)
    back = dequantize_density(q, 0.8, lo, hi)
    assert lo == 0 and np.all(back[sigma == 0] == 0)  # pruned voxels stay exactly empty
    gamma_err = np.abs(back.astype(np.float64) ** 0.8 - sigma ** 0.8)
    assert gamma_err.max() <= (hi ** 0.8 - lo ** 0.8) / 510 * (1 + 1e-4)
    assert np.all(np.diff(back[np.argsort(sigma)]) >= 0)  # monotone
    # gamma 0.8 spends finer steps on low densities than a linear code would
    low = (sigma > 0) & (sigma < 5)
    linear = np.round(sigma / hi * 255) / 255 * hi
    assert np.abs(back - sigma)[low].mean() < np.abs(linear - sigma)[low].mean()


def test_lod_bands_reproduce_the_papers_distances():
    """Eq. 6 with alpha = 110 deg, R = 1440: a level-0 voxel that is 2.2 px at 2 m switches at 2 m and,
    at 0.88 px, at 5 m; the blend bands are 1.8-2.2 and 4.8-5.2 (eq. 10)."""
    k = math.tan(math.radians(55)) * 2 * 1440
    bands = LodConfig().bands(2.2 * 2 / k, 3)
    np.testing.assert_allclose(bands, [(1.8, 2.2), (4.8, 5.2)], rtol=1e-9)
    assert LodConfig(distances=(1.0, 3.0)).bands(0.01, 3) == [(0.9, 1.1), (2.88, 3.12)]
    with pytest.raises(VitrinaError):
        LodConfig(distances=(3.0, 1.0)).bands(0.01, 3)


def test_lod_weights_are_continuous_across_the_bands():
    bands = np.array([(1.8, 2.2), (4.8, 5.2)])
    ts = np.linspace(0.5, 7.0, 13001)
    weights = np.zeros((len(ts), 3))
    for row, t in enumerate(ts):
        k, w = _level_at(t, bands, True)
        weights[row, k] += w
        if k < 2:
            weights[row, k + 1] += 1 - w
    assert np.allclose(weights.sum(1), 1)
    jump = np.abs(np.diff(weights, axis=0)).max()
    assert jump <= (ts[1] - ts[0]) / 0.4 * 1.001  # slope of eq. 10's ramps, no step anywhere
    at = lambda t: weights[np.argmin(np.abs(ts - t))]  # noqa: E731
    assert np.allclose(at(1.0), [1, 0, 0]) and np.allclose(at(2.0), [0.5, 0.5, 0])
    assert np.allclose(at(3.5), [0, 1, 0]) and np.allclose(at(6.0), [0, 0, 1])


def test_presets_and_levels(baked):
    assert (preset("pc").resolution, preset("pc").samples) == (512, 16)
    assert (preset("pico4").resolution, preset("pico4").samples, preset("pico4").rgb_bits) == (384, 8, (5, 6, 5))
    q = preset("quest2")
    assert (q.resolution, q.samples, q.rgb_bits) == (256, 4, (4, 5, 4))
    assert preset("pico4", samples=16, resolution=None).samples == 16
    with pytest.raises(VitrinaError, match="unknown preset"):
        preset("vive")
    levels = baked.asset.static.levels
    assert [lv.dims for lv in levels] == [(64,) * 3, (32,) * 3, (16,) * 3]
    assert [lv.voxel_size for lv in levels] == pytest.approx([2 / 64, 4 / 64, 8 / 64])
    assert levels[0].nbytes < 0.5 * 64 ** 3 * 3  # sparse: far below a dense 5-6-5 + 8-bit grid


def test_a_non_cubic_box_bakes_to_cubic_voxels_and_loads():
    """The trainer shrinks its box to the occupied cells: levels keep cubic voxels, fewer per short axis."""
    ball = textured_field(40)
    box = torch.tensor([[-0.8, -0.6, -0.5], [0.9, 0.6, 0.7]])
    field = GridField(GridFieldConfig(resolution=40), box)
    t = [torch.linspace(float(box[0, a]), float(box[1, a]), 40) for a in range(3)]
    pts = torch.stack(torch.meshgrid(*t, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():  # resample the ball field's raw grids onto the new box
        p01 = ball.normalize(pts)
        field.density.copy_(trilinear(ball.density, 40, p01))
        field.color.copy_(trilinear(ball.color, 40, p01))
    result = bake(field, BakeConfig(**FAST), log=lambda *_: None)
    level = result.asset.static.levels[0]
    assert level.dims == (64, 46, 46) and level.voxel_size == pytest.approx(1.7 / 64)
    scene = PlayerScene.from_asset(parse_asset(asset_bytes(result.asset)))
    cams = orbit_cameras(box.numpy(), 2, 40, 40)
    for i in range(2):
        ref = render_field(field, cams, i, level.voxel_size, None, (1, 1, 1), 1e-3)
        assert psnr(scene.render(cams, i, RenderConfig(lod=False))["rgb"], ref) >= 30


def test_baking_a_view_dependent_field_keeps_it_and_says_so(tmp_path):
    from vitrina.asset import read_asset
    from vitrina.bake import bake_run
    from vitrina.checkpoint import save_field

    for degree, kept in ((0, True), (1, True), (1, False)):
        messages = []
        save_field(tmp_path / "field.pt", textured_field(24, degree))
        config = BakeConfig(**FAST, levels=2, view_dependent=kept)
        bake_run(tmp_path / "field.pt", tmp_path / "a.vitrina", config, log=messages.append)
        levels = read_asset(tmp_path / "a.vitrina").static.levels
        assert [lv.view is not None for lv in levels] == [degree == 1 and kept] * 2
        said = [m for m in messages if "view-dependent" in m]
        assert len(said) == degree and all(("baked, 9 more bytes" in m) == kept for m in said)


def test_view_vectors_reproduce_the_fields_color_along_any_direction():
    """One sample per voxel: sigmoid(logit(diffuse) + a . d) from the bake equals the field's
    query_rgb(points, d) at the sampled point (the view vectors are the SH basis, rewritten)."""
    f = glossy_field(24)
    vs, origin, _, _ = level_grid(f.box.numpy().astype(np.float64), 32, 0, 8)
    positions = np.array([[1, 1, 1], [2, 2, 1], [1, 2, 3]])
    values = sample_bricks(f, origin, vs, 8, positions, 1, np.random.default_rng(3), view=True)
    # the one sample point of each voxel: the Halton point shifted by the same rng draw
    local = np.stack(np.meshgrid(*[np.arange(8)] * 3, indexing="ij"), -1).reshape(-1, 3)
    shift = np.random.default_rng(3).random((len(positions), 512, 3))
    points = origin + (positions[:, None] * 8 + local[None] + np.mod(halton(1)[0] + shift, 1.0)) * vs
    dirs = np.random.default_rng(4).normal(size=points.shape)
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    with torch.no_grad():
        truth = f.query_rgb(torch.from_numpy(points.reshape(-1, 3)).float(),
                            torch.from_numpy(dirs.reshape(-1, 3)).float()).numpy().reshape(points.shape)
    diffuse, a = values[..., :3], values[..., 4:].reshape(*values.shape[:2], 3, 3)
    logit = np.log(diffuse / (1 - diffuse)) + (a * dirs[:, :, None]).sum(-1)
    np.testing.assert_allclose(1 / (1 + np.exp(-logit)), truth, atol=2e-4)
    assert np.abs(truth - diffuse).max() > 0.2  # the directions matter


def test_a_view_dependent_bake_renders_the_fields_highlights():
    """Player vs the field's own render, both view-dependent (check views, level 0): the baked view
    vectors are worth many dB over the diffuse part alone."""
    f = glossy_field(40)
    scores = {}
    for kept in (True, False):
        result = bake(f, BakeConfig(**FAST, levels=1, view_dependent=kept), log=lambda *_: None)
        scene = PlayerScene.from_asset(parse_asset(asset_bytes(result.asset)))
        cams = orbit_cameras(f.box.numpy(), 3, 48, 48)
        step = result.raw[0].voxel_size
        scores[kept] = min(psnr(scene.render(cams, i, RenderConfig(lod=False, early_stop=1e-3))["rgb"],
                                render_field(f, cams, i, step, None, (1, 1, 1), 1e-3)) for i in range(3))
    assert scores[True] >= 30.0 and scores[False] <= scores[True] - 8.0, scores


def test_an_environment_map_is_baked_as_the_color_the_cameras_saw(data_dir, tmp_path):
    """The asset cannot carry a run's environment map: it stands in its mean over the training rays,
    which is what the cameras saw (a sphere average would weigh unseen, untrained directions)."""
    from vitrina.bake import asset_background
    from vitrina.datasets import load
    from vitrina.fields.background import EnvironmentMap
    from vitrina.train import TrainConfig, Trainer
    from vitrina.checkpoint import load_field
    from vitrina.runs import CheckpointMeta
    from vitrina.train.run import save_run_checkpoint

    env = EnvironmentMap(8)
    with torch.no_grad():
        env.logits[:, :, :4] = -3.0  # the upper half (up = +z) dark, the lower half bright
        env.logits[:, :, 4:] = 3.0
    down = torch.nn.functional.normalize(torch.randn(5000, 3) * torch.tensor([1.0, 1.0, 0.1]) - torch.tensor([0, 0, 1.0]), dim=-1)
    assert env.mean_seen(down).min() > 0.9 and env.mean_seen(-down).max() < 0.1

    trainer = Trainer(load(data_dir / "dnerf_lego_tiny"), TrainConfig(max_steps=2, background="envmap",
                                                                     envmap_height=8, init_from_points=False), log=lambda *_: None)
    with torch.no_grad():
        trainer.envmap.logits.copy_(env.logits)
    save_run_checkpoint(tmp_path, trainer)
    _, _, extra = load_field(tmp_path)
    expected = env.mean_seen(trainer.rays.dirs)
    torch.testing.assert_close(extra["background_seen"], expected)
    messages = []
    meta = CheckpointMeta.from_extra(extra)
    assert asset_background(meta, messages.append) == pytest.approx(tuple(expected.tolist()))
    assert "mean over the training views' rays" in messages[0]
    assert asset_background(CheckpointMeta(background=torch.ones(3)), messages.append) == (1.0, 1.0, 1.0)


def test_a_runs_bake_checks_from_its_training_cameras(data_dir, tmp_path):
    """bake_run looks from the capture's own cameras (check_views of them, resized to check_size with
    their field of view), and from an orbit when the run's dataset is gone (said in the log)."""
    import json

    from vitrina.bake import bake_run
    from vitrina.bake.bake import check_cameras
    from vitrina.datasets import load
    from vitrina.train import TrainConfig
    from vitrina.train.run import train_run

    run = tmp_path / "run"
    train_run(data_dir / "dnerf_lego_tiny", run, TrainConfig(max_steps=20, rays_per_step=512), train_views="0:50:5",
              max_renders=0, log=lambda *_: None)
    cams = load(data_dir / "dnerf_lego_tiny").cameras[list(range(0, 50, 5))]
    check = check_cameras(cams, 4, 48)
    assert len(check) == 4 and set(check.width) == {48} and np.allclose(check.fx / check.width, cams.fx[0] / cams.width[0])
    assert np.allclose(check.c2w, cams.c2w[[0, 3, 6, 9]])
    messages = []
    bake_run(run, tmp_path / "a.vitrina", BakeConfig(**FAST, levels=1), log=messages.append)
    assert "bake checks: from the run's 10 training cameras" in "\n".join(messages)
    config = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps(config | {"data": str(tmp_path / "gone")}))
    messages = []
    bake_run(run, tmp_path / "b.vitrina", BakeConfig(**FAST, levels=1), log=messages.append)
    assert "the bake checks orbit views" in "\n".join(messages)
