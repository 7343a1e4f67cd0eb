"""The viewer's HTTP server: the static page files and the one named asset, nothing else.

Every URL is looked up in a fixed table built at start (``routes``); no request path is ever joined
onto a folder, so ``../``, its percent-encoded forms, encoded slashes and absolute paths cannot name
a file outside the table: they get 404 like any other unknown path.

A request must name this server in its ``Host`` header (a loopback name, the ``--host`` value, or an
IP address when listening on every interface): a page on another site that re-points its own DNS
name at 127.0.0.1 (DNS rebinding) sends its own name there, and gets 421, never the asset. A fixed
pool of worker threads serves connections in turn, each dropped once idle for ``read_timeout``.

With ``tls`` (``vitrina view --lan``) the same server speaks HTTPS only, with a certificate made on
this machine for the address it listens on (:mod:`vitrina.viewer.tls`); the TLS handshake runs in the
worker, under the same timeout, so a client that stalls in it holds one worker, never the listener.
"""
from __future__ import annotations

import errno
import ipaddress
import os
import queue
import re
import socket
import sys
import threading
import webbrowser
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path
from urllib.parse import unquote, urlsplit

from vitrina.asset import Asset, read_asset
from vitrina.errors import VitrinaError

WEB_DIR = Path(__file__).with_name("web")  # package data: the page, its ES modules and the GLSL shader
ASSET_URL = "/asset.vitrina"  # where the page fetches the asset from, whatever the file is called
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".glsl": "text/plain; charset=utf-8"}
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "[::1]"})
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
# the page's own limits (web/asset.js: MAX_DYNAMIC, MAX_SLOTS, MAX_TEXTURE_3D), checked here at start
MAX_DYNAMIC = 4
MAX_SLOTS = 16
MAX_TEXTURE_3D = 2048
_RANGE = re.compile(r"bytes=(\d*)-(\d*)")
_COPY_CHUNK = 1 << 20


@dataclass
class ViewerConfig:
    # loopback only by default: the asset is the user's work; a headset on USB reaches it through
    # `adb reverse tcp:PORT tcp:PORT` (WebXR needs a secure context, which http://localhost is)
    host: str = "127.0.0.1"
    port: int = 8000  # 0: any free port
    open_browser: bool = True
    read_timeout: float = 15.0  # seconds a connection may sit idle (or stall mid-request) before it is dropped
    tls: bool = False  # HTTPS with a self-signed certificate for ``host`` (an IP address): vitrina view --lan
    tls_dir: Path | None = None  # where that certificate is kept (default: vitrina.viewer.tls.tls_dir())


def routes(asset: Path) -> dict[str, tuple[Path, str]]:
    """URL path -> (file, content type) for the viewer's files and the asset."""
    table = {f"/{p.name}": (p, CONTENT_TYPES[p.suffix]) for p in sorted(WEB_DIR.iterdir())
             if p.is_file() and p.suffix in CONTENT_TYPES}
    table["/"] = table["/index.html"]
    table[ASSET_URL] = (Path(asset).resolve(), "application/octet-stream")
    return table


def _host_name(header: str) -> str | None:
    """The name part of a Host header, lower case, without port or trailing dot; None if malformed."""
    value = header.strip().lower()
    if value.startswith("["):  # an IPv6 literal keeps its brackets, as in a URL
        end = value.find("]")
        name, port = (value[:end + 1], value[end + 1:]) if end > 0 else (None, "")
    else:
        name, _, port = value.partition(":")
        port = f":{port}" if port else ""
    if not name or (port and not re.fullmatch(r":\d{1,5}", port)):
        return None
    return name.rstrip(".")


def _is_ip_literal(name: str) -> bool:
    try:
        ipaddress.ip_address(name.strip("[]"))
    except ValueError:
        return False
    return True


def byte_range(header: str | None, size: int) -> tuple[int, int] | None | str:
    """The (start, end) of a single ``Range: bytes=a-b`` (``a-``, ``-n``) request over ``size`` bytes, end
    exclusive; None to send the whole file (no header, or one this server does not parse: several
    ranges, other units); ``"unsatisfiable"`` when it lies outside the file."""
    match = _RANGE.fullmatch(header.strip()) if header else None
    if match is None or match.group(1) == match.group(2) == "":
        return None
    first, last = match.groups()
    if first == "":  # the last n bytes
        n = int(last)
        return (max(size - n, 0), size) if n > 0 and size > 0 else "unsatisfiable"
    start = int(first)
    if last != "" and int(last) < start:
        return None  # an invalid range (RFC 9110 14.1.1): ignored
    if start >= size:
        return "unsatisfiable"
    return start, size if last == "" else min(int(last) + 1, size)


def page_cannot_draw(asset: Asset) -> str | None:
    """Why the page (web/asset.js) would refuse ``asset`` beyond the format's own rules, or None: its
    extra checks, in the same order, so that ``vitrina view`` refuses at start what the page cannot show."""
    levels = asset.static.levels
    if any(abs(v - (1.0 if i % 5 == 0 else 0.0)) >= 1e-6 for i, v in enumerate(asset.static.transform)):
        return "this viewer draws static objects in world space only (transform must be identity)"
    brick = levels[0].brick_size
    if any(level.brick_size != brick for level in levels):
        return "this viewer needs the same brick size at every level"
    drawn, slots = [], len(levels)
    for obj in asset.dynamic:
        a, b, c, _, d, e, f, _, g, h, i = obj.transform[:11]
        det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
        where = f"dynamic object {obj.name!r}"
        if tuple(obj.transform[12:]) != (0.0, 0.0, 0.0, 1.0) or not det > 1e-12:
            return f"{where}: its transform must be a similarity s*R|t with s > 0 (last row 0 0 0 1)"
        if any(level.brick_size != brick for level in obj.levels):
            return f"{where}: this viewer needs the static object's brick size ({brick}) at every level"
        count = min(len(obj.levels), len(levels))  # static level k reads canonical level min(k, count - 1)
        if len(drawn) < MAX_DYNAMIC and slots + count <= MAX_SLOTS:  # the rest are listed as not drawn
            drawn.append((obj, count))
            slots += count

    def stack(grids):  # renderer.js stacks grids along z of one 3D texture
        return [max(g[0] for g in grids), max(g[1] for g in grids), sum(g[2] for g in grids)]

    sides = {"stacked indirection grid": stack([lv.bricks for lv in levels] +
                                               [lv.bricks for obj, n in drawn for lv in obj.levels[:n]]),
             "stacked skip grid": stack([[n * brick // max(brick >> k, 1) for n in lv.bricks]
                                         for k, lv in enumerate(levels)])}
    if drawn:  # (K, DX, DY, DZ, 3) codes, laid out as [DZ, DY, K * DX]
        shapes = [obj.deformation.displacement.shape for obj, _ in drawn]
        sides["displacement grids"] = stack([[dz, dy, k * dx] for k, dx, dy, dz, _ in shapes])
    for name, size in sides.items():
        if max(size) > MAX_TEXTURE_3D:
            return (f"the {name} would be a {'x'.join(map(str, size))} texture; this viewer draws at most "
                    f"{MAX_TEXTURE_3D} texels a side")
    return None


class _Handler(BaseHTTPRequestHandler):
    server: "ViewerServer"
    protocol_version = "HTTP/1.1"

    def setup(self):
        self.timeout = self.server.read_timeout  # StreamRequestHandler applies it to the socket
        super().setup()

    def do_GET(self):  # noqa: N802 (http.server's naming)
        self._send(body=True)

    def do_HEAD(self):  # noqa: N802
        self._send(body=False)

    def _send(self, body: bool) -> None:
        if not self.server.host_allowed(self.headers.get("Host")):
            self.send_error(HTTPStatus.MISDIRECTED_REQUEST,
                            explain="this viewer answers only requests for its own address (localhost, or --host)")
            return
        entry = self.server.routes.get(unquote(urlsplit(self.path).path))
        try:
            f = open(entry[0], "rb") if entry else None
        except OSError:
            f = None  # the asset was moved away while serving: as if it never existed
        if f is None:
            self.send_error(HTTPStatus.NOT_FOUND)
            return
        with f:
            size = os.fstat(f.fileno()).st_size
            span = byte_range(self.headers.get("Range"), size)
            if span == "unsatisfiable":
                self.send_response(HTTPStatus.REQUESTED_RANGE_NOT_SATISFIABLE)
                self.send_header("Content-Range", f"bytes */{size}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            start, end = span or (0, size)
            self.send_response(HTTPStatus.PARTIAL_CONTENT if span else HTTPStatus.OK)
            self.send_header("Content-Type", entry[1])
            self.send_header("Content-Length", str(end - start))
            if span:
                self.send_header("Content-Range", f"bytes {start}-{end - 1}/{size}")
            self.send_header("Accept-Ranges", "bytes")
            self.send_header("Cache-Control", "no-cache")  # a re-baked asset shows on reload
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            if body:
                self._copy(f, start, end - start)

    def _copy(self, f, start: int, length: int) -> None:
        """Send ``length`` bytes of ``f`` from ``start``; if the file has shrunk meanwhile (a bake still
        writing it), close the connection, so that the page sees a broken download instead of waiting."""
        f.seek(start)
        try:
            while length > 0:
                chunk = f.read(min(length, _COPY_CHUNK))
                if not chunk:
                    self.close_connection = True
                    return
                self.wfile.write(chunk)
                length -= len(chunk)
        except OSError:  # the page was closed mid-download, or stopped reading past the timeout
            self.close_connection = True

    def log_message(self, format, *args):  # noqa: A002
        pass  # no access log: the terminal shows the URL and nothing else


class ViewerServer(HTTPServer):
    """An HTTP server with a fixed pool of worker threads: accepted connections wait in a queue for a
    free worker (socketserver's ThreadingMixIn starts a thread per connection, without bound)."""

    workers = 32
    request_queue_size = 128  # listen backlog: connections the kernel holds until they are accepted

    def __init__(self, asset: Path, config: ViewerConfig):
        self.routes = routes(asset)
        self.read_timeout = config.read_timeout
        bound = config.host.lower()
        self.any_address = bound in WILDCARD_HOSTS
        self.host_names = LOOPBACK_NAMES | {f"[{bound}]" if ":" in bound else bound}
        self.address_family = socket.AF_INET6 if ":" in config.host else socket.AF_INET
        self._connections: queue.SimpleQueue = queue.SimpleQueue()
        self.tls, self.certificate = None, None
        if config.tls:
            from vitrina.viewer.tls import server_context

            if not _is_ip_literal(config.host) or bound in WILDCARD_HOSTS:
                raise VitrinaError(f"HTTPS needs the one IP address to listen on (its certificate names it), "
                                   f"not {config.host!r}")
            self.tls, self.certificate = server_context(config.host, config.tls_dir)
        try:
            super().__init__((config.host, config.port), _Handler)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise VitrinaError(f"port {config.port} is in use: pick another with --port, or --port 0 for any "
                                   "free one") from None
            raise VitrinaError(f"cannot listen on {config.host}:{config.port}: {exc.strerror or exc}") from None
        for n in range(self.workers):  # daemons: Ctrl-C does not wait for a headset's open connection
            threading.Thread(target=self._work, name=f"viewer-worker-{n}", daemon=True).start()

    def host_allowed(self, header: str | None) -> bool:
        name = _host_name(header) if header else None
        return name is not None and (name in self.host_names or (self.any_address and _is_ip_literal(name)))

    def process_request(self, request, client_address):
        self._connections.put((request, client_address))

    def _work(self) -> None:
        while (item := self._connections.get()) is not None:
            request, client_address = item
            try:
                if self.tls is not None:
                    request.settimeout(self.read_timeout)  # a stalled handshake is dropped like an idle client
                    request = self.tls.wrap_socket(request, server_side=True)
                self.finish_request(request, client_address)
            except Exception:  # noqa: BLE001 (one connection's failure must not end its worker)
                self.handle_error(request, client_address)
            finally:
                self.shutdown_request(request)

    def handle_error(self, request, client_address):
        # a client going away, or one not speaking TLS to HTTPS (ssl.SSLError is one), is no error of ours
        if not isinstance(sys.exc_info()[1], OSError):
            super().handle_error(request, client_address)

    def server_close(self):
        super().server_close()
        for _ in range(self.workers):
            self._connections.put(None)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        if host in ("0.0.0.0", "::"):
            host = "127.0.0.1"  # reachable from this machine; other machines use this machine's address
        scheme = "https" if self.tls is not None else "http"
        return f"{scheme}://{f'[{host}]' if ':' in host else host}:{port}/"


def make_server(asset: Path, config: ViewerConfig = ViewerConfig()) -> ViewerServer:
    """A server for ``asset``, validated first (by the format's rules and the page's) so that a file the
    page could not show fails here in one line, not in the browser."""
    asset = Path(asset)
    problem = page_cannot_draw(read_asset(asset))
    if problem:
        raise VitrinaError(f"{asset}: the viewer cannot draw this asset: {problem}")
    return ViewerServer(asset, config)


def serve(asset: Path, config: ViewerConfig = ViewerConfig(), log=print) -> None:
    """Serve the viewer for ``asset`` until Ctrl-C."""
    with make_server(asset, config) as server:
        try:  # Ctrl-C at any moment from here on, even before the first request, is a clean stop
            log(f"viewing {asset} at {server.url}  (Ctrl-C stops)")
            if server.tls is not None:
                from vitrina.viewer.tls import fingerprint, qr_text

                log(qr_text(server.url))
                log(f"open {server.url} in the headset's browser (on the same Wi-Fi), or scan the code; it warns once "
                    f"about the self-signed certificate: accept it if its SHA-256 fingerprint is "
                    f"{fingerprint(server.certificate)}")
            if config.open_browser:
                webbrowser.open(server.url)
            server.serve_forever()
        except KeyboardInterrupt:
            log("stopped")
