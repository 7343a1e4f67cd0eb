"""The viewer page's first view, framed on the product: what ``web/framing.js`` computes, here for
``vitrina publish``'s poster (and the tests, which hold the two to each other).

The product is what the asset's dynamic objects hold (a moving product, alone or placed in a scene by
``vitrina compose``), else the static object's content. Its box: per axis, the span of its voxels'
opacity without ``TRIM`` of it at each end (stray floaters), at the object's coarsest drawn level, a
dynamic object's voxels only where its region grid says the product is, in world space. The camera
looks at the box's centre from ``ELEVATION_DEG`` above the horizon, at the distance where the box spans
``FILL`` of the view's height; further back if the turntable would take it past ``MAX_FILL`` of the
view's width or height at some azimuth.

    from vitrina.viewer.framing import first_camera
    camera = first_camera(read_asset("scene.vitrina"), 800, 600)   # vitrina.cameras.Cameras, one view
"""
from __future__ import annotations

import math

import numpy as np

from vitrina.asset import Asset, QuantizedLevel
from vitrina.cameras import Cameras, focal_from_fov, look_at

ELEVATION_DEG = 20.0
FILL = 0.65
MAX_FILL = (0.9, 0.85)  # width, height
TRIM = 0.01
FOV_X_DEG = 40.0  # main.js: the orbit cameras' horizontal field of view
TURNTABLE_STEPS = 16
MAX_DYNAMIC = 4  # web/asset.js: the dynamic objects the page draws


def _level_content(level: QuantizedLevel, inside=None) -> np.ndarray | None:
    """``(2, 3)`` min / max corner (object space) of the level's content, or None if it has none;
    ``inside(points (N, 3)) -> (N,) bool`` keeps the voxels whose centres it accepts."""
    g = level.density_gamma
    lo, hi = level.density_min ** g, level.density_max ** g
    q = np.arange(256)
    alpha = 1 - np.exp(-((lo + q / 255 * (hi - lo)) ** (1 / g)) * level.voxel_size)
    b = level.brick_size
    coords = np.argwhere(level.indirection >= 0)  # (M, 3) brick coordinates, C order as the page walks them
    if not len(coords):
        return None
    ids = level.indirection[tuple(coords.T)]
    weights = alpha[level.density[ids]]  # (M, B, B, B)
    m, x, y, z = np.nonzero(weights)
    ijk = coords[m] * b + np.stack([x, y, z], -1)  # voxel indices
    weights = weights[m, x, y, z]
    keep = (ijk < np.asarray(level.dims)).all(-1)
    ijk, weights = ijk[keep], weights[keep]
    if inside is not None and len(ijk):
        centres = np.asarray(level.origin) + (ijk + 0.5) * level.voxel_size
        mask = inside(centres)
        ijk, weights = ijk[mask], weights[mask]
    total = float(weights.sum()) if len(weights) else 0.0
    if not total > 0:
        return None
    box = np.zeros((2, 3))
    for a in range(3):
        running = np.cumsum(np.bincount(ijk[:, a], weights, minlength=level.dims[a]))
        first = int(np.searchsorted(running, TRIM * running[-1]))
        last = min(int(np.searchsorted(running, (1 - TRIM) * running[-1])), level.dims[a] - 1)
        box[:, a] = level.origin[a] + np.array([first, last + 1]) * level.voxel_size
    return box


def _transform_box(box: np.ndarray, transform) -> np.ndarray:
    m = np.asarray(transform, np.float64).reshape(4, 4)
    corners = np.array([[box[(c >> a) & 1, a] for a in range(3)] for c in range(8)])
    world = corners @ m[:3, :3].T + m[:3, 3]
    return np.stack([world.min(0), world.max(0)])


def product_box(asset: Asset) -> np.ndarray:
    """``(2, 3)``: the product's box in world space, as the page frames it."""
    boxes = []
    for obj in asset.dynamic[:MAX_DYNAMIC]:
        d = obj.deformation
        rb, grid = np.asarray(d.region_box, np.float64), np.asarray(d.region.shape)

        def inside(points, rb=rb, grid=grid, region=d.region):
            cells = np.floor((points - rb[0]) / (rb[1] - rb[0]) * grid).astype(np.int64)
            ok = ((cells >= 0) & (cells < grid)).all(-1)
            ok[ok] = region[tuple(cells[ok].T)] != 0
            return ok

        levels = obj.levels[:len(asset.static.levels)]
        box = _level_content(levels[-1], inside)
        if box is not None:
            boxes.append(_transform_box(box, obj.transform))
    if boxes:
        return np.stack([np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)])
    box = _level_content(asset.static.levels[-1])
    return box if box is not None else np.asarray(asset.box, np.float64)


def _forward(azimuth: float, elevation: float) -> np.ndarray:
    ce = math.cos(elevation)
    return np.array([-ce * math.cos(azimuth), -ce * math.sin(azimuth), -math.sin(elevation)])


def _extent(box, target, azimuth, elevation, distance, f, width, height) -> tuple[float, float]:
    forward = _forward(azimuth, elevation)
    eye = target - forward * distance
    c2w = look_at(eye, target)
    corners = np.array([[box[(c >> a) & 1, a] for a in range(3)] for c in range(8)]) - eye
    depth = corners @ forward
    if not (depth > 0).all():
        return math.inf, math.inf
    x, y = f * (corners @ c2w[:3, 0]) / depth, f * (corners @ c2w[:3, 1]) / depth
    return float(np.ptp(x)) / width, float(np.ptp(y)) / height


def _nearest(fits, lo: float, hi: float) -> float:
    if fits(lo):
        return lo
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        if fits(mid):
            hi = mid
        else:
            lo = mid
    return hi


def framed_orbit(box, f: float, width: int, height: int) -> dict:
    """The first orbit for a ``width`` x ``height`` view of focal ``f`` (pixels): target, distance,
    azimuth and elevation (radians), radius (the box's bounding sphere)."""
    box = np.asarray(box, np.float64)
    target, radius = box.mean(0), 0.5 * float(np.linalg.norm(box[1] - box[0]))
    elevation, azimuth = math.radians(ELEVATION_DEG), 0.0
    lo, hi = radius * 1.0001, radius * 1e4
    fill = _nearest(lambda d: _extent(box, target, azimuth, elevation, d, f, width, height)[1] <= FILL, lo, hi)

    def turntable(d):
        for k in range(TURNTABLE_STEPS):
            w, h = _extent(box, target, 2 * math.pi * k / TURNTABLE_STEPS, elevation, d, f, width, height)
            if w > MAX_FILL[0] or h > MAX_FILL[1]:
                return False
        return True

    return {"target": target, "distance": max(fill, _nearest(turntable, lo, hi)), "azimuth": azimuth,
            "elevation": elevation, "radius": radius}


def first_camera(asset: Asset, width: int, height: int) -> Cameras:
    """The page's first camera for a ``width`` x ``height`` view (the pinhole of ``main.js``)."""
    f = float(focal_from_fov(math.radians(FOV_X_DEG), width))
    orbit = framed_orbit(product_box(asset), f, width, height)
    eye = orbit["target"] - _forward(orbit["azimuth"], orbit["elevation"]) * orbit["distance"]
    return Cameras(look_at(eye, orbit["target"])[None], f, f, width / 2, height / 2, width, height)
