"""What sparse points say about a capture: the support plane, the product's points and box, the stand.

Everything is in the scene's world frame and units. Tolerances are fractions of ``scale``, the median
distance from the cameras to their common focus, so one setting serves a DTU skull seen from 4 units
and a synthetic watch seen from 2.2.

- The **support plane** is the plane (normal within ``max_tilt_deg`` of the cameras' mean up, below
  the focus) with the most points near the focus: a table, a plinth top, a product's own base plate.
- The **product** is the connected cluster of points above it holding most points near the focus.
- The **support patch** is the plane's points connected to the product. It is a **stand** when it
  looks like the background (most of its points have colors common at the image borders: it
  continues out of the pictures, as a table does) or when it goes down like a pedestal; a flat base
  unlike the background with nothing under it (LEGO's base plate on white) is part of the product.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from vitrina.cameras import Cameras
from vitrina.datasets.scene import focus_point


@dataclass
class GeometryConfig:
    """Settings of :func:`analyse`; lengths are fractions of ``scale``.

    - ``plane_tolerance``: a point this close to a plane is on it (a DTU table's points: 0.001).
    - ``link``: points closer than this are connected (the product cluster); ``patch_link`` for
      the support patch, whose points are sparser (a plain plinth top: 13 instead of 33 points
      linked at ``link`` in a 20-photo capture).
    - ``near``: the radius around the focus that scores planes and clusters.
    - ``max_tilt_deg``: largest angle between the support's normal and the cameras' mean up.
    - ``ransac_iterations``; ``outlier_sigma``: statistical outlier filter on the mean 8-NN distance.
    - ``min_product_points``: a product cluster with fewer points is not trusted (the scene box is
      used instead).
    - ``box_margin``: the product box grows by this fraction of its size on every side, since SfM
      finds no points on textureless parts (a skull's smooth cranium).
    - ``background_likeness``, ``pedestal``: the support is a stand when at least this fraction of
      its points looks like the image borders, or when it goes down at least this fraction of the
      product's height.
    """

    plane_tolerance: float = 0.003
    link: float = 0.1
    patch_link: float = 0.2
    near: float = 0.3
    max_tilt_deg: float = 60.0
    ransac_iterations: int = 6000
    outlier_sigma: float = 2.0
    min_product_points: int = 20
    box_margin: float = 0.3
    background_likeness: float = 0.3
    pedestal: float = 0.2
    seed: int = 0


@dataclass
class Box:
    """An oriented box: a world point ``x`` is inside when ``(x - origin) @ axes.T`` lies in
    ``[lo, hi]``. ``axes (3, 3)``: rows are unit axes (the third is "up" on a support plane)."""

    origin: np.ndarray
    axes: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @staticmethod
    def from_corners(values) -> "Box":
        """The world-axis box ``(x0, y0, z0, x1, y1, z1)`` (scene units)."""
        corners = np.asarray(values, dtype=np.float64).reshape(2, 3)
        return Box(np.zeros(3), np.eye(3), corners.min(0), corners.max(0))

    def to_local(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.origin) @ self.axes.T

    def contains(self, points: np.ndarray) -> np.ndarray:
        local = self.to_local(points)
        return np.all((local >= self.lo) & (local <= self.hi), axis=1)

    def corners(self) -> np.ndarray:
        """The 8 corners, world ``(8, 3)``."""
        pick = np.array(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij")).reshape(3, -1).T
        return np.where(pick == 0, self.lo, self.hi) @ self.axes + self.origin

    def as_dict(self) -> dict:
        return {"origin": self.origin.tolist(), "axes": self.axes.tolist(), "lo": self.lo.tolist(),
                "hi": self.hi.tolist()}


@dataclass
class Stand:
    """A prism under the support plane, in a plane frame (``origin`` on the plane; ``axes`` rows e1,
    e2 in the plane and its upward normal): the convex counter-clockwise ``polygon (K, 2)`` in
    (e1, e2) from height ``bottom`` (< 0, scene units) up to 0; ``points (P, 3)`` world: the
    stand's sparse points (the support patch and what is under it)."""

    origin: np.ndarray
    axes: np.ndarray
    polygon: np.ndarray
    bottom: float
    points: np.ndarray

    def grown(self, fraction: float, bottom: float) -> "Stand":
        """The prism widened by ``fraction`` of its size about its centre, reaching down to ``bottom``."""
        centre = self.polygon.mean(0)
        return Stand(self.origin, self.axes, centre + (1 + fraction) * (self.polygon - centre),
                     min(self.bottom, bottom), self.points)

    def ring(self, height: float) -> np.ndarray:
        """The polygon's vertices at ``height``, world ``(K, 3)``."""
        local = np.column_stack([self.polygon, np.full(len(self.polygon), height)])
        return local @ self.axes + self.origin


@dataclass
class Geometry:
    """What :func:`analyse` found. ``plane (4,)`` is ``(n, d)`` with ``n . x + d = 0`` and ``n`` up, or
    None; ``product_points (P, 3)`` world; ``box`` the region the product is in; ``stand`` or None;
    ``stats`` counts and measures, ``notes`` the decisions in words (both for the report)."""

    scale: float
    focus: np.ndarray
    plane: np.ndarray | None
    product_points: np.ndarray
    box: Box
    stand: Stand | None
    stats: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def summary(self) -> dict:
        return {"box": self.box.as_dict(), "plane": None if self.plane is None else self.plane.tolist(),
                "stand": self.stand is not None, "stats": self.stats, "notes": self.notes}


def camera_frame(cameras: Cameras) -> tuple[np.ndarray, float, np.ndarray]:
    """``focus (3,)`` (nearest point to the optical axes), ``scale`` (median camera distance to it)
    and the cameras' mean ``up (3,)`` unit vector."""
    focus = focus_point(cameras)
    scale = float(np.median(np.linalg.norm(cameras.centers - focus, axis=1)))
    up = cameras.c2w[:, :3, 1].mean(0)
    return focus, scale, up / (np.linalg.norm(up) + 1e-12)


def remove_outliers(points: np.ndarray, sigma: float, k: int = 8) -> np.ndarray:
    """Boolean ``(P,)``: points whose mean distance to their ``k`` nearest neighbours is at most
    ``sigma`` standard deviations above the cloud's mean (isolated SfM mismatches are not)."""
    if len(points) <= k:
        return np.ones(len(points), bool)
    dist, _ = cKDTree(points).query(points, k + 1)
    mean = dist[:, 1:].mean(1)
    return mean <= mean.mean() + sigma * mean.std()


def _planes(normal: np.ndarray, point: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals ``(K, 3)`` turned towards ``up`` and offsets ``(K,)`` of planes through ``point``."""
    normal = normal / np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    normal = normal * np.where(normal @ up < 0, -1.0, 1.0)[:, None]
    return normal, -np.einsum("kj,kj->k", normal, point)


def _refit(points: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane ``(n, d)`` through ``points (P, 3)``, ``n`` towards ``up``."""
    center = points.mean(0)
    n = np.linalg.svd(points - center)[2][2]
    n = n if n @ up > 0 else -n
    return n, float(-n @ center)


def fit_support_plane(points: np.ndarray, focus: np.ndarray, up: np.ndarray, scale: float,
                      cfg: GeometryConfig, centers: np.ndarray) -> np.ndarray | None:
    """RANSAC for the support: returns ``(4,)`` ``(n, d)`` with ``n . up > 0``, or None.

    Hypotheses are planes through 3 points: half drawn anywhere, half from one point near the focus
    and two of its 12 nearest neighbours (a plinth top with 1% of a capture's points is almost never
    drawn thrice by chance, but its points are each other's neighbours). A plane is kept when
    near-horizontal (``max_tilt_deg`` from ``up``) with ``focus`` and every camera centre
    (``centers (N, 3)``) above it, and scored by its inliers minus the points under it, both within
    ``near`` of the focus. The 20 best are refitted by least squares to their inliers (a plane
    through 3 close points tilts) and rescored; the winner is refitted to all its inliers.
    """
    tol = cfg.plane_tolerance * scale
    near = points[np.linalg.norm(points - focus, axis=1) < cfg.near * scale]
    if len(points) < 20 or len(near) < 13:
        return None
    rng = np.random.default_rng(cfg.seed)
    half = cfg.ransac_iterations // 2
    anywhere = points[rng.integers(0, len(points), (half, 3))]
    _, neighbours = cKDTree(points).query(near, 13)
    local = points[neighbours[np.arange(len(near))[rng.integers(0, len(near), half)][:, None],
                              np.column_stack([np.zeros(half, int), rng.choice(np.arange(1, 13), (half, 2))])]]
    tri = np.concatenate([anywhere, local])
    normal, offset = _planes(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), tri[:, 0], up)

    def admissible(n: np.ndarray, d: np.ndarray) -> np.ndarray:
        # A support is under the product and under every camera (a phone is not held below the
        # table); the cameras' mean up is only a rough "up": one-sided captures tilt it (DTU: 43 deg).
        return ((n @ up > np.cos(np.radians(cfg.max_tilt_deg))) & (n @ focus + d > 2 * tol)
                & np.all(centers @ n.T + d > 0, axis=0))

    def score(n: np.ndarray, d: np.ndarray) -> np.ndarray:
        # Points on it and (almost) none under it near the product: a plane through the product has
        # many under it. In chunks: one (P, K) distance matrix for all hypotheses would be large.
        out = []
        for k in range(0, len(n), 512):
            dist = near @ n[k:k + 512].T + d[k:k + 512]
            out.append((np.abs(dist) < tol).sum(0) - (dist < -2 * tol).sum(0))
        return np.concatenate(out) if out else np.zeros(0, int)

    keep = admissible(normal, offset)
    normal, offset = normal[keep], offset[keep]
    if not len(normal):
        return None
    best_n, best_d, best = None, 0.0, 9  # a support needs at least 10 points near the focus
    for k in np.argsort(-score(normal, offset))[:20]:
        on = near[np.abs(near @ normal[k] + offset[k]) < 3 * tol]
        if len(on) < 3:
            continue
        n, d = _refit(on, up)
        if admissible(n[None], np.array([d]))[0] and (value := score(n[None], np.array([d]))[0]) > best:
            best_n, best_d, best = n, d, value
    if best_n is None:
        return None
    n, d = _refit(points[np.abs(points @ best_n + best_d) < tol], up)
    return np.append(n, d)


def components(points: np.ndarray, radius: float) -> np.ndarray:
    """Connected-component label ``(P,)`` of the graph that links points closer than ``radius``."""
    if not len(points):
        return np.zeros(0, np.int64)
    tree = cKDTree(points)
    graph = tree.sparse_distance_matrix(tree, radius, output_type="coo_matrix")
    return connected_components(graph, directed=False)[1]


def convex_outline(flat: np.ndarray, margin: float) -> np.ndarray | None:
    """Counter-clockwise convex hull ``(K, 2)`` of 2-D points grown by ``margin`` (the hull of a
    16-gon around each hull vertex), or None when the points are too few or collinear."""
    if len(flat) < 3:
        return None
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = margin * np.stack([np.cos(angles), np.sin(angles)], -1)
    try:
        grown = (flat[ConvexHull(flat).vertices, None] + ring[None]).reshape(-1, 2)
        return grown[ConvexHull(grown).vertices]
    except QhullError:
        return None


def inside_polygon(xy: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Boolean ``(M,)``: 2-D points inside a convex counter-clockwise ``polygon (K, 2)``."""
    a, edge = polygon, np.roll(polygon, -1, axis=0) - polygon
    cross = edge[None, :, 0] * (xy[:, None, 1] - a[None, :, 1]) - edge[None, :, 1] * (xy[:, None, 0] - a[None, :, 0])
    return np.all(cross >= 0, axis=1)


def plane_axes(normal: np.ndarray, spread: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rows e1, e2, n: e1 the main in-plane direction of ``spread (P, 3)``, e2 = n x e1."""
    flat = spread - spread.mean(0)
    flat = flat - np.outer(flat @ normal, normal)
    e1 = np.linalg.svd(flat, full_matrices=False)[2][0] if len(flat) >= 2 else np.zeros(3)
    if np.linalg.norm(e1) < 1e-9:  # no spread: any in-plane direction
        e1 = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    e1 = e1 / np.linalg.norm(e1)
    return np.stack([e1, np.cross(normal, e1), normal])


def padded_box(origin: np.ndarray, axes: np.ndarray, points: np.ndarray, focus: np.ndarray, margin: float,
               pad: float, floor: float | None = None) -> Box:
    """The box (frame ``origin``, ``axes``) around the 1st-99th percentile of ``points`` per axis,
    at least twice as high above its floor as ``focus`` (world), grown by ``margin`` of its size plus
    ``pad`` on each side; ``floor`` sets its lowest height.

    Twice the focus, because the cameras aim at the product's middle while SfM may find no points on
    its upper part (a bottle's plain glass neck and cap above a textured label).
    """
    local = (points - origin) @ axes.T
    lo, hi = np.percentile(local, 1, axis=0), np.percentile(local, 99, axis=0)
    if floor is not None:
        lo[2] = floor
    hi[2] = max(hi[2], 2 * ((focus - origin) @ axes[2]) - lo[2])
    grow = margin * (hi - lo) + pad
    lo, hi = lo - grow, hi + grow
    if floor is not None:
        lo[2] = floor
    return Box(origin, axes, lo, hi)


def analyse(points: np.ndarray | None, cameras: Cameras, cfg: GeometryConfig | None = None,
            product_box: Box | None = None, fallback_box: np.ndarray | None = None,
            background_likeness: Callable[[np.ndarray], float] | None = None) -> Geometry:
    """Support plane, product points and box, and stand from sparse ``points (P, 3)``.

    ``product_box`` (the user's) replaces the box found from the points. When the product cluster has
    under ``min_product_points`` the product box is ``fallback_box (2, 3)`` (the scene box) and there
    is no stand.
    ``background_likeness(points) -> [0, 1]`` says how much those points look like the image borders
    (:func:`vitrina.segment.refine.border_likeness`); without it only a pedestal makes a stand.
    """
    cfg = cfg or GeometryConfig()
    focus, scale, up = camera_frame(cameras)
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[remove_outliers(pts, cfg.outlier_sigma)]
    if product_box is not None:
        focus = product_box.corners().mean(0)
    tol, link = cfg.plane_tolerance * scale, cfg.link * scale
    plane = fit_support_plane(pts, focus, up, scale, cfg, cameras.centers)
    geo = Geometry(scale, focus, plane, np.zeros((0, 3)), product_box, None, {"points": len(pts)})
    height = pts @ plane[:3] + plane[3] if plane is not None else (pts - focus) @ up
    if plane is None:
        geo.notes.append(f"no support plane among {len(pts)} points")

    if product_box is not None:  # its points, less those on or under the support (a box drawn loosely)
        geo.product_points = pts[product_box.contains(pts) & ((height > 2 * tol) if plane is not None else True)]
        geo.notes.append("product box given by the user")
    else:
        candidates = pts[height > 2 * tol] if plane is not None else pts
        near = np.linalg.norm(candidates - focus, axis=1) < cfg.near * scale
        labels = components(candidates, link)
        cluster = candidates[labels == np.bincount(labels[near]).argmax()] if near.any() else candidates[:0]
        if len(cluster) < cfg.min_product_points:
            box = fallback_box if fallback_box is not None else np.stack([focus - 0.25 * scale, focus + 0.25 * scale])
            geo.box, geo.plane = Box.from_corners(np.ravel(box)), None
            geo.notes.append(f"only {len(cluster)} points on the product: the product box is the scene box")
            return geo
        geo.product_points = cluster
    product = geo.product_points
    geo.stats["product_points"] = len(product)
    if plane is None:
        if geo.box is None:
            geo.box = padded_box(focus, np.eye(3), product, focus, cfg.box_margin, 2 * tol)
        return geo

    origin = focus - (plane[:3] @ focus + plane[3]) * plane[:3]
    axes = plane_axes(plane[:3], product if len(product) >= 2 else pts)
    # The support patch: points on the plane linked to the product (through the product's points).
    on_plane = np.flatnonzero(np.abs(height) < tol)
    labels = components(np.concatenate([product, pts[on_plane]]), cfg.patch_link * scale)
    patch = pts[on_plane[np.isin(labels[len(product):], labels[:len(product)])]]
    # Grown by a margin: the patch's points stop short of the support's real edge (a plinth's sides).
    polygon = convex_outline(((patch - origin) @ axes.T)[:, :2], 5 * tol)
    below = pts[height < -2 * tol]
    under = np.zeros(len(below), bool)
    if polygon is not None and len(below):
        under = inside_polygon(((below - origin) @ axes.T)[:, :2], polygon)
    depth = float(np.percentile(-(below[under] @ plane[:3] + plane[3]), 95)) if under.any() else 0.0
    product_height = float(np.percentile(product @ plane[:3] + plane[3], 99)) if len(product) else 0.0
    likeness = background_likeness(patch) if background_likeness is not None and len(patch) else 0.0
    geo.stats |= {"support_points": len(patch), "support_depth": round(depth, 6),
                  "product_height": round(product_height, 6), "support_background_likeness": round(likeness, 4)}
    if polygon is not None and product_height > 0 and (
            likeness >= cfg.background_likeness or depth >= cfg.pedestal * product_height):
        geo.stand = Stand(origin, axes, polygon, -max(depth, 2 * tol), np.concatenate([patch, below[under]]))
        geo.notes.append(f"stand: the support under the product ({len(patch)} points) looks {likeness:.0%} "
                         f"like the image borders and goes {depth:.3g} down")
    else:
        geo.notes.append(f"no stand: the support under the product ({len(patch)} points) looks {likeness:.0%} "
                         f"like the image borders and goes only {depth:.3g} down, so it is the product's base")
        product = geo.product_points = np.concatenate([product, patch, below[under]])
    if geo.box is None:
        geo.box = padded_box(origin, axes, product, focus, cfg.box_margin, 2 * tol, floor=-tol if geo.stand else None)
    return geo
