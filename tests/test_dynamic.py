"""The dynamic product: Δ(x, t) only inside the region, L_time's gradient, the region from label maps,
training on a synth clip against a static fit, the dynamic asset (round trip, validation) and the
player animating it."""
import json
import struct

import numpy as np
import pytest
import torch

from vitrina.asset import asset_bytes, parse_asset
from vitrina.errors import VitrinaError
from vitrina.evaluate import psnr
from vitrina.fields.deformation import (DeformationField, DeformationFieldConfig, DeformedField, DynamicRegion,
                                        TimeAppearance, region_from_masks, temporal_loss)
from vitrina.fields.grid import GridField, GridFieldConfig
from vitrina.synth import SynthConfig, product_primitives, product_yaw, render_dynamic

BOX = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])


def random_dynamic(dtype=torch.float32, region_box=((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))) -> DeformedField:
    torch.manual_seed(0)
    canonical = GridField(GridFieldConfig(), BOX, resolution=12)
    deformation = DeformationField(DeformationFieldConfig(), torch.tensor(region_box))
    with torch.no_grad():
        canonical.density.normal_(3, 2)
        canonical.color.normal_()
        for p in deformation.parameters():
            p.normal_(0, 0.3)
    field = DeformedField(canonical, deformation, DynamicRegion(torch.tensor(region_box), 1), TimeAppearance(4))
    with torch.no_grad():
        field.appearance.logits.normal_()
    return field.to(dtype)


def test_deformation_is_small_and_evaluated_only_inside_the_region():
    from vitrina.train.dynamic import DynamicTrainConfig

    field = random_dynamic()
    assert field.deformation.parameter_count <= 100_000
    # the whole object at the default settings: the final canonical grid plus Δ, under the paper's 5 M
    config = DynamicTrainConfig()
    grid = config.resolution_schedule[-1][1] ** 3 * config.field.channels
    assert grid + field.deformation.parameter_count <= 5_000_000
    calls = []
    field.deformation.register_forward_hook(lambda m, inputs, out: calls.append(len(inputs[0])))
    points = torch.rand(1000, 3) * 2 - 1
    times = torch.rand(1000)
    inside = ((points.abs() < 0.5).all(-1))
    canon, _ = field.canonical_points(points, times)
    assert calls == [int(inside.sum())]
    assert torch.equal(canon[~inside], points[~inside])  # Δ = 0 outside: static parts untouched
    assert (canon[inside] - points[inside]).abs().max() > 1e-3
    density, rgb = field.query(points, times)
    assert torch.allclose(density[~inside], field.canonical.query_density(points[~inside]), atol=1e-6)


def test_time_loss_gradient_matches_finite_differences():
    field = random_dynamic(torch.float64)
    points = torch.rand(64, 3, dtype=torch.float64) - 0.5
    times = torch.rand(64, dtype=torch.float64) * 0.9
    params = [p for p in field.parameters() if p.requires_grad]
    loss = temporal_loss(field, points, times, 0.05, 0.02)
    grads = torch.autograd.grad(loss, params)
    gen = torch.Generator().manual_seed(1)
    directions = [torch.randn(p.shape, generator=gen, dtype=torch.float64) for p in params]
    analytic = sum((g * d).sum() for g, d in zip(grads, directions))
    eps = 1e-6
    with torch.no_grad():
        values = []
        for sign in (1, -1):
            for p, d in zip(params, directions):
                p.add_(sign * eps * d)
            values.append(temporal_loss(field, points, times, 0.05, 0.02))
            for p, d in zip(params, directions):
                p.sub_(sign * eps * d)
    numeric = (values[0] - values[1]) / (2 * eps)
    assert abs(float(analytic) - float(numeric)) < 1e-6 * max(1.0, abs(float(numeric)))
    assert loss.item() > 0


def test_region_from_label_maps_holds_the_moving_product():
    cfg = SynthConfig(product="watch", width=96, height=72)
    clip = render_dynamic(cfg, n_frames=24)
    box = np.array([[-0.9] * 3, [0.9] * 3])
    region = region_from_masks(clip, np.arange(24), box, [2], 32)
    # points on the product's surfaces at every frame's yaw: all inside the region
    rng = np.random.default_rng(0)
    samples = []
    for t in clip.times:
        for prim in product_primitives("watch", float(product_yaw(cfg, t))):
            # inside the solid: a box's half extents, or a cylinder's (radius, radius, half height)
            half = prim.size if prim.kind == "box" else np.array([prim.size[0], prim.size[0], prim.size[1]]) / [1.5, 1.5, 1]
            local = rng.uniform(-1, 1, (200, 3)) * half * 0.9
            samples.append(local @ prim.rotation.T + prim.center)
    points = torch.as_tensor(np.concatenate(samples), dtype=torch.float32)
    assert float(region.contains(points).float().mean()) > 0.99
    assert region.mask.fraction < 0.4  # and it is local: most of the box has no Δ


@pytest.fixture(scope="module")
def clip():
    """A tiny synth clip (the watch turning at 0.5 Hz, light pulsing at 1 Hz): train and held-out frames."""
    scene = render_dynamic(SynthConfig(product="watch", width=40, height=30), n_frames=16)
    test = np.array([3, 8, 13])
    return scene, np.setdiff1d(np.arange(16), test), test


# the mechanism at test size: a narrower Δ than the paper's (32 units, fewer octaves), few steps
TINY = dict(budget_minutes=10, max_steps=60, rays_per_step=512, resolution_schedule=((0.0, 32), (0.5, 40)))


@pytest.fixture(scope="module")
def trained(clip):
    from vitrina.train.dynamic import DynamicTrainConfig, DynamicTrainer

    scene, train, _ = clip
    config = DynamicTrainConfig(**TINY, occupancy_warmup=30, occupancy_every=30, occupancy_times=4,
                                deformation=DeformationFieldConfig(hidden=32, position_frequencies=4, time_frequencies=3))
    trainer = DynamicTrainer(scene, config, train, log=lambda r: None)
    trainer.fit()
    return trainer


def test_dynamic_fit_beats_a_static_fit_on_held_out_frames(clip, trained):
    from vitrina.train.trainer import TrainConfig, Trainer

    scene, train, test = clip
    static = Trainer(scene, TrainConfig(**TINY), train, log=lambda r: None)
    static.fit()
    dynamic_psnr = np.mean([psnr(trained.render_frame(int(i)), scene.load_image(int(i))) for i in test])
    static_psnr = np.mean([psnr(static.render_frame(int(i)), scene.load_image(int(i))) for i in test])
    assert dynamic_psnr > 19.0
    assert dynamic_psnr > static_psnr + 0.3


@pytest.fixture(scope="module")
def deformed():
    """A random object with a smooth, visible motion: dense canonical grid, a small random Δ."""
    field = random_dynamic()
    with torch.no_grad():
        for p in field.deformation.mlp.parameters():
            p.mul_(0.5)
    return field


@pytest.fixture(scope="module")
def dynamic_asset(deformed):
    from vitrina.bake import BakeConfig
    from vitrina.bake.dynamic import bake_dynamic

    config = BakeConfig(resolution=32, samples=2, levels=1, check_views=2, check_size=16, prune_k=None, prune_psnr=None,
                        adaptive_samples=2)
    asset, _ = bake_dynamic(deformed, config, None, (1.0, 1.0, 1.0), keyframes=8, deformation_dims=12, log=lambda m: None)
    return asset


def test_dynamic_asset_round_trips_bytes_equal_and_refuses_bad_deformations(dynamic_asset):
    data = asset_bytes(dynamic_asset)
    again = parse_asset(data)
    assert len(again.dynamic) == 1 and again.dynamic[0].deformation.keyframes == 8
    assert asset_bytes(again) == data
    json_len = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + json_len])

    def repacked(mutate):
        d = json.loads(json.dumps(doc))
        mutate(d["objects"][1])
        text = json.dumps(d, separators=(",", ":")).encode()
        text += b" " * ((-(28 + len(text))) % 16)
        binary = data[20 + json_len + 8:]
        total = 28 + len(text) + len(binary)
        return struct.pack("<4sII", b"VTRN", 1, total) + struct.pack("<I4s", len(text), b"JSON") + text + \
            struct.pack("<I4s", len(binary), b"BIN\x00") + binary

    cases = [(lambda o: o["deformation"].update(keyframes=9), "holds"),
             (lambda o: o["deformation"].update(dims=[12, 12, 1]), "outside"),
             (lambda o: o.update(time_range=[1.0, 0.5]), "increasing"),
             (lambda o: o.update(loop_hz=0), "outside"),
             (lambda o: o["deformation"].update(type="mlp"), "displacement_grids"),
             (lambda o: o["deformation"].pop("region"), "lacks")]
    for mutate, expected in cases:
        with pytest.raises(VitrinaError, match=expected):
            parse_asset(repacked(mutate))


def test_player_animates_the_dynamic_object_like_the_field(deformed, dynamic_asset):
    from vitrina.player import RenderConfig, orbit_cameras
    from vitrina.player.dynamic import AnimatedScene
    from vitrina.render.joint import PlacedField, render_image_joint

    animated = AnimatedScene(dynamic_asset)
    cams = orbit_cameras(np.asarray(dynamic_asset.box), 1, 32, 32)
    config = RenderConfig(step_ratio=0.5, early_stop=1e-3, lod=False)
    frames = {u: animated.render(cams, 0, config, clip=u)["rgb"] for u in (0.0, 0.6)}
    assert psnr(frames[0.0], frames[0.6]) < 32.0  # it moves (measured 29.6 dB between the two times)
    for u, image in frames.items():  # and it moves as the field does (measured 38-39 dB)
        field_render = render_image_joint([PlacedField(deformed)], cams, 0, u, 0.02, torch.ones(3), 1e-3)["rgb"]
        assert psnr(image, field_render) > 35.0


def test_train_dynamic_cli_refuses_a_capture_without_times(data_dir, tmp_path, capsys):
    from vitrina.cli import main

    code = main(["train", str(data_dir / "blender_lego_400"), "--dynamic", "-o", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert code == 1 and "no per-frame times" in err and "\n" not in err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("kept", [0.3, 0.95])
def test_displace_matches_forward_and_differentiates_only_rows_with_a_gradient(kept):
    """The renderer's Δ: forward's values, and its parameter gradients, whether the rows with a
    gradient are gathered (few) or not (most)."""
    field = random_dynamic()
    gen = torch.Generator().manual_seed(3)
    points, times = torch.rand(500, 3, generator=gen) - 0.5, torch.rand(500, generator=gen)
    weights = torch.randn(500, 3, generator=gen) * (torch.rand(500, 1, generator=gen) < kept)
    grads = []
    for fn in (field.deformation.forward, field.deformation.displace):
        field.zero_grad()
        delta = fn(points, times)
        (delta * weights).sum().backward()
        grads.append((delta.detach(), [p.grad.clone() for p in field.deformation.parameters()]))
    (d_ref, g_ref), (d_fast, g_fast) = grads
    torch.testing.assert_close(d_fast, d_ref, atol=1e-6, rtol=1e-6)
    for a, b in zip(g_fast, g_ref):
        torch.testing.assert_close(a, b, atol=1e-5 * float(b.abs().max()), rtol=1e-5)


def test_matte_isolates_the_product_and_its_alpha_loss_makes_it_opaque(clip):
    """--matte: the product alone on a color far from its own, and the label maps as its alpha."""
    from dataclasses import replace

    from vitrina.render.deformed import render_image_deformed
    from vitrina.train.clips import dynamic_labels, matte_color_for, matte_scene
    from vitrina.train.dynamic import DynamicTrainConfig, DynamicTrainer

    scene, train, test = clip
    labels = dynamic_labels(scene, None)
    color = matte_color_for(scene, labels, train)
    product = np.concatenate([scene.load_image(int(i))[np.isin(scene.load_mask(int(i)), labels)] for i in train])
    assert np.percentile(np.linalg.norm(product - color, axis=-1), 2) > 0.3  # no product pixel blends into it
    matted = matte_scene(scene, labels, color, "clip")
    i = int(train[0])
    inside = np.isin(scene.load_mask(i), labels)
    assert np.array_equal(matted.load_image(i)[inside], scene.load_image(i)[inside])
    assert np.all(matted.load_image(i)[~inside] == color) and matted.points is None
    assert np.array_equal(matted.background, color)

    translucency = {}  # mean 1 - opacity on the product's pixels of the held-out frames
    for weight in (0.0, 0.5):
        config = DynamicTrainConfig(**TINY, occupancy_warmup=30, occupancy_every=30, occupancy_times=4,
                                    deformation=DeformationFieldConfig(hidden=32, position_frequencies=4, time_frequencies=3),
                                    matte=True, matte_color=tuple(color), matte_alpha=weight, background="constant")
        trainer = DynamicTrainer(matted, config, train, log=lambda r: None)
        trainer.fit()
        translucency[weight] = np.mean([1 - render_image_deformed(
            trainer.dynamic_field, matted.cameras, int(k), float(matted.times[k]), trainer.sample_step, trainer.occupancy,
            trainer.background)["opacity"][np.isin(matted.load_mask(int(k)), labels)].mean() for k in test])
    assert translucency[0.5] < 0.9 * translucency[0.0], translucency  # measured 0.43 vs 0.52

    bare = replace(scene, masks=None, mask_classes={})
    with pytest.raises(VitrinaError, match="--matte needs label maps"):
        matte_scene(bare, labels, color, "clip")


@pytest.fixture(scope="module")
def opaque_dynamic():
    """An opaque orange ball (one color everywhere, so any other color in a picture is an artefact)
    moving by a small random Δ inside its region, and a small static cube outside the region (the
    static object needs a brick), baked like dynamic_asset: the region's static bricks are all added
    by the player for the object."""
    from vitrina.bake import BakeConfig
    from vitrina.bake.dynamic import bake_dynamic

    torch.manual_seed(0)
    canonical = GridField(GridFieldConfig(), BOX, resolution=24)
    region_box = torch.tensor([[-0.6] * 3, [0.6] * 3])
    deformation = DeformationField(DeformationFieldConfig(), region_box)
    t = torch.linspace(-1, 1, 24)
    p = torch.stack(torch.meshgrid(t, t, t, indexing="ij"), -1).view(-1, 3)
    solid = (p.norm(dim=-1) < 0.4) | ((p - torch.tensor([0.8, 0.8, -0.8])).abs().amax(-1) < 0.12)
    with torch.no_grad():
        canonical.density[:, 0] = torch.where(solid, 60.0, -30.0)
        canonical.color[:] = torch.logit(torch.tensor(ORANGE))
        for q in deformation.parameters():
            q.normal_(0, 0.3)
        for q in deformation.mlp.parameters():
            q.mul_(0.15)
    field = DeformedField(canonical, deformation, DynamicRegion(region_box, 1))
    config = BakeConfig(resolution=32, samples=2, levels=1, check_views=2, check_size=16, prune_k=None, prune_psnr=None,
                        adaptive_samples=2)
    asset, _ = bake_dynamic(field, config, None, (1.0, 1.0, 1.0), keyframes=8, deformation_dims=12, log=lambda m: None)
    return field, asset


ORANGE = (0.9, 0.55, 0.25)


def test_player_shows_no_dark_fringe_where_it_adds_bricks_for_the_dynamic_object(opaque_dynamic):
    """Issue 33: the empty voxels of the bricks the player adds for the object held black, which the
    trilinear reads mixed into the colour at the object's edges."""
    from vitrina.player import RenderConfig, orbit_cameras
    from vitrina.player.dynamic import AnimatedScene
    from vitrina.render.joint import PlacedField, render_image_joint

    field, asset = opaque_dynamic
    animated = AnimatedScene(asset)
    cams = orbit_cameras(np.asarray(asset.box), 2, 48, 48)
    config = RenderConfig(step_ratio=0.5, early_stop=1e-3, lod=False)

    def own_color(out):  # the color of what the ray met: the picture without the white background's share
        alpha = out["opacity"][..., None]
        return (out["rgb"] - (1 - alpha)) / np.maximum(alpha, 1e-6)

    for u in (0.0, 0.6):
        for i in range(2):
            out = animated.render(cams, i, config, clip=u)
            ref = render_image_joint([PlacedField(field)], cams, i, u, 0.02, torch.ones(3), 1e-3)
            # black in the added bricks falls below the bound; what is left above it is the silhouette,
            # which the 32^3 level draws a little wider than the field
            assert psnr(out["rgb"], ref["rgb"]) > 30.5, (u, i)
            edge = (ref["opacity"] > 0.05) & (ref["opacity"] < 0.95) & (out["opacity"] > 0.05)
            assert edge.sum() >= 10
            # at the edges the player shows the field's own color, not a darker one
            ratio = own_color(out)[edge].mean() / own_color(ref)[edge].mean()
            assert ratio > 0.99, (u, i, ratio)
            assert np.abs(own_color(out)[edge].mean(0) - ORANGE).max() < 0.01
