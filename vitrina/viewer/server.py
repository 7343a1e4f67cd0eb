"""The viewer's HTTP server: the static page files and the one named asset, nothing else.

Every URL is looked up in a fixed table built at start (``routes``); no request path is ever joined
onto a folder, so ``../``, its percent-encoded forms, encoded slashes and absolute paths cannot name
a file outside the table: they get 404 like any other unknown path.
"""
from __future__ import annotations

import errno
import os
import shutil
import socket
import webbrowser
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlsplit

from vitrina.asset import read_asset
from vitrina.errors import VitrinaError

WEB_DIR = Path(__file__).with_name("web")  # package data: the page, its ES modules and the GLSL shader
ASSET_URL = "/asset.vitrina"  # where the page fetches the asset from, whatever the file is called
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".glsl": "text/plain; charset=utf-8"}


@dataclass
class ViewerConfig:
    # loopback only by default: the asset is the user's work; a headset on USB reaches it through
    # `adb reverse tcp:PORT tcp:PORT` (WebXR needs a secure context, which http://localhost is)
    host: str = "127.0.0.1"
    port: int = 8000  # 0: any free port
    open_browser: bool = True


def routes(asset: Path) -> dict[str, tuple[Path, str]]:
    """URL path -> (file, content type) for the viewer's files and the asset."""
    table = {f"/{p.name}": (p, CONTENT_TYPES[p.suffix]) for p in sorted(WEB_DIR.iterdir())
             if p.is_file() and p.suffix in CONTENT_TYPES}
    table["/"] = table["/index.html"]
    table[ASSET_URL] = (Path(asset).resolve(), "application/octet-stream")
    return table


class _Handler(BaseHTTPRequestHandler):
    server: "ViewerServer"
    protocol_version = "HTTP/1.1"

    def do_GET(self):  # noqa: N802 (http.server's naming)
        self._send(body=True)

    def do_HEAD(self):  # noqa: N802
        self._send(body=False)

    def _send(self, body: bool) -> None:
        entry = self.server.routes.get(unquote(urlsplit(self.path).path))
        try:
            f = open(entry[0], "rb") if entry else None
        except OSError:
            f = None  # the asset was moved away while serving: as if it never existed
        if f is None:
            self.send_error(HTTPStatus.NOT_FOUND)
            return
        with f:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", entry[1])
            self.send_header("Content-Length", str(os.fstat(f.fileno()).st_size))
            self.send_header("Cache-Control", "no-cache")  # a re-baked asset shows on reload
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            if body:
                try:
                    shutil.copyfileobj(f, self.wfile)
                except (BrokenPipeError, ConnectionResetError):
                    pass  # the page was closed mid-download

    def log_message(self, format, *args):  # noqa: A002
        pass  # no access log: the terminal shows the URL and nothing else


class ViewerServer(ThreadingHTTPServer):
    daemon_threads = True  # Ctrl-C does not wait for a headset's open connection

    def __init__(self, asset: Path, config: ViewerConfig):
        self.routes = routes(asset)
        self.address_family = socket.AF_INET6 if ":" in config.host else socket.AF_INET
        try:
            super().__init__((config.host, config.port), _Handler)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise VitrinaError(f"port {config.port} is in use: pick another with --port, or --port 0 for any "
                                   "free one") from None
            raise VitrinaError(f"cannot listen on {config.host}:{config.port}: {exc.strerror or exc}") from None

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        if host in ("0.0.0.0", "::"):
            host = "127.0.0.1"  # reachable from this machine; other machines use this machine's address
        return f"http://{f'[{host}]' if ':' in host else host}:{port}/"


def make_server(asset: Path, config: ViewerConfig = ViewerConfig()) -> ViewerServer:
    """A server for ``asset``, validated first so that a bad file fails here in one line, not in the page."""
    asset = Path(asset)
    read_asset(asset)
    return ViewerServer(asset, config)


def serve(asset: Path, config: ViewerConfig = ViewerConfig(), log=print) -> None:
    """Serve the viewer for ``asset`` until Ctrl-C."""
    with make_server(asset, config) as server:
        try:  # Ctrl-C at any moment from here on, even before the first request, is a clean stop
            log(f"viewing {asset} at {server.url}  (Ctrl-C stops)")
            if config.open_browser:
                webbrowser.open(server.url)
            server.serve_forever()
        except KeyboardInterrupt:
            log("stopped")
