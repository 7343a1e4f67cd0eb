"""The web viewer in a real browser (Debian's chromium, headless, WebGL2 through SwiftShader, driven by
Playwright) against the CPU player on a small lego asset; WebXR through Meta's emulator (iwer, Quest 3);
and the server's path and binding rules, and `vitrina view` itself."""
import base64
import http.client
import json
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from vitrina.asset import read_asset
from vitrina.bake import BakeConfig, bake_run, psnr
from vitrina.cli import main
from vitrina.player import PlayerScene, cameras_from_json, orbit_cameras
from vitrina.train import TrainConfig
from vitrina.train.run import train_run
from vitrina.viewer import ASSET_URL, ViewerConfig, make_server

CHROMIUM = Path("/usr/bin/chromium")
NPM_DIR = Path(__file__).with_name("viewer")  # package.json + package-lock.json: iwer, for the tests only
IWER = NPM_DIR / "node_modules" / "iwer" / "build" / "iwer.js"
BROWSER_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
# iwer plays the headset: a Quest 3 with both eyes, installed before the page's own scripts run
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


@pytest.fixture(scope="session")
def browser():
    if not CHROMIUM.exists():
        pytest.fail("no /usr/bin/chromium: run scripts/system-deps.sh test (make test does)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=str(CHROMIUM), args=BROWSER_ARGS)
        yield chromium
        chromium.close()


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
        page, errors = open_page(browser, server.url + "?scale=1")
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


def test_vr_session_renders_two_eyes_with_the_stereo_offset(browser, lego_asset, iwer_script):
    asset = read_asset(lego_asset)
    player = PlayerScene.from_asset(asset)
    with Served(lego_asset) as server:
        page, errors = open_page(browser, server.url + "?scale=1", (320, 180), iwer_script + "\n" + HEADSET)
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
        page, errors = open_page(browser, server.url, (320, 240))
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
    (json_length,) = struct.unpack_from("<I", data, 12)
    doc = json.loads(data[20:20 + json_length])
    doc["objects"].append(obj)
    text = json.dumps(doc).encode()
    text += b" " * (-(28 + len(text)) % 16)
    binary = data[28 + json_length:]
    head = struct.pack("<4sII", b"VTRN", 1, 28 + len(text) + len(binary)) + struct.pack("<I4s", len(text), b"JSON")
    return head + text + data[20 + json_length:28 + json_length] + binary


def test_unknown_object_kinds_are_listed_not_drawn(browser, lego_asset, tmp_path):
    asset = tmp_path / "with-particles.vitrina"
    asset.write_bytes(with_object(lego_asset.read_bytes(), {"name": "sparkles", "kind": "particles"}))
    assert read_asset(asset).skipped_objects == ["sparkles (particles)"]  # the Python reader agrees
    camera = camera_json(orbit_cameras(read_asset(lego_asset).box, 1, 64, 72), 0)
    shots = []
    for path in (lego_asset, asset):
        with Served(path) as server:
            page, errors = open_page(browser, server.url + "?scale=1")
            page.evaluate("() => window.vitrina.ready")
            shots.append(page.evaluate("camera => window.vitrina.renderCamera(camera)", camera))
            skipped = page.inner_text("#hud-skipped")
            # the time controls exist, idle until dynamic objects are drawn (issue 8)
            idle = page.evaluate("() => ['time', 'play'].map((id) => document.getElementById(id).disabled)")
            page.close()
        assert errors == [] and idle == [True, True]
    assert skipped == "not drawn yet: sparkles (particles)"
    assert shots[0]["rgba"] == shots[1]["rgba"]  # the static scene, byte for byte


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
    proc = subprocess.Popen([sys.executable, "-m", "vitrina", "view", str(lego_asset), "--port", "0", "--no-open"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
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
