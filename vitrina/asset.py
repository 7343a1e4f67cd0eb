"""The ``.vitrina`` asset: one binary file, glTF-GLB-like (``docs/asset-format.md`` is the byte-level spec).

    header   "VTRN" | uint32 version | uint32 total length                     (12 bytes, little endian)
    chunk 0  uint32 length | "JSON" | UTF-8 JSON, space-padded                 (BIN data starts 16-aligned)
    chunk 1  uint32 length | "BIN\\0" | buffer views, each 16-aligned, zero-padded
    chunk 2  uint32 8 | "CRC\\0" | uint32 CRC-32 of chunk 0's data | of chunk 1's  (version 2; none in 1)

A static object is a list of LOD levels; each level is a sparse brick grid: an ``int32`` indirection
grid over the level's bricks (-1: empty brick) and a pool of bricks, color packed 5-6-5 (or any
``rgb_bits``) into ``uint16`` with per-channel min/max, density in ``uint8`` after a gamma curve,
and optionally view-dependent color (nine ``uint8`` coefficients per voxel).
The reader trusts nothing: magic, version, checksums, every length, offset, type and range is checked
before an array is touched (arrays are views into the file's bytes, each length-checked first, so no
declared size can make it allocate), and any failure is one :class:`~vitrina.errors.VitrinaError` line.
"""
from __future__ import annotations

import json
import math
import os
import stat
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vitrina.errors import VitrinaError

MAGIC = b"VTRN"
VERSION = 2  # what the writer writes
READABLE_VERSIONS = (1, 2)  # version 1: the same layout without the CRC chunk
CHUNK_JSON = b"JSON"
CHUNK_BIN = b"BIN\x00"
CHUNK_CRC = b"CRC\x00"
MAX_FILE_BYTES = 2 ** 32  # the header's uint32 total length
ALIGN = 16  # every buffer view and the BIN data start on 16 bytes: typed-array views need no copy
MAX_DIM = 4096  # voxels per axis of one level; bounds the work of a ray (and of a corrupt file)
MAX_LEVELS = 8
VIEW_COEFFICIENTS = 9  # view-dependent color: a 3-vector per color channel
MAX_VIEW = 1e3  # |coefficient| bound (logit units per unit of direction)
_HEADER = struct.Struct("<4sII")
_CHUNK = struct.Struct("<I4s")
_CRCS = struct.Struct("<II")  # the CRC chunk's data: CRC-32 of the JSON data, of the BIN data
IDENTITY = tuple(float(v) for v in np.eye(4).ravel())


@dataclass
class QuantizedLevel:
    """One LOD level as stored. Voxel (i, j, k) of the level covers world
    ``origin + [i, i+1) * voxel_size`` (likewise j, k); values sit at voxel centres.

    ``indirection: (BX, BY, BZ)`` int32, brick id or -1; ``rgb: (N, B, B, B)`` uint16 packed
    ``R << (g+b) | G << b | B``; ``density: (N, B, B, B)`` uint8 (see :mod:`vitrina.bake.quantize`).
    Brick voxels are x-major (``[x, y, z]``), like the indirection grid.
    """

    voxel_size: float  # scene units
    origin: tuple[float, float, float]  # world position of voxel corner (0, 0, 0)
    dims: tuple[int, int, int]  # voxels per axis
    brick_size: int
    indirection: np.ndarray
    rgb: np.ndarray
    density: np.ndarray
    rgb_bits: tuple[int, int, int] = (5, 6, 5)
    rgb_min: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgb_max: tuple[float, float, float] = (1.0, 1.0, 1.0)
    density_gamma: float = 0.8
    density_min: float = 0.0  # per scene unit
    density_max: float = 1.0
    # optional view-dependent color: ``(N, B, B, B, 9)`` uint8, per channel a 3-vector a_c decoded per
    # coefficient ``min + q / 255 * (max - min)``; color_c(d) = sigmoid(logit(diffuse_c) + a_c . d)
    view: np.ndarray | None = None
    view_min: tuple[float, ...] = ()
    view_max: tuple[float, ...] = ()

    @property
    def brick_count(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def bricks(self) -> tuple[int, int, int]:
        return tuple(int(v) for v in self.indirection.shape)

    @property
    def nbytes(self) -> int:
        return self.indirection.nbytes + self.rgb.nbytes + self.density.nbytes + \
            (0 if self.view is None else self.view.nbytes)


@dataclass
class StaticObject:
    """A baked static field: LOD levels fine to coarse (level k's voxels are 2^k times level 0's) and
    the distance bands (scene units from the eye) where level k hands over to k+1."""

    levels: list[QuantizedLevel]
    lod_bands: list[tuple[float, float]]  # len(levels) - 1 pairs (start, end)
    name: str = "scene"
    transform: tuple[float, ...] = IDENTITY  # object -> world, 4x4 row-major


@dataclass
class Deformation:
    """A dynamic object's motion as per-keyframe displacement grids, linear in time (chosen over
    evaluating the MLP per sample by measured cost: bench/dynamic.py). Object units throughout.

    ``displacement: (K, DX, DY, DZ, 3)`` uint8, vertex (i, j, k) at ``box[0] + (i, j, k) / (dims - 1) *
    (box[1] - box[0])``, decoded per axis ``min + q / 255 * (max - min)``. ``region: (GX, GY, GZ)`` uint8
    cells over ``region_box`` (1: Δ applies, the object exists there; 0: it does not). ``gain: (K, 3)``
    color multipliers per keyframe, or None.
    """

    box: tuple[tuple[float, float, float], tuple[float, float, float]]
    displacement: np.ndarray
    displacement_min: tuple[float, float, float]
    displacement_max: tuple[float, float, float]
    region_box: tuple[tuple[float, float, float], tuple[float, float, float]]
    region: np.ndarray
    gain: np.ndarray | None = None

    @property
    def keyframes(self) -> int:
        return int(self.displacement.shape[0])


@dataclass
class DynamicObject:
    """A moving product: its canonical field (LOD levels as a static object's, over ``box``), its
    deformation, and how it plays: normalised clip time ``u = frac(seconds * loop_hz)`` maps to
    keyframe ``u * (K - 1)``; ``time_range`` is the clip's span in seconds (informative)."""

    levels: list[QuantizedLevel]
    lod_bands: list[tuple[float, float]]
    box: tuple[tuple[float, float, float], tuple[float, float, float]]  # canonical box, object units
    deformation: Deformation
    time_range: tuple[float, float] = (0.0, 1.0)
    loop_hz: float = 1.0
    name: str = "product"
    transform: tuple[float, ...] = IDENTITY  # object -> world, 4x4 row-major (a similarity)


@dataclass
class Asset:
    box: tuple[tuple[float, float, float], tuple[float, float, float]]  # scene box, world units
    background: tuple[float, float, float]
    static: StaticObject
    lod: dict = field(default_factory=dict)  # how the bands were derived (eq. 6-9 constants)
    bake: dict = field(default_factory=dict)  # the bake report (settings, statistics); informative only
    skipped_objects: list[str] = field(default_factory=list)  # objects of kinds this reader does not know
    dynamic: list[DynamicObject] = field(default_factory=list)


# ---- writing --------------------------------------------------------------------------------------------


def _level_json(level: QuantizedLevel, views: list[bytes]) -> dict:
    def view(arr: np.ndarray, dtype: str) -> int:
        views.append(np.ascontiguousarray(arr, dtype=np.dtype(dtype).newbyteorder("<")).tobytes())
        return len(views) - 1

    out = {
        "voxel_size": float(level.voxel_size), "origin": [float(v) for v in level.origin],
        "dims": [int(v) for v in level.dims], "brick_size": int(level.brick_size),
        "bricks": list(level.bricks), "brick_count": level.brick_count,
        "indirection": view(level.indirection, "i4"), "rgb": view(level.rgb, "u2"),
        "density": view(level.density, "u1"),
        "rgb_bits": [int(b) for b in level.rgb_bits], "rgb_min": [float(v) for v in level.rgb_min],
        "rgb_max": [float(v) for v in level.rgb_max], "density_gamma": float(level.density_gamma),
        "density_min": float(level.density_min), "density_max": float(level.density_max),
    }
    if level.view is not None:
        out |= {"view": view(level.view, "u1"), "view_min": [float(v) for v in level.view_min],
                "view_max": [float(v) for v in level.view_max]}
    return out


def _box_json(box) -> list:
    return [[float(v) for v in corner] for corner in box]


def _dynamic_json(obj: DynamicObject, views: list[bytes]) -> dict:
    d = obj.deformation
    levels = [_level_json(level, views) for level in obj.levels]
    views.append(np.ascontiguousarray(d.displacement, np.uint8).tobytes())
    views.append(np.ascontiguousarray(d.region, np.uint8).tobytes())
    return {"name": obj.name, "kind": "dynamic", "transform": [float(v) for v in obj.transform],
            "box": _box_json(obj.box), "lod_bands": [[float(a), float(b)] for a, b in obj.lod_bands],
            "levels": levels, "time_range": [float(v) for v in obj.time_range], "loop_hz": float(obj.loop_hz),
            "deformation": {"type": "displacement_grids", "keyframes": d.keyframes, "box": _box_json(d.box),
                            "dims": [int(v) for v in d.displacement.shape[1:4]], "displacement": len(views) - 2,
                            "displacement_min": [float(v) for v in d.displacement_min],
                            "displacement_max": [float(v) for v in d.displacement_max],
                            "region_box": _box_json(d.region_box), "region_dims": [int(v) for v in d.region.shape],
                            "region": len(views) - 1,
                            "gain": None if d.gain is None else [[float(v) for v in g] for g in d.gain]}}


def _pad(n: int) -> int:
    return (-n) % ALIGN


def asset_bytes(asset: Asset) -> bytes:
    """The file contents of ``asset`` (deterministic: the same asset always gives the same bytes)."""
    from vitrina import __version__

    blobs: list[bytes] = []
    static = asset.static
    obj = {"name": static.name, "kind": "static", "transform": [float(v) for v in static.transform],
           "lod_bands": [[float(a), float(b)] for a, b in static.lod_bands],
           "levels": [_level_json(level, blobs) for level in static.levels]}
    objects = [obj] + [_dynamic_json(d, blobs) for d in asset.dynamic]
    views, offset = [], 0
    for blob in blobs:
        views.append({"offset": offset, "length": len(blob)})
        offset += len(blob) + _pad(len(blob))
    doc = {"asset": {"format": "vitrina", "version": VERSION, "generator": f"vitrina {__version__}"},
           "scene": {"box": [[float(v) for v in corner] for corner in asset.box],
                     "background": [float(v) for v in asset.background]},
           "lod": asset.lod, "views": views, "objects": objects, "bake": asset.bake}
    text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * ((-(_HEADER.size + 2 * _CHUNK.size + len(text))) % ALIGN)
    binary = b"".join(blob + b"\x00" * _pad(len(blob)) for blob in blobs)
    total = _HEADER.size + 3 * _CHUNK.size + len(text) + len(binary) + _CRCS.size
    if total >= MAX_FILE_BYTES:
        raise VitrinaError(f"the asset would be {total / 2 ** 30:.1f} GiB; the format holds 4 GiB at most: "
                           "bake at a lower resolution or prune more")
    return b"".join([_HEADER.pack(MAGIC, VERSION, total), _CHUNK.pack(len(text), CHUNK_JSON), text,
                     _CHUNK.pack(len(binary), CHUNK_BIN), binary,
                     _CHUNK.pack(_CRCS.size, CHUNK_CRC), _CRCS.pack(zlib.crc32(text), zlib.crc32(binary))])


def write_asset(path: Path, asset: Asset) -> Path:
    """Write ``asset`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    data = asset_bytes(asset)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


# ---- reading --------------------------------------------------------------------------------------------


class _Bad(Exception):
    """Internal: a validation failure, turned into a VitrinaError naming the file."""


def _reject_constant(name):
    raise _Bad(f"JSON holds {name}, which the format does not allow")


def _obj(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise _Bad(f"{where} must be a JSON object")
    return value


def _key(d: dict, key: str, where: str):
    if key not in d:
        raise _Bad(f"{where} lacks '{key}'")
    return d[key]


def _num(value, where: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _Bad(f"{where} must be a finite number")
    if not lo <= value <= hi:
        raise _Bad(f"{where} = {value} is outside [{lo}, {hi}]")
    return float(value)


def _int(value, where: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _Bad(f"{where} must be an integer")
    if not lo <= value <= hi:
        raise _Bad(f"{where} = {value} is outside [{lo}, {hi}]")
    return value


def _list(value, n: int, where: str) -> list:
    if not isinstance(value, list) or len(value) != n:
        raise _Bad(f"{where} must be a list of {n}")
    return value


def _vec(value, n: int, where: str, lo: float = -math.inf, hi: float = math.inf) -> tuple[float, ...]:
    return tuple(_num(v, f"{where}[{i}]", lo, hi) for i, v in enumerate(_list(value, n, where)))


def _ints(value, n: int, where: str, lo: int, hi: int) -> tuple[int, ...]:
    return tuple(_int(v, f"{where}[{i}]", lo, hi) for i, v in enumerate(_list(value, n, where)))


def _size(n: int) -> str:
    return f"{n / 2 ** 20:.1f} MiB" if n >= 2 ** 20 else f"{n} bytes"


def _array(binary: memoryview, views: list, index, dtype: str, shape: tuple[int, ...], where: str) -> np.ndarray:
    """A read-only view into the BIN data. The shape's byte count (exact integers) is checked against the
    whole BIN data, then against the view (whose bounds were checked when the views were read), before
    the array exists."""
    i = _int(index, where, 0, len(views) - 1)
    view = views[i]
    expected = math.prod(shape) * np.dtype(dtype).itemsize  # Python ints: no overflow on hostile shapes
    if expected > len(binary):
        raise _Bad(f"{where}: its shape {list(shape)} needs {_size(expected)}, more than the file's whole BIN "
                   f"data ({_size(len(binary))}): the file is damaged or was not written by vitrina bake")
    if view["length"] != expected:
        raise _Bad(f"{where}: view {i} holds {view['length']} bytes, its shape {list(shape)} needs {expected}")
    raw = binary[view["offset"]:view["offset"] + view["length"]]
    return np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<")).reshape(shape)


def _level(d, binary: memoryview, views: list, box: np.ndarray, where: str) -> QuantizedLevel:
    d = _obj(d, where)
    g = lambda key: _key(d, key, where)  # noqa: E731
    extent = box[1] - box[0]
    vs = _num(g("voxel_size"), f"{where}.voxel_size", 1e-12)
    origin = _vec(g("origin"), 3, f"{where}.origin")
    dims = _ints(g("dims"), 3, f"{where}.dims", 1, MAX_DIM)
    b = _int(g("brick_size"), f"{where}.brick_size", 1, 64)
    if b & (b - 1):
        raise _Bad(f"{where}.brick_size {b} is not a power of two")
    bricks = _ints(g("bricks"), 3, f"{where}.bricks", 1, MAX_DIM)
    if bricks != tuple(-(-n // b) for n in dims):
        raise _Bad(f"{where}.bricks {list(bricks)} does not match dims {list(dims)} / brick size {b}")
    # the level must cover the scene box, and no more than a voxel beyond it (that bounds every ray's steps)
    lo, hi = np.array(origin), np.array(origin) + np.array(dims) * vs
    tol = 1e-4 * float(extent.max())
    if np.any(lo > box[0] + tol) or np.any(hi < box[1] - tol) or np.any(hi - lo > extent + vs + tol):
        raise _Bad(f"{where} (voxel size {vs:g}, dims {list(dims)}) does not cover the scene box")
    n = _int(g("brick_count"), f"{where}.brick_count", 0, int(np.prod(bricks)))
    bits = _ints(g("rgb_bits"), 3, f"{where}.rgb_bits", 1, 8)
    if sum(bits) > 16:
        raise _Bad(f"{where}.rgb_bits {list(bits)} do not fit 16 bits")
    rgb_min, rgb_max = _vec(g("rgb_min"), 3, f"{where}.rgb_min"), _vec(g("rgb_max"), 3, f"{where}.rgb_max")
    gamma = _num(g("density_gamma"), f"{where}.density_gamma", 0.05, 20.0)
    dmin = _num(g("density_min"), f"{where}.density_min", 0.0, 1e30)
    dmax = _num(g("density_max"), f"{where}.density_max", 0.0, 1e30)
    if any(a > c for a, c in zip(rgb_min, rgb_max)) or dmin > dmax:
        raise _Bad(f"{where}: a quantization minimum exceeds its maximum")
    ind = _array(binary, views, g("indirection"), "i4", bricks, f"{where}.indirection")
    if ind.size and (ind.min() < -1 or ind.max() >= n):
        raise _Bad(f"{where}.indirection points outside the {n} bricks of the pool")
    rgb = _array(binary, views, g("rgb"), "u2", (n, b, b, b), f"{where}.rgb")
    density = _array(binary, views, g("density"), "u1", (n, b, b, b), f"{where}.density")
    view, view_min, view_max = None, (), ()
    if "view" in d:  # optional: view-dependent color
        view_min = _vec(g("view_min"), VIEW_COEFFICIENTS, f"{where}.view_min", -MAX_VIEW, MAX_VIEW)
        view_max = _vec(g("view_max"), VIEW_COEFFICIENTS, f"{where}.view_max", -MAX_VIEW, MAX_VIEW)
        if any(a > c for a, c in zip(view_min, view_max)):
            raise _Bad(f"{where}: a view_min exceeds its view_max")
        view = _array(binary, views, d["view"], "u1", (n, b, b, b, VIEW_COEFFICIENTS), f"{where}.view")
    return QuantizedLevel(vs, origin, dims, b, ind, rgb, density, bits, rgb_min, rgb_max, gamma, dmin, dmax,
                          view, view_min, view_max)


def _static(d, binary: memoryview, views: list, box: np.ndarray, where: str) -> StaticObject:
    name = _key(d, "name", where)
    if not isinstance(name, str):
        raise _Bad(f"{where}.name must be a string")
    transform = _vec(_key(d, "transform", where), 16, f"{where}.transform")
    levels_json = _key(d, "levels", where)
    if not isinstance(levels_json, list) or not 1 <= len(levels_json) <= MAX_LEVELS:
        raise _Bad(f"{where}.levels must be a list of 1 to {MAX_LEVELS} levels")
    levels = [_level(lv, binary, views, box, f"{where}.levels[{k}]") for k, lv in enumerate(levels_json)]
    for k, level in enumerate(levels):
        if not math.isclose(level.voxel_size, levels[0].voxel_size * 2 ** k, rel_tol=1e-5):
            raise _Bad(f"{where}.levels[{k}].voxel_size must be 2^{k} times level 0's")
    bands_json = _list(_key(d, "lod_bands", where), len(levels) - 1, f"{where}.lod_bands")
    bands = [_vec(p, 2, f"{where}.lod_bands[{k}]", 0.0) for k, p in enumerate(bands_json)]
    edges = [e for p in bands for e in p]
    if edges != sorted(edges):
        raise _Bad(f"{where}.lod_bands must be increasing: [start, end] of one band before the next")
    return StaticObject(levels, bands, name, transform)


MAX_KEYFRAMES = 256
MAX_DEFORMATION_DIM = 256


def _box(value, where: str) -> np.ndarray:
    corners = _list(value, 2, where)
    box = np.array([_vec(c, 3, f"{where}[{i}]") for i, c in enumerate(corners)])
    if np.any(box[1] <= box[0]):
        raise _Bad(f"{where} must have min < max on every axis")
    return box


def _dynamic(d, binary: memoryview, views: list, where: str) -> DynamicObject:
    box = _box(_key(d, "box", where), f"{where}.box")
    canonical = _static(d, binary, views, box, where)  # the same levels, transform and bands as a static object
    if any(level.view is not None for level in canonical.levels):
        raise _Bad(f"{where}: a dynamic object's levels cannot have view-dependent color")
    time_range = _vec(_key(d, "time_range", where), 2, f"{where}.time_range")
    if time_range[1] <= time_range[0]:
        raise _Bad(f"{where}.time_range must be increasing")
    loop_hz = _num(_key(d, "loop_hz", where), f"{where}.loop_hz", 1e-6, 1e3)
    w = f"{where}.deformation"
    deform = _obj(_key(d, "deformation", where), w)
    g = lambda key: _key(deform, key, w)  # noqa: E731
    if g("type") != "displacement_grids":
        raise _Bad(f"{w}.type must be 'displacement_grids'")
    k = _int(g("keyframes"), f"{w}.keyframes", 1, MAX_KEYFRAMES)
    dims = _ints(g("dims"), 3, f"{w}.dims", 2, MAX_DEFORMATION_DIM)
    region_dims = _ints(g("region_dims"), 3, f"{w}.region_dims", 1, MAX_DEFORMATION_DIM)
    dmin, dmax = _vec(g("displacement_min"), 3, f"{w}.displacement_min"), _vec(g("displacement_max"), 3, f"{w}.displacement_max")
    if any(a > b for a, b in zip(dmin, dmax)):
        raise _Bad(f"{w}: a displacement minimum exceeds its maximum")
    displacement = _array(binary, views, g("displacement"), "u1", (k, *dims, 3), f"{w}.displacement")
    region = _array(binary, views, g("region"), "u1", region_dims, f"{w}.region")
    gain = g("gain")
    if gain is not None:
        gain = np.array([_vec(v, 3, f"{w}.gain[{i}]", 0.0, 16.0) for i, v in enumerate(_list(gain, k, f"{w}.gain"))],
                        np.float32)
    deformation = Deformation(tuple(map(tuple, _box(g("box"), f"{w}.box"))), displacement, dmin, dmax,
                              tuple(map(tuple, _box(g("region_box"), f"{w}.region_box"))), region, gain)
    return DynamicObject(canonical.levels, canonical.lod_bands, tuple(map(tuple, box)), deformation, time_range,
                         loop_hz, canonical.name, canonical.transform)


def parse_asset(data: bytes, source: str = "asset") -> Asset:
    """Validate and decode the bytes of a ``.vitrina`` file. Arrays are read-only views into ``data``."""
    try:
        return _parse(memoryview(data))
    except _Bad as exc:
        raise VitrinaError(f"{source}: {exc}") from None


def _chunks(data: memoryview, version: int) -> dict[bytes, memoryview]:
    """The chunks' data by type, their layout checked (and from version 2 their CRC-32s)."""
    kinds = (CHUNK_JSON, CHUNK_BIN) if version == 1 else (CHUNK_JSON, CHUNK_BIN, CHUNK_CRC)
    pos = _HEADER.size
    chunks = {}
    for expected in kinds:
        name = expected.rstrip(bytes(1)).decode()
        if pos + _CHUNK.size > len(data):
            raise _Bad(f"file ends before the {name} chunk")
        length, kind = _CHUNK.unpack_from(data, pos)
        if kind != expected:
            raise _Bad(f"chunk at byte {pos} is {kind!r}, expected {expected!r}")
        pos += _CHUNK.size
        if length > len(data) - pos:
            raise _Bad(f"the {name} chunk claims {length} bytes, past the end of the file")
        chunks[kind] = data[pos:pos + length]
        pos += length
    if pos != len(data):
        raise _Bad(f"{len(data) - pos} stray bytes after the {name} chunk")
    bin_start = _HEADER.size + 2 * _CHUNK.size + len(chunks[CHUNK_JSON])
    if bin_start % ALIGN:
        raise _Bad(f"the BIN chunk starts at byte {bin_start}, not on a {ALIGN}-byte boundary")
    if version > 1:
        if len(chunks[CHUNK_CRC]) != _CRCS.size:
            raise _Bad(f"the CRC chunk holds {len(chunks[CHUNK_CRC])} bytes, not {_CRCS.size}")
        for name, kind, stored in zip(("JSON", "BIN"), (CHUNK_JSON, CHUNK_BIN), _CRCS.unpack(chunks[CHUNK_CRC])):
            if zlib.crc32(chunks[kind]) != stored:
                raise _Bad(f"{name} chunk checksum mismatch (CRC-32): the file is damaged (bit rot or a truncated "
                           "copy); bake it again")
    return chunks


def _parse(data: memoryview) -> Asset:
    if len(data) < _HEADER.size or bytes(data[:4]) != MAGIC:
        raise _Bad("not a vitrina asset (no 'VTRN' magic at the start)")
    _, version, total = _HEADER.unpack_from(data, 0)
    if version not in READABLE_VERSIONS:
        raise _Bad(f"asset format version {version}; this vitrina reads versions "
                   f"{', '.join(map(str, READABLE_VERSIONS))} (re-bake the run, or update vitrina)")
    if total != len(data):
        raise _Bad(f"the header says {total} bytes but the file has {len(data)} (truncated or damaged)")
    chunks = _chunks(data, version)
    binary = chunks[CHUNK_BIN]
    length = len(binary)
    try:
        doc = json.loads(bytes(chunks[CHUNK_JSON]).decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise _Bad(f"the JSON chunk is not valid UTF-8 JSON ({str(exc).splitlines()[0][:80]})") from None
    doc = _obj(doc, "JSON")
    head = _obj(_key(doc, "asset", "JSON"), "asset")
    # the header's version decides the layout; the JSON's copy need only name a version this reader knows
    if head.get("format") != "vitrina" or head.get("version") not in READABLE_VERSIONS:
        raise _Bad(f"the JSON's asset.format/version are not 'vitrina'/{' or '.join(map(str, READABLE_VERSIONS))}")
    views = _key(doc, "views", "JSON")
    if not isinstance(views, list):
        raise _Bad("views must be a list")
    for i, v in enumerate(views):
        v = _obj(v, f"views[{i}]")
        off = _int(_key(v, "offset", f"views[{i}]"), f"views[{i}].offset", 0, length)
        n = _int(_key(v, "length", f"views[{i}]"), f"views[{i}].length", 0, length - off)
        if off % ALIGN:
            raise _Bad(f"views[{i}].offset {off} is not a multiple of {ALIGN}")
        views[i] = {"offset": off, "length": n}
    scene = _obj(_key(doc, "scene", "JSON"), "scene")
    corners = _list(_key(scene, "box", "scene"), 2, "scene.box")
    box = np.array([_vec(c, 3, f"scene.box[{i}]") for i, c in enumerate(corners)])
    if np.any(box[1] <= box[0]):
        raise _Bad("scene.box must have min < max on every axis")
    background = _vec(_key(scene, "background", "scene"), 3, "scene.background", 0.0, 1.0)
    objects = _key(doc, "objects", "JSON")
    if not isinstance(objects, list):
        raise _Bad("objects must be a list")
    static, skipped, dynamic = None, [], []
    for i, o in enumerate(objects):
        o = _obj(o, f"objects[{i}]")
        kind = _key(o, "kind", f"objects[{i}]")
        if kind == "dynamic":
            dynamic.append(_dynamic(o, binary, views, f"objects[{i}]"))
            continue
        if kind != "static":
            skipped.append(f"{o.get('name', i)} ({kind})")  # a later format minor's object: not drawn here
            continue
        if static is not None:
            raise _Bad("more than one static object")
        static = _static(o, binary, views, box, f"objects[{i}]")
    if static is None:
        raise _Bad("no static object")
    if dynamic and any(level.view is not None for level in static.levels):
        raise _Bad("view-dependent color and dynamic objects in one asset: not supported (re-bake)")
    lod, bake = doc.get("lod", {}), doc.get("bake", {})
    if not isinstance(lod, dict) or not isinstance(bake, dict):
        raise _Bad("lod and bake must be JSON objects")
    return Asset((tuple(box[0]), tuple(box[1])), background, static, lod, bake, skipped, dynamic)


def read_asset(path: Path) -> Asset:
    """Read and validate a ``.vitrina`` file; a missing, corrupt or truncated file is one VitrinaError line."""
    path = Path(path)
    try:
        info = path.stat()
        # checked before opening: a FIFO blocks, a device never ends, a file past the format's limit is no asset
        if stat.S_ISDIR(info.st_mode):
            raise VitrinaError(f"{path} is a folder; give a .vitrina asset")
        if not stat.S_ISREG(info.st_mode):
            raise VitrinaError(f"{path} is not a regular file; give a .vitrina asset")
        if info.st_size >= MAX_FILE_BYTES:
            raise VitrinaError(f"{path}: {info.st_size / 2 ** 30:.1f} GiB, more than an asset can hold (4 GiB); "
                               "not a vitrina asset")
        data = path.read_bytes()
    except FileNotFoundError:
        raise VitrinaError(f"no asset at {path}; bake one first (vitrina bake RUN -o {path.name})") from None
    except OSError as exc:
        raise VitrinaError(f"cannot read {path}: {exc.strerror or exc}") from None
    return parse_asset(data, str(path))
