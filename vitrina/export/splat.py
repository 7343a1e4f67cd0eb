"""3D Gaussian splats from an asset or a run: the standard 3DGS PLY (INRIA's layout), read by
SuperSplat / PlayCanvas, Spark (three.js), Babylon.js and the Unity and Unreal splat plug-ins; the
same Gaussians as Niantic's SPZ, or as a binary glTF with Khronos' ``KHR_gaussian_splatting``
(:func:`write_splat_glb`).

One isotropic Gaussian per occupied voxel (density above the level for ``min_opacity``), at the voxel's
centre, standard deviation ``SCALE_PER_VOXEL`` voxel sizes,
opacity ``1 - exp(-sigma * voxel size)`` (the voxel's own alpha along a ray through it), color the
baked RGB (``f_dc = (rgb - 0.5) / C0``). An asset's view-dependent color (docs/asset-format.md:
``sigmoid(logit(c) + a . d)``, d the unit ray direction) becomes degree-1 spherical harmonics by its
first-order expansion at the diffuse color, ``c + c (1 - c) a . d`` (:func:`sh_rest`). Splat viewers expect +Y
up, vitrina is +Z up: positions and the SH directions are turned as the GLB export turns its mesh,
``(x, y, z) -> (x, z, -y)``; one scene unit = one metre.

``max_splats``: an asset's coarser LOD levels are tried first (each 8 voxels merged into one by the
bake), then the faintest splats of the chosen level are dropped until the count fits.
"""
from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path

import numpy as np

from vitrina.errors import VitrinaError
from vitrina.outputs import atomic_file

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
# Gaussian standard deviation in voxel sizes: chosen by Spark's picture against the player's (docs/benchmarks.md);
# below 1/sqrt(2 pi), the width whose footprint covers a voxel's face, as surfaces are several voxels deep
SCALE_PER_VOXEL = 0.3
MAX_OPACITY = 0.995  # a logit needs alpha < 1
SPLAT_BYTES = 4 * 26 + 96  # a file row (17 or 26 float32) and the arrays that build it, per splat
# glb-splat, per splat: the arrays above, then the GLB's buffer (23 float32 and COLOR_0's 4 bytes) and
# pygltflib's copy of it as it packs the file (tracemalloc's peak on the test asset: 327 bytes a splat)
GLB_SPLAT_BYTES = SPLAT_BYTES + 2 * 96
GLB_SPLAT_EXTENSION = "KHR_gaussian_splatting"


class Splats:
    """Gaussians in vitrina's frame (+Z up): ``positions (N, 3)``, ``sigma (N,)`` std dev, ``opacity (N,)``
    in (0, 1), ``rgb (N, 3)`` diffuse color, ``view (N, 9) | None`` the asset's view coefficients."""

    def __init__(self, positions, sigma, opacity, rgb, view=None, voxel_size=0.0, level=0, note=""):
        self.positions, self.sigma, self.opacity, self.rgb, self.view = positions, sigma, opacity, rgb, view
        self.voxel_size, self.level, self.note = voxel_size, level, note

    def __len__(self) -> int:
        return len(self.positions)

    def keep(self, index: np.ndarray) -> "Splats":
        return Splats(self.positions[index], self.sigma[index], self.opacity[index], self.rgb[index],
                      None if self.view is None else self.view[index], self.voxel_size, self.level, self.note)


def density_for(min_opacity: float, voxel_size: float) -> float:
    """The density whose voxel alpha ``1 - exp(-sigma * voxel_size)`` is ``min_opacity``."""
    return -math.log1p(-min_opacity) / voxel_size


def splats_from_level(q, level: int, min_opacity: float) -> Splats:
    """The voxels of one asset level (a QuantizedLevel) denser than ``min_opacity``'s density."""
    from vitrina.player import dequantize_level

    lv = dequantize_level(q)
    b = lv.brick_size
    vs = lv.voxel_size
    stored = np.argwhere(lv.indirection >= 0)
    ids = lv.indirection[tuple(stored.T)]
    sigma = lv.rgba[ids, :, 3]  # (bricks, B^3)
    keep = sigma > density_for(min_opacity, vs)
    brick_of, voxel_of = np.nonzero(keep)
    local = np.stack(np.unravel_index(voxel_of, (b, b, b)), -1)  # brick voxels x-major
    ijk = stored[brick_of] * b + local
    inside = (ijk < np.asarray(lv.dims)).all(1)  # a brick's padding past dims is no voxel
    brick_of, voxel_of, ijk = brick_of[inside], voxel_of[inside], ijk[inside]
    rgba = lv.rgba[ids[brick_of], voxel_of]
    view = None if lv.view is None else lv.view[ids[brick_of], voxel_of]
    opacity = np.minimum(-np.expm1(-rgba[:, 3].astype(np.float64) * vs), MAX_OPACITY)
    return Splats(lv.origin + (ijk + 0.5) * vs, np.full(len(ijk), SCALE_PER_VOXEL * vs), opacity,
                  rgba[:, :3].astype(np.float64), view, vs, level)


def splats_from_asset(path: Path, level: int, min_opacity: float, max_splats: int | None,
                      max_memory: int | None = None, splat_bytes: int = SPLAT_BYTES) -> Splats:
    from vitrina.asset import read_asset
    from vitrina.memory import check_memory, default_limit

    asset = read_asset(path)
    if asset.dynamic:
        raise VitrinaError(f"{path}: splat files hold a static scene; this asset has moving parts "
                           f"({', '.join(o.name for o in asset.dynamic)}): export a static asset")
    levels = asset.static.levels
    if not 0 <= level < len(levels):
        raise VitrinaError(f"--level {level}: this asset has levels 0 to {len(levels) - 1}")
    q = levels[level]
    voxels = q.brick_count * q.brick_size ** 3  # the decoded level, then a row of the file per voxel at most
    check_memory(voxels * (16 + (36 if q.view is not None else 0) + splat_bytes), max_memory or default_limit(),
                 f"exporting level {level} as splats ({voxels} voxels)", "export a coarser --level")
    splats = splats_from_level(q, level, min_opacity)
    while max_splats is not None and len(splats) > max_splats and splats.level + 1 < len(levels):
        splats = splats_from_level(levels[splats.level + 1], splats.level + 1, min_opacity)
        splats.note = f"merged: level {splats.level} of the asset (voxels {2 ** (splats.level - level)}x larger)"
    return splats


def splats_from_run(run: Path, min_opacity: float, max_memory: int | None) -> Splats:
    from vitrina.export.volume import volume_from_run

    volume = volume_from_run(run, max_memory=max_memory)
    vs = float(volume.spacing.max())
    index = np.argwhere(volume.sigma > density_for(min_opacity, vs))
    sigma = volume.sigma[tuple(index.T)].astype(np.float64)
    opacity = np.minimum(-np.expm1(-sigma * vs), MAX_OPACITY)
    return Splats(volume.points(index), np.full(len(index), SCALE_PER_VOXEL * vs), opacity,
                  volume.rgb[tuple(index.T)].astype(np.float64), None, vs, 0)


def fit(splats: Splats, max_splats: int | None) -> Splats:
    """At most ``max_splats``: the most opaque kept (the faintest matter least to any picture)."""
    if max_splats is None or len(splats) <= max_splats:
        return splats
    order = np.argsort(-splats.opacity, kind="stable")[:max_splats]
    kept = splats.keep(np.sort(order))
    kept.note = (splats.note + "; " if splats.note else "") + f"the {len(splats) - max_splats} faintest dropped"
    return kept


def sh_rest(rgb: np.ndarray, view: np.ndarray) -> np.ndarray:
    """Degree-1 SH coefficients (N, 3 channels, 3) in the file's +Y-up frame from vitrina's view vectors,
    by the first-order expansion of ``sigmoid(logit(c) + a . d)`` at the diffuse color: ``c + k a . d``,
    ``k = c (1 - c)`` (a least-squares fit over all directions measured worse against the player: it moves
    the color seen head-on to fit directions no camera sees).

    3DGS: color = 0.5 + C0 f_dc + C1 (-y f_1 + z f_2 - x f_3), (x, y, z) the unit direction from the
    camera in the file's frame, vitrina's (x, y, z) -> (x, z, -y): vitrina's d = (x, -z, y), so
    k a . d = k (a_x x - a_y z + a_z y), and f_1 = -k a_z / C1, f_2 = -k a_y / C1, f_3 = -k a_x / C1."""
    c = np.clip(rgb, 0.001, 0.999)
    k = (c * (1 - c))[..., None]  # (N, 3, 1)
    a = view.reshape(-1, 3, 3)  # per channel (a_x, a_y, a_z)
    return -k * a[..., [2, 1, 0]] / SH_C1


def write_splat_ply(out: Path, splats: Splats) -> None:
    from plyfile import PlyData, PlyElement

    arrays = splat_arrays(splats)
    rest = arrays["shN"].transpose(0, 2, 1).reshape(len(splats), -1)  # channel-major, as INRIA's save_ply
    columns = [("x", arrays["means"][:, 0]), ("y", arrays["means"][:, 1]), ("z", arrays["means"][:, 2])]
    columns += [(f"n{axis}", 0.0) for axis in "xyz"]
    columns += [(f"f_dc_{k}", arrays["sh0"][:, k]) for k in range(3)]
    columns += [(f"f_rest_{i}", rest[:, i]) for i in range(rest.shape[1])]
    columns += [("opacity", arrays["opacities"])] + [(f"scale_{k}", arrays["scales"][:, k]) for k in range(3)]
    columns += [(f"rot_{k}", arrays["quats"][:, k]) for k in range(4)]
    rows = np.zeros(len(splats), [(name, "f4") for name, _ in columns])
    for name, values in columns:
        rows[name] = values
    comments = ["vitrina gaussian splats: +Y up (vitrina's +Z up turned (x, y, z) -> (x, z, -y)), 1 unit = 1 m",
                f"vitrina level {splats.level}, voxel {splats.voxel_size:.6g}, sigma {SCALE_PER_VOXEL} voxel"]
    with atomic_file(out) as tmp:  # the comment is what lets --overwrite replace this file
        PlyData([PlyElement.describe(rows, "vertex")], byte_order="<", comments=comments).write(str(tmp))


def splat_arrays(splats: Splats) -> dict:
    """The file's arrays, in its +Y-up frame: means, log scales, unit quaternions (w first), logit
    opacities, SH DC (N, 3) and the rest (N, coefficients, 3 channels)."""
    from vitrina.export.export import Z_UP_TO_Y_UP

    n = len(splats)
    quats = np.zeros((n, 4), np.float32)
    quats[:, 0] = 1.0  # isotropic Gaussians need no turn
    rest = (np.zeros((n, 0, 3)) if splats.view is None else
            sh_rest(splats.rgb, splats.view).transpose(0, 2, 1))
    return {"means": (splats.positions @ Z_UP_TO_Y_UP.T).astype(np.float32),
            "scales": np.repeat(np.log(splats.sigma)[:, None], 3, 1).astype(np.float32), "quats": quats,
            "opacities": np.log(splats.opacity / (1 - splats.opacity)).astype(np.float32),
            "sh0": ((splats.rgb - 0.5) / SH_C0).astype(np.float32), "shN": rest.astype(np.float32)}


def gzip_with_comment(payload: bytes, comment: str) -> bytes:
    """``payload`` as a gzip member whose header carries ``comment`` (RFC 1952 FCOMMENT), which every
    gzip reader skips: the .spz container is gzip, and this is where vitrina's signature fits."""
    deflate = zlib.compressobj(9, zlib.DEFLATED, -15)
    body = deflate.compress(payload) + deflate.flush()
    header = b"\x1f\x8b\x08\x10" + b"\x00" * 4 + b"\x02\xff" + comment.encode("latin-1") + b"\x00"
    return header + body + struct.pack("<II", zlib.crc32(payload), len(payload) & 0xFFFFFFFF)


def write_splat_spz(out: Path, splats: Splats) -> None:
    """Niantic's SPZ (version 3, the gzip container every SPZ reader opens), encoded by gsply."""
    import gzip
    import tempfile

    import gsply

    from vitrina.outputs import SIGNATURE

    arrays = splat_arrays(splats)
    with tempfile.TemporaryDirectory(dir=Path(out).parent, prefix=".vitrina-spz-") as tmp:
        raw = Path(tmp) / "splats.spz"
        gsply.write_spz(raw, gsply.GSData(**arrays), version=3)
        payload = gzip.decompress(raw.read_bytes())
    with atomic_file(out) as tmp:
        tmp.write_bytes(gzip_with_comment(payload, f"{SIGNATURE} (+Y up, 1 unit = 1 m)"))


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """The sRGB transfer function undone (IEC 61966-2-1), for glTF's linear ``COLOR_0``."""
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def write_splat_glb(out: Path, splats: Splats) -> None:
    """A binary glTF of one ``POINTS`` primitive with Khronos' ``KHR_gaussian_splatting`` (the ellipse
    kernel), built with pygltflib from the arrays the PLY holds (:func:`splat_arrays`), activated as the
    extension wants them: ``POSITION`` (+Y up, metres, as the PLY), ``KHR_gaussian_splatting:ROTATION``
    unit quaternions (x, y, z, w), ``:SCALE`` linear standard deviations (the PLY's ``exp(scale)``),
    ``:OPACITY`` in [0, 1] (the PLY's ``sigmoid(opacity)``), ``:SH_DEGREE_0_COEF_0`` the PLY's ``f_dc``
    and ``:SH_DEGREE_1_COEF_0..2`` (m = -1, 0, 1; RGB each) its ``f_rest``, the same basis and signs as
    3DGS: all float VEC3 / VEC4 / SCALAR. ``COLOR_0`` (unsigned byte, normalized) is the fallback for
    a reader without the extension: the diffuse color decoded to linear, alpha the opacity. Color space
    ``srgb_rec709_display``: vitrina's colors are the photos' sRGB values. The extension goes in
    ``extensionsUsed`` only (a reader without it still has the point cloud); the asset's generator is
    ``vitrina``, which lets ``--overwrite`` replace the file."""
    import pygltflib as gl

    arrays = splat_arrays(splats)
    n = len(splats)
    prefix = f"{GLB_SPLAT_EXTENSION}:"
    diffuse = np.clip(0.5 + SH_C0 * arrays["sh0"].astype(np.float64), 0.0, 1.0)
    opacity = 1.0 / (1.0 + np.exp(-arrays["opacities"].astype(np.float64)))
    color = np.round(np.concatenate([srgb_to_linear(diffuse), opacity[:, None]], 1) * 255).astype(np.uint8)
    columns = [("POSITION", arrays["means"]), ("COLOR_0", color),
               (prefix + "ROTATION", arrays["quats"][:, [1, 2, 3, 0]]),  # the PLY's w first, glTF's w last
               (prefix + "SCALE", np.exp(arrays["scales"].astype(np.float64))),
               (prefix + "OPACITY", opacity), (prefix + "SH_DEGREE_0_COEF_0", arrays["sh0"])]
    columns += [(f"{prefix}SH_DEGREE_1_COEF_{m}", arrays["shN"][:, m]) for m in range(arrays["shN"].shape[1])]
    del arrays, diffuse, color
    kinds = {1: gl.SCALAR, 3: gl.VEC3, 4: gl.VEC4}
    accessors, views, blob = [], [], bytearray()
    for i, (name, values) in enumerate(columns):
        values = np.ascontiguousarray(values if values.dtype == np.uint8 else values.astype("<f4"))
        width = 1 if values.ndim == 1 else values.shape[1]
        views.append(gl.BufferView(buffer=0, byteOffset=len(blob), byteLength=values.nbytes, target=gl.ARRAY_BUFFER))
        accessor = gl.Accessor(bufferView=i, componentType=gl.UNSIGNED_BYTE if values.dtype == np.uint8 else gl.FLOAT,
                               normalized=True if values.dtype == np.uint8 else None, count=n, type=kinds[width])
        if name == "POSITION":  # glTF requires its bounds
            accessor.min, accessor.max = values.min(0).tolist(), values.max(0).tolist()
        accessors.append(accessor)
        blob += values.tobytes()
        blob += b"\0" * (-len(blob) % 4)
        columns[i] = (name, None)
    kernel = {"kernel": "ellipse", "colorSpace": "srgb_rec709_display", "projection": "perspective",
              "sortingMethod": "cameraDistance"}
    primitive = gl.Primitive(attributes=gl.Attributes(**{name: i for i, (name, _) in enumerate(columns)}),
                             mode=gl.POINTS, extensions={GLB_SPLAT_EXTENSION: kernel})
    about = {"up": "+y (glTF); vitrina's +z turned (x, y, z) -> (x, z, -y)", "level": splats.level,
             "voxel_size": splats.voxel_size, "sigma_per_voxel": SCALE_PER_VOXEL}
    gltf = gl.GLTF2(asset=gl.Asset(generator="vitrina", version="2.0", extras={"vitrina": about}),
                    extensionsUsed=[GLB_SPLAT_EXTENSION], scene=0, scenes=[gl.Scene(nodes=[0])],
                    nodes=[gl.Node(mesh=0, name="splats")], meshes=[gl.Mesh(primitives=[primitive], name="splats")],
                    accessors=accessors, bufferViews=views, buffers=[gl.Buffer(byteLength=len(blob))])
    gltf.set_binary_blob(blob)  # pygltflib packs the GLB from it (one copy)
    with atomic_file(out) as tmp:  # the generator is what lets --overwrite replace this file
        gltf.save_binary(str(tmp))


WRITERS = {"splat": write_splat_ply, "spz": write_splat_spz, "glb-splat": write_splat_glb}


def export_splats(source: Path, out: Path, level: int = 0, min_opacity: float = 0.02, max_splats: int | None = None,
                  max_memory: int | None = None, fmt: str = "splat") -> dict:
    """``vitrina export --format splat`` (a PLY), ``spz`` or ``glb-splat``; ``out`` was checked by the
    caller. Returns what was written."""
    if not 0 < min_opacity < 1:
        raise VitrinaError(f"--min-opacity {min_opacity}: give a value between 0 and 1")
    if max_splats is not None and max_splats < 1:
        raise VitrinaError(f"--max-splats {max_splats}: give a positive count")
    source = Path(source)
    if not source.exists():
        raise VitrinaError(f"{source} does not exist: give a .vitrina asset or a run folder from vitrina train")
    if source.is_file() and source.suffix == ".vitrina":
        splats = splats_from_asset(source, level, min_opacity, max_splats, max_memory,
                                   GLB_SPLAT_BYTES if fmt == "glb-splat" else SPLAT_BYTES)
    else:
        splats = splats_from_run(source, min_opacity, max_memory)
    splats = fit(splats, max_splats)
    if not len(splats):
        raise VitrinaError(f"no voxel reaches opacity {min_opacity}: lower --min-opacity")
    WRITERS[fmt](out, splats)
    world = splats.positions
    return {"splats": len(splats), "sh_degree": 0 if splats.view is None else 1, "level": splats.level,
            "voxel_size": splats.voxel_size, "reduced": splats.note or None,
            "up": "+y (splat viewers); vitrina +z -> +y", "bounds": [world.min(0).round(4).tolist(),
                                                                    world.max(0).round(4).tolist()]}
