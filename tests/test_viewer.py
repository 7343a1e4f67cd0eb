"""The web viewer in a real browser (Debian's chromium, headless, WebGL2 through SwiftShader, driven by
Playwright) against the CPU player on a small lego asset and on a tiny analytic asset with a dynamic
object; WebXR through Meta's emulator (iwer, Quest 3); and the server's path and binding rules, and
`vitrina view` itself; the server's Host check, ranges, timeouts and worker pool."""
import base64
import http.client
import io
import json
import math
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from _asset_files import chunk_data, mutations, pack
from vitrina.asset import Asset, Deformation, DynamicObject, StaticObject, asset_bytes, parse_asset, read_asset, \
    write_asset
from vitrina.bake import BakeConfig, bake, bake_run
from vitrina.bake.bake import level_grid, quantize_level
from vitrina.cli import main
from vitrina.evaluate import psnr
from vitrina.player import PlayerScene, SparseLevel, cameras_from_json, orbit_cameras
from vitrina.player.dynamic import AnimatedScene
from vitrina.train import TrainConfig
from vitrina.train.run import train_run
from vitrina.errors import VitrinaError
from vitrina.viewer import ASSET_URL, ViewerConfig, make_server
from vitrina.viewer.server import page_cannot_draw

NPM_DIR = Path(__file__).with_name("viewer")  # package.json + package-lock.json: iwer, for the tests only
IWER = NPM_DIR / "node_modules" / "iwer" / "build" / "iwer.js"
# iwer plays the headset: a Quest 3 with both eyes, installed before the page's own scripts run
# the page turns the product and plays it from the start: tests that read one camera or one time ask it not to
STILL = "autorotate=0&play=0"
HEADSET = ("const device = new IWER.XRDevice(IWER.metaQuest3);"
           "device.installRuntime({forceInstall: true}); device.stereoEnabled = true; window.xrDevice = device;")


@pytest.fixture(scope="session")
def lego_asset(data_dir, tmp_path_factory) -> Path:
    """A small lego asset: 80 steps on 20 views at 32^3 -> 64^3, baked at 96^3 with 3 levels (~1 MiB)."""
    root = tmp_path_factory.mktemp("lego")
    config = TrainConfig(max_steps=80, budget_minutes=2, rays_per_step=1024, resolution_schedule=((0.0, 32), (0.5, 64)))
    train_run(data_dir / "blender_lego_400", root / "run", config, train_views="0:100:5", max_renders=0,
              log=lambda *_: None)
    asset = root / "lego.vitrina"
    bake_run(root / "run", asset, BakeConfig(resolution=96, samples=2, check_views=2, check_size=48), log=lambda *_: None)
    return asset


@pytest.fixture(scope="session")
def iwer_script() -> str:
    """iwer's browser build, installed by `npm ci` from the committed lockfile on first use."""
    if not IWER.exists():
        if shutil.which("npm") is None:
            pytest.fail("npm is missing: install Node.js (Debian: apt-get install npm) for the WebXR tests")
        done = subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=NPM_DIR, capture_output=True, text=True)
        if done.returncode:
            pytest.fail(f"npm ci in {NPM_DIR} failed: {done.stderr.strip().splitlines()[-1:]}")
    return IWER.read_text()


class Served:
    """A viewer server on a free port in a background thread."""

    def __init__(self, asset: Path, **config):
        self.server = make_server(asset, ViewerConfig(port=0, open_browser=False, **config))
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self.server

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


def open_page(browser, url: str, size=(320, 200), init_script: str | None = None):
    """(page, console errors) with the viewer loaded; the errors list keeps filling while the page lives."""
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    if init_script:
        page.add_init_script(init_script)
    page.goto(url)
    return page, errors


def image_of(shot: dict) -> np.ndarray:
    rgba = np.frombuffer(base64.b64decode(shot["rgba"]), np.uint8)
    return rgba.reshape(shot["height"], shot["width"], 4)[..., :3] / 255.0


def camera_json(cameras, i: int) -> dict:
    return {"transform_matrix": cameras.c2w[i].tolist(), "fl_x": float(cameras.fx[i]), "fl_y": float(cameras.fy[i]),
            "cx": float(cameras.cx[i]), "cy": float(cameras.cy[i]), "w": int(cameras.width[i]),
            "h": int(cameras.height[i])}


def object_fraction(image: np.ndarray, background) -> float:
    return float((np.abs(image - np.asarray(background)).sum(-1) > 0.1).mean())


def test_page_renders_the_players_image(browser, lego_asset):
    asset = read_asset(lego_asset)
    player = PlayerScene.from_asset(asset)
    cams = orbit_cameras(asset.box, 4, 180, 216)  # the player's orbit cameras, at a quarter of 720x860
    with Served(lego_asset) as server:
        page, errors = open_page(browser, server.url + "?scale=1&" + STILL)
        assert page.evaluate("() => window.vitrina.ready") is True
        for i in (0, 1):
            shot = page.evaluate("camera => window.vitrina.renderCamera(camera)", camera_json(cams, i))
            ref = player.render(cams, i)
            image = image_of(shot)
            assert object_fraction(image, asset.background) > 0.05  # the lego is in view, not an empty frame
            assert psnr(image, ref["rgb"]) >= 30.0
            # the same algorithm: skipping, termination and LOD take the same samples (float32 vs float64)
            assert shot["samplesPerRay"] == pytest.approx(float(ref["samples"].mean()), rel=0.01)
        # the on-screen frame was drawn too: its HUD reads samples per ray back from the GPU
        page.wait_for_function("() => Number(document.getElementById('hud-samples').textContent) > 0")
        # dynamic resolution: frames costing 40 ms * scale^2, reported as a vsync-locked headset's frame
        # intervals (never under 11.1 ms), settle on the 90 fps target (scale near sqrt(11.1 / 40) = 0.53)
        scales = page.evaluate("""async () => {
            const { DynamicResolution } = await import('./resolution.js');
            const drs = new DynamicResolution(1000 / 90);
            const seen = [];
            for (let i = 0; i < 120; i++) seen.push(drs.update(Math.max(40 * drs.scale ** 2, 1000 / 90)));
            return seen.slice(-30);
        }""")
        page.close()
    assert errors == []
    costs = 40 * np.square(scales)  # ms: within -20% / +15% of the target once settled
    assert 0.8 * 1000 / 90 <= costs.min() and costs.max() <= 1.15 * 1000 / 90


def test_page_renders_view_dependent_color_as_the_player(browser, tmp_path):
    """An asset with view-dependent color (a glossy analytic field): the shader's image is the player's,
    and far from the player's image of the same asset without its view vectors."""
    from _fields import glossy_field

    result = bake(glossy_field(40), BakeConfig(resolution=64, samples=4, check_views=2, check_size=48, levels=2),
                  log=lambda *_: None)
    path = write_asset(tmp_path / "glossy.vitrina", result.asset)
    asset = read_asset(path)
    player = PlayerScene.from_asset(asset)
    diffuse = PlayerScene.from_asset(asset)
    diffuse.has_view = False
    cams = orbit_cameras(asset.box, 3, 96, 80)
    with Served(path) as server:
        page, errors = open_page(browser, server.url + "?scale=1&" + STILL)
        assert page.evaluate("() => window.vitrina.ready") is True
        for i in (0, 1):
            image = image_of(page.evaluate("camera => window.vitrina.renderCamera(camera)", camera_json(cams, i)))
            ref = player.render(cams, i)["rgb"]
            assert object_fraction(image, asset.background) > 0.05
            assert psnr(image, ref) >= 30.0
            assert psnr(image, diffuse.render(cams, i)["rgb"]) <= psnr(image, ref) - 6.0
        page.close()
    assert errors == []


def test_vr_session_renders_two_eyes_with_the_stereo_offset(browser, lego_asset, iwer_script):
    asset = read_asset(lego_asset)
    player = PlayerScene.from_asset(asset)
    with Served(lego_asset) as server:
        page, errors = open_page(browser, server.url + "?scale=1&" + STILL, (320, 180), iwer_script + "\n" + HEADSET)
        page.evaluate("() => window.vitrina.ready")
        page.click("#enter-vr")
        page.wait_for_function("() => window.vitrina.viewer.vr && window.vitrina.viewer.vr.session")
        shots = {s["eye"]: s for s in page.evaluate("() => window.vitrina.captureVR()")}
        ipd = page.evaluate("() => window.xrDevice.ipd")
        page.evaluate("() => window.vitrina.viewer.vr.end()")  # as the headset's own exit does
        page.wait_for_function("() => !window.vitrina.viewer.vr")
        page.close()
    assert errors == []
    assert sorted(shots) == ["left", "right"]
    left, right = (image_of(shots[e]) for e in ("left", "right"))
    assert left.shape == right.shape == (180, 160, 3)  # one half of the canvas per eye
    cams = {e: cameras_from_json(json.dumps(shots[e]["camera"]))[0] for e in shots}
    # the eyes sit one IPD apart along the left eye's x axis (scene units: the scene is shown 1 m across)
    box = np.array(asset.box)
    scene_per_metre = 0.5 * np.linalg.norm(box[1] - box[0]) / 0.5
    offset = cams["right"].c2w[0, :3, 3] - cams["left"].c2w[0, :3, 3]
    np.testing.assert_allclose(offset, cams["left"].c2w[0, :3, 0] * ipd * scene_per_metre, atol=1e-3)
    for eye, image in (("left", left), ("right", right)):
        assert object_fraction(image, asset.background) > 0.01
        own = psnr(image, player.render(cams[eye], 0)["rgb"])
        other = psnr(image, player.render(cams["right" if eye == "left" else "left"], 0)["rgb"])
        assert own >= 30.0
        assert own > other + 5.0  # each image is its own eye's view, not the other's (nor a mono copy)


def test_orbit_and_fly_controls(browser, lego_asset):
    with Served(lego_asset) as server:
        page, errors = open_page(browser, server.url + "?" + STILL, (320, 240))
        page.evaluate("() => window.vitrina.ready")
        state = "() => { const c = window.vitrina.viewer.controls; return [c.eye, c.target, c.forward()]; }"
        eye0, target, _ = page.evaluate(state)
        page.mouse.move(250, 120)  # right of the HUD, above the toolbar
        page.mouse.down()
        page.mouse.move(290, 120, steps=4)  # 40 px right: the scene turns 0.32 rad about +z
        page.mouse.up()
        eye1, target1, forward = page.evaluate(state)
        page.select_option("#mode", "fly")
        page.keyboard.down("w")
        page.wait_for_function("(e) => window.vitrina.viewer.controls.eye[0] !== e[0]", arg=eye1)
        page.keyboard.up("w")
        eye2, _, _ = page.evaluate(state)
        page.close()
    assert errors == []
    eye0, eye1, eye2, target, forward = (np.array(v) for v in (eye0, eye1, eye2, target, forward))
    assert np.allclose(target1, target)
    assert np.linalg.norm(eye1 - target) == pytest.approx(np.linalg.norm(eye0 - target), rel=1e-6)  # an orbit
    turn = np.arctan2(*(eye1 - target)[1::-1]) - np.arctan2(*(eye0 - target)[1::-1])
    assert turn == pytest.approx(-40 * 0.008, abs=1e-6)
    assert eye1[2] == pytest.approx(eye0[2])  # elevation unchanged by a horizontal drag
    step = eye2 - eye1  # W flies along the view direction
    assert np.linalg.norm(step) > 0 and np.dot(step, forward) / np.linalg.norm(step) == pytest.approx(1.0, abs=1e-6)


def with_object(data: bytes, obj: dict) -> bytes:
    """The asset bytes with one more entry in the JSON's objects (a kind from a later format minor)."""
    text, binary = chunk_data(data)
    doc = json.loads(text)
    doc["objects"].append(obj)
    text = json.dumps(doc).encode()
    return pack(text + b" " * (-(28 + len(text)) % 16), binary)


def test_unknown_object_kinds_are_listed_not_drawn(browser, lego_asset, tmp_path):
    asset = tmp_path / "with-particles.vitrina"
    asset.write_bytes(with_object(lego_asset.read_bytes(), {"name": "sparkles", "kind": "particles"}))
    assert read_asset(asset).skipped_objects == ["sparkles (particles)"]  # the Python reader agrees
    camera = camera_json(orbit_cameras(read_asset(lego_asset).box, 1, 64, 72), 0)
    shots = []
    for path in (lego_asset, asset):
        with Served(path) as server:
            page, errors = open_page(browser, server.url + "?scale=1&" + STILL)
            page.evaluate("() => window.vitrina.ready")
            shots.append(page.evaluate("camera => window.vitrina.renderCamera(camera)", camera))
            skipped = page.inner_text("#hud-skipped")
            # the time controls exist, idle: a static asset has nothing to play
            idle = page.evaluate("() => ['time', 'play'].map((id) => document.getElementById(id).disabled)")
            page.close()
        assert errors == [] and idle == [True, True]
    assert skipped == "not drawn: sparkles (particles)"
    assert shots[0]["rgba"] == shots[1]["rgba"]  # the static scene, byte for byte


def analytic_level(fn, box, resolution: int, k: int, brick: int = 8):
    """Level k of a bake at ``resolution`` of the density / color function ``fn(points) -> (sigma, rgb)``
    over ``box``, sampled at the voxel centres, empty bricks dropped, quantized as the bake does."""
    vs, origin, dims, bricks = level_grid(np.asarray(box, np.float64), resolution, k, brick)
    n = np.array(bricks) * brick
    ijk = np.stack(np.meshgrid(*[np.arange(a) for a in n], indexing="ij"), -1)
    sigma, rgb = fn(origin + (ijk + 0.5) * vs)
    rgba = np.concatenate([rgb, np.where((ijk < dims).all(-1), sigma, 0.0)[..., None]], -1)
    rgba = rgba.reshape(bricks[0], brick, bricks[1], brick, bricks[2], brick, 4).transpose(0, 2, 4, 1, 3, 5, 6)
    rgba = rgba.reshape(*bricks, brick ** 3, 4)  # brick voxels x-major
    keep = (rgba[..., 3] > 0).any(-1)
    ind = np.full(bricks, -1, np.int32)
    ind[keep] = np.arange(int(keep.sum()), dtype=np.int32)
    return quantize_level(SparseLevel(vs, origin, dims, brick, ind, rgba[keep].astype(np.float32)), (5, 6, 5), 0.8)


def _ramp(distance, width):  # 0 outside a solid, 1 inside, linear over ``width`` across its surface
    return np.clip(distance / width + 0.5, 0, 1)


def _stand(p):
    """A checkered slab and a green pillar (which the dynamic object's region reaches)."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    slab = np.minimum(np.minimum(0.8 - np.abs(x), 0.8 - np.abs(y)), np.minimum(z + 0.95, -0.55 - z))
    pillar = np.minimum(0.14 - np.hypot(x - 0.45, y - 0.45), np.minimum(z + 0.6, 0.25 - z))
    checker = ((np.floor(2.5 * x) + np.floor(2.5 * y)) % 2)[..., None] > 0
    rgb = np.where(checker, [0.85, 0.8, 0.7], [0.35, 0.3, 0.45])
    return 40 * _ramp(np.maximum(slab, pillar), 0.1), np.where((pillar > -0.05)[..., None], [0.2, 0.6, 0.3], rgb)


def _spinner(p):
    """Object space: a patterned ball and a red nose on +x (so that turning shows)."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    ball = 0.3 - np.sqrt(x * x + y * y + z * z)
    nose = np.minimum(np.minimum(0.15 - np.abs(x - 0.3), 0.08 - np.abs(y)), 0.08 - np.abs(z))
    rgb = np.stack([0.5 + 0.4 * np.sin(9 * x + 1), 0.5 + 0.4 * np.cos(7 * y - 2 * z), 0.5 + 0.4 * np.sin(8 * z + 3 * x)], -1)
    # 14 per object unit: see-through at the edges, so that density (and its / scale) shows in the picture
    return 14 * _ramp(np.maximum(ball, nose), 0.05), np.where((nose > -0.03)[..., None], [0.9, 0.2, 0.1], rgb)


def _rot_z(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def dynamic_asset(tmp_path_factory) -> Path:
    """A tiny asset with a dynamic object, built directly (no training, deterministic, ~20 ms): a stand
    of 2 levels (32^3, 16^3; the LOD band lies across the object from the test camera) and a spinner
    (one canonical level, so static level 1 reads canonical level 0) placed by a similarity (scale 0.75,
    25 degrees about z, a shift), 5 keyframes of displacement grids (7^3: turning 0 -> 1.4 rad and back
    about z while bobbing), color gains per keyframe, a region grid that cuts the ball's top off, and
    loop_hz 0.5 (a 2 s clip)."""
    box = ((-1.0,) * 3, (1.0,) * 3)
    static = StaticObject([analytic_level(_stand, box, 32, k) for k in range(2)], [(2.9, 3.5)])
    object_box = ((-0.5,) * 3, (0.5,) * 3)
    canonical = [analytic_level(_spinner, object_box, 32, 0)]
    grid_box = np.array([[-0.6] * 3, [0.6] * 3])
    ticks = np.linspace(0, 1, 7)
    vertices = grid_box[0] + np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), -1) * (grid_box[1] - grid_box[0])
    # canonical = observed + Δ: a turn by a reads the canonical object turned back by a
    grids = np.stack([vertices @ _rot_z(-a).T - vertices - [0, 0, h]
                      for a, h in zip([0.0, 0.7, 1.4, 0.7, 0.0], [0.0, 0.08, 0.0, -0.08, 0.0])])
    lo, hi = grids.reshape(-1, 3).min(0), grids.reshape(-1, 3).max(0)
    codes = np.round((grids - lo) / (hi - lo) * 255).astype(np.uint8)
    region = np.ones((6, 6, 6), np.uint8)
    region[:, :, 4:] = 0  # the object exists only below z = 0.22 (object units): the ball's cap is cut off
    gain = np.array([[1, 1, 1], [1.3, 0.9, 0.8], [0.8, 1.1, 1.3], [1.2, 1.2, 0.9], [1, 1, 1]], np.float32)
    deformation = Deformation(tuple(map(tuple, grid_box)), codes, tuple(lo), tuple(hi), ((-0.65,) * 3, (0.65,) * 3),
                              region, gain)
    transform = np.eye(4)
    transform[:3, :3] = 0.75 * _rot_z(math.radians(25))
    transform[:3, 3] = [0.05, -0.1, 0.0]
    spinner = DynamicObject(canonical, [], object_box, deformation, (0.0, 2.0), 0.5, "spinner", tuple(transform.ravel()))
    path = tmp_path_factory.mktemp("dynamic") / "spinner.vitrina"
    write_asset(path, Asset(box, (1.0, 1.0, 1.0), static, dynamic=[spinner]))
    return path


def test_page_animates_dynamic_objects_as_the_player_does(browser, dynamic_asset):
    asset = read_asset(dynamic_asset)
    animated = AnimatedScene(asset)
    cams = orbit_cameras(asset.box, 1, 64, 64, elevation_deg=25, distance=3.2)
    times = (0.3, 1.1)  # clip times 0.15 and 0.55: between keyframes 0-1 and 2-3
    refs = {t: animated.render(cams, 0, seconds=t) for t in times}
    with Served(dynamic_asset) as server:
        page, errors = open_page(browser, server.url + "?scale=1&" + STILL)
        assert page.evaluate("() => window.vitrina.ready") is True
        controls = page.evaluate("() => ['time', 'play'].map((id) => document.getElementById(id).disabled)")
        shots = {}
        for t in (*times, times[0] + 2.0):  # the last: one loop later, the first time's picture again
            shots[t] = page.evaluate("([camera, t]) => { window.vitrina.viewer.setTime(t); "
                                     "return window.vitrina.renderCamera(camera); }", [camera_json(cams, 0), t])
        hud = page.inner_text("#hud-time")
        page.click("#play")  # the clock runs: frames advance the time
        page.wait_for_function("() => window.vitrina.viewer.time > 2.4")
        page.click("#play")
        paused = page.evaluate("() => [window.vitrina.viewer.playing, document.getElementById('play').textContent]")
        page.close()
    assert errors == []
    assert controls == [False, False] and paused == [False, "Play"]
    assert hud.startswith(f"{times[0] + 2.0:.2f} s (15%")
    images = {t: image_of(shot) for t, shot in shots.items()}
    for t in times:
        assert object_fraction(images[t], asset.background) > 0.2
        # measured 62.2 dB at both times (SwiftShader's float32 against the player's float64, largest
        # pixel difference 0.002). The bound is well above 30 dB because a viewer that gets one rule
        # wrong still measured 30-41 dB here: no division by the scale 41, no gain 38, every region
        # brick counted as stored 36, no region grid 30-34, canonical level k instead of min(k, 0) 33,
        # no interpolation between keyframes 30.
        assert psnr(images[t], refs[t]["rgb"]) >= 50.0, t
        # skipping counts the region's voxels as occupied at every time: never fewer samples than the
        # player, whose merged levels hold the object only where it is now (measured 10.7 vs 8.7)
        assert shots[t]["samplesPerRay"] >= 0.99 * float(refs[t]["samples"].mean())
    # the time is not ignored: the two times' pictures differ far more than viewer and player do
    # (measured 25.5 dB between the player's two pictures, and between the viewer's 1.1 s and them at 0.3 s)
    assert psnr(refs[times[0]]["rgb"], refs[times[1]]["rgb"]) < 30.0
    assert psnr(images[times[1]], refs[times[0]]["rgb"]) < 30.0
    assert psnr(images[times[0] + 2.0], images[times[0]]) >= 50.0  # the clip loops (measured: identical bytes)


CUBE_CENTRE = np.array([0.35, -0.3, 0.25])


def _cube(p):
    """A cube 0.4 a side off the scene box's centre, two-toned by height (the product of a static asset)."""
    d = 0.2 - np.abs(p - CUBE_CENTRE).max(-1)
    return 40 * _ramp(d, 0.05), np.where((p[..., 2:] > CUBE_CENTRE[2]), [0.8, 0.3, 0.2], [0.2, 0.3, 0.7])


@pytest.fixture(scope="module")
def cube_asset(tmp_path_factory) -> Path:
    """A static asset of one level (64^3) holding only the cube, in the box [-1, 1]^3."""
    box = ((-1.0,) * 3, (1.0,) * 3)
    path = tmp_path_factory.mktemp("cube") / "cube.vitrina"
    write_asset(path, Asset(box, (1.0, 1.0, 1.0), StaticObject([analytic_level(_cube, box, 64, 0)], [])))
    return path


CAMERA_STATE = "() => ({...window.vitrina.viewer.cameraState(), box: window.vitrina.viewer.productBox})"
TURN = "() => [window.vitrina.viewer.controls.azimuth, performance.now(), window.vitrina.viewer.cameraState()]"
TURN_RAD_S = 2 * math.pi / 40  # main.js: a turn in 40 s


def test_page_opens_framed_on_the_product(browser, cube_asset, dynamic_asset):
    """The first view looks at the product's centre from 20 degrees up, the product spanning ~65 % of the
    view's height, as vitrina.viewer.framing computes it: a static asset's content (a cube off the box's
    centre), or a composition's moving object (not its stand)."""
    from vitrina.cameras import focal_from_fov
    from vitrina.viewer.framing import FOV_X_DEG, framed_orbit, product_box

    size = (200, 150)
    f = float(focal_from_fov(math.radians(FOV_X_DEG), size[0]))
    states, frames = {}, {}
    for name, path in (("cube", cube_asset), ("spinner", dynamic_asset)):
        with Served(path) as server:
            page, errors = open_page(browser, server.url + "?scale=1&ui=0&" + STILL, size)
            page.evaluate("() => window.vitrina.ready")
            states[name] = page.evaluate(CAMERA_STATE)
            page.wait_for_function("() => window.vitrina.viewer.sharp")
            frames[name] = np.asarray(Image.open(io.BytesIO(page.locator("#view").screenshot())))[..., :3] / 255
            # STILL: neither the clock nor the turntable runs, frames later
            states[name]["time"], states[name]["later"] = page.evaluate(
                "() => [window.vitrina.viewer.time, window.vitrina.viewer.controls.azimuth]")
            page.close()
        assert errors == []
        asset = read_asset(path)
        python = framed_orbit(product_box(asset), f, *size)
        np.testing.assert_allclose(states[name]["box"], product_box(asset), atol=1e-9)
        np.testing.assert_allclose(states[name]["target"], python["target"], atol=1e-9)
        assert states[name]["distance"] == pytest.approx(python["distance"], rel=1e-9)
        assert states[name]["elevationDeg"] == pytest.approx(20.0) and states[name]["azimuthDeg"] == 0.0
    # the cube: the look-at point is its centre (to half a voxel of 1/32), and it fills 55-75 % of the
    # first frame's height, centred in it
    cube = states["cube"]
    assert np.linalg.norm(np.array(cube["target"]) - CUBE_CENTRE) < 0.02
    mask = (np.abs(frames["cube"] - 1.0).sum(-1) > 0.1)
    rows, cols = np.nonzero(mask)
    assert 0.55 <= (rows.max() - rows.min() + 1) / size[1] <= 0.75
    assert abs(0.5 * (rows.max() + rows.min()) / size[1] - 0.5) < 0.05
    assert abs(0.5 * (cols.max() + cols.min()) / size[0] - 0.5) < 0.05
    assert 0.1 < mask.mean() < 0.5
    # the spinner (object space: the ball of radius 0.3 and its nose to x = 0.45, cut off above z = 0.22;
    # placed at scale 0.75, 25 degrees about z, shifted by (0.05, -0.1, 0)): its centre, not the stand's
    centre = 0.75 * _rot_z(math.radians(25)) @ np.array([0.075, 0.0, -0.04]) + [0.05, -0.1, 0.0]
    assert np.linalg.norm(np.array(states["spinner"]["target"]) - centre) < 0.03
    assert all(s["time"] == 0.0 and s["later"] == 0.0 for s in states.values())


def test_page_turns_the_product_until_touched(browser, cube_asset):
    """A turn in 40 s about the vertical through the product's centre, without input; a pointer press
    stops it for good (?autorotate=0 never starts it: test_page_opens_framed_on_the_product)."""
    with Served(cube_asset) as server:
        page, errors = open_page(browser, server.url + "?play=0", (160, 120))
        page.evaluate("() => window.vitrina.ready")
        a0, t0, s0 = page.evaluate(TURN)
        time.sleep(1.5)
        a1, t1, s1 = page.evaluate(TURN)
        page.mouse.click(80, 60)  # a press and a release, no move
        a2, _, _ = page.evaluate(TURN)
        time.sleep(1.0)
        a3, _, s3 = page.evaluate(TURN)
        page.close()
    assert errors == []
    turned, elapsed = a1 - a0, (t1 - t0) / 1000
    # frames count at most 0.1 s each (a slow machine turns less), and the readings fall between frames:
    # at most one frame's turn more than the time between them
    assert 0.3 * TURN_RAD_S * elapsed < turned <= TURN_RAD_S * (elapsed + 0.1) + 1e-9, (turned, elapsed)
    for s in (s1, s3):  # about the vertical through the framed centre: target, distance, height kept
        np.testing.assert_allclose(s["target"], s0["target"], atol=1e-12)
        assert s["distance"] == s0["distance"] and s["eye"][2] == pytest.approx(s0["eye"][2], abs=1e-12)
    assert a3 == a2  # not a radian more after the press


def test_page_plays_the_product_from_the_start(browser, dynamic_asset):
    """Without a click the clock runs (the button offers to pause) as the view turns; a key press stops
    the turning, not the clock."""
    with Served(dynamic_asset) as server:
        page, errors = open_page(browser, server.url + "?scale=0.25", (160, 120))
        page.evaluate("() => window.vitrina.ready")
        page.wait_for_function("() => window.vitrina.viewer.time > 0.4 && window.vitrina.viewer.controls.azimuth > 0")
        t, slider, button, hud = page.evaluate(
            "() => { const v = window.vitrina.viewer, $ = (id) => document.getElementById(id);"
            " return [v.time, Number($('time').value), $('play').textContent, $('hud-time').textContent]; }")
        page.keyboard.press("x")
        a0, _, _ = page.evaluate(TURN)
        time.sleep(0.5)
        a1, _, _ = page.evaluate(TURN)
        later = page.evaluate("() => window.vitrina.viewer.time")
        page.close()
    assert errors == []
    assert button == "Pause" and hud.startswith(f"{t:.2f} s") and slider == pytest.approx(t % 2.0, abs=0.01)
    assert a1 == a0 and later > t

def test_a_bad_file_shows_a_message(browser, lego_asset, tmp_path):
    asset = tmp_path / "scene.vitrina"
    shutil.copy(lego_asset, asset)
    with Served(asset) as server:  # valid at start: the server checks the file before it serves
        asset.write_bytes(lego_asset.read_bytes()[:-100])  # then damaged, as by a bake still writing it
        page, _ = open_page(browser, server.url)
        page.wait_for_selector("#status.error")
        message = page.inner_text("#status-text")
        page.close()
    assert message.startswith("Cannot show this asset: the header says") and "truncated" in message


def _get(server, path: str, method: str = "GET") -> tuple[int, bytes, str]:
    conn = http.client.HTTPConnection(*server.server_address[:2], timeout=10)
    conn.putrequest(method, path, skip_accept_encoding=True)  # the path exactly as given, no normalisation
    conn.endheaders()
    response = conn.getresponse()
    body = response.read()
    conn.close()
    return response.status, body, response.getheader("Content-Type", "")


def test_server_serves_the_viewer_and_the_asset_only(lego_asset, tmp_path):
    with Served(lego_asset) as server:
        status, body, kind = _get(server, "/")
        assert status == 200 and b'<script type="module" src="main.js">' in body and kind.startswith("text/html")
        status, body, kind = _get(server, "/main.js?v=1")
        assert status == 200 and kind.startswith("text/javascript")  # ES modules need a JavaScript type
        status, body, _ = _get(server, ASSET_URL)
        assert status == 200 and body == lego_asset.read_bytes()
        status, body, _ = _get(server, ASSET_URL, "HEAD")
        assert status == 200 and body == b""
        for path in ["/../pyproject.toml", "/..%2fserver.py", "/%2e%2e/%2e%2e/etc/passwd", "/%2E%2E%2F%2E%2E%2Fetc%2Fpasswd",
                     "/etc/passwd", "//etc/passwd", "/%2fetc%2fpasswd", "http://127.0.0.1/../etc/passwd",
                     "/main.js/../../server.py", "/..\\server.py", "/server.py", "/__init__.py", "/web/index.html",
                     "/" + lego_asset.name, str(lego_asset), "/" + str(lego_asset), "/%00", "/index.html%00.js"]:
            assert _get(server, path)[0] == 404, path
        assert _get(server, "/", "POST")[0] == 501


def _other_address() -> str | None:
    """A non-loopback IPv4 address of this machine, if it has one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))  # no packet is sent: this only picks the outgoing interface
            address = s.getsockname()[0]
        except OSError:
            return None
    return None if address.startswith("127.") else address


def test_server_binds_loopback_unless_told(lego_asset):
    with Served(lego_asset) as server:
        assert server.server_address[0] == "127.0.0.1" and server.url.startswith("http://127.0.0.1:")
        other = _other_address()
        if other is not None:  # this machine's LAN address does not reach a loopback-only server
            with pytest.raises(OSError):
                socket.create_connection((other, server.server_address[1]), timeout=2).close()
    with Served(lego_asset, host="0.0.0.0") as server:
        assert server.server_address[0] == "0.0.0.0"
        other = _other_address() or "127.0.0.1"
        socket.create_connection((other, server.server_address[1]), timeout=2).close()


def test_view_verb_prints_the_url_and_stops_on_ctrl_c(lego_asset, tmp_path, capsys):
    # Ctrl-C as a terminal delivers it: a runner started in the background (`cmd &` in a script) passes
    # SIGINT ignored to its children, and Python then keeps ignoring it, so the child gets the default back
    proc = subprocess.Popen([sys.executable, "-m", "vitrina", "view", str(lego_asset), "--port", "0", "--no-open"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = proc.stdout.readline()
        url = line.split(" at ")[1].split()[0]
        host, port = url.removeprefix("http://").rstrip("/").split(":")
        conn = http.client.HTTPConnection(host, int(port), timeout=10)
        conn.request("GET", ASSET_URL)
        assert conn.getresponse().read() == lego_asset.read_bytes()
        conn.close()
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    assert host == "127.0.0.1"
    assert proc.returncode == 0 and "stopped" in out and "Traceback" not in err
    # bad input: one line and a non-zero exit
    assert main(["view", str(tmp_path / "missing.vitrina"), "--no-open"]) == 1
    bad = tmp_path / "bad.vitrina"
    bad.write_bytes(b"not an asset")
    assert main(["view", str(bad), "--no-open"]) == 1
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        assert main(["view", str(lego_asset), "--no-open", "--port", str(taken.getsockname()[1])]) == 1
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 3 and "no asset at" in errors[0] and "VTRN" in errors[1] and "is in use" in errors[2]


def _request(server, path: str = "/", host: str | None = None, headers: dict | None = None):
    """(status, response, body) of one GET; ``host`` replaces the Host header http.client would send."""
    conn = http.client.HTTPConnection(*server.server_address[:2], timeout=10)
    conn.putrequest("GET", path, skip_host=host is not None, skip_accept_encoding=True)
    for key, value in ({"Host": host} if host is not None else {}).items() | (headers or {}).items():
        conn.putheader(key, value)
    conn.endheaders()
    response = conn.getresponse()
    body = response.read()
    conn.close()
    return response.status, response, body


def test_server_answers_only_requests_for_its_own_names(dynamic_asset):
    with Served(dynamic_asset) as server:
        port = server.server_address[1]
        for host in (f"localhost:{port}", "localhost", f"127.0.0.1:{port}", f"[::1]:{port}", "LocalHost."):
            assert _request(server, ASSET_URL, host)[0] == 200, host
        # DNS rebinding: another site's name pointed at 127.0.0.1 arrives with that name
        for host in ("evil.example", f"evil.example:{port}", f"localhost.evil.example:{port}", "127.0.0.1.nip.io",
                     "192.168.1.5", "", "localhost:http", "[::1"):
            status, _, body = _request(server, ASSET_URL, host)
            assert status == 421 and b"VTRN" not in body, host
    with Served(dynamic_asset, host="0.0.0.0") as server:  # other machines reach it by this one's address
        assert _request(server, "/", "192.168.1.5:8000")[0] == 200
        assert _request(server, "/", "evil.example:8000")[0] == 421


def test_server_answers_byte_ranges(dynamic_asset):
    data = dynamic_asset.read_bytes()
    n = len(data)
    with Served(dynamic_asset) as server:
        for header, (a, b) in {"bytes=0-99": (0, 100), "bytes=100-": (100, n), "bytes=-16": (n - 16, n),
                               f"bytes={n - 1}-{n + 50}": (n - 1, n)}.items():
            status, response, body = _request(server, ASSET_URL, headers={"Range": header})
            assert status == 206 and body == data[a:b], header
            assert response.getheader("Content-Range") == f"bytes {a}-{b - 1}/{n}"
        for header in (f"bytes={n}-", "bytes=-0"):
            status, response, body = _request(server, ASSET_URL, headers={"Range": header})
            assert status == 416 and body == b"" and response.getheader("Content-Range") == f"bytes */{n}", header
        # what this server does not parse (several ranges, other units, an invalid range) gets the whole file
        for header in ("bytes=0-1,5-6", "items=0-1", "bytes=50-10", "bytes=x-"):
            status, response, body = _request(server, ASSET_URL, headers={"Range": header})
            assert status == 200 and body == data and response.getheader("Accept-Ranges") == "bytes", header


def test_server_drops_idle_clients_and_serves_others_meanwhile(dynamic_asset):
    with Served(dynamic_asset, read_timeout=1.0) as server:
        address = server.server_address[:2]
        idle = socket.create_connection(address, timeout=10)  # connects, sends nothing
        slow = socket.create_connection(address, timeout=10)
        slow.sendall(b"GET / HTTP/1.1\r\nHost: localhost\r\n")  # never ends its headers
        kept = http.client.HTTPConnection(*address, timeout=10)  # keep-alive after one answer
        kept.request("GET", "/")
        kept.getresponse().read()
        start = time.perf_counter()
        assert _request(server, "/")[0] == 200  # served meanwhile
        assert idle.recv(1) == b"" and slow.recv(1) == b"" and kept.sock.recv(1) == b""  # closed by the server
        elapsed = time.perf_counter() - start
        for s in (idle, slow):
            s.close()
        kept.close()
    assert 0.5 < elapsed < 3.0  # dropped by the timeout, not at once


def test_server_serves_200_concurrent_requests(dynamic_asset):
    sizes = {"/": len((Path(__file__).parents[1] / "vitrina/viewer/web/index.html").read_bytes()),
             ASSET_URL: dynamic_asset.stat().st_size}
    with Served(dynamic_asset) as server:
        def get(i: int) -> tuple[int, bool]:
            path = ASSET_URL if i % 2 else "/"
            conn = http.client.HTTPConnection(*server.server_address[:2], timeout=30)
            conn.request("GET", path)
            response = conn.getresponse()
            ok = len(response.read()) == sizes[path]
            conn.close()
            return response.status, ok

        start = time.perf_counter()
        with ThreadPoolExecutor(max_workers=200) as clients:  # all 200 at once
            results = list(clients.map(get, range(200)))
        elapsed = time.perf_counter() - start
        workers = sum(t.name.startswith("viewer-worker-") for t in threading.enumerate())
    assert results.count((200, True)) == 200 and elapsed < 30.0, (results, elapsed)
    assert workers >= server.workers  # the fixed pool (and no thread per connection beyond it)


def undrawable_assets(dynamic_asset: Path) -> dict[str, tuple[Asset, str]]:
    """Assets the format allows but the page cannot draw, and a word of the reason."""
    from vitrina.asset import QuantizedLevel

    cases = {}
    shifted = read_asset(dynamic_asset)
    shifted.static.transform = tuple(np.array([[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]).ravel())
    cases["static transform"] = shifted, "world space only"
    box = ((-1.0,) * 3, (1.0,) * 3)
    mixed = Asset(box, (1.0,) * 3, StaticObject([analytic_level(_stand, box, 32, 0),
                                                 analytic_level(_stand, box, 32, 1, brick=4)], [(2.9, 3.5)]))
    cases["brick sizes"] = mixed, "same brick size"
    # a tall thin level of 1-voxel bricks: its indirection grid stacks 2049 deep
    column = QuantizedLevel(1.0, (0.0, 0.0, 0.0), (1, 1, 2049), 1, np.zeros((1, 1, 2049), np.int32),
                            np.zeros((1, 1, 1, 1), np.uint16), np.full((1, 1, 1, 1), 9, np.uint8))
    cases["tall"] = Asset(((0.0,) * 3, (1.0, 1.0, 2049.0)), (1.0,) * 3, StaticObject([column], [])), "2049 texture"
    long_clip = read_asset(dynamic_asset)
    d = long_clip.dynamic[0].deformation
    d.displacement = np.zeros((64, 33, 2, 2, 3), np.uint8)  # 64 keyframes of 33 slices: 2112 deep
    d.gain = None
    cases["keyframes"] = long_clip, "displacement grids"
    mirrored = read_asset(dynamic_asset)
    mirrored.dynamic[0].transform = tuple(np.diag([-1.0, 1.0, 1.0, 1.0]).ravel())
    cases["mirrored"] = mirrored, "similarity"
    return cases


def test_server_refuses_at_start_an_asset_the_page_cannot_draw(dynamic_asset, tmp_path, capsys):
    for name, (asset, words) in undrawable_assets(dynamic_asset).items():
        path = write_asset(tmp_path / f"{name}.vitrina", asset)
        read_asset(path)  # a valid file
        with pytest.raises(VitrinaError, match=f"the viewer cannot draw this asset: .*{words}"):
            make_server(path, ViewerConfig(port=0, open_browser=False))
        assert main(["view", str(path), "--no-open", "--port", "0"]) == 1
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 5 and all("cannot draw" in e for e in errors)


def test_page_reader_agrees_with_the_servers_checks(browser, dynamic_asset):
    """The page's parseAsset and the server's start-up checks (parse_asset + page_cannot_draw) accept and
    refuse the same files: a version 1 file, 90 mutations, and the undrawable assets above."""
    data = dynamic_asset.read_bytes()
    text, binary = chunk_data(data)
    files = [pack(text, binary, version=1), data]
    files += [m for _, m in mutations(np.random.default_rng(5), data, json.loads(text), 90)]
    files += [asset_bytes(asset) for asset, _ in undrawable_assets(dynamic_asset).values()]
    rotten = bytearray(data)
    rotten[len(data) // 2] ^= 0x08
    files.append(bytes(rotten))

    def python_verdict(content: bytes) -> str | None:
        try:
            problem = page_cannot_draw(parse_asset(content, "x"))
        except VitrinaError as exc:
            return str(exc)
        return problem

    with Served(dynamic_asset) as server:
        page, errors = open_page(browser, server.url + "?" + STILL)
        verdicts = page.evaluate("""async (files) => {
            const { parseAsset, AssetError, crc32 } = await import('./asset.js');
            const verdicts = files.map((b64) => {
                const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
                try { parseAsset(bytes.buffer); return null; }
                catch (e) { return [e instanceof AssetError, e.message]; }
            });
            return { verdicts, crc: crc32(new TextEncoder().encode('123456789')) };
        }""", [base64.b64encode(f).decode() for f in files])
        page.close()
    assert verdicts["crc"] == 0xCBF43926  # the CRC-32 check value: the page's table is zlib's
    for i, (content, js) in enumerate(zip(files, verdicts["verdicts"])):
        py = python_verdict(content)
        assert (js is None) == (py is None), (i, js, py)
        if js is not None:
            assert js[0] and "\n" not in js[1], js  # an AssetError line: the page shows it as the reason
            assert ("checksum mismatch" in js[1]) == ("checksum mismatch" in py), (js, py)
    assert verdicts["verdicts"][0] is None and "BIN chunk checksum mismatch" in verdicts["verdicts"][-1][1]
    assert 10 <= verdicts["verdicts"].count(None) <= len(files) - 50  # both outcomes well represented


def test_page_says_so_when_the_download_breaks_off(browser, dynamic_asset, tmp_path):
    with Served(dynamic_asset) as server:
        class BreaksOff(server.RequestHandlerClass):
            def _copy(self, f, start, length):  # half the asset, then the connection closes
                if self.path != ASSET_URL:
                    return super()._copy(f, start, length)
                super()._copy(f, start, length // 2)
                self.close_connection = True

        server.RequestHandlerClass = BreaksOff
        page, _ = open_page(browser, server.url)
        page.wait_for_selector("#status.error")
        broken = page.inner_text("#status-text")
        page.close()
    asset = tmp_path / "scene.vitrina"
    shutil.copy(dynamic_asset, asset)
    with Served(asset) as server:  # valid at start, then a bit rots
        rotten = bytearray(asset.read_bytes())
        rotten[len(rotten) // 2] ^= 0x08
        asset.write_bytes(bytes(rotten))
        page, _ = open_page(browser, server.url)
        page.wait_for_selector("#status.error")
        damaged = page.inner_text("#status-text")
        page.close()
    assert broken.startswith("Cannot show this asset: the download of the asset broke off after"), broken
    assert "reload the page" in broken
    assert damaged.startswith("Cannot show this asset: BIN chunk checksum mismatch"), damaged
