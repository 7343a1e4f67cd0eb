"""The GLB export in Google's <model-viewer> (the 3D web component product pages use; from npm by
tests/mesh's lockfile), in the viewer tests' headless Chromium: it loads without errors, at the
exported mesh's size, and draws the product."""
import io
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from test_splat import glossy_asset  # noqa: F401
from vitrina.export import ExportConfig, export

NPM_DIR = Path(__file__).with_name("mesh")  # package.json + package-lock.json: @google/model-viewer
MODEL_VIEWER = NPM_DIR / "node_modules" / "@google" / "model-viewer" / "dist" / "model-viewer.min.js"
ORIGIN = "http://mesh.test/"  # no server: Playwright answers every request from tests/mesh or the export


@pytest.fixture(scope="session")
def model_viewer() -> Path:
    if not MODEL_VIEWER.exists():
        if shutil.which("npm") is None:
            pytest.fail("npm is missing: install Node.js (Debian: apt-get install npm) for the mesh tests")
        done = subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=NPM_DIR, capture_output=True, text=True)
        if done.returncode:
            pytest.fail(f"npm ci in {NPM_DIR} failed: {done.stderr.strip().splitlines()[-1:]}")
    return MODEL_VIEWER


def test_glb_export_loads_in_model_viewer(browser, model_viewer, glossy_asset, tmp_path):  # noqa: F811
    glb = tmp_path / "product.glb"
    export(glossy_asset, glb, ExportConfig(format="glb", faces=20_000), log=lambda *_: None)
    mesh = trimesh.load(glb, force="mesh")
    extent = mesh.bounds[1] - mesh.bounds[0]  # metres, +Y up: what model-viewer reports
    page = browser.new_page(viewport={"width": 320, "height": 240})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)

    def answer(route):
        name = route.request.url.removeprefix(ORIGIN).split("?")[0]
        path = glb if name == "product.glb" else (NPM_DIR / name).resolve()
        if path != glb and not path.is_relative_to(NPM_DIR.resolve()) or not path.is_file():
            return route.fulfill(status=404)
        kind = {".js": "text/javascript", ".html": "text/html", ".glb": "model/gltf-binary"}.get(
            path.suffix, "application/octet-stream")
        route.fulfill(status=200, body=path.read_bytes(), headers={"Content-Type": kind})

    page.route(ORIGIN + "**", answer)
    page.goto(ORIGIN + "view.html")
    outcome = page.evaluate("() => window.outcome")
    page.wait_for_timeout(1000)  # a few frames after the load
    shot = np.asarray(Image.open(io.BytesIO(page.locator("#product").screenshot())).convert("RGB")) / 255.0
    page.close()
    assert "error" not in outcome and outcome["loaded"] is True, outcome
    size = np.array([outcome["size"][k] for k in "xyz"])
    np.testing.assert_allclose(size, extent, rtol=1e-3)  # the mesh as exported: metres, +Y up
    drawn = (np.abs(shot - 1.0).sum(-1) > 0.1).mean()  # pixels that are not the white page
    assert drawn > 0.05, drawn
    assert errors == [], errors
