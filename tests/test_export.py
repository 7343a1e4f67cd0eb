"""GLB / PLY export: an analytic field (a sphere with a color gradient) exported from a run and from
its baked asset, loaded back with trimesh, checked against the sphere's radius and colors."""
import json

import numpy as np
import pytest
import torch
import trimesh

from vitrina.bake import bake_run, preset
from vitrina.cli import main
from vitrina.export import Z_UP_TO_Y_UP, ExportConfig, export
from vitrina.fields.grid import GridField, GridFieldConfig
from vitrina.checkpoint import save_field

RADIUS = 0.5  # scene units
RES = 48  # field vertices per axis over [-1, 1]^3: a vertex every 0.0426


def color_of(points: np.ndarray) -> np.ndarray:
    """The field's color at ``points (P, 3)``: red grows with x, blue falls with z."""
    x, z = points[:, 0], points[:, 2]
    return np.stack([0.2 + 0.3 * (x + 1), np.full_like(x, 0.5), 0.8 - 0.3 * (z + 1)], -1)


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    """(field .pt, asset .vitrina): density 200 / unit inside the sphere, falling off over ~0.03 units."""
    root = tmp_path_factory.mktemp("sphere")
    field = GridField(GridFieldConfig(resolution=RES), [[-1, -1, -1], [1, 1, 1]], resolution=RES)
    ticks = np.linspace(-1, 1, RES)
    points = np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).reshape(-1, 3)
    sigma = 200.0 / (1.0 + np.exp((np.linalg.norm(points, axis=1) - RADIUS) / 0.015)) + 1e-4
    raw = np.log(np.expm1(sigma)) - field.config.density_shift  # softplus(raw + shift) = sigma
    rgb = color_of(points)
    with torch.no_grad():
        field.density.copy_(torch.from_numpy(raw[:, None]).float())
        field.color.copy_(torch.from_numpy(np.log(rgb / (1 - rgb))).float())
    path = save_field(root / "field.pt", field, None, {"background": torch.ones(3)})
    asset = root / "sphere.vitrina"
    bake_run(path, asset, preset("pico4", resolution=64, check_views=2, check_size=48), log=lambda *_: None)
    return path, asset


@pytest.mark.parametrize("source", ["run", "asset"])
def test_glb_loads_in_trimesh_with_the_sphere_and_its_colors(sphere, source, tmp_path):
    path = sphere[0] if source == "run" else sphere[1]
    out = tmp_path / "sphere.glb"
    report = export(path, out, ExportConfig(format="glb", faces=3000), log=lambda *_: None)
    mesh = trimesh.load(out, force="mesh")
    assert len(mesh.faces) == report["faces"] and 2000 <= len(mesh.faces) <= 3000
    vertices = np.asarray(mesh.vertices) @ Z_UP_TO_Y_UP  # glTF +Y up back to vitrina's +Z up
    assert np.allclose(np.asarray(mesh.vertices)[:, 1], vertices[:, 2])  # what was up is +y in the file
    radius = np.linalg.norm(vertices, axis=1)
    assert abs(radius.mean() - RADIUS) < 0.003 and np.abs(radius - RADIUS).max() < 0.02
    colors = np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0
    error = np.abs(colors - color_of(vertices)).mean()
    assert error < (0.005 if source == "run" else 0.01)  # the asset adds 5-6-5 quantization and a coarser grid


def test_ply_points_are_inside_the_sphere_with_its_colors(sphere, tmp_path):
    out = tmp_path / "sphere.ply"
    report = export(sphere[1], out, ExportConfig(format="ply"), log=lambda *_: None)
    cloud = trimesh.load(out)
    points = np.asarray(cloud.vertices)
    assert len(points) == report["points"] > 1000
    spacing = 2.0 / 64
    assert np.linalg.norm(points, axis=1).max() < RADIUS + spacing
    # every voxel of the solid ball's interior is there: the count matches its volume in voxels
    assert len(points) == pytest.approx(4 / 3 * np.pi * RADIUS ** 3 / spacing ** 3, rel=0.02)
    assert np.abs(np.asarray(cloud.colors)[:, :3] / 255.0 - color_of(points)).mean() < 0.01


def test_cli_export_refuses_overwrite_and_bad_names(sphere, tmp_path, capsys):
    out = tmp_path / "s.glb"
    assert main(["export", str(sphere[1]), "-o", str(out), "--faces", "500", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["faces"] <= 500
    for args in (["-o", str(out)], ["-o", str(tmp_path / "s.obj")], ["-o", str(tmp_path / "a.glb"), "--format", "ply"],
                 ["-o", str(tmp_path / "b.glb"), "--iso", "1e9"]):
        assert main(["export", str(sphere[1]), *args]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len([line for line in err if "error" in line]) == 1 and "Traceback" not in "".join(err)
    assert main(["export", str(tmp_path / "missing.vitrina"), "-o", str(tmp_path / "m.glb")]) == 1
    assert "does not exist" in capsys.readouterr().err
