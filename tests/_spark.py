"""Spark (three.js' Gaussian-splat renderer, from npm by tests/splat's lockfile) drawing one splat file in
headless Chromium from one of vitrina's cameras (tests/splat/render.html): shared by tests/test_splat.py,
tests/test_glb_splat.py and bench/splat.py. No pytest here: the bench imports it too.

The page gets its files one of two ways. Without a server, Playwright's route answers every request
(no port to open: the tests' small files). A route's body travels to Chromium inside one DevTools
command, base64-encoded (4/3 of the file), and Chromium's DevTools pipe takes no command over 100 MiB
(``kReceiveBufferSizeForDevTools``: past it, "Connection closed, not enough capacity" and the
connection is gone), so a file over ~75 MiB (about 750 000 splats of SH-degree-1 PLY) never reaches
the page that way. :class:`FileServer` serves tests/splat and the files over HTTP on 127.0.0.1
instead: Spark's worker fetches the file itself, at loopback speed, whatever its size.
"""
from __future__ import annotations

import base64
import contextlib
import fcntl
import functools
import http.server
import io
import json
import os
import shutil
import subprocess
import threading
import time
import urllib.parse
from pathlib import Path

import numpy as np
from PIL import Image

from vitrina.export import Z_UP_TO_Y_UP

NPM_DIR = Path(__file__).with_name("splat")  # package.json + package-lock.json: three, Spark, splat-transform
SPARK = NPM_DIR / "node_modules" / "@sparkjsdev" / "spark" / "dist" / "spark.module.js"
ORIGIN = "http://splat.test/"  # no server: Playwright answers every request from tests/splat or the export
CONTENT_TYPES = {".js": "text/javascript", ".mjs": "text/javascript", ".html": "text/html",
                 ".wasm": "application/wasm"}
ROUTE_BODY_LIMIT = 75 * 2 ** 20  # bytes: base64 of it stays under Chromium's 100 MiB DevTools command
PROGRESS = "spark-progress "  # render.html's console lines about loading and drawing (JSON after it)


@contextlib.contextmanager
def npm_lock(folder: Path):
    """One `npm ci` at a time in ``folder``: pytest-xdist workers share the checkout (a lock on the folder itself)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def npm_install(folder: Path, installed) -> str | None:
    """`npm ci` in ``folder`` from its committed lockfile unless ``installed()`` already holds (checked under
    the lock: another process's install may be under way). Returns why it failed, or None."""
    with npm_lock(folder):
        if installed():
            return None
        if shutil.which("npm") is None:
            return f"npm is missing: install Node.js (Debian: apt-get install npm) for the tests using {folder}"
        done = subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=folder, capture_output=True, text=True)
        if done.returncode:
            return f"npm ci in {folder} failed: {done.stderr.strip().splitlines()[-1:]}"
    return None


def route_files(page, files: dict[str, Path], root: Path = NPM_DIR, origin: str = ORIGIN) -> None:
    """Answer the page's requests under ``origin`` from ``files`` (by name) or the ``root`` folder; 404 else."""
    root = root.resolve()

    def answer(route):
        name = route.request.url.removeprefix(origin).split("?")[0]
        path = files[name] if name in files else (root / name).resolve()
        if name not in files and not path.is_relative_to(root) or not path.is_file():
            return route.fulfill(status=404)
        if path.stat().st_size > ROUTE_BODY_LIMIT:  # would close Chromium's DevTools pipe: fail, do not hang
            return route.fulfill(status=413, body=f"{name}: over {ROUTE_BODY_LIMIT >> 20} MiB, serve it by FileServer")
        kind = CONTENT_TYPES.get(path.suffix, "application/octet-stream")
        route.fulfill(status=200, body=path.read_bytes(), headers={"Content-Type": kind})

    page.route(origin + "**", answer)


class _Handler(http.server.SimpleHTTPRequestHandler):
    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map, **CONTENT_TYPES}

    def __init__(self, *args, files: dict[str, Path], **kwargs):
        self.files = files
        super().__init__(*args, **kwargs)

    def do_GET(self) -> None:
        if self.path.split("?", 1)[0] == "/favicon.ico":  # the browser asks; a 404 would be a console error
            self.send_response(204)
            self.end_headers()
            return
        super().do_GET()

    def translate_path(self, path: str) -> str:
        name = urllib.parse.unquote(path.split("?", 1)[0].split("#", 1)[0]).lstrip("/")
        if name in self.files:
            return str(self.files[name])
        return super().translate_path(path)  # inside the root folder only

    def log_message(self, *args) -> None:  # quiet: the bench prints its own table
        pass


class FileServer:
    """``root`` (tests/splat: render.html, node_modules) and added files over HTTP on 127.0.0.1, from a
    thread of this process: ``with FileServer() as server: server.add(path)`` gives the name to ask for
    under ``server.url``."""

    def __init__(self, root: Path = NPM_DIR):
        self.files: dict[str, Path] = {}
        handler = functools.partial(_Handler, files=self.files, directory=str(root))
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/"
        self.thread = threading.Thread(target=self.httpd.serve_forever, name="spark-files", daemon=True)
        self.thread.start()

    def add(self, path: Path) -> str:
        path = Path(path).resolve()
        name = path.name
        if self.files.get(name, path) != path:
            name = f"{len(self.files)}-{name}"  # two files of one name: the later one renamed
        self.files[name] = path
        return name

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()

    def __enter__(self) -> "FileServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def spark_camera(cameras, i: int) -> dict:
    """Camera ``i`` as render.html takes it: vitrina's frame turned into the file's +Y up, OpenGL c2w."""
    turn = np.eye(4)
    turn[:3, :3] = Z_UP_TO_Y_UP
    c2w = turn @ cameras.c2w[i]
    return {"c2w": c2w.T.ravel().tolist(), "fy": float(cameras.fy[i]), "width": int(cameras.width[i]),
            "height": int(cameras.height[i])}


def decode_png(data_url: str) -> np.ndarray:
    png = base64.b64decode(data_url.split(",", 1)[1])
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")) / 255.0


class SparkPage:
    """One page drawing one splat file with Spark: the file is loaded (fetched, parsed, uploaded) by the
    first :meth:`shot`, and kept for the next ones (one load for every view of a file).

    ``server``: a :class:`FileServer` to fetch from (any size); None: Playwright's route (small files).
    ``progress``: called with each of render.html's progress reports (dicts) as they come."""

    def __init__(self, browser, splat: Path, width: int, height: int, server: FileServer | None = None,
                 progress=None):
        self.page = browser.new_page(viewport={"width": int(width), "height": int(height)})
        self.errors: list[str] = []
        self.reported = 0  # errors up to here came with an earlier shot
        self.last_progress: dict | None = None
        self.progress = progress
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.on("console", self._console)
        if server is None:
            route_files(self.page, {splat.name: splat})
            origin, self.name = ORIGIN, splat.name
        else:
            origin, self.name = server.url, server.add(splat)
        self.page.goto(origin + "render.html")
        self.page.wait_for_function("() => window.ready === true")

    def _console(self, message) -> None:
        if message.type == "error":
            self.errors.append(message.text)
        elif message.text.startswith(PROGRESS):
            with contextlib.suppress(ValueError):
                self.last_progress = json.loads(message.text[len(PROGRESS):])
                if self.progress:
                    self.progress(self.last_progress)

    def shot(self, cameras, i: int, background, timeout_s: float | None = None, frames: int = 200,
             settle_ms: int = 2000) -> dict:
        """Spark's picture from camera ``i``: render.html's result (``stable``, ``frames``, ``times`` (ms a
        frame), ``loadMs`` (0 once loaded), ``numSplats``) with ``image`` (H, W, 3) in [0, 1], ``seconds``
        and ``errors``; after ``timeout_s`` (None: no limit) instead ``{"error": ..., "last_progress": ...}``
        (the page is then of no further use: close it, and the browser, whose GPU process may still be busy)."""
        args = {"url": urllib.parse.quote(self.name), "camera": spark_camera(cameras, i),
                "background": [float(v) for v in background], "frames": int(frames), "settleMs": int(settle_ms)}
        start = time.perf_counter()
        # started, not awaited: the wait below has a timeout that holds even while the page is busy
        self.page.evaluate("(args) => { window.result = undefined; window.shot(args).then("
                           "(r) => { window.result = r; }, (e) => { window.result = { error: String(e) }; }); }", args)
        try:
            self.page.wait_for_function("() => window.result !== undefined", polling=250,
                                        timeout=0 if timeout_s is None else timeout_s * 1000)
            result = self.page.evaluate("() => window.result")
        except Exception as exc:  # playwright's TimeoutError (or the page gone)
            result = {"error": f"no picture after {time.perf_counter() - start:.0f} s ({type(exc).__name__})",
                      "last_progress": self.last_progress}
        errors, self.reported = self.errors[self.reported:], len(self.errors)
        result.update(seconds=round(time.perf_counter() - start, 2), errors=errors)
        if "png" in result:
            result["image"] = decode_png(result.pop("png"))
        return result

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.page.close()


def spark_image(browser, splat: Path, cameras, i: int, background, server: FileServer | None = None
                ) -> tuple[np.ndarray, bool]:
    """Spark's picture of ``splat`` from camera ``i`` (vitrina's frame, turned into the file's +Y up), and
    whether it had settled (two frames alike); a page's error fails it."""
    page = SparkPage(browser, splat, int(cameras.width[i]), int(cameras.height[i]), server)
    try:
        shot = page.shot(cameras, i, background)
    finally:
        page.close()
    assert "error" not in shot and shot["errors"] == [], shot.get("error") or shot["errors"]
    return shot["image"], shot["stable"]
