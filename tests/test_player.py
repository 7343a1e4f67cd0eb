"""The CPU player against the PyTorch reference renderer, skipping that changes no pixel, early
termination, LOD blending, and the bake / render verbs end to end."""
import json

import numpy as np
import pytest
import torch
from PIL import Image

from _fields import textured_field
from vitrina.asset import parse_asset, asset_bytes
from vitrina.bake import BakeConfig, LodConfig, bake
from vitrina.cameras import look_at
from vitrina.cli import main
from vitrina.errors import VitrinaError
from vitrina.evaluate import psnr
from vitrina.player import PlayerScene, RenderConfig, cameras_from_json, dequantize_level, orbit_cameras
from vitrina.render import render_rays
from vitrina.checkpoint import save_field

BG = (1.0, 1.0, 1.0)
EXACT = RenderConfig(early_stop=1e-3, lod=False)  # the reference renderer's termination, one level


@pytest.fixture(scope="module")
def field():
    return textured_field(40)


@pytest.fixture(scope="module")
def baked(field):
    # LOD switch distances inside the object (cameras at ~3): bands and level changes are exercised
    config = BakeConfig(resolution=64, samples=8, check_views=4, check_size=48, lod=LodConfig(distances=(2.5, 2.9)))
    return bake(field, config, log=lambda *_: None)


@pytest.fixture(scope="module")
def cams():
    return orbit_cameras(np.array([[-1.0] * 3, [1.0] * 3]), 3, 56, 64, fov_deg=50, distance=3.0)


def reference(field, cams, i, step):
    o, d = cams.image_rays(i)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    o, d = (torch.from_numpy(a.reshape(-1, 3).astype(np.float32)) for a in (o, d))
    with torch.no_grad():
        out = render_rays(field, o, d, step, background=torch.tensor(BG), early_stop=1e-3)
    return out["rgb"].numpy().reshape(int(cams.height[i]), int(cams.width[i]), 3)


def test_player_on_unquantized_level0_matches_the_pytorch_reference(field, baked, cams):
    """Bake error eps_b: same rays, step and termination, so only the baking differs (target 35 dB)."""
    scene = PlayerScene(baked.raw[:1], [], field.box.numpy(), BG)
    values = [psnr(scene.render(cams, i, EXACT)["rgb"], reference(field, cams, i, baked.raw[0].voxel_size))
              for i in range(len(cams))]
    assert min(values) >= 35.0, values


def test_quantization_and_the_whole_chain_through_bytes(field, baked, cams):
    box = field.box.numpy()
    unquantized = PlayerScene(baked.pruned, baked.asset.static.lod_bands, box, BG)
    loaded = PlayerScene.from_asset(parse_asset(asset_bytes(baked.asset)))
    for i in range(len(cams)):
        quant = loaded.render(cams, i, RenderConfig())["rgb"]
        assert psnr(quant, unquantized.render(cams, i, RenderConfig())["rgb"]) >= 34.0  # eps_q, paper 34.3
        whole = loaded.render(cams, i, RenderConfig(lod=False))["rgb"]  # LOD is held to its own test
        assert psnr(whole, reference(field, cams, i, baked.raw[0].voxel_size)) >= 30.0  # everything at once


def test_skipping_changes_no_pixel_and_cuts_samples(field, baked, cams):
    scene = PlayerScene.from_asset(baked.asset)
    bands = baked.asset.static.lod_bands
    for i in range(len(cams)):
        for lod in (False, True):
            on = scene.render(cams, i, RenderConfig(lod=lod))
            off = scene.render(cams, i, RenderConfig(lod=lod, skip=False))
            for key in ("rgb", "depth", "opacity"):
                assert np.array_equal(on[key], off[key]), (i, lod, key)
            assert on["samples"].sum() < 0.6 * off["samples"].sum()
    # the rays did cross both bands and reach level 2
    out = scene.render(cams, 0, RenderConfig())
    hit = out["opacity"] > 0.5
    surface = out["depth"][hit] / out["opacity"][hit]
    assert surface.min() < bands[0][0] and surface.max() > bands[1][0]


def test_skipping_and_termination_cut_samples_three_times(baked, cams):
    scene = PlayerScene.from_asset(baked.asset)
    dense = scene.render(cams, 0, RenderConfig(skip=False, early_stop=0.0, lod=False))
    fast = scene.render(cams, 0, RenderConfig(lod=False))
    assert dense["samples"].mean() >= 3 * fast["samples"].mean()
    assert psnr(fast["rgb"], dense["rgb"]) >= 35.0  # T < 0.05 leaves little behind on opaque parts


def test_lod_blends_coarser_levels_without_holes(field, baked, cams):
    scene = PlayerScene.from_asset(baked.asset)  # its bands lie inside the object
    near = scene.render(cams, 1, RenderConfig(lod=False))
    lod = scene.render(cams, 1, RenderConfig())
    holes = (near["opacity"] > 0.9) & (lod["opacity"] < 0.5)
    assert holes.mean() < 0.005 and np.abs(lod["opacity"] - near["opacity"]).mean() < 0.04
    assert psnr(lod["rgb"], near["rgb"]) >= 24.0
    # seen from beyond the bands, level 2 alone draws the object: 4 voxels a step, coarse cells
    far = PlayerScene([dequantize_level(q) for q in baked.asset.static.levels], [(0.01, 0.02), (0.03, 0.04)],
                      field.box.numpy(), BG).render(cams, 1, RenderConfig())
    assert far["samples"].sum() < 0.7 * near["samples"].sum()
    assert psnr(far["rgb"], near["rgb"]) >= 20.0


def test_cameras_from_json():
    inline = json.dumps({"transform_matrix": look_at(np.array([0, -3.0, 0]), np.zeros(3)).tolist(),
                         "w": 40, "h": 30, "camera_angle_x": 0.8})
    cams, stems = cameras_from_json(inline)
    assert len(cams) == 1 and stems == ["camera_000"] and cams.cx[0] == 20 and cams.fx[0] == pytest.approx(
        20 / np.tan(0.4))
    frames = {"fl_x": 50, "w": 40, "h": 30, "frames": [
        {"file_path": "images/r_7.png", "transform_matrix": np.eye(4).tolist()},
        {"transform_matrix": np.eye(4).tolist(), "w": 20}]}
    cams, stems = cameras_from_json(json.dumps(frames))
    assert stems == ["r_7", "camera_001"] and list(cams.width) == [40, 20]
    for bad in ("{}", "[1]", '{"frames": []}', '{"transform_matrix": [1, 2], "w": 4, "h": 4, "fl_x": 1}',
                "not json", "/no/such/file.json"):
        with pytest.raises(VitrinaError):
            cameras_from_json(bad)


def test_bake_and_render_verbs(field, tmp_path, capsys):
    run = tmp_path / "run"
    save_field(run / "checkpoints" / "field.pt", field, None, {"background": torch.tensor([1.0, 1.0, 1.0])})
    asset = tmp_path / "scene.vitrina"
    assert main(["bake", str(run), "-o", str(asset), "--preset", "quest2", "--resolution", "64",
                 "--samples", "2", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["bytes"] == asset.stat().st_size and report["config"]["rgb_bits"] == [4, 5, 4]
    frames = tmp_path / "frames"
    assert main(["render", str(asset), "--orbit", "2", "--size", "32x24", "-o", str(frames)]) == 0
    assert sorted(p.name for p in frames.iterdir()) == [".vitrina-output.json", "orbit_000.png", "orbit_001.png",
                                                         "render.json"]
    image = np.asarray(Image.open(frames / "orbit_000.png"))
    assert image.shape == (24, 32, 3) and image.min() < 200  # something was drawn on the white background
    camera = {"transform_matrix": look_at(np.array([0, -3.0, 0.5]), np.zeros(3)).tolist(), "w": 16, "h": 16,
              "fl_x": 20, "file_path": "shot.png"}
    assert main(["render", str(asset), "--camera", json.dumps(camera), "-o", str(tmp_path / "one"),
                 "--no-skip", "--no-lod"]) == 0
    assert (tmp_path / "one" / "shot.png").exists()
    video = tmp_path / "turn.mp4"
    assert main(["render", str(asset), "--orbit", "3", "--size", "32x32", "-o", str(video)]) == 0
    assert video.stat().st_size > 500
    capsys.readouterr()
    not_an_asset = tmp_path / "bad.vitrina"
    not_an_asset.write_bytes(b"hello")
    for argv in (["render", str(not_an_asset), "--orbit", "1", "-o", str(tmp_path / "x")],
                 ["bake", str(tmp_path / "nope"), "-o", str(tmp_path / "y.vitrina")],
                 ["render", str(asset), "--orbit", "1", "--size", "big", "-o", str(tmp_path / "z")]):
        assert main(argv) == 1
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "error:" in err and "Traceback" not in err


def test_a_level_without_bricks_decodes_and_renders_empty():
    """A level whose object holds nothing (e.g. the static part of a dynamic bake whose region is the
    whole scene): no bricks to decode, and the player draws only the background."""
    from vitrina.asset import QuantizedLevel
    from vitrina.cameras import Cameras, look_at
    from vitrina.player import RenderConfig
    from vitrina.player.scene import PlayerScene, dequantize_level

    empty = QuantizedLevel(0.25, (-1.0, -1.0, -1.0), (8, 8, 8), 8, np.full((1, 1, 1), -1, np.int32),
                           np.zeros((0, 8, 8, 8), np.uint16), np.zeros((0, 8, 8, 8), np.uint8))
    level = dequantize_level(empty)
    assert level.rgba.shape == (0, 512, 4)
    scene = PlayerScene([level], [], np.array([[-1.0] * 3, [1.0] * 3]), np.array([0.2, 0.4, 0.6], np.float32))
    cams = Cameras(look_at(np.array([0.0, -3.0, 0.5]), np.zeros(3))[None], 20.0, 20.0, 8.0, 6.0, 16, 12)
    out = scene.render(cams, 0, RenderConfig())
    np.testing.assert_allclose(out["rgb"], np.broadcast_to([0.2, 0.4, 0.6], (12, 16, 3)), atol=1e-6)
    assert float(out["opacity"].max()) == 0.0
