"""GLB meshes and PLY point clouds from a density volume.

GLB: marching cubes (scikit-image) on density at ``surface`` times the density of solid matter (the
99.9th percentile of the samples): a trained grid's density is a blurred step, and its half-maximum
is where the surface is however far training went (a fixed absolute level either misses a softly
trained field or bloats a crisp one). Vertex colors from the volume (density-weighted), floaters below
``min_component`` of the triangles dropped and the rest simplified to ``faces`` triangles (open3d
quadric decimation), written by trimesh. glTF is +Y up and metres; vitrina's scenes are +Z up, so
the mesh is turned (x, y, z) -> (x, z, -y) and scaled by nothing (one scene unit = one metre).

PLY: the samples denser than the same iso-level, as points with their color and density, in
vitrina's own frame (+Z up; PLY has no convention).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vitrina.errors import VitrinaError
from vitrina.export.volume import DensityVolume, load_volume
from vitrina.outputs import atomic_file, check_file

FORMATS = ("glb", "ply", "splat", "spz", "glb-splat")
# splat: the 3DGS PLY, spz: Niantic's compressed splats, glb-splat: glTF's KHR_gaussian_splatting (vitrina.export.splat)
SPLAT_FORMATS = ("splat", "spz", "glb-splat")
SUFFIXES = {"glb": ".glb", "ply": ".ply", "splat": ".ply", "spz": ".spz", "glb-splat": ".glb"}
SOLID_PERCENTILE = 99.9  # of the samples: the density inside solid matter, robust to a few hot voxels
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # row vectors: p @ M.T


@dataclass
class ExportConfig:
    format: str = "glb"  # "glb" (mesh), "ply" (point cloud), "splat" / "spz" / "glb-splat" (3D Gaussian splats)
    faces: int = 200_000  # GLB: triangles after simplification (a WebXR page stays fluid below ~500k)
    surface: float = 0.5  # iso-level as a share of the density of solid matter (99.9th percentile)
    iso: float | None = None  # an explicit iso density per scene unit (overrides ``surface``)
    level: int = 0  # asset LOD level to export (0: finest)
    min_component: float = 0.01  # GLB: drop connected pieces with fewer than this share of the triangles
    max_points: int = 2_000_000  # PLY: keep at most this many points (evenly strided)
    max_memory: int | None = None  # bytes the dense volume may take; None: half the machine's RAM
    min_opacity: float = 0.02  # splat: voxels whose alpha (1 - exp(-sigma * voxel)) is below this are left out
    max_splats: int | None = None  # splat: at most this many (coarser LOD levels first, then the faintest dropped)

    def __post_init__(self):
        if self.format not in FORMATS:
            raise VitrinaError(f"unknown export format '{self.format}'; choose one of: {', '.join(FORMATS)}")
        if self.faces < 4:
            raise VitrinaError(f"--faces {self.faces}: give at least 4 triangles")
        if not 0 < self.surface < 1:
            raise VitrinaError(f"--surface {self.surface}: give a value between 0 and 1")


def iso_density(volume: DensityVolume, config: ExportConfig) -> float:
    """Density per scene unit of the surface: ``surface`` x the 99.9th percentile, unless ``iso`` is given."""
    if config.iso is not None:
        return float(config.iso)
    return config.surface * float(np.percentile(volume.sigma, SOLID_PERCENTILE))


def mesh_from_volume(volume: DensityVolume, config: ExportConfig, log=print):
    """(vertices (V, 3) world, faces (F, 3) int, colors (V, 3) in [0, 1], iso density)."""
    import open3d as o3d
    from skimage.measure import marching_cubes

    iso = iso_density(volume, config)
    if not volume.sigma.max() > iso:
        raise VitrinaError(f"no density reaches the iso-level {iso:.3g}: lower --surface or give --iso "
                           f"(the largest density is {volume.sigma.max():.3g})")
    verts, faces, _, _ = marching_cubes(volume.sigma, level=iso, spacing=tuple(volume.spacing))
    verts = verts + volume.origin
    log(f"  marching cubes at density {iso:.3g}: {len(verts)} vertices, {len(faces)} triangles")
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(faces))
    mesh.vertex_colors = o3d.utility.Vector3dVector(volume.color_at(verts))
    clusters, sizes, _ = (np.asarray(x) for x in mesh.cluster_connected_triangles())
    small = sizes[clusters] < config.min_component * len(faces)
    if small.any():
        mesh.remove_triangles_by_mask(small)
        mesh.remove_unreferenced_vertices()
        log(f"  dropped {int((sizes < config.min_component * len(faces)).sum())} floaters "
            f"({int(small.sum())} triangles)")
    if len(mesh.triangles) > config.faces:
        mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=config.faces)
        mesh.remove_degenerate_triangles()
        mesh.remove_unreferenced_vertices()
        log(f"  simplified to {len(mesh.triangles)} triangles")
    # the volume's padding and the decimation can put vertices up to a voxel past the box, where the
    # asset holds nothing (content that the box cuts, e.g. a floor, closes there)
    vertices = np.clip(np.asarray(mesh.vertices), volume.box[0], volume.box[1])
    return vertices, np.asarray(mesh.triangles), np.clip(np.asarray(mesh.vertex_colors), 0, 1), iso


def write_glb(out: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> None:
    """A binary glTF of one mesh with per-vertex RGBA colors, turned +Y up."""
    import trimesh

    rgba = np.concatenate([np.round(colors * 255), np.full((len(colors), 1), 255)], 1).astype(np.uint8)
    mesh = trimesh.Trimesh(vertices @ Z_UP_TO_Y_UP.T, faces, vertex_colors=rgba, process=False)
    from trimesh.exchange.gltf import export_glb

    def sign(tree: dict) -> None:  # the generator names vitrina: what lets --overwrite replace this file
        tree.setdefault("asset", {})["generator"] = "vitrina"

    with atomic_file(out) as tmp:
        tmp.write_bytes(export_glb(trimesh.Scene(mesh), tree_postprocessor=sign))


def write_ply(out: Path, points: np.ndarray, colors: np.ndarray, density: np.ndarray) -> None:
    """A binary PLY point cloud: x, y, z (float32), red, green, blue (uint8), density (float32)."""
    from plyfile import PlyData, PlyElement

    rows = np.empty(len(points), [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
                                  ("blue", "u1"), ("density", "f4")])
    for k, name in enumerate("xyz"):
        rows[name] = points[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        rows[name] = np.round(colors[:, k] * 255)
    rows["density"] = density
    with atomic_file(out) as tmp:  # the comment is what lets --overwrite replace this file
        PlyData([PlyElement.describe(rows, "vertex")], comments=["vitrina point cloud"]).write(str(tmp))


def export(source: Path, out: Path, config: ExportConfig = ExportConfig(), overwrite: bool = False,
           log=print) -> dict:
    """``vitrina export``: an asset or run -> ``out`` (.glb or .ply); returns what was written."""
    source, out = Path(source), Path(out)
    check_file(out, (SUFFIXES[config.format],), overwrite, inputs=[source])
    start = time.perf_counter()
    if config.format in SPLAT_FORMATS:
        from vitrina.export.splat import export_splats

        report = export_splats(source, out, config.level, config.min_opacity, config.max_splats, config.max_memory,
                               fmt=config.format)
        return {"source": str(source), "out": str(out), "format": config.format, **report, "bytes": out.stat().st_size,
                "seconds": round(time.perf_counter() - start, 2)}
    volume = load_volume(source, config.level, config.max_memory)
    log(f"  {source}: {'x'.join(map(str, volume.sigma.shape))} samples, spacing {volume.spacing.min():.4g}")
    report = {"source": str(source), "out": str(out), "format": config.format}
    if config.format == "glb":
        vertices, faces, colors, iso = mesh_from_volume(volume, config, log)
        write_glb(out, vertices, faces, colors)
        report.update(vertices=int(len(vertices)), faces=int(len(faces)), up="+y (glTF); vitrina +z -> glTF +y")
        world = vertices
    else:
        iso = iso_density(volume, config)
        index = np.argwhere(volume.sigma > iso)
        if not len(index):
            raise VitrinaError(f"no density reaches {iso:.3g}: lower --surface or give --iso")
        index = index[::max(1, -(-len(index) // config.max_points))]
        world = volume.points(index)
        write_ply(out, world, volume.rgb[tuple(index.T)], volume.sigma[tuple(index.T)])
        report.update(points=int(len(world)), up="+z (vitrina's frame)")
    report.update(iso_density=round(iso, 4), bounds=[world.min(0).round(4).tolist(), world.max(0).round(4).tolist()],
                  bytes=out.stat().st_size, seconds=round(time.perf_counter() - start, 2))
    return report
