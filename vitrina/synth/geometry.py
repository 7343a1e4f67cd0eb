"""Analytic geometry of vitrina's synthetic product scenes: primitives, layout, ray intersection.

World frame: z up, scene units. The product stands centred at the origin inside [-0.5, 0.5]^3 on a
square plinth (the stand, label STAND) whose top is the plane z = STAND_TOP; the plinth stands on the
floor of a closed box room (label BACKGROUND): the large textured room of the "room" set, or the
"studio" set's plain room just outside the camera ring (a seamless sweep, its floor textured only near
the stand). Every surface belongs to one primitive, described in its
own local frame ``local = (world - center) @ rotation`` (``rotation`` columns are the local axes):

- ``"box"``: the solid ``|local_k| <= size_k`` (``size`` = half extents, (3,)), seen from outside;
- ``"cylinder"``: the solid ``hypot(x, y) <= radius, |z| <= half_height``, ``size = (radius, half_height)``;
- ``"room"``: the inside of a box ``|local_k| <= size_k``; rays start inside it and hit its walls.

A *part* names the face a ray hits (for normals and textures): box and room ``2 * axis + (0 on the
+ face, 1 on the - face)``; cylinder 0 side, 1 top cap (+z), 2 bottom cap (-z).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vitrina.datasets.scene import BACKGROUND, PRODUCT, STAND

PRODUCTS = ("watch", "bottle", "box")
STAND_TOP = -0.4  # z of the plinth top = bottom of every product
STAND_HALF = 0.45  # half width of the square plinth
FLOOR = -1.5
ROOM_CENTER = (0.0, 0.0, 0.5)
ROOM_HALF = (3.6, 3.2, 2.0)  # walls at x = +-3.6, y = +-3.2; floor z = -1.5, ceiling z = 2.5
SETS = ("room", "studio")
STUDIO_CENTER = (0.0, 0.0, 0.9)
STUDIO_HALF = (2.9, 2.9, 2.4)  # walls at +-2.9, just beyond the camera ring and the light; ceiling z = 3.3


@dataclass
class Primitive:
    """One analytic solid (or the room). See the module docstring for ``kind``, ``size`` and parts."""

    kind: str
    label: int  # BACKGROUND, STAND or PRODUCT
    material: str  # key of vitrina.synth.texture.MATERIALS
    center: np.ndarray  # (3,) world
    rotation: np.ndarray  # (3, 3) local -> world, columns are the local axes
    size: np.ndarray  # box/room: (3,) half extents; cylinder: (radius, half_height)

    def __post_init__(self):
        self.center = np.asarray(self.center, dtype=np.float64)
        self.rotation = np.asarray(self.rotation, dtype=np.float64)
        self.size = np.asarray(self.size, dtype=np.float64)

    def to_local(self, points: np.ndarray) -> np.ndarray:
        """World points ``(M, 3)`` -> local coordinates ``(M, 3)``."""
        return mul3(points - self.center, self.rotation)

    def rotated_z(self, angle: float) -> "Primitive":
        """The primitive turned by ``angle`` radians about the world z axis through the origin."""
        rz = rotation_z(angle)
        return Primitive(self.kind, self.label, self.material, rz @ self.center, rz @ self.rotation,
                         self.size)

    def as_dict(self) -> dict:
        """JSON-friendly description (lists of floats), as stored in ``Scene.metadata["primitives"]``."""
        return {"kind": self.kind, "label": int(self.label), "material": self.material,
                "center": self.center.tolist(), "rotation": self.rotation.tolist(),
                "size": self.size.tolist()}


def rotation_z(angle: float) -> np.ndarray:
    """3x3 rotation by ``angle`` radians about +z (counter-clockwise seen from above)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_EYE = np.eye(3)
# Local z of the watch case points at world -y (towards the first ring camera), local y is world up.
_FACING_FRONT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# Local z along world +x (the watch crown).
_ALONG_X = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def _cyl(material, center, radius, half_height, rotation=_EYE) -> Primitive:
    return Primitive("cylinder", PRODUCT, material, center, rotation, (radius, half_height))


def _box(material, center, half, rotation=_EYE) -> Primitive:
    return Primitive("box", PRODUCT, material, center, rotation, half)


def product_primitives(product: str, yaw: float = 0.0) -> list[Primitive]:
    """The product's primitives, turned by ``yaw`` radians about the vertical axis through the origin.

    Every product contains the origin inside one of its solids (so the origin's projection is always a
    product pixel) and rests on the plinth top (z = STAND_TOP).
    """
    b = STAND_TOP
    if product == "watch":  # upright case on its strap, dial facing -y
        parts = [_cyl("watch_case", (0, 0, 0.02), 0.26, 0.05, _FACING_FRONT),
                 _cyl("bezel", (0, 0, 0.02), 0.29, 0.035, _FACING_FRONT),
                 _cyl("crown", (0.305, 0, 0.02), 0.035, 0.03, _ALONG_X),
                 _box("strap", (0, 0.07, 0.5 * (b + 0.46)), (0.12, 0.025, 0.5 * (0.46 - b)))]
    elif product == "bottle":  # body, shoulder, neck, screw cap
        parts = [_cyl("glass", (0, 0, 0.5 * (b + 0.12)), 0.2, 0.5 * (0.12 - b)),
                 _cyl("glass", (0, 0, 0.16), 0.13, 0.04),
                 _cyl("glass", (0, 0, 0.27), 0.07, 0.07),
                 _cyl("cap", (0, 0, 0.395), 0.085, 0.055)]
    elif product == "box":  # packaging box, turned 20 degrees on the plinth
        parts = [_box("print", (0, 0, 0), (0.28, 0.18, -b), rotation_z(np.radians(20.0)))]
    else:
        raise ValueError(f"unknown product '{product}'; choose one of: {', '.join(PRODUCTS)}")
    return [p.rotated_z(yaw) for p in parts] if yaw else parts


def scene_primitives(product: str, yaw: float = 0.0, with_product: bool = True,
                     set: str = "room") -> list[Primitive]:
    """All primitives of a scene: ``[room, stand, *product]`` (the product turned by ``yaw`` radians)
    in the room of ``set`` (one of :data:`SETS`)."""
    if product not in PRODUCTS:
        raise ValueError(f"unknown product '{product}'; choose one of: {', '.join(PRODUCTS)}")
    if set not in SETS:
        raise ValueError(f"unknown set '{set}'; choose one of: {', '.join(SETS)}")
    room = (Primitive("room", BACKGROUND, "room", ROOM_CENTER, _EYE, ROOM_HALF) if set == "room" else
            Primitive("room", BACKGROUND, "studio", STUDIO_CENTER, _EYE, STUDIO_HALF))
    stand_half_h = 0.5 * (STAND_TOP - FLOOR)
    stand = Primitive("box", STAND, "stone", (0, 0, FLOOR + stand_half_h), _EYE,
                      (STAND_HALF, STAND_HALF, stand_half_h))
    return [room, stand, *(product_primitives(product, yaw) if with_product else [])]


def stand_markers() -> np.ndarray:
    """The four top corners of the plinth, ``(4, 3)`` world: fixed markers for composition."""
    s = STAND_HALF
    return np.array([[s, s, STAND_TOP], [-s, s, STAND_TOP], [-s, -s, STAND_TOP], [s, -s, STAND_TOP]])


# ---- ray intersection --------------------------------------------------------------------------
def mul3(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """``x (M, 3) @ m (3, 3)`` column by column, without BLAS: its worker threads stall badly on a
    loaded 2-core machine for these tall, thin products."""
    out = np.empty((len(x), 3), dtype=np.result_type(x, m))
    for k in range(3):
        out[:, k] = x[:, 0] * m[0, k] + x[:, 1] * m[1, k] + x[:, 2] * m[2, k]
    return out


def dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot products of ``(M, 3)`` arrays -> ``(M,)``."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def intersect(prim: Primitive, origins: np.ndarray, dirs: np.ndarray, t_min: float = 0.0):
    """First hit of rays ``origin + t * dir`` (``(R, 3)`` each, float64) with one primitive.

    Returns ``t: (R,)`` (inf on a miss; in units of ``dirs``, so z-depth for camera rays) and
    ``part: (R,)`` int64. Only hits with ``t > t_min`` count.
    """
    o = mul3(origins - prim.center, prim.rotation)
    d = mul3(dirs, prim.rotation)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if prim.kind == "cylinder":
            return _hit_cylinder(o, d, *prim.size, t_min)
        # Ray parameters where it crosses the near (lo) and far (hi) plane of each slab.
        lo, hi = [], []
        for k in range(3):
            ta = (-prim.size[k] - o[:, k]) / d[:, k]
            tb = (prim.size[k] - o[:, k]) / d[:, k]
            lo.append(np.minimum(ta, tb))
            hi.append(np.maximum(ta, tb))
        axis = np.zeros(len(o), dtype=np.int64)
        if prim.kind == "room":  # leave the box: the nearest exit plane
            t = hi[0]
            for k in (1, 2):
                nearer = hi[k] < t
                t = np.where(nearer, hi[k], t)
                axis[nearer] = k
            negative = np.take_along_axis(d, axis[:, None], 1)[:, 0] < 0
            t = np.where(t > t_min, t, np.inf)
        else:  # slab test: enter all three slabs before leaving any
            t = lo[0]
            for k in (1, 2):
                later = lo[k] > t
                t = np.where(later, lo[k], t)
                axis[later] = k
            t_leave = np.minimum(np.minimum(hi[0], hi[1]), hi[2])
            negative = np.take_along_axis(d, axis[:, None], 1)[:, 0] > 0  # entering through the - face
            t = np.where((t <= t_leave) & (t > t_min), t, np.inf)
    return t, 2 * axis + negative


def _hit_cylinder(o, d, radius, half_height, t_min):
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - radius**2
    root = np.sqrt(b * b - a * c)
    # Entering root of a t^2 + 2 b t + c = 0, in the cancellation-free form for approaching rays.
    t_side = np.where(b < 0, c / (root - b), (-b - root) / a)
    side_ok = (t_side > t_min) & (np.abs(o[:, 2] + t_side * d[:, 2]) <= half_height)
    t = np.where(side_ok, t_side, np.inf)
    part = np.zeros(len(o), dtype=np.int64)
    for cap, z in ((1, half_height), (2, -half_height)):
        t_cap = (z - o[:, 2]) / d[:, 2]
        x, y = o[:, 0] + t_cap * d[:, 0], o[:, 1] + t_cap * d[:, 1]
        better = (t_cap > t_min) & (x * x + y * y <= radius**2) & (t_cap < t)
        t = np.where(better, t_cap, t)
        part[better] = cap
    return t, part


def trace(prims: list[Primitive], origins: np.ndarray, dirs: np.ndarray, t_min: float = 0.0):
    """Nearest hit over all primitives -> ``t: (R,)`` (inf on a miss), ``index: (R,)`` into ``prims``
    (-1 on a miss), ``part: (R,)``."""
    t = np.full(len(origins), np.inf)
    index = np.full(len(origins), -1, dtype=np.int64)
    part = np.zeros(len(origins), dtype=np.int64)
    for k, prim in enumerate(prims):
        tk, pk = intersect(prim, origins, dirs, t_min)
        nearer = tk < t
        t = np.where(nearer, tk, t)
        index[nearer] = k
        part[nearer] = pk[nearer]
    return t, index, part


def local_normals(prim: Primitive, local: np.ndarray, part: np.ndarray) -> np.ndarray:
    """Unit normals ``(M, 3)`` in local coordinates at surface points ``local: (M, 3)`` of the given
    parts: outward for solids, pointing into the room for the room's walls."""
    n = np.zeros_like(local)
    rows = np.arange(len(local))
    if prim.kind == "cylinder":
        side = part == 0
        rho = np.hypot(local[side, 0], local[side, 1])
        n[side, 0], n[side, 1] = local[side, 0] / rho, local[side, 1] / rho
        n[part == 1, 2] = 1.0
        n[part == 2, 2] = -1.0
        return n
    sign = np.where(part % 2 == 0, 1.0, -1.0)
    n[rows, part // 2] = -sign if prim.kind == "room" else sign
    return n
