"""Export an asset or a trained run to files other tools open: a GLB mesh (marching cubes, vertex
colors, simplified), a PLY point cloud, or 3D Gaussian splats (the 3DGS PLY, SPZ, or glTF with
KHR_gaussian_splatting: vitrina.export.splat).

    from vitrina.export import ExportConfig, export
    export("scene.vitrina", "scene.glb", ExportConfig(format="glb", faces=100_000))
"""
from vitrina.export.export import FORMATS, Z_UP_TO_Y_UP, ExportConfig, export, mesh_from_volume
from vitrina.export.volume import DensityVolume, load_volume

__all__ = ["FORMATS", "Z_UP_TO_Y_UP", "DensityVolume", "ExportConfig", "export", "load_volume", "mesh_from_volume"]
