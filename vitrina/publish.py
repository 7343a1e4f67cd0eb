"""``vitrina publish``: an asset as a self-contained static web page, for any static host or CDN.

The folder holds the viewer's own page (``vitrina/viewer/web/``: the page ``vitrina view`` serves, not a
copy of it), the asset as ``asset.vitrina``, ``poster.png`` (the CPU player's render from the page's
first camera, framed on the product: ``vitrina.viewer.framing``), ``embed.html`` (the ``<iframe>`` to paste) and ``README.txt``. Every URL in it is
relative, so it works at any sub-path; nothing is fetched from elsewhere. What differs from
``vitrina view`` is only the page's config block in ``index.html`` (see ``main.js``: pageOptions) and
its title.

    from vitrina.publish import publish
    publish("scene.vitrina", "site/", title="Watch")
"""
from __future__ import annotations

import html
import json
import shutil
import time
from pathlib import Path

import numpy as np

from vitrina.errors import VitrinaError
from vitrina.outputs import atomic_file, atomic_text, check_folder, make_folder

POSTER_SIZE = (800, 600)  # px: the poster is also the page's backdrop while the asset loads
CONFIG_BLOCK = '<script type="application/json" id="vitrina-config">{}</script>'
TITLE_TAG = "<title>vitrina viewer</title>"


def parse_background(text: str | None) -> list[float] | None:
    """``--background``: ``#rrggbb``, ``#rgb`` (``#`` optional), ``r,g,b`` in [0, 1], or None."""
    if text is None:
        return None
    t = text.strip().lstrip("#")
    if len(t) in (3, 6) and all(c in "0123456789abcdefABCDEF" for c in t):
        t = "".join(c * 2 for c in t) if len(t) == 3 else t
        return [int(t[i:i + 2], 16) / 255 for i in (0, 2, 4)]
    try:
        values = [float(v) for v in t.split(",")]
    except ValueError:
        values = []
    if len(values) != 3 or not all(0.0 <= v <= 1.0 for v in values):
        raise VitrinaError(f"--background {text}: give a color as #rrggbb or r,g,b in [0, 1]")
    return values


def page_files() -> list[Path]:
    """The viewer's page files, exactly those ``vitrina view`` serves."""
    from vitrina.viewer.server import CONTENT_TYPES, WEB_DIR

    return [p for p in sorted(WEB_DIR.iterdir()) if p.is_file() and p.suffix in CONTENT_TYPES]


def index_html(source: str, title: str, config: dict) -> str:
    """The viewer's index.html with ``title`` (escaped) and ``config`` in its config block."""
    if source.count(CONFIG_BLOCK) != 1 or source.count(TITLE_TAG) != 1:
        raise VitrinaError("the viewer's index.html has no config block or title to fill: reinstall vitrina")
    # "<" escaped: no text in the JSON can close the script element
    block = CONFIG_BLOCK.replace("{}", json.dumps(config, separators=(",", ":")).replace("<", "\\u003c"))
    return source.replace(CONFIG_BLOCK, block).replace(TITLE_TAG, f"<title>{html.escape(title)}</title>")


def embed_html(title: str) -> str:
    """A page that shows the snippet to paste and a live preview of it (the iframe, relative here)."""
    t = html.escape(title)
    snippet = (f'<iframe src="https://YOUR-HOST/PATH/TO/THIS/FOLDER/" title="{t}" width="800" height="600"\n'
               '        style="border:0; max-width:100%" allow="xr-spatial-tracking; fullscreen" loading="lazy">\n'
               '</iframe>')
    return f"""<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{t}: embed</title>
<link rel="icon" href="data:,">
</head>
<body style="font: 14px system-ui, sans-serif; margin: 2em">
<p>Paste this into your page, with the address this folder is served from:</p>
<pre id="snippet" style="background: #eee; padding: 1em">{html.escape(snippet)}</pre>
<p>Preview (the same iframe, pointing at this folder):</p>
<iframe id="preview" src="index.html" title="{t}" width="800" height="600" style="border:0; max-width:100%"
        allow="xr-spatial-tracking; fullscreen"></iframe>
</body>
</html>
"""


README = """{title}: a 3D product view made by vitrina publish
{underline}

This folder is a complete static web page: upload it as it is to any static host or CDN
(GitHub Pages, Netlify, S3 / CloudFront, nginx, Apache ...), at any path, e.g.
https://shop.example/products/watch/ . It needs no server code and fetches nothing from elsewhere.

  index.html            the viewer page (open the folder's URL)
  embed.html            the <iframe> snippet to paste into another page, with a preview
  asset.vitrina         the 3D asset ({asset_mib:.1f} MiB); the page downloads it once
  poster.png            a still of the product ({poster_w}x{poster_h}), shown while the asset loads
  *.js, *.css, *.glsl   the viewer's code and shader

Folder size: {folder_mib:.1f} MiB.

Try it here first:  python3 -m http.server 8000 --bind 127.0.0.1   (in this folder, or any folder
above it; then open http://127.0.0.1:8000/ and the path down to this folder). Opening index.html from
disk (file://) works only in browsers that let pages read local files; Chrome and Edge do not.

Hosting notes
- Serve .js as text/javascript (every common host does): the page is made of ES modules.
- Headsets: WebXR ("Enter VR") needs https (or http://localhost); any https host is fine.
- Compression: .vitrina, .js and .glsl compress well with gzip or brotli; let the host do it.
- In an <iframe>, allow="xr-spatial-tracking" lets the page enter VR.

The page opens framed on the product and, with autorotate=1 (the default), turns it slowly (a turn in
40 s) until the visitor touches the page (a click, a drag, the wheel, a key, "Enter VR"); then it stays
still. Moving parts play from the start, looping.

URL options (add to the page's URL, e.g. index.html?autorotate=0&ui=0&scale=0.5)
  autorotate=0   do not turn the product before the visitor touches it
  ui=0           no toolbar or HUD: only the product        hud=1   show the HUD (frame time, LOD)
  scale=0.5      render at a fixed share of the resolution (0.05 to 1; default: adapt to the frame rate)
  play=0         do not play the moving parts from the start (this page plays them: play=1)
  poster=1       show the poster and load the 3D view only on a click (saves the visitor's bandwidth)
  background=ffffff  background color, hex (or r,g,b in 0..1)
This page's defaults: {defaults}.

Events (for analytics): the page fires DOM events on its window, and when it is inside an <iframe>
posts the same to the parent page as a message {{source: "vitrina", type, detail}}:
  vitrina-progress       the asset downloads: detail {{loaded, total}} (bytes)
  vitrina-load           the first frame is on screen: detail {{firstFrameMs (since the page started
                         loading), bytes, width, height, levels, dynamic (names of moving parts)}}
  vitrina-camera-change  the visitor moved the view (at most 4 a second, and once when moves stop):
                         detail {{mode, eye, target, azimuthDeg, elevationDeg, distance}}
  vitrina-enter-vr       a headset session started: detail {{mode: "immersive-vr"}}
  vitrina-exit-vr        it ended
  vitrina-error          the page cannot show the asset: detail {{message}}
In the embedding page:
  window.addEventListener("message", (e) => {{
    if (e.data && e.data.source === "vitrina") console.log(e.data.type, e.data.detail);
  }});
"""


def poster_image(asset, background, size=POSTER_SIZE) -> np.ndarray:
    """The CPU player's render from the page's first camera (framed on the product as main.js frames
    it, for a view of the poster's size), moving parts at time 0: uint8 (H, W, 3)."""
    from vitrina.player import PlayerScene
    from vitrina.player.output import _to_uint8
    from vitrina.viewer.framing import first_camera

    cameras = first_camera(asset, *size)
    if asset.dynamic:
        from vitrina.player.dynamic import AnimatedScene

        scene = AnimatedScene(asset).at(seconds=0.0)
    else:
        scene = PlayerScene.from_asset(asset)
    return _to_uint8(scene.render(cameras, 0, background=background)["rgb"])


def publish(asset_path: Path, out: Path, title: str | None = None, poster: bool = False, autorotate: bool = True,
            background: str | None = None, overwrite: bool = False, max_memory: int | None = None,
            log=print) -> dict:
    """Write the static site for ``asset_path`` into the folder ``out``; returns what was written."""
    from PIL import Image

    from vitrina.asset import read_asset
    from vitrina.memory import check_memory, default_limit
    from vitrina.player.output import render_peak_bytes
    from vitrina.viewer.framing import first_camera
    from vitrina.viewer.server import page_cannot_draw

    asset_path, out = Path(asset_path), Path(out)
    color = parse_background(background)
    check_folder(out, "site", overwrite, inputs=[asset_path])
    asset = read_asset(asset_path)
    problem = page_cannot_draw(asset)
    if problem:
        raise VitrinaError(f"{asset_path}: the viewer cannot draw this asset: {problem}")
    check_memory(render_peak_bytes(asset, first_camera(asset, *POSTER_SIZE), False),
                 max_memory or default_limit(), "rendering the poster", "publish a smaller asset")
    title = title if title is not None else asset_path.stem
    if not title.strip():
        raise VitrinaError("--title is empty: give the product's name")
    start = time.perf_counter()
    image = poster_image(asset, color)
    poster_s = time.perf_counter() - start
    config = {"hud": False, "play": True, "autorotate": autorotate, "poster": poster, "posterImage": "poster.png",
              "background": color}
    make_folder(out, "site", replace=True)
    files = page_files()
    for source in files:
        if source.name != "index.html":
            with atomic_file(out / source.name) as tmp:
                shutil.copyfile(source, tmp)
    with atomic_file(out / "asset.vitrina") as tmp:
        shutil.copyfile(asset_path, tmp)
    with atomic_file(out / "poster.png") as tmp:
        Image.fromarray(image).save(tmp, format="PNG")
    atomic_text(out / "embed.html", embed_html(title))
    index = index_html(next(f for f in files if f.name == "index.html").read_text(encoding="utf-8"), title, config)
    atomic_text(out / "index.html", index)
    shown = {k: config[k] for k in ("autorotate", "poster", "play")}
    defaults = ", ".join(f"{k}={int(v)}" for k, v in shown.items()) + ", hud=0" + \
        (f", background={'%02x%02x%02x' % tuple(round(c * 255) for c in color)}" if color else "")

    def folder_bytes() -> int:
        return sum(p.stat().st_size for p in out.iterdir() if p.is_file())

    facts = dict(title=title, underline="=" * (len(title) + 45), asset_mib=asset_path.stat().st_size / 2 ** 20,
                 poster_w=POSTER_SIZE[0], poster_h=POSTER_SIZE[1], defaults=defaults)
    size = folder_bytes() + len(README.format(folder_mib=0.0, **facts).encode())  # the README counts itself
    atomic_text(out / "README.txt", README.format(folder_mib=size / 2 ** 20, **facts))
    log(f"  poster rendered in {poster_s:.1f} s")
    written = sorted(p.name for p in out.iterdir() if p.is_file())
    return {"asset": str(asset_path), "out": str(out), "title": title, "files": written, "bytes": folder_bytes(),
            "asset_bytes": asset_path.stat().st_size, "poster_seconds": round(poster_s, 2)}
