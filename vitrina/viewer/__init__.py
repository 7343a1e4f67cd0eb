"""``vitrina view``: a local HTTP server and the static WebGL2 / WebXR page that ray-marches an asset.

The page (``web/``: plain ES modules and one GLSL fragment shader, no build step) runs the player's
algorithm (``vitrina.player.kernel``) per fragment, so each checks the other.

    from vitrina.viewer import ViewerConfig, serve
    serve("scene.vitrina", ViewerConfig(port=8000, open_browser=False))
"""
from vitrina.viewer.server import ASSET_URL, WEB_DIR, ViewerConfig, ViewerServer, make_server, serve

__all__ = ["ASSET_URL", "WEB_DIR", "ViewerConfig", "ViewerServer", "make_server", "serve"]
