"""``vitrina view``: a local HTTP server and the static WebGL2 / WebXR page that ray-marches an asset.

The page (``web/``: plain ES modules and one GLSL fragment shader, no build step) runs the player's
algorithm (``vitrina.player.kernel``) per fragment, so each checks the other. Dynamic objects are
animated as ``vitrina.player.dynamic`` animates them: for the time on the page's clock (slider, play /
pause, ``Viewer.setTime``) two extra passes of the same shader resample each object into the static
bricks its region reaches, and the march reads the merged voxels.

    from vitrina.viewer import ViewerConfig, serve
    serve("scene.vitrina", ViewerConfig(port=8000, open_browser=False))
"""
from vitrina.viewer.server import ASSET_URL, WEB_DIR, ViewerConfig, ViewerServer, make_server, serve

__all__ = ["ASSET_URL", "WEB_DIR", "ViewerConfig", "ViewerServer", "make_server", "serve"]
