"""glTF splats (`vitrina export --format glb-splat`): a binary glTF with Khronos' KHR_gaussian_splatting
holding the very Gaussians of the 3DGS PLY (`--format splat`), activated as the extension wants them.
Read back with pygltflib, checked by the Khronos glTF-Validator, against PlayCanvas' splat-transform
(which writes the same extension from the PLY), and drawn by the PlayCanvas engine's reader of the
extension as Spark draws the PLY (all from npm by tests/splat's lockfile)."""
import base64
import io
import json
import shutil
import subprocess

import numpy as np
import pygltflib
import pytest
from PIL import Image
from plyfile import PlyData

from test_splat import NPM_DIR, ORIGIN, glossy_asset, npm_ci, npm_packages, spark_image  # noqa: F401
from test_viewer import object_fraction
from vitrina.asset import read_asset, write_asset
from vitrina.bake import BakeConfig, bake
from vitrina.cli import main
from vitrina.errors import VitrinaError
from vitrina.evaluate import psnr
from vitrina.export import Z_UP_TO_Y_UP, ExportConfig, export
from vitrina.export.splat import (GLB_SPLAT_BYTES, SCALE_PER_VOXEL, SH_C0, SH_C1, SPLAT_BYTES, splats_from_asset,
                                  write_splat_glb)
from vitrina.player import orbit_cameras

EXT = "KHR_gaussian_splatting"
FLOAT, UNSIGNED_BYTE = 5126, 5121
WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}


def read_glb(path):
    """(the glTF, {attribute: (count, width) array}, {attribute: accessor}) by pygltflib."""
    gltf = pygltflib.GLTF2.load(str(path))
    blob = gltf.binary_blob()
    arrays, accessors = {}, {}
    for name, index in vars(gltf.meshes[0].primitives[0].attributes).items():
        if index is None:
            continue
        accessor = gltf.accessors[index]
        view = gltf.bufferViews[accessor.bufferView]
        dtype = {FLOAT: "<f4", UNSIGNED_BYTE: "u1"}[accessor.componentType]
        arrays[name] = np.frombuffer(blob, dtype, accessor.count * WIDTH[accessor.type],
                                     view.byteOffset + (accessor.byteOffset or 0)).reshape(accessor.count, -1)
        accessors[name] = accessor
    return gltf, arrays, accessors


def srgb_to_linear(c):
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_glb_splat_holds_the_ply_splats_as_the_extension_says(glossy_asset, tmp_path):  # noqa: F811
    ply_path, glb_path = tmp_path / "g.ply", tmp_path / "g.glb"
    ply_report = export(glossy_asset, ply_path, ExportConfig(format="splat"), log=lambda *_: None)
    report = export(glossy_asset, glb_path, ExportConfig(format="glb-splat"), log=lambda *_: None)
    ply = PlyData.read(str(ply_path))["vertex"].data
    gltf, got, accessors = read_glb(glb_path)
    n = len(ply)
    assert report["splats"] == ply_report["splats"] == n and report["sh_degree"] == 1
    assert gltf.asset.generator == "vitrina" and gltf.asset.version == "2.0"
    assert gltf.extensionsUsed == [EXT] and not gltf.extensionsRequired  # a reader without it has a point cloud
    primitive = gltf.meshes[0].primitives[0]
    assert primitive.mode == 0  # POINTS
    assert primitive.extensions == {EXT: {"kernel": "ellipse", "colorSpace": "srgb_rec709_display",
                                          "projection": "perspective", "sortingMethod": "cameraDistance"}}
    kinds = {name: (a.type, a.componentType, bool(a.normalized), a.count) for name, a in accessors.items()}
    assert kinds == {"POSITION": ("VEC3", FLOAT, False, n), "COLOR_0": ("VEC4", UNSIGNED_BYTE, True, n),
                     f"{EXT}:ROTATION": ("VEC4", FLOAT, False, n), f"{EXT}:SCALE": ("VEC3", FLOAT, False, n),
                     f"{EXT}:OPACITY": ("SCALAR", FLOAT, False, n),
                     **{f"{EXT}:SH_DEGREE_{d}_COEF_{m}": ("VEC3", FLOAT, False, n) for d, m in
                        ((0, 0), (1, 0), (1, 1), (1, 2))}}
    # the PLY's numbers, activated: positions as they are (+Y up), w last, linear scales, opacity in [0, 1]
    position = np.stack([ply["x"], ply["y"], ply["z"]], -1)
    np.testing.assert_array_equal(got["POSITION"], position)
    np.testing.assert_allclose(accessors["POSITION"].min, position.min(0), rtol=0, atol=0)
    np.testing.assert_allclose(accessors["POSITION"].max, position.max(0), rtol=0, atol=0)
    np.testing.assert_array_equal(got[f"{EXT}:ROTATION"], np.stack([ply[f"rot_{k}"] for k in (1, 2, 3, 0)], -1))
    assert np.abs(np.linalg.norm(got[f"{EXT}:ROTATION"], axis=1) - 1).max() < 1e-6  # unit quaternions
    np.testing.assert_allclose(got[f"{EXT}:SCALE"], np.exp(np.stack([ply[f"scale_{k}"] for k in range(3)], -1)),
                               rtol=1e-6)
    level = read_asset(glossy_asset).static.levels[0]
    np.testing.assert_allclose(got[f"{EXT}:SCALE"], SCALE_PER_VOXEL * level.voxel_size, rtol=1e-5)  # metres
    opacity = got[f"{EXT}:OPACITY"][:, 0]
    np.testing.assert_allclose(opacity, 1 / (1 + np.exp(-ply["opacity"].astype(np.float64))), rtol=1e-6)
    assert 0.02 - 1e-6 <= opacity.min() and opacity.max() <= 0.995 + 1e-6
    np.testing.assert_array_equal(got[f"{EXT}:SH_DEGREE_0_COEF_0"], np.stack([ply[f"f_dc_{k}"] for k in range(3)], -1))
    for m in range(3):  # f_rest is channel-major (R coefficients 0..2, then G, then B)
        np.testing.assert_array_equal(got[f"{EXT}:SH_DEGREE_1_COEF_{m}"],
                                      np.stack([ply[f"f_rest_{3 * c + m}"] for c in range(3)], -1))
    diffuse = np.clip(0.5 + SH_C0 * got[f"{EXT}:SH_DEGREE_0_COEF_0"].astype(np.float64), 0, 1)
    fallback = got["COLOR_0"] / 255.0  # linear, as glTF's COLOR_0 is; alpha the opacity
    assert np.abs(fallback[:, :3] - srgb_to_linear(diffuse)).max() <= 0.5 / 255 + 1e-9
    assert np.abs(fallback[:, 3] - opacity).max() <= 0.5 / 255 + 1e-9


def test_glb_splat_color_by_the_spec_is_the_assets_color(glossy_asset, tmp_path):  # noqa: F811
    """The extension's lighting formula (real SH with the Condon-Shortley phase, direction from the camera
    to the splat in glTF's frame) gives vitrina's view-dependent color (first order: c + c(1 - c) a . d,
    d in vitrina's +Z-up frame) for every splat and direction."""
    out = tmp_path / "g.glb"
    export(glossy_asset, out, ExportConfig(format="glb-splat"), log=lambda *_: None)
    _, got, _ = read_glb(out)
    splats = splats_from_asset(glossy_asset, 0, 0.02, None)
    assert len(splats) == len(got["POSITION"])
    # positions: vitrina's voxel centres turned +Y up
    np.testing.assert_allclose(got["POSITION"], splats.positions @ Z_UP_TO_Y_UP.T, atol=1e-6)
    rng = np.random.default_rng(0)
    c = np.clip(splats.rgb, 0.001, 0.999)
    a = splats.view.reshape(-1, 3, 3)  # per channel, vitrina's (a_x, a_y, a_z)
    sh = [got[f"{EXT}:SH_DEGREE_1_COEF_{m}"].astype(np.float64) for m in range(3)]
    worst, swing = 0.0, 0.0
    for d in rng.normal(size=(8, 3)):
        x, y, z = d / np.linalg.norm(d)  # glTF frame
        spec = (SH_C0 * got[f"{EXT}:SH_DEGREE_0_COEF_0"] + 0.5
                - SH_C1 * y * sh[0] + SH_C1 * z * sh[1] - SH_C1 * x * sh[2])
        d_vitrina = np.array([x, y, z]) @ Z_UP_TO_Y_UP  # back to +Z up
        model = splats.rgb + c * (1 - c) * (a @ d_vitrina)
        worst = max(worst, np.abs(spec - model).max())
        swing = max(swing, np.abs(model - splats.rgb).max())
    assert worst < 1e-5, worst
    assert swing > 0.1, swing  # the view term is there to get wrong


def test_glb_splat_max_splats_max_memory_and_cli(glossy_asset, tmp_path, capsys):  # noqa: F811
    full = export(glossy_asset, tmp_path / "full.glb", ExportConfig(format="glb-splat"), log=lambda *_: None)
    small = export(glossy_asset, tmp_path / "small.glb", ExportConfig(format="glb-splat", max_splats=full["splats"] // 4),
                   log=lambda *_: None)
    assert small["level"] == 1 and small["splats"] <= full["splats"] // 4 and "merged" in small["reduced"]
    tiny = export(glossy_asset, tmp_path / "tiny.glb", ExportConfig(format="glb-splat", max_splats=100),
                  log=lambda *_: None)
    assert tiny["splats"] == 100 and "faintest dropped" in tiny["reduced"]
    _, got, _ = read_glb(tmp_path / "tiny.glb")
    assert all(len(v) == 100 for v in got.values())
    # --max-memory: the GLB's estimate is its own (larger than the PLY's), checked before any array
    level = read_asset(glossy_asset).static.levels[0]
    voxels = level.brick_count * level.brick_size ** 3
    between = voxels * (16 + 36) + voxels * (SPLAT_BYTES + GLB_SPLAT_BYTES) // 2
    export(glossy_asset, tmp_path / "fits.ply", ExportConfig(format="splat", max_memory=between), log=lambda *_: None)
    with pytest.raises(VitrinaError, match="needs about .* of memory"):
        export(glossy_asset, tmp_path / "over.glb", ExportConfig(format="glb-splat", max_memory=between),
               log=lambda *_: None)
    assert not (tmp_path / "over.glb").exists()
    # the CLI: its own file replaced with --overwrite, another's .glb never; one-line errors
    out = tmp_path / "cli.glb"
    assert main(["export", str(glossy_asset), "-o", str(out), "--format", "glb-splat", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["splats"] == full["splats"]
    assert main(["export", str(glossy_asset), "-o", str(out), "--format", "glb-splat", "--overwrite",
                 "--max-splats", "500"]) == 0
    assert "500 splats" in capsys.readouterr().out and read_glb(out)[1]["POSITION"].shape == (500, 3)
    foreign = tmp_path / "foreign.glb"
    foreign.write_bytes(b"glTF\x02\x00\x00\x00" + b"\x00" * 12)
    for args in (["-o", str(foreign), "--overwrite"], ["-o", str(tmp_path / "x.ply")],
                 ["-o", str(tmp_path / "m.glb"), "--max-memory", "1K"], ["-o", str(tmp_path / "l.glb"), "--level", "9"]):
        assert main(["export", str(glossy_asset), "--format", "glb-splat", *args]) == 1, args
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 4 and all(e.startswith("vitrina export: error:") for e in errors), errors
    assert foreign.read_bytes() == b"glTF\x02\x00\x00\x00" + b"\x00" * 12


def test_glb_splat_without_view_dependent_color_has_sh_degree_0(tmp_path):
    from _fields import textured_field

    result = bake(textured_field(24), BakeConfig(resolution=32, samples=2, check_views=1, check_size=32, levels=1),
                  log=lambda *_: None)
    asset = write_asset(tmp_path / "plain.vitrina", result.asset)
    report = export(asset, tmp_path / "plain.glb", ExportConfig(format="glb-splat"), log=lambda *_: None)
    _, got, _ = read_glb(tmp_path / "plain.glb")
    assert report["sh_degree"] == 0 and len(got["POSITION"]) == report["splats"] > 100
    assert sorted(got) == sorted(["POSITION", "COLOR_0", f"{EXT}:ROTATION", f"{EXT}:SCALE", f"{EXT}:OPACITY",
                                  f"{EXT}:SH_DEGREE_0_COEF_0"])


@pytest.fixture(scope="module")
def splat_packages(npm_packages):  # noqa: F811
    """tests/splat's packages with this file's own (glTF-Validator, PlayCanvas): a checkout installed before
    they joined the lockfile gets them."""
    npm_ci(npm_packages, lambda: all((npm_packages / "node_modules" / name / "package.json").exists()
                                     for name in ("gltf-validator", "playcanvas")))
    return npm_packages


def validate(npm_dir, path) -> dict:
    done = subprocess.run([shutil.which("node") or "node", "validate.mjs", str(path)], cwd=npm_dir,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout)


def test_gltf_validator_finds_no_error_but_the_extension_semantics(splat_packages, glossy_asset, tmp_path):  # noqa: F811
    """glTF-Validator 2.0.0-dev.3.10 (the newest on npm) predates extension-prefixed attribute semantics
    (KhronosGroup/glTF-Validator#252, open): it reports each KHR_gaussian_splatting:* attribute as
    MESH_PRIMITIVE_INVALID_ATTRIBUTE. Every other check (GLB layout, buffers, alignment, accessor bounds
    against the data) passes with no error and no warning."""
    out = tmp_path / "g.glb"
    report = export(glossy_asset, out, ExportConfig(format="glb-splat"), log=lambda *_: None)
    result = validate(splat_packages, out)
    issues = result["issues"]
    prefixed = [m for m in issues["messages"] if m["severity"] == 0]
    assert {m["code"] for m in prefixed} == {"MESH_PRIMITIVE_INVALID_ATTRIBUTE"}, prefixed
    assert sorted(m["pointer"].rsplit("/", 1)[1] for m in prefixed) == sorted(
        f"{EXT}:{s}" for s in ("ROTATION", "SCALE", "OPACITY", "SH_DEGREE_0_COEF_0", "SH_DEGREE_1_COEF_0",
                               "SH_DEGREE_1_COEF_1", "SH_DEGREE_1_COEF_2"))
    assert issues["numErrors"] - len(prefixed) == 0 and issues["numWarnings"] == 0
    assert result["info"]["generator"] == "vitrina" and result["info"]["totalVertexCount"] == report["splats"]
    assert result["info"]["drawCallCount"] == 1 and result["info"]["totalTriangleCount"] == 0
    # the validator does read the data: a POSITION bound the data does not reach is an error
    data = bytearray(out.read_bytes())
    head = data[:4096].decode("latin-1")
    start = head.index('"max":[') + len('"max":[')
    first = head[start:head.index(",", start)]
    bad = "9" * len(first)  # a bound past the data, the same length: the JSON chunk stays whole
    data[start:start + len(first)] = bad.encode()
    corrupted = tmp_path / "corrupted.glb"
    corrupted.write_bytes(bytes(data))
    codes = {m["code"] for m in validate(splat_packages, corrupted)["issues"]["messages"] if m["severity"] == 0}
    assert "ACCESSOR_MAX_MISMATCH" in codes, codes


def test_splat_transform_writes_the_same_glb_from_the_ply(npm_packages, glossy_asset, tmp_path):  # noqa: F811
    """PlayCanvas' splat-transform 3.10.2 writes KHR_gaussian_splatting from vitrina's PLY: the same
    splats, attribute by attribute, once its reading of a PLY (a 180-degree turn about Z, its
    Transform.PLY) is undone: x and y negated, the quaternions turned, SH m = -1 and m = 1 negated."""
    ply_path, glb_path, theirs_path = tmp_path / "g.ply", tmp_path / "g.glb", tmp_path / "theirs.glb"
    export(glossy_asset, ply_path, ExportConfig(format="splat"), log=lambda *_: None)
    export(glossy_asset, glb_path, ExportConfig(format="glb-splat"), log=lambda *_: None)
    cli = [shutil.which("node") or "node", str(npm_packages / "node_modules/@playcanvas/splat-transform/bin/cli.mjs")]
    done = subprocess.run(cli + ["-q", str(ply_path), str(theirs_path)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    theirs_gltf, theirs, _ = read_glb(theirs_path)
    _, ours, _ = read_glb(glb_path)
    assert theirs_gltf.asset.generator.startswith("splat-transform") and theirs_gltf.extensionsUsed == [EXT]
    assert sorted(theirs) == sorted(ours) and len(theirs["POSITION"]) == len(ours["POSITION"])
    flip = np.array([-1.0, -1.0, 1.0])
    np.testing.assert_allclose(theirs["POSITION"] * flip, ours["POSITION"], atol=1e-6)
    # a turn by pi about z, q_z = (0, 0, 1, 0), times ours (identity): (0, 0, 1, ~0)
    np.testing.assert_allclose(theirs[f"{EXT}:ROTATION"], np.tile([0.0, 0.0, 1.0, 0.0], (len(ours["POSITION"]), 1)),
                               atol=1e-6)
    for name in ("SCALE", "OPACITY", "SH_DEGREE_0_COEF_0", "SH_DEGREE_1_COEF_1"):
        np.testing.assert_allclose(theirs[f"{EXT}:{name}"], ours[f"{EXT}:{name}"], rtol=1e-6, atol=1e-7)
    for m in (0, 2):
        np.testing.assert_allclose(-theirs[f"{EXT}:SH_DEGREE_1_COEF_{m}"], ours[f"{EXT}:SH_DEGREE_1_COEF_{m}"],
                                   rtol=1e-6, atol=1e-7)
    assert np.abs(ours[f"{EXT}:SH_DEGREE_1_COEF_0"]).max() > 0.1  # nonzero, so the signs were tested


def playcanvas_image(browser, glb, cameras, i: int, background) -> tuple[np.ndarray, dict]:
    """The PlayCanvas engine's picture of ``glb`` (its container loader, KHR_gaussian_splatting to a gsplat
    component) from camera ``i`` (vitrina's frame, turned into glTF's +Y up), as spark_image draws a PLY."""
    page = browser.new_page(viewport={"width": int(cameras.width[i]), "height": int(cameras.height[i])})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)

    def answer(route):
        name = route.request.url.removeprefix(ORIGIN).split("?")[0]
        path = glb if name == glb.name else (NPM_DIR / name).resolve()
        if path != glb and not path.is_relative_to(NPM_DIR.resolve()) or not path.is_file():
            return route.fulfill(status=404)
        kind = {".js": "text/javascript", ".mjs": "text/javascript", ".html": "text/html"}.get(
            path.suffix, "application/octet-stream")
        route.fulfill(status=200, body=path.read_bytes(), headers={"Content-Type": kind})

    page.route(ORIGIN + "**", answer)
    page.goto(ORIGIN + "playcanvas.html")
    page.wait_for_function("() => window.ready === true")
    turn = np.eye(4)
    turn[:3, :3] = Z_UP_TO_Y_UP
    c2w = turn @ cameras.c2w[i]
    camera = {"c2w": c2w.T.ravel().tolist(), "fy": float(cameras.fy[i]), "width": int(cameras.width[i]),
              "height": int(cameras.height[i])}
    shot = page.evaluate("(args) => window.shot(args)", {"url": glb.name, "camera": camera,
                                                       "background": [float(v) for v in background]})
    page.close()
    assert errors == [], errors
    png = base64.b64decode(shot.pop("png").split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")) / 255.0, shot


def test_playcanvas_draws_the_glb_as_spark_draws_the_ply(browser, splat_packages, glossy_asset, tmp_path):  # noqa: F811
    """PlayCanvas 2.24.3 reads the .glb by its own KHR_gaussian_splatting loader; Spark 2.4.0 the PLY: the
    same picture, view-dependent color included (the glb without its SH terms is far off). At 288x240:
    the test asset's splats (0.3 voxel) are under half a pixel at 96x80, where PlayCanvas drops them."""
    glb, ply, diffuse = tmp_path / "g.glb", tmp_path / "g.ply", tmp_path / "diffuse.glb"
    export(glossy_asset, glb, ExportConfig(format="glb-splat"), log=lambda *_: None)
    export(glossy_asset, ply, ExportConfig(format="splat"), log=lambda *_: None)
    flat = splats_from_asset(glossy_asset, 0, 0.02, None)
    flat.view = None
    write_splat_glb(diffuse, flat)
    asset = read_asset(glossy_asset)
    cams = orbit_cameras(asset.box, 3, 288, 240)
    scores = []
    for i in (0, 1):
        image, shot = playcanvas_image(browser, glb, cams, i, asset.background)
        assert shot["stable"] and shot["gsplatAssets"] == 1 and shot["gsplatComponents"] == 1, shot
        assert object_fraction(image, asset.background) > 0.05
        reference, stable = spark_image(browser, ply, cams, i, asset.background)
        assert stable
        scores.append(psnr(image, reference))
        if i == 0:
            control = psnr(playcanvas_image(browser, diffuse, cams, i, asset.background)[0], reference)
    # measured 33.3 and 30.9 dB; the diffuse-only control 21.8 dB
    assert min(scores) >= 28.0 and control < min(scores) - 5.0, (scores, control)
