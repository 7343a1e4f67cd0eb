"""Export an asset or a trained run to files other tools open: a GLB mesh (marching cubes, vertex
colors, simplified) or a PLY point cloud.

    from vitrina.export import ExportConfig, export
    export("scene.vitrina", "scene.glb", ExportConfig(format="glb", faces=100_000))
"""
from vitrina.export.export import FORMATS, Z_UP_TO_Y_UP, ExportConfig, export, mesh_from_volume
from vitrina.export.volume import DensityVolume, load_volume

__all__ = ["FORMATS", "Z_UP_TO_Y_UP", "DensityVolume", "ExportConfig", "export", "load_volume", "mesh_from_volume"]
