"""The CPU reference renderer of a ``.vitrina`` asset: brick ray marching with trilinear filtering,
empty-space skipping, early ray termination and LOD blending, the same algorithm as the web viewer.

    from vitrina.asset import read_asset
    from vitrina.player import PlayerScene, RenderConfig, orbit_cameras
    scene = PlayerScene.from_asset(read_asset("scene.vitrina"))
    image = scene.render(orbit_cameras(scene.box, 8), 0)["rgb"]
"""
from vitrina.player.cameras import cameras_from_json, orbit_cameras
from vitrina.player.scene import PlayerScene, RenderConfig, SparseLevel, dequantize_level

__all__ = ["PlayerScene", "RenderConfig", "SparseLevel", "cameras_from_json", "dequantize_level", "orbit_cameras"]
