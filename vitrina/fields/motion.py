"""The rigid part of a moving product: a turntable, estimated from the label maps.

A product on a turntable turns about one axis at a steady speed. Δ(x, t) as an MLP would have to learn
that coherent motion point by point (it fails once the product moves more than its own size, issue 33);
a turntable has five numbers: the axis (a unit direction and a point on it) and the speed. The
canonical frame is the product at t = 0, so a world point x at time t comes from the canonical point

    x_c = R(axis, -θ(t)) (x - pivot) + pivot,   θ(t) = 2π · turns · t   (t in [0, 1], right-handed about axis)

(:class:`~vitrina.fields.deformation.DeformationField` adds it to its MLP's residual, which a
turntable run leaves at zero). :func:`estimate_turntable` finds it: the axis is the scene's up (+z:
vitrina's scenes are normalised so) through the point nearest to every silhouette's centroid ray, the
speed is the one whose visual hull best covers every frame's silhouette (a wrong speed carves the
product away; turntable clips have one camera per time, so no other frame-to-frame cue is free). The
training (:mod:`vitrina.train.turntable`) keeps it fixed.
"""
from __future__ import annotations

import math

import numpy as np
import torch

SPEED_RANGE = 2.0  # turns per clip searched either way: a 25-30 frame clip turns far less
COARSE_STEP = 0.02  # turns per clip: 7.2 degrees at the clip's end, inside the best's plateau
FINE_STEP = 0.002


def rotation_matrices(axis: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rodrigues: unit ``axis (3,)`` and ``angles (P,)`` radians -> ``(P, 3, 3)`` rotations (differentiable)."""
    k = axis / axis.norm()
    zero = torch.zeros((), dtype=k.dtype)
    cross = torch.stack([torch.stack([zero, -k[2], k[1]]), torch.stack([k[2], zero, -k[0]]),
                         torch.stack([-k[1], k[0], zero])])
    s, c = torch.sin(angles)[:, None, None], torch.cos(angles)[:, None, None]
    return torch.eye(3, dtype=k.dtype) + s * cross + (1 - c) * (cross @ cross)


def turned_back(points: torch.Tensor, times: torch.Tensor, axis: torch.Tensor, pivot: torch.Tensor,
                turns: torch.Tensor) -> torch.Tensor:
    """World points ``(P, 3)`` at ``times (P,)`` -> the canonical points (t = 0) of a turn of ``turns``
    over the clip about ``axis`` through ``pivot``: Rodrigues' formula on vectors (a handful of
    ``(P, 3)`` operations a sample, where ``(P, 3, 3)`` matrices cost a step several times more)."""
    k = axis / axis.norm()
    angle = -2 * math.pi * turns * times.to(turns.dtype)
    c, s = torch.cos(angle)[:, None], torch.sin(angle)[:, None]
    v = (points - pivot).to(k.dtype)
    rotated = v * c + torch.linalg.cross(k.expand_as(v), v) * s + k * ((v @ k)[:, None] * (1 - c))
    return rotated + pivot


class Turntable(torch.nn.Module):
    """The rigid turn: world points ``(P, 3)`` at times ``(P,)`` -> canonical points (see the module docstring).

    ``axis`` is kept unnormalised as a parameter (its direction is what counts), ``pivot`` is a point on
    the axis (world units), ``turns`` the turns over the clip (negative: clockwise about ``axis``).
    """

    def __init__(self, axis=(0.0, 0.0, 1.0), pivot=(0.0, 0.0, 0.0), turns: float = 0.0):
        super().__init__()
        self.axis = torch.nn.Parameter(torch.as_tensor(axis, dtype=torch.float32).clone())
        self.pivot = torch.nn.Parameter(torch.as_tensor(pivot, dtype=torch.float32).clone())
        self.turns = torch.nn.Parameter(torch.tensor(float(turns)))

    def angles(self, times: torch.Tensor) -> torch.Tensor:
        """θ(t) in radians, ``(P,)``."""
        return 2 * math.pi * self.turns * times.to(self.turns.dtype)

    def canonical(self, points: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
        return turned_back(points, times, self.axis, self.pivot, self.turns)

    def forward(self, points: torch.Tensor, times: torch.Tensor) -> torch.Tensor:
        """The rigid displacement ``x_c - x``, ``(P, 3)``."""
        return (self.canonical(points, times) - points).to(points.dtype)

    def object_to_world(self, time: float) -> np.ndarray:
        """``(4, 4)``: the canonical object placed at ``time`` (the viewer's per-keyframe transform)."""
        with torch.no_grad():
            rot = rotation_matrices(self.axis, self.angles(torch.tensor([float(time)])))[0].double().numpy()
        pivot = self.pivot.detach().double().numpy()
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = rot, pivot - rot @ pivot
        return out

    def describe(self) -> dict:
        axis = self.axis.detach() / self.axis.detach().norm()
        return {"axis": [round(float(v), 6) for v in axis], "pivot": [round(float(v), 6) for v in self.pivot.detach()],
                "turns": round(float(self.turns.detach()), 6)}


# ---- the estimate from the label maps ------------------------------------------------------------------


def _coverage(masks, cameras, frames, times, rel: torch.Tensor, pivot: np.ndarray, speeds: np.ndarray) -> np.ndarray:
    """For each candidate speed ``(S,)`` of a turn about +z: the visual hull of ``rel`` (canonical cells
    ``(V, 3)``, relative to the pivot) carved by every frame's label map, then how much of the label maps
    its projection covers (mean over frames) -> ``(S,)``. A wrong speed carves the product away (low
    coverage), and a speed that holds the cameras still in the object's frame keeps a big hull whose
    outline still misses the silhouettes seen from elsewhere — coverage, unlike the hull's size, has
    no such degenerate best.

    A turn by angle a about +z is linear in (cos a, sin a), so each frame's camera-space points are
    ``cos a · A + sin a · B + C`` with ``A, B, C (V, 3)`` computed once a frame."""
    n_speeds, n_cells = len(speeds), len(rel)
    x, y, z = rel[:, 0:1], rel[:, 1:2], rel[:, 2:3]

    def camera_terms(k):
        i = int(frames[k])
        if cameras.is_distorted[i]:
            raise ValueError("the turntable estimate takes undistorted cameras")
        w2c = torch.as_tensor(cameras.w2c_cv(i), dtype=torch.float32)
        rot, shift = w2c[:3, :3], w2c[:3, 3] + w2c[:3, :3] @ torch.as_tensor(pivot, dtype=torch.float32)
        return x * rot[:, 0] + y * rot[:, 1], x * rot[:, 1] - y * rot[:, 0], z * rot[:, 2] + shift

    def pixels(k, pairs):  # frame k's pixel (flat index) of (speed, cell) pairs, and whether it is seen
        mask, i = masks[k][0], int(frames[k])
        a_, b_, c_ = (t[pairs[1]] for t in camera_terms(k))
        angle = torch.as_tensor(2 * np.pi * speeds * times[k], dtype=torch.float32)[pairs[0], None]
        cam = torch.cos(angle) * a_ + torch.sin(angle) * b_ + c_
        scale = mask.shape[1] / float(cameras.width[i])
        u = torch.floor((cam[:, 0] / cam[:, 2] * float(cameras.fx[i]) + float(cameras.cx[i])) * scale)
        v = torch.floor((cam[:, 1] / cam[:, 2] * float(cameras.fy[i]) + float(cameras.cy[i])) * scale)
        h, w = mask.shape
        seen = (cam[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        return torch.where(seen, v.clamp(0, h - 1).long() * w + u.clamp(0, w - 1).long(), 0), seen

    pairs = (torch.arange(n_speeds).repeat_interleave(n_cells), torch.arange(n_cells).repeat(n_speeds))
    for k in range(len(masks)):  # carve (a cell outside a picture is not carved by it); what is gone stays gone
        flat, seen = pixels(k, pairs)
        keep = ~seen | masks[k][0].reshape(-1)[flat]
        pairs = (pairs[0][keep], pairs[1][keep])
    cells = pairs  # the hull: (speed, cell) pairs left
    coverage = torch.zeros(n_speeds, dtype=torch.float64)
    for k, (_, core) in enumerate(masks):  # draw the hull (projected again: keeping every frame's costs more)
        flat, seen = pixels(k, cells)
        drawn = torch.zeros(n_speeds, core.numel(), dtype=torch.bool)
        drawn[cells[0][seen], flat[seen]] = True
        drawn = torch.nn.functional.max_pool2d(drawn.view(n_speeds, 1, *core.shape).float(), 3, 1, 1) > 0
        coverage += (drawn.view(n_speeds, -1) & core.reshape(-1)).sum(1) / max(int(core.sum()), 1)
    return (coverage / len(masks)).numpy()


def _swept_cylinder(scene, frames, masks) -> tuple[np.ndarray, float, float, float]:
    """Where the product turns, from its silhouettes: the pivot ``(3,)`` nearest to every frame's ray
    through its silhouette's centroid (on a turntable they circle the axis), and the cylinder about +z
    through it that holds every silhouette: ``(pivot, radius, z0, z1)``, world units."""
    cameras = scene.cameras
    origins, dirs, extents = [], [], []
    for mask, i in zip(masks, frames):
        vs, us = np.nonzero(mask)
        if len(us) == 0:
            continue
        o, d = cameras.pixel_rays(int(i), np.array([[us.mean() + 0.5, vs.mean() + 0.5]]))
        origins.append(o[0])
        dirs.append(d[0] / np.linalg.norm(d[0]))
        extents.append((int(i), us, vs))
    origins, dirs = np.array(origins), np.array(dirs)
    across = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]  # (M, 3, 3) projectors across each ray
    pivot = np.linalg.lstsq(across.sum(0), np.einsum("mij,mj->i", across, origins), rcond=None)[0]
    radius, z0, z1 = 0.0, np.inf, -np.inf
    for i, us, vs in extents:  # the silhouette's extent at the pivot's depth, in world units
        uv, depth = cameras.project(pivot[None], i)
        if depth[0] <= 0:
            continue
        radius = max(radius, np.abs(us + 0.5 - uv[0, 0]).max() * depth[0] / float(cameras.fx[i]))
        half = np.array([vs.min(), vs.max() + 1.0]) - uv[0, 1]
        per_px = depth[0] / float(cameras.fy[i])  # world units a pixel at the pivot's depth (image v points down)
        z0, z1 = min(z0, pivot[2] - half[1] * per_px), max(z1, pivot[2] - half[0] * per_px)
    return pivot, 1.1 * radius, z0, z1


@torch.no_grad()
def estimate_turntable(scene, frames, dynamic_labels, resolution: int = 20,
                       log=print) -> tuple[Turntable, tuple[float, float, float]]:
    """The turntable that best explains the label maps of ``frames`` (see the module docstring).

    The pivot and the cylinder the hull is carved in (``resolution`` cells across) come from the
    silhouettes (:func:`_swept_cylinder`); the label maps are scaled so that a cell covers about a
    pixel, dilated by a pixel to carve (cells are coarse) and compared undilated. Speeds: a coarse
    search over ±``SPEED_RANGE`` turns, then a fine one at twice the resolution around the best; the
    best is a plateau (a hull of coarse cells explains its silhouettes for nearby speeds too), so the
    middle of the plateau is taken. Returns the turntable and the cylinder it sweeps, ``(radius, z0,
    z1)`` world units.
    """
    import cv2

    frames = np.asarray(frames)
    times = np.asarray(scene.times, np.float64)[frames]
    full = [np.isin(scene.load_mask(int(i)), dynamic_labels).astype(np.uint8) for i in frames]
    pivot, radius, z0, z1 = _swept_cylinder(scene, frames, full)
    cameras = scene.cameras
    distance = float(np.median(np.linalg.norm(cameras.centers[frames] - pivot, axis=1)))

    def search(speeds, cells_across):
        ticks = (torch.arange(cells_across, dtype=torch.float32) + 0.5) / cells_across
        lo = torch.tensor([-radius, -radius, z0 - pivot[2]], dtype=torch.float32)
        span = torch.tensor([2 * radius, 2 * radius, z1 - z0], dtype=torch.float32)
        rel = lo + torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).reshape(-1, 3) * span
        rel = rel[rel[:, :2].norm(dim=1) <= radius]
        scale = min(1.0, distance * cells_across / (2 * radius * float(np.median(cameras.fx[frames]))))
        masks = []
        for labels in full:
            small = cv2.resize(labels, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            masks.append((torch.from_numpy(cv2.dilate(small, np.ones((3, 3), np.uint8)) > 0), torch.from_numpy(small > 0)))
        chunk = max(1, 1_000_000 // len(rel))
        return np.concatenate([_coverage(masks, cameras, frames, times, rel, pivot, speeds[a:a + chunk])
                               for a in range(0, len(speeds), chunk)])

    def plateau_middle(speeds, scores):
        best = int(np.argmax(scores))
        lo = hi = best
        while lo > 0 and scores[lo - 1] >= scores[best] - 1e-3:
            lo -= 1
        while hi < len(scores) - 1 and scores[hi + 1] >= scores[best] - 1e-3:
            hi += 1
        return 0.5 * (speeds[lo] + speeds[hi]), float(scores[best])

    coarse = np.arange(-SPEED_RANGE, SPEED_RANGE + 1e-9, COARSE_STEP)
    coarse_scores = search(coarse, resolution)
    speed, _ = plateau_middle(coarse, coarse_scores)
    fine = np.arange(speed - 2 * COARSE_STEP, speed + 2 * COARSE_STEP + 1e-9, FINE_STEP)
    speed, covered = plateau_middle(fine, search(fine, 2 * resolution))
    still = float(coarse_scores[int(np.argmin(np.abs(coarse)))])
    log(f"turntable from the label maps: {speed:+.3f} turns over the clip about +z through "
        f"({pivot[0]:.3f}, {pivot[1]:.3f}); silhouettes covered {covered:.1%} (standing still: {still:.1%})")
    return Turntable((0.0, 0.0, 1.0), pivot, speed), (float(radius), float(z0), float(z1))
