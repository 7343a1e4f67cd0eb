"""The GLB export in Google's <model-viewer> (the 3D web component product pages use; from npm by
tests/mesh's lockfile), in the viewer tests' headless Chromium: it loads without errors, at the
exported mesh's size, and draws the product; compressed by glTF-Transform (meshopt, Draco; the same
lockfile) it is smaller and model-viewer draws the same picture, its decoders served from node_modules."""
import io
import json
import shutil
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from test_splat import glossy_asset, npm_ci  # noqa: F401
from vitrina.evaluate import psnr
from vitrina.export import ExportConfig, export

NPM_DIR = Path(__file__).with_name("mesh")  # package.json + package-lock.json: model-viewer, glTF-Transform
MODEL_VIEWER = NPM_DIR / "node_modules" / "@google" / "model-viewer" / "dist" / "model-viewer.min.js"
GLTF_TRANSFORM = NPM_DIR / "node_modules" / "@gltf-transform" / "cli" / "bin" / "cli.js"
ORIGIN = "http://mesh.test/"  # no server: Playwright answers every request from tests/mesh or the export
TYPES = {".js": "text/javascript", ".cjs": "text/javascript", ".html": "text/html", ".glb": "model/gltf-binary",
         ".wasm": "application/wasm"}


@pytest.fixture(scope="session")
def model_viewer() -> Path:
    """tests/mesh's packages (model-viewer, glTF-Transform), by `npm ci` from the lockfile on first use."""
    npm_ci(NPM_DIR, lambda: MODEL_VIEWER.exists() and GLTF_TRANSFORM.exists())
    return MODEL_VIEWER


def show(browser, glb: Path) -> tuple[dict, np.ndarray, list, list]:
    """model-viewer's load outcome, its picture (H, W, 3) in [0, 1], the page's errors, and any request
    that left the page's origin (there must be none: no CDN)."""
    page = browser.new_page(viewport={"width": 320, "height": 240})
    errors, outside = [], []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)

    def elsewhere(route):
        outside.append(route.request.url)
        route.abort()

    def answer(route):
        name = route.request.url.removeprefix(ORIGIN).split("?")[0]
        path = glb if name == glb.name else (NPM_DIR / name).resolve()
        if path != glb and not path.is_relative_to(NPM_DIR.resolve()) or not path.is_file():
            return route.fulfill(status=404)
        route.fulfill(status=200, body=path.read_bytes(),
                      headers={"Content-Type": TYPES.get(path.suffix, "application/octet-stream")})

    page.route("**/*", elsewhere)  # routes run last-registered first: this one takes what the next does not
    page.route(ORIGIN + "**", answer)
    page.goto(ORIGIN + f"view.html?src={glb.name}")
    outcome = page.evaluate("() => window.outcome")
    shot = settled_picture(page)
    page.close()
    return outcome, shot, errors, outside


def settled_picture(page, wait_s: float = 30.0) -> np.ndarray:
    """model-viewer's picture (H, W, 3) in [0, 1] once two screenshots 0.5 s apart are the same: it fades
    the model in over a few frames after the load, and a loaded machine draws them slowly."""
    def picture():
        return np.asarray(Image.open(io.BytesIO(page.locator("#product").screenshot())).convert("RGB")) / 255.0

    deadline, previous = time.monotonic() + wait_s, picture()
    while time.monotonic() < deadline:
        page.wait_for_timeout(500)
        current = picture()
        if np.array_equal(current, previous):
            return current
        previous = current
    pytest.fail(f"model-viewer's picture still changed after {wait_s:.0f} s")


def drawn(shot: np.ndarray) -> float:
    return float((np.abs(shot - 1.0).sum(-1) > 0.1).mean())  # pixels that are not the white page


def test_glb_export_loads_in_model_viewer(browser, model_viewer, glossy_asset, tmp_path):  # noqa: F811
    glb = tmp_path / "product.glb"
    export(glossy_asset, glb, ExportConfig(format="glb", faces=20_000), log=lambda *_: None)
    mesh = trimesh.load(glb, force="mesh")
    extent = mesh.bounds[1] - mesh.bounds[0]  # metres, +Y up: what model-viewer reports
    outcome, shot, errors, outside = show(browser, glb)
    assert "error" not in outcome and outcome["loaded"] is True, outcome
    size = np.array([outcome["size"][k] for k in "xyz"])
    np.testing.assert_allclose(size, extent, rtol=1e-3)  # the mesh as exported: metres, +Y up
    assert drawn(shot) > 0.05, drawn(shot)
    assert errors == [] and outside == [], (errors, outside)


def glb_json(path: Path) -> dict:
    """The JSON chunk of a binary glTF."""
    data = path.read_bytes()
    length, kind = struct.unpack_from("<II", data, 12)
    assert data[:4] == b"glTF" and kind == 0x4E4F534A
    return json.loads(data[20:20 + length])


def test_compressed_glb_draws_the_same_product_in_model_viewer(browser, model_viewer, glossy_asset, tmp_path):  # noqa: F811
    """`npx @gltf-transform/cli meshopt|draco in.glb out.glb` (docs/exports.md's commands, glTF-Transform's
    defaults): each file is a fraction of the export and model-viewer, with the decoder from
    node_modules (meshoptimizer's, three's Draco), draws it as it draws the uncompressed GLB."""
    glb = tmp_path / "product.glb"
    export(glossy_asset, glb, ExportConfig(format="glb", faces=20_000), log=lambda *_: None)
    outcome, reference, errors, outside = show(browser, glb)
    assert outcome.get("loaded") is True and errors == [] and outside == [], (outcome, errors, outside)
    assert drawn(reference) > 0.05
    node = shutil.which("node") or "node"
    sizes, scores = {"glb": glb.stat().st_size}, {}
    for method, extension in (("meshopt", "EXT_meshopt_compression"), ("draco", "KHR_draco_mesh_compression")):
        out = tmp_path / f"product-{method}.glb"
        done = subprocess.run([node, str(GLTF_TRANSFORM), method, str(glb), str(out)], capture_output=True, text=True,
                              timeout=300)
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        assert extension in glb_json(out).get("extensionsRequired", []), method  # compressed, not just copied
        sizes[method] = out.stat().st_size
        outcome, shot, errors, outside = show(browser, out)
        assert "error" not in outcome and outcome["loaded"] is True, (method, outcome)
        assert errors == [] and outside == [], (method, errors, outside)  # the local decoder, no CDN
        assert drawn(shot) > 0.05, (method, drawn(shot))
        scores[method] = psnr(shot, reference)
    # test mesh (10 308 triangles): 207 168 bytes; meshopt 46 252 (22 %), draco 28 456 (14 %)
    assert sizes["meshopt"] < sizes["glb"] / 3 and sizes["draco"] < sizes["glb"] / 5, sizes
    # positions quantized to 14 bits, colors to 8: measured 60.3 dB (meshopt), 61.1 dB (Draco); a visible
    # change is far below the bound: 8-bit positions, or the export at 2 000 triangles, both 24.7 dB
    assert all(score >= 45.0 for score in scores.values()), scores
