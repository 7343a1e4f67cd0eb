"""The whole chain: ``vitrina demo --no-view`` at test size (synthetic photos -> SfM -> train -> bake
-> presets -> report), its resumability, the report's numbers, exports of its asset, and one-line
errors from a failing stage."""
import dataclasses
import json
import re
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import pytest
import trimesh
from PIL import Image

from vitrina.asset import read_asset
from vitrina.cli import main
from vitrina.datasets import load
from vitrina.datasets.scene import PRODUCT
from vitrina.evaluate import psnr
from vitrina.export import Z_UP_TO_Y_UP
from vitrina.pipeline import STATE, tiny_demo_config
from vitrina.report import product_psnr
from vitrina.checkpoint import load_field
from vitrina.train.trainer import Trainer


INTERRUPT_AT = 30  # training step at which the first demo invocation is interrupted (Ctrl-C)


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    """The tiny demo, interrupted once during training and then run again to the end."""
    out = tmp_path_factory.mktemp("demo") / "demo"
    original = Trainer.train_step

    def interrupt(self, *args, **kwargs):
        if self.step == INTERRUPT_AT:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Trainer, "train_step", interrupt)
        assert main(["demo", "-o", str(out), "--no-view", "--tiny"]) == 1
    state = json.loads((out / STATE).read_text())
    assert list(state["stages"]) == ["process"]  # training was not finished, so not recorded
    assert main(["demo", "-o", str(out), "--no-view", "--tiny"]) == 0
    return out


def test_demo_report_numbers(demo_out):
    report = json.loads((demo_out / "report.json").read_text())
    cap = report["capture"]["counts"]
    assert cap["images"] == 20 and cap["registered"] >= 18  # synthetic photos: SfM places (nearly) all
    scene = load(demo_out / "scene")
    holdout = json.loads((demo_out / "run" / "config.json").read_text())["holdout_frames"]
    assert holdout == list(range(0, len(scene), 8)) and report["training"]["holdout_frames"] == len(holdout)
    # held-out PSNR beats the best constant image (the mean color of each photo) by a clear margin
    constant = np.mean([psnr(np.broadcast_to(scene.load_image(i).mean((0, 1)), scene.load_image(i).shape),
                             scene.load_image(i)) for i in holdout])
    field_psnr = report["held_out"]["field"]["psnr"]
    assert field_psnr > constant + 1.0
    # the player's render of the asset (on the run's environment map) agrees with the field
    asset = report["held_out"]["asset"]
    assert abs(asset["psnr"] - field_psnr) < 1.5 and len(asset["frames"]) == 2
    assert all(f["ms"] > 0 and f["samples_per_ray"] > 0 for f in asset["frames"])
    # its error image is the real error: recompute one frame's PSNR from the strip's middle panel
    strip = np.asarray(Image.open(demo_out / asset["frames"][0]["image"]), np.float32) / 255
    w = strip.shape[1] // 3
    assert psnr(strip[:, w:2 * w], strip[:, :w]) == pytest.approx(asset["frames"][0]["psnr"], abs=0.3)
    # asset size per preset: the files' sizes, and each file is a readable asset
    tiny = tiny_demo_config()
    assert set(report["assets"]) == set(tiny.run.size_presets)
    for name, entry in report["assets"].items():
        assert Path(entry["path"]).stat().st_size == entry["bytes"]
        assert read_asset(entry["path"]).static.levels[0].dims[0] <= 64
    # the training curves come from metrics.jsonl (one point per logged step)
    # ... and training resumed from the Ctrl-C checkpoint: every logged step once, none lost or repeated
    steps = [json.loads(line)["step"] for line in (demo_out / "run" / "metrics.jsonl").read_text().splitlines()]
    log_every = tiny.run.train.log_every
    assert steps == list(range(log_every, tiny.run.train.max_steps + 1, log_every))
    assert report["training"]["steps"] == steps[-1] and "resuming the interrupted training" in \
        (demo_out / "pipeline.log").read_text()
    assert Image.open(demo_out / report["training"]["plots"]["psnr"]).size == (560, 300)
    video = imageio.get_reader(demo_out / report["turntable"]["video"])
    assert video.count_frames() == tiny.run.report.turntable_frames
    html = (demo_out / "report.html").read_text()
    for src in re.findall(r"src='([^']+)'", html):
        assert (demo_out / src).exists(), src
    assert f"{field_psnr:.2f}" in html
    # the pictures lead (held-out pairs, then the turntable), the numbers follow in one short table, and
    # the capture's per-photo table is folded
    first_pair = html.index(f"<img src='{report['held_out']['asset']['frames'][0]['image']}'")
    assert first_pair < html.index("<video") < html.index("<h2>Numbers</h2>") < html.index("<h2>Capture</h2>")
    photos = len(report["capture"]["images"])
    assert f"<details><summary>every photo ({photos})</summary><table>" in html
    assert html.count("<tr>", html.index("<details>"), html.index("</details>")) == photos + 1


def test_demo_first_held_out_view_and_its_one_turning_product(demo_out):
    """The demo at test size (its own studio photos, 80 steps; its clip's turntable, 300 steps): the first
    held-out photo's PSNR bounded, the turn found, and one watch in the composition — the still scene's
    own emptied where the turning one stands — scored at the clip's held-out times."""
    import torch

    from vitrina import runs
    from vitrina.compose.composition import load_composition
    from vitrina.fields.deformation import DynamicRegion

    report = json.loads((demo_out / "report.json").read_text())
    first = report["held_out"]["field"]["per_frame"][0]
    assert first["psnr"] > 20.0, first  # measured 21.4 (the photos 08 and 16: 25.7, 23.8)
    moving = report["composition"]["moving_product"]
    assert abs(moving["turntable"]["turns"] - 1.0) < 0.05  # the demo's watch turns once over its clip
    assert len(moving["frames"]) == 2 and moving["psnr"] > 21.0, moving  # measured 22.2
    spec = json.loads((demo_out / "composition" / "composition.json").read_text())
    carve = np.load(demo_out / "composition" / spec["carve"]["file"])
    region = DynamicRegion(torch.as_tensor(carve["box"]), carve["occupied"].shape[0], torch.as_tensor(carve["occupied"]))
    # the region's cells a cell away from its edge (trilinear reads there touch no vertex outside it)
    core = -torch.nn.functional.max_pool3d(-region.mask.occupied[None, None].float(), 3, 1, 1)[0, 0] > 0
    points = region.mask.cell_centers()[core.view(-1)]
    still, _, _ = runs.StaticRun(Path(spec["static_run"]), {}).field()
    (carved, _), *_ = load_composition(demo_out / "composition")
    with torch.no_grad():
        before, after = still.query_density(points), carved.field.query_density(points)
    assert len(points) and float(before.max()) > 10.0 and float(after.max()) < 1e-3  # the still watch: there, gone
    near = torch.nn.functional.max_pool3d(region.mask.occupied[None, None].float(), 3, 1, 1)[0, 0] > 0
    outside = region.mask.cell_centers()[~near.view(-1)]  # a cell or more away from the carve: untouched
    with torch.no_grad():
        torch.testing.assert_close(carved.field.query_density(outside[::50]), still.query_density(outside[::50]))


def test_report_psnr_inside_the_product_mask(demo_out):
    """Held-out PSNR inside the product's label (the scene's masks), per photo and the mean, field and asset."""
    report = json.loads((demo_out / "report.json").read_text())
    scene = load(demo_out / "scene")
    names = scene.frame_names()
    holdout = json.loads((demo_out / "run" / "config.json").read_text())["holdout_frames"]
    field, asset = report["held_out"]["field"], report["held_out"]["asset"]
    assert [r["frame"] for r in field["per_frame"]] == [names[i] for i in holdout]
    for r in field["per_frame"]:
        i = names.index(r["frame"])
        product = scene.load_mask(i) == PRODUCT
        assert 0 < product.mean() < 0.5
        render = np.asarray(Image.open(demo_out / "run" / "renders" / f"{r['frame']}.png"), np.float32) / 255
        assert r["psnr_product"] == pytest.approx(psnr(render, scene.load_image(i), product), abs=1e-3)
    assert field["psnr_product"] == pytest.approx(np.mean([r["psnr_product"] for r in field["per_frame"]]), abs=1e-3)
    for f in asset["frames"]:  # from the strip's truth and render panels (8-bit), inside the same mask
        strip = np.asarray(Image.open(demo_out / f["image"]), np.float32) / 255
        w = strip.shape[1] // 3
        product = scene.load_mask(names.index(f["frame"])) == PRODUCT
        assert f["psnr_product"] == pytest.approx(psnr(strip[:, w:2 * w], strip[:, :w], product), abs=0.3)
        assert f["psnr_product"] != f["psnr"]
    assert asset["psnr_product"] == pytest.approx(np.mean([f["psnr_product"] for f in asset["frames"]]), abs=1e-3)
    # the numbers table: a row per held-out photo and the means, whole frame and inside the mask
    html = (demo_out / "report.html").read_text()
    table = html[html.index("<h2>Numbers</h2>"):html.index("<h2>Capture</h2>")]
    assert "field PSNR in the product&#x27;s mask, dB" in table and "asset PSNR in the product&#x27;s mask, dB" in table
    assert all(f"<td>{r['frame']}</td><td>{r['psnr']:.2f}</td><td>{r['psnr_product']:.2f}</td>" in table
               for r in field["per_frame"])
    assert f"<td>{field['psnr_product']:.2f}</td>" in table and f"<td>{asset['psnr_product']:.2f}</td>" in table
    # no labels, or no product in the frame: no in-mask number
    unlabeled = dataclasses.replace(scene, masks=None, mask_paths=None)
    assert product_psnr(scene.load_image(0), scene.load_image(0), unlabeled, 0) is None


def test_rerun_skips_finished_stages_and_redoes_a_missing_one(demo_out, capsys):
    state = json.loads((demo_out / STATE).read_text())
    (demo_out / "report.json").unlink()
    assert main(["demo", "-o", str(demo_out), "--no-view", "--tiny"]) == 0
    again = json.loads((demo_out / STATE).read_text())
    for name in ("process", "train", "bake", "presets"):
        assert again["stages"][name] == state["stages"][name]  # not run again
    assert (demo_out / "report.json").exists()
    log = (demo_out / "pipeline.log").read_text()
    assert log.count("train: skipped") == 1 and log.count("report: start") == 2 and log.count("process: start") == 1


def test_exports_of_the_demo_asset_fit_the_scene_and_the_field(demo_out, tmp_path):
    asset = demo_out / "asset.vitrina"
    out = tmp_path / "demo.glb"
    assert main(["export", str(asset), "-o", str(out), "--faces", "5000"]) == 0
    mesh = trimesh.load(out, force="mesh")
    vertices = np.asarray(mesh.vertices) @ Z_UP_TO_Y_UP
    box = np.asarray(read_asset(asset).box)
    assert len(mesh.faces) <= 5000 and (vertices >= box[0] - 1e-4).all() and (vertices <= box[1] + 1e-4).all()
    field, _, _ = load_field(demo_out / "run")
    import torch

    with torch.no_grad():
        expected = field.query_rgb(torch.from_numpy(vertices.astype(np.float32))).numpy()
    colors = np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0
    assert np.median(np.abs(colors - expected).mean(1)) < 0.03


def test_failing_stage_is_one_line(tmp_path, capsys):
    photos = tmp_path / "photos"
    photos.mkdir()
    for k in range(3):
        Image.fromarray(np.full((60, 80, 3), 40 * k, np.uint8)).save(photos / f"p{k}.png")
    assert main(["run", str(photos), "-o", str(tmp_path / "out")]) == 1
    err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(err) == 1 and "stage process failed" in err[0] and "at least 8" in err[0]
    assert main(["run", str(tmp_path / "missing"), "-o", str(tmp_path / "out2")]) == 1
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "mine.txt").write_text("a user's file")
    assert main(["run", str(photos), "-o", str(tmp_path / "busy")]) == 1
    assert "not a vitrina run folder" in capsys.readouterr().err
    assert (tmp_path / "busy" / "mine.txt").exists()
