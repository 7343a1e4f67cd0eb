"""Gaussian-splat export (`vitrina export --format splat`): the file is the standard 3DGS PLY, and a
maintained splat renderer (Spark on three.js, from npm by tests/splat's lockfile, in the viewer tests'
headless Chromium) draws it from the player's camera close to the player's own image; a glossy asset's
view-dependent color survives as degree-1 spherical harmonics."""
import gzip
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData

from _spark import NPM_DIR, ORIGIN, SPARK, npm_install, spark_image  # noqa: F401 (the other tests import them here)
from test_viewer import object_fraction
from vitrina.asset import read_asset, write_asset
from vitrina.bake import BakeConfig, bake
from vitrina.cli import main
from vitrina.evaluate import psnr
from vitrina.export import Z_UP_TO_Y_UP, ExportConfig, export
from vitrina.export.splat import SCALE_PER_VOXEL, SH_C0
from vitrina.player import PlayerScene, orbit_cameras

PLY_FIELDS = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
TAIL_FIELDS = ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def npm_ci(folder, installed) -> None:
    """`npm ci` in ``folder`` from its committed lockfile unless ``installed()`` already holds (one install at
    a time across pytest-xdist workers); the test fails with the reason if it cannot."""
    failure = npm_install(folder, installed)
    if failure:
        pytest.fail(failure)


@pytest.fixture(scope="session")
def npm_packages() -> Path:
    """tests/splat's packages, installed by `npm ci` from the committed lockfile on first use."""
    npm_ci(NPM_DIR, SPARK.exists)
    return NPM_DIR


@pytest.fixture(scope="module")
def glossy_asset(tmp_path_factory) -> Path:
    """A baked analytic field with view-dependent color (the viewer tests' glossy field)."""
    from _fields import glossy_field

    result = bake(glossy_field(40), BakeConfig(resolution=64, samples=4, check_views=2, check_size=48, levels=2),
                  log=lambda *_: None)
    return write_asset(tmp_path_factory.mktemp("glossy") / "glossy.vitrina", result.asset)


def test_splat_ply_is_the_standard_3dgs_layout(glossy_asset, tmp_path):
    out = tmp_path / "glossy.ply"
    report = export(glossy_asset, out, ExportConfig(format="splat"), log=lambda *_: None)
    ply = PlyData.read(str(out))
    vertex = ply["vertex"]
    names = [p.name for p in vertex.properties]
    assert names == PLY_FIELDS + [f"f_rest_{i}" for i in range(9)] + TAIL_FIELDS and ply.byte_order == "<"
    assert all(p.val_dtype in ("f4", "float32") for p in vertex.properties)
    assert len(vertex) == report["splats"] and report["sh_degree"] == 1
    asset = read_asset(glossy_asset)
    level = asset.static.levels[0]
    data = vertex.data
    # every stored voxel that is not nearly empty is one splat, at its centre, turned +Y up
    positions = np.stack([data["x"], data["y"], data["z"]], -1) @ Z_UP_TO_Y_UP  # back to +Z up
    grid = (positions - np.asarray(level.origin)) / level.voxel_size - 0.5
    assert np.abs(grid - np.round(grid)).max() < 1e-3  # voxel centres
    opacity = 1 / (1 + np.exp(-data["opacity"]))
    assert opacity.min() >= 0.02 - 1e-6 and opacity.max() <= 0.995 + 1e-6
    np.testing.assert_allclose(np.exp(data["scale_0"]), SCALE_PER_VOXEL * level.voxel_size, rtol=1e-5)
    assert (data["rot_0"] == 1).all() and (data["rot_1"] == 0).all()
    color = 0.5 + SH_C0 * np.stack([data[f"f_dc_{k}"] for k in range(3)], -1)
    assert color.min() >= 0.0 and color.max() <= 1.0
    # --max-splats: the asset's coarser level first (merged voxels), then the faintest dropped
    small = export(glossy_asset, tmp_path / "small.ply", ExportConfig(format="splat", max_splats=report["splats"] // 4),
                   log=lambda *_: None)
    assert small["level"] == 1 and small["splats"] <= report["splats"] // 4 and "merged" in small["reduced"]
    tiny = export(glossy_asset, tmp_path / "tiny.ply", ExportConfig(format="splat", max_splats=100), log=lambda *_: None)
    assert tiny["splats"] == 100 and "faintest dropped" in tiny["reduced"]


def test_spark_renders_the_export_as_the_player_draws_the_asset(browser, npm_packages, glossy_asset, tmp_path):
    asset = read_asset(glossy_asset)
    player = PlayerScene.from_asset(asset)
    diffuse_player = PlayerScene.from_asset(asset)
    diffuse_player.has_view = False
    cams = orbit_cameras(asset.box, 3, 96, 80)
    out = tmp_path / "glossy.ply"
    export(glossy_asset, out, ExportConfig(format="splat"), log=lambda *_: None)
    spz = tmp_path / "glossy.spz"
    export(glossy_asset, spz, ExportConfig(format="spz"), log=lambda *_: None)
    assert spz.stat().st_size < out.stat().st_size / 5
    scores = []
    for i in (0, 1):
        image, stable = spark_image(browser, out, cams, i, asset.background)
        if i == 0:  # the .spz of the same splats (quantized) draws the same picture
            assert psnr(spark_image(browser, spz, cams, i, asset.background)[0], image) >= 35.0
        reference = player.render(cams, i)["rgb"]
        assert stable  # the sort had settled: two frames alike
        assert object_fraction(image, asset.background) > 0.05
        scores.append((psnr(image, reference), psnr(image, diffuse_player.render(cams, i)["rgb"])))
    # measured 26.1 and 25.0 dB (the diffuse color alone: 18.7 and 17.8); Spark against the player's
    # diffuse image of the same asset: lower, so the SH terms carry the highlights the player draws
    assert all(own >= 24.0 for own, _ in scores) and np.mean([own for own, _ in scores]) >= 25.0, scores
    assert all(own > diffuse + 1.0 for own, diffuse in scores), scores  # measured 4.0 and 1.5 dB closer


def test_cli_splat_export_and_refusals(glossy_asset, tmp_path, capsys):
    out = tmp_path / "g.ply"
    assert main(["export", str(glossy_asset), "-o", str(out), "--format", "splat", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["splats"] > 1000
    assert main(["export", str(glossy_asset), "-o", str(out), "--format", "splat", "--overwrite"]) == 0  # its own file
    capsys.readouterr()
    other = tmp_path / "other.ply"
    other.write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    for args in (["-o", str(other), "--format", "splat", "--overwrite"], ["-o", str(tmp_path / "a.ply"), "--format",
                 "splat", "--min-opacity", "1.5"], ["-o", str(tmp_path / "b.ply"), "--format", "splat", "--max-splats",
                 "0"], ["-o", str(tmp_path / "c.spz"), "--format", "splat"],
                 ["-o", str(tmp_path / "d.ply"), "--format", "splat", "--level", "7"]):
        assert main(["export", str(glossy_asset), *args]) == 1, args
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 5 and all(e.startswith("vitrina export: error:") for e in errors), errors
    assert other.read_bytes().startswith(b"ply\nformat ascii")  # not vitrina's: left alone
    spz = tmp_path / "g.spz"  # the format from the name; --overwrite replaces vitrina's .spz, not another's
    assert main(["export", str(glossy_asset), "-o", str(spz)]) == 0
    assert main(["export", str(glossy_asset), "-o", str(spz), "--overwrite"]) == 0
    foreign = tmp_path / "foreign.spz"
    foreign.write_bytes(gzip.compress(b"NGSP"))
    assert main(["export", str(glossy_asset), "-o", str(foreign), "--overwrite"]) == 1
    assert gzip.decompress(foreign.read_bytes()) == b"NGSP" and "not a file vitrina wrote" in capsys.readouterr().err


def test_splat_transform_reads_the_ply_and_writes_sog(npm_packages, glossy_asset, tmp_path):
    """PlayCanvas' splat-transform (SuperSplat's converter) takes the PLY to .sog, and back: same splats."""
    out = tmp_path / "glossy.ply"
    report = export(glossy_asset, out, ExportConfig(format="splat"), log=lambda *_: None)
    cli = [shutil.which("node") or "node", str(npm_packages / "node_modules/@playcanvas/splat-transform/bin/cli.mjs")]
    for args in (["-g", "cpu", str(out), str(tmp_path / "glossy.sog")],  # no GPU here: its k-means on the CPU
                 [str(tmp_path / "glossy.sog"), str(tmp_path / "back.csv")]):
        done = subprocess.run(cli + args, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert 0 < (tmp_path / "glossy.sog").stat().st_size < out.stat().st_size / 4
    back = np.genfromtxt(tmp_path / "back.csv", delimiter=",", names=True)
    assert len(back) == report["splats"] and "f_rest_8" in back.dtype.names  # every splat, SH degree 1 kept
    ply = PlyData.read(str(out))["vertex"].data
    source = np.stack([ply["x"], ply["y"], ply["z"]], -1)
    decoded = np.stack([back["x"], back["y"], back["z"]], -1)
    extent = source.max(0) - source.min(0)
    # .sog stores positions quantized (and may reorder): the same cloud, to its precision
    assert np.abs(np.sort(decoded, 0) - np.sort(source, 0)).max() < 0.01 * extent.max()
