"""`vitrina publish`: the static site served by `python -m http.server` from a parent folder at a
sub-path, in headless Chromium (the viewer tests' browser and iwer): the page draws the player's
image, plays the moving parts, turns by itself, fires its analytics events (also across an iframe),
and enters WebXR; the folder's files, relative URLs, escaping and refusals."""
import io
import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from test_viewer import HEADSET, camera_json, dynamic_asset, image_of, iwer_script, object_fraction  # noqa: F401
from vitrina.asset import read_asset
from vitrina.cameras import focal_from_fov
from vitrina.cli import main
from vitrina.evaluate import psnr
from vitrina.outputs import MARKER
from vitrina.player import orbit_cameras
from vitrina.player.dynamic import AnimatedScene
from vitrina.publish import POSTER_SIZE, publish
from vitrina.viewer.framing import FOV_X_DEG, framed_orbit, product_box

AUTOROTATE_RAD_S = 2 * math.pi / 40  # main.js: a turn in 40 s
TITLE = 'Watch </title><script>alert("x")</script> & co'
EVENTS = ("vitrina-progress", "vitrina-load", "vitrina-enter-vr", "vitrina-exit-vr", "vitrina-camera-change",
          "vitrina-error")
# records the page's events (on its window, or as messages from an iframe) before any script runs
RECORDER = ("window.seen = []; for (const t of %s) window.addEventListener(t, (e) => window.seen.push([t, e.detail]));"
            "window.addEventListener('message', (e) => { if (e.data && e.data.source === 'vitrina') "
            "window.seen.push(['message:' + e.data.type, e.data.detail]); });") % json.dumps(EVENTS)


class StaticServer:
    """``python -m http.server`` on 127.0.0.1, a free port, serving ``root``; killed on exit."""

    def __init__(self, root: Path):
        self.proc = subprocess.Popen([sys.executable, "-u", "-m", "http.server", "0", "--bind", "127.0.0.1"],
                                     cwd=root, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)

    def __enter__(self) -> str:
        deadline = time.monotonic() + 20
        line = ""
        while "port" not in line and time.monotonic() < deadline:
            line = self.proc.stdout.readline()
        match = re.search(r"port (\d+)", line)
        if not match:
            self.proc.kill()
            pytest.fail(f"python -m http.server did not start: {line!r}")
        return f"http://127.0.0.1:{match.group(1)}"

    def __exit__(self, *exc):
        self.proc.kill()
        self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def site(dynamic_asset, tmp_path_factory):  # noqa: F811
    """(web root, the site's URL path under it): published into a sub-folder, as on a shop's host."""
    root = tmp_path_factory.mktemp("www")
    out = root / "products" / "watch"
    report = publish(dynamic_asset, out, title=TITLE, log=lambda *_: None)  # autorotate and play: the defaults
    assert report["bytes"] == sum(p.stat().st_size for p in out.iterdir())
    return root, "/products/watch/"


def events(page, kind: str) -> list:
    return [detail for name, detail in page.evaluate("() => window.seen") if name == kind]


def open_site(browser, url, size=(320, 200), init=""):
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    requests = []
    page.on("request", lambda r: requests.append(r.url))
    page.add_init_script(RECORDER + init)
    page.goto(url)
    return page, errors, requests


def test_published_page_draws_plays_turns_and_reports(browser, site, dynamic_asset):  # noqa: F811
    root, path = site
    asset = read_asset(dynamic_asset)
    cams = orbit_cameras(asset.box, 1, 64, 64, elevation_deg=25, distance=3.2)
    reference = AnimatedScene(asset).render(cams, 0, seconds=0.3)["rgb"]
    with StaticServer(root) as origin:
        # a quarter of the resolution on screen: the view turns and plays, so frames never stop (the
        # reference image below is rendered at full resolution all the same)
        page, errors, requests = open_site(browser, origin + path + "?scale=0.25")
        page.wait_for_function("() => window.seen.some(([t]) => t === 'vitrina-load')")
        title = page.title()
        injected = page.evaluate("() => document.querySelectorAll('script').length")
        poster_hidden = page.evaluate("() => document.getElementById('poster').hidden")
        hud = page.evaluate("() => getComputedStyle(document.getElementById('hud')).display")
        first = page.evaluate("() => ({...window.vitrina.viewer.cameraState(), box: window.vitrina.viewer.productBox})")
        # the moving parts play and the view turns by itself: both without any input
        page.wait_for_function("() => window.vitrina.viewer.time > 0.5 && window.vitrina.viewer.controls.azimuth > 0.05")
        assert events(page, "vitrina-camera-change") == []  # autorotation is not the visitor's move
        shot = page.evaluate("([camera]) => { window.vitrina.viewer.setTime(0.3); "
                             "return window.vitrina.renderCamera(camera); }", [camera_json(cams, 0)])
        screen = np.asarray(Image.open(io.BytesIO(page.locator("#view").screenshot())))[..., :3] / 255
        page.mouse.move(250, 100)
        # the clock starts before the read: the page turns on while the reading comes back
        read = time.monotonic()
        before = page.evaluate("() => window.vitrina.viewer.controls.azimuth")
        page.mouse.down()  # autorotation stops here
        drift = math.degrees(AUTOROTATE_RAD_S) * (time.monotonic() - read)
        page.mouse.move(290, 100, steps=4)
        page.mouse.up()
        # the trailing event, once the moves stop, reports where the drag left the orbit: wait for it (a
        # loaded machine draws slowly) and read the orbit with it; autorotation stays off from the press on
        settled = page.wait_for_function(
            "() => { const c = window.vitrina.viewer.controls;"
            " const moved = window.seen.filter(([t]) => t === 'vitrina-camera-change');"
            " const last = moved.length >= 2 && moved[moved.length - 1][1];"
            " return !c.dragging && last && Math.abs(last.azimuthDeg - c.azimuth * 180 / Math.PI) < 1e-9"
            " && !window.vitrina.viewer.autorotate && {after: c.azimuth}; }", timeout=60_000).json_value()
        moved, after = events(page, "vitrina-camera-change"), settled["after"]
        progress, (load,) = events(page, "vitrina-progress"), events(page, "vitrina-load")
        page.close()
    assert errors == []
    assert title == TITLE and injected == 2  # the title escaped: the config block and main.js, no third
    assert poster_hidden and hud == "none"
    # the page opens framed on the product as `vitrina view` does (and as the poster is drawn)
    f = float(focal_from_fov(math.radians(FOV_X_DEG), 320))
    framed = framed_orbit(product_box(asset), f, 320, 200)
    np.testing.assert_allclose(first["box"], product_box(asset), atol=1e-9)
    np.testing.assert_allclose(first["target"], framed["target"], atol=1e-9)
    assert first["distance"] == pytest.approx(framed["distance"], rel=1e-9) and first["elevationDeg"] == pytest.approx(20)
    size = dynamic_asset.stat().st_size
    assert progress[-1] == {"loaded": size, "total": size}
    assert load["bytes"] == size and load["dynamic"] == ["spinner"] and 0 < load["firstFrameMs"] < 60_000
    assert object_fraction(screen, asset.background) > 0.05  # the canvas shows the scene, not a blank page
    assert psnr(image_of(shot), reference) >= 50.0  # the viewer's own image (as test_viewer measures)
    # the drag turned the orbit by 40 px * 0.008 rad from where autorotation had it (which ran on until
    # the button went down, by at most one more frame of 0.1 s), and the last event (once the moves
    # stopped) says where the drag left it
    assert moved[-1]["mode"] == "orbit" and moved[-1]["azimuthDeg"] == pytest.approx(math.degrees(after), abs=1e-9)
    turned, frame = math.degrees(after - before), math.degrees(AUTOROTATE_RAD_S) * 0.1
    assert -math.degrees(40 * 0.008) - 0.01 <= turned <= -math.degrees(40 * 0.008) + drift + frame, (turned, drift)
    assert all(u.startswith(origin + path) for u in requests), requests  # relative URLs: under the sub-path only


def test_published_page_enters_vr_and_reports_through_an_iframe(browser, site, iwer_script):  # noqa: F811
    root, path = site
    with StaticServer(root) as origin:
        page, errors, _ = open_site(browser, origin + path + "?scale=0.5", (320, 180),
                                    "\n" + iwer_script + "\n" + HEADSET)
        page.evaluate("() => window.vitrina.ready")
        page.click("#enter-vr")
        page.wait_for_function("() => window.seen.some(([t]) => t === 'vitrina-enter-vr')")
        shots = page.evaluate("() => window.vitrina.captureVR()")
        page.evaluate("() => window.vitrina.viewer.vr.end()")
        page.wait_for_function("() => window.seen.some(([t]) => t === 'vitrina-exit-vr')")
        page.close()
        # the embed page: its iframe's events reach the parent as messages
        embed, embed_errors, _ = open_site(browser, origin + path + "embed.html", (900, 700))
        embed.wait_for_function("() => window.seen.some(([t]) => t === 'message:vitrina-load')", timeout=60_000)
        kinds = {name for name, _ in embed.evaluate("() => window.seen")}
        embed.close()
        # poster=1: nothing is downloaded before the click
        lazy, lazy_errors, requests = open_site(browser, origin + path + "?poster=1&ui=0")
        lazy.wait_for_selector("#reveal", state="visible")
        toolbar = lazy.evaluate("() => getComputedStyle(document.getElementById('toolbar')).display")
        time.sleep(0.5)
        before = [u for u in requests if u.endswith("asset.vitrina")]
        lazy.click("#reveal")
        lazy.wait_for_function("() => window.seen.some(([t]) => t === 'vitrina-load')")
        lazy.close()
    assert errors == [] and embed_errors == [] and lazy_errors == []
    assert toolbar == "none"
    assert sorted(s["eye"] for s in shots) == ["left", "right"]
    assert {"message:vitrina-progress", "message:vitrina-load"} <= kinds
    assert before == [] and any(u.endswith("asset.vitrina") for u in requests)


def test_site_folder_is_self_contained_and_relative(site, dynamic_asset):  # noqa: F811
    root, path = site
    out = root / path.strip("/")
    names = sorted(p.name for p in out.iterdir())
    web = Path(__file__).parents[1] / "vitrina/viewer/web"
    for source in web.iterdir():  # the viewer's own files, byte for byte, except index.html's config
        if source.name != "index.html":
            assert (out / source.name).read_bytes() == source.read_bytes(), source.name
    assert {MARKER, "README.txt", "embed.html", "index.html", "asset.vitrina", "poster.png"} <= set(names)
    assert (out / "asset.vitrina").read_bytes() == dynamic_asset.read_bytes()
    poster = np.asarray(Image.open(out / "poster.png"))
    assert poster.shape == (POSTER_SIZE[1], POSTER_SIZE[0], 3)
    assert object_fraction(poster / 255, read_asset(dynamic_asset).background) > 0.05
    for name in names:  # no absolute URL the page would fetch: everything is beside index.html
        if name.endswith((".html", ".js", ".css")):
            text = (out / name).read_text()
            assert not re.search(r"""(src|href)=["'](/|https?:)|fetch\(\s*["'`](/|https?:)|import[^;]*from\s*["'](/|https?:)""",
                                 text.replace('src="https://YOUR-HOST', "")), name
    readme = (out / "README.txt").read_text()
    size = sum(p.stat().st_size for p in out.iterdir()) / 2 ** 20
    assert f"Folder size: {size:.1f} MiB" in readme
    assert all(e in readme for e in EVENTS) and "autorotate=1" in readme and "ui=0" in readme


def test_publish_verb_checks_its_output_first_and_refuses_bad_input(dynamic_asset, tmp_path, capsys):  # noqa: F811
    out = tmp_path / "site"
    assert main(["publish", str(dynamic_asset), "-o", str(out), "--background", "#fff", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    config = json.loads(re.search(r'id="vitrina-config">(.*?)</script>', (out / "index.html").read_text()).group(1))
    assert config["background"] == [1.0, 1.0, 1.0] and config["autorotate"] is True and config["play"] is True
    assert summary["title"] == dynamic_asset.stem and "index.html" in summary["files"]
    (out / "index.html").write_text("stale")
    assert main(["publish", str(dynamic_asset), "-o", str(out), "--overwrite", "--no-autorotate"]) == 0  # replaced
    config = json.loads(re.search(r'id="vitrina-config">(.*?)</script>', (out / "index.html").read_text()).group(1))
    assert config["autorotate"] is False
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    bad = tmp_path / "bad.vitrina"
    bad.write_bytes(b"not an asset")
    capsys.readouterr()
    for args in ([str(dynamic_asset), "-o", str(out)],  # exists, no --overwrite
                 [str(dynamic_asset), "-o", str(foreign), "--overwrite"],  # not vitrina's
                 [str(tmp_path / "missing.vitrina"), "-o", str(tmp_path / "a")],
                 [str(bad), "-o", str(tmp_path / "b")],
                 [str(dynamic_asset), "-o", str(tmp_path / "c"), "--background", "orange"],
                 [str(dynamic_asset), "-o", str(tmp_path / "d"), "--title", " "]):
        assert main(["publish", *args]) == 1, args
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 6 and all(e.startswith("vitrina publish: error:") for e in errors), errors
    assert "--overwrite" in errors[0] and "not a folder vitrina wrote" in errors[1] and "VTRN" in errors[3]
    assert "#rrggbb" in errors[4]
    assert (foreign / "notes.txt").read_text() == "keep me" and not (tmp_path / "a").exists()
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists() and not (tmp_path / "d").exists()
