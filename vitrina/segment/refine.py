"""Per-image refinement by color (OpenCV GrabCut) and multi-view consistency (a voxel volume).

Images are cut at a reduced working size (``SegmentConfig.work_size`` on the long side): GrabCut's
time grows with the pixel count, and 400 px lost nothing against 600 px on 20 DTU views (product
IoU 0.944 and 0.934; 300 px: 0.938, but LEGO and synth lost 0.6-2 points there). Scaling labels
back up costs at most 0.005 IoU (DTU's own masks, down to 400 px and up again: 0.995).
Only RGB reaches this module: RGBA images are composited on the scene's background first
(:meth:`Scene.load_image`), so an alpha channel is never an input.
"""
from __future__ import annotations

import cv2
import numpy as np

from vitrina.cameras import Cameras
from vitrina.segment.geometry import Box, Stand

COLOR_BINS = 8  # quantisation per channel for "common colors" (8^3 bins)
COLOR_COMMON = 0.002  # a bin holding at least this fraction of the sampled pixels is common
BORDER_BAND = 0.05  # the border band is this fraction of the short image side
KNOWN_MIN = 0.01  # the known background must cover this fraction of an image to sample its colors
NEAR = 1e-6  # scene units: stand faces are clipped to lie in front of the camera


def working_cameras(cameras: Cameras, long_side: int) -> Cameras:
    """The cameras of images resized so that their long side is at most ``long_side`` pixels."""
    f = np.minimum(1.0, long_side / np.maximum(cameras.width, cameras.height))
    c = cameras
    return Cameras(c.c2w, c.fx * f, c.fy * f, c.cx * f, c.cy * f, np.round(c.width * f), np.round(c.height * f),
                   c.distortion)


def to_working(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """float RGB ``(H, W, 3)`` in [0, 1] -> uint8 RGB resized (area average) to ``size = (w, h)``."""
    rgb8 = np.round(np.clip(image[..., :3], 0, 1) * 255).astype(np.uint8)
    if (rgb8.shape[1], rgb8.shape[0]) == tuple(size):
        return rgb8
    return cv2.resize(rgb8, size, interpolation=cv2.INTER_AREA)


def common_colors(rgb8: np.ndarray, sample: np.ndarray) -> np.ndarray:
    """Boolean ``(H, W)``: pixels whose quantised color is common among the ``sample`` pixels
    (``(H, W)`` bool); all False for an empty sample."""
    q = (rgb8.astype(np.int64) * COLOR_BINS) // 256
    q = (q[..., 0] * COLOR_BINS + q[..., 1]) * COLOR_BINS + q[..., 2]
    if not sample.any():
        return np.zeros(q.shape, bool)
    return (np.bincount(q[sample], minlength=COLOR_BINS ** 3) >= COLOR_COMMON * sample.sum())[q]


def border_band(shape: tuple[int, int]) -> np.ndarray:
    """Boolean ``(H, W)``: the image's outer band, ``BORDER_BAND`` of the short side wide."""
    h, w = shape
    b = max(1, int(BORDER_BAND * min(h, w)))
    band = np.zeros((h, w), bool)
    band[:b], band[-b:], band[:, :b], band[:, -b:] = True, True, True, True
    return band


def pixels_of(cameras: Cameras, i: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integer pixel ``col, row (P,)`` of world ``points (P, 3)`` in camera i, and whether each lies
    in the image in front of the camera (``col, row`` are 0 where not)."""
    uv, z = cameras.project(points, i)
    with np.errstate(invalid="ignore"):
        col, row = np.floor(uv[:, 0]), np.floor(uv[:, 1])
        ok = (z > 0) & (col >= 0) & (col < cameras.width[i]) & (row >= 0) & (row < cameras.height[i])
    return np.where(ok, col, 0).astype(np.int64), np.where(ok, row, 0).astype(np.int64), ok


def border_likeness(images: list[np.ndarray], cameras: Cameras, points: np.ndarray) -> float:
    """Median over views of the fraction of ``points (P, 3)`` in the image whose color is common in
    its border band: near 1 for a table that runs out of the pictures, 0 for a base plate on white."""
    scores = []
    for i, rgb8 in enumerate(images):
        col, row, ok = pixels_of(cameras, i, points)
        if ok.any():
            scores.append(float(np.mean(common_colors(rgb8, border_band(rgb8.shape[:2]))[row[ok], col[ok]])))
    return float(np.median(scores)) if scores else 0.0


def box_region(cameras: Cameras, i: int, box: Box) -> np.ndarray:
    """Boolean ``(H, W)``: the projection of ``box`` (convex hull of its corners) in camera i; the
    whole image when a corner is behind the camera."""
    h, w = int(cameras.height[i]), int(cameras.width[i])
    uv, z = cameras.project(box.corners(), i)
    if np.any(z <= 0):
        return np.ones((h, w), bool)
    region = np.zeros((h, w), np.uint8)
    hull = cv2.convexHull(np.round(uv * 16).astype(np.int32))  # 4 fractional bits: sub-pixel corners
    cv2.fillConvexPoly(region, hull, 1, lineType=cv2.LINE_8, shift=4)
    return region.astype(bool)


def disc_mask(shape: tuple[int, int], cameras: Cameras, i: int, points: np.ndarray, radius: int) -> np.ndarray:
    """Boolean ``(H, W)``: discs of ``radius`` px around the pixels of ``points (P, 3)``."""
    out = np.zeros(shape, np.uint8)
    col, row, ok = pixels_of(cameras, i, points)
    out[row[ok], col[ok]] = 1
    if radius > 0:
        out = cv2.dilate(out, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2))
    return out.astype(bool)


def first_trimap(rgb8: np.ndarray, region: np.ndarray, seeds: np.ndarray) -> np.ndarray:
    """GrabCut trimap ``(H, W)`` of ``cv2.GC_*`` from the product box's projection ``region`` and
    the product's ``seeds``.

    Outside the region is background. Inside, a color common in the known background (outside
    the region; its border band when the region fills the image) starts as probable background,
    any other as probable product: starting the product's color model with the white of a backdrop,
    or the brown of a table, inside the box made GrabCut keep them (measured: LEGO 0.93 -> 0.99,
    DTU 0.88 -> 0.94 product IoU). ``seeds``: pixels of the product's SfM points, product wherever
    they project (a solid's point lies inside its silhouette, seen or hidden).
    """
    known = ~region if (~region).mean() > KNOWN_MIN else border_band(region.shape)
    trimap = np.where(region, cv2.GC_PR_FGD, cv2.GC_BGD).astype(np.uint8)
    trimap[region & common_colors(rgb8, known)] = cv2.GC_PR_BGD
    trimap[region & seeds] = cv2.GC_FGD
    return trimap


def hull_trimap(hull: np.ndarray, first: np.ndarray, band: int) -> np.ndarray:
    """GrabCut trimap ``(H, W)`` around the product volume's silhouette ``hull``: product where the
    eroded hull and the first cut agree, probable product in the rest of the hull, probable
    background in a ``band``-px ring around it, background beyond."""
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band + 1,) * 2)
    hull8 = hull.astype(np.uint8)
    inner = cv2.erode(hull8, kernel).astype(bool)
    outer = cv2.dilate(hull8, kernel, iterations=2).astype(bool)
    trimap = np.full(hull.shape, cv2.GC_BGD, np.uint8)
    trimap[outer] = cv2.GC_PR_BGD
    trimap[hull] = cv2.GC_PR_FGD
    trimap[inner & first] = cv2.GC_FGD
    return trimap


def grabcut(rgb8: np.ndarray, trimap: np.ndarray, iterations: int) -> np.ndarray:
    """OpenCV GrabCut from a trimap of ``cv2.GC_*`` values ``(H, W)`` -> product bool ``(H, W)``.

    Only the bounding rectangle of the undecided pixels, with a margin of decided ones for the
    color models, is cut (GrabCut's time grows with the pixels it is given).
    """
    decided = (trimap == cv2.GC_FGD) | (trimap == cv2.GC_PR_FGD)
    unsure = (trimap == cv2.GC_PR_FGD) | (trimap == cv2.GC_PR_BGD)
    if not unsure.any():
        return decided
    rows, cols = np.flatnonzero(unsure.any(1)), np.flatnonzero(unsure.any(0))
    h, w = trimap.shape
    pad = max(8, int(0.05 * max(h, w)))
    r0, r1 = max(rows[0] - pad, 0), min(rows[-1] + pad + 1, h)
    c0, c1 = max(cols[0] - pad, 0), min(cols[-1] + pad + 1, w)
    crop = np.ascontiguousarray(trimap[r0:r1, c0:c1])
    product, background = np.isin(crop, (cv2.GC_FGD, cv2.GC_PR_FGD)), np.isin(crop, (cv2.GC_BGD, cv2.GC_PR_BGD))
    if not product.any() or not background.any():  # GrabCut needs pixels for both color models
        return decided
    models = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.setRNGSeed(0)  # GrabCut's k-means start draws from OpenCV's global generator: repeatable cuts
    cv2.grabCut(np.ascontiguousarray(rgb8[r0:r1, c0:c1]), crop, None, *models, iterations, cv2.GC_INIT_WITH_MASK)
    decided[r0:r1, c0:c1] = (crop == cv2.GC_FGD) | (crop == cv2.GC_PR_FGD)
    return decided


def stand_trimap(prism: np.ndarray, reach: np.ndarray, seeds: np.ndarray, product: np.ndarray) -> np.ndarray:
    """GrabCut trimap ``(H, W)`` for stand against background: probable stand in the stand prism's
    projection, probable background in the wider ``reach``, background beyond and on the
    ``product``; ``seeds`` (the stand's points) are stand."""
    trimap = np.where(reach, cv2.GC_PR_BGD, cv2.GC_BGD).astype(np.uint8)
    trimap[prism] = cv2.GC_PR_FGD
    trimap[seeds & reach] = cv2.GC_FGD
    trimap[product] = cv2.GC_BGD
    return trimap


# ---- the 3-D product volume ----------------------------------------------------------------------

def voxel_centers(box: Box, resolution: int) -> tuple[np.ndarray, float]:
    """World centres ``(V, 3)`` of a grid of cubic cells over ``box``, ``resolution`` cells along its
    longest side, and the cell size (scene units)."""
    size = box.hi - box.lo
    cell = float(size.max() / resolution)
    counts = np.maximum(1, np.ceil(size / cell).astype(int))
    ticks = [box.lo[k] + (np.arange(counts[k]) + 0.5) * size[k] / counts[k] for k in range(3)]
    local = np.stack(np.meshgrid(*ticks, indexing="ij"), -1).reshape(-1, 3)
    return local @ box.axes + box.origin, cell


def carve(centers: np.ndarray, cameras: Cameras, masks: list[np.ndarray], weights: np.ndarray,
          keep: float) -> np.ndarray:
    """Boolean ``(V,)``: voxels that at least ``keep`` of the weight of the views seeing them in frame
    call product in their ``masks`` (working size). ``keep = 1`` is the visual hull; less forgives a
    view that misses a part. ``weights (N,)``: given masks (user, dataset) count more."""
    votes, seen = np.zeros(len(centers)), np.zeros(len(centers))
    for i, mask in enumerate(masks):
        col, row, ok = pixels_of(cameras, i, centers)
        seen += weights[i] * ok
        votes += weights[i] * (ok & mask[row, col])
    return (seen > 0) & (votes >= keep * seen - 1e-9)


def splat(centers: np.ndarray, cell: float, cameras: Cameras, i: int) -> np.ndarray:
    """Boolean ``(H, W)``: the silhouette of voxels at ``centers (V, 3)`` in camera i: their centres'
    pixels, closed and dilated by the cells' median projected half-size."""
    h, w = int(cameras.height[i]), int(cameras.width[i])
    out = np.zeros((h, w), np.uint8)
    col, row, ok = pixels_of(cameras, i, centers)
    if not ok.any():
        return out.astype(bool)
    out[row[ok], col[ok]] = 1
    _, z = cameras.project(centers[ok], i)
    radius = int(np.ceil(0.5 * cell * cameras.fx[i] / np.median(z)))
    disc = lambda r: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)  # noqa: E731
    out = cv2.morphologyEx(out, cv2.MORPH_CLOSE, disc(radius))
    return cv2.dilate(out, disc(radius // 2)).astype(bool)


# ---- the stand prism -----------------------------------------------------------------------------

def stand_region(cameras: Cameras, i: int, stand: Stand) -> np.ndarray:
    """Boolean ``(H, W)``: the projection of the stand prism in camera i, its faces filled after
    clipping each to the view frustum (so a table reaching behind the camera projects exactly)."""
    h, w = int(cameras.height[i]), int(cameras.width[i])
    top, bottom = stand.ring(0.0), stand.ring(stand.bottom)
    faces = [top, bottom] + [np.stack([top[k], top[k - 1], bottom[k - 1], bottom[k]]) for k in range(len(top))]
    fx, fy, cx, cy = cameras.fx[i], cameras.fy[i], cameras.cx[i], cameras.cy[i]
    # Half-spaces normal . p >= offset in OpenCV camera coordinates: 1 px beyond each image side, in front.
    planes = [((fx, 0, cx + 1), 0.0), ((-fx, 0, w + 1 - cx), 0.0), ((0, fy, cy + 1), 0.0),
              ((0, -fy, h + 1 - cy), 0.0), ((0, 0, 1), NEAR)]
    w2c = cameras.w2c_cv(i)
    out = np.zeros((h, w), np.uint8)
    for face in faces:
        cam = face @ w2c[:3, :3].T + w2c[:3, 3]
        for normal, offset in planes:
            cam = clip_polygon(cam, np.array(normal, dtype=np.float64), offset)
        if len(cam) >= 3:
            uv = np.stack([fx * cam[:, 0] / cam[:, 2] + cx, fy * cam[:, 1] / cam[:, 2] + cy], -1)
            cv2.fillConvexPoly(out, np.round(uv * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    return out.astype(bool)


def clip_polygon(points: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """The part ``(K', 3)`` of a convex polygon ``(K, 3)`` where ``normal . p >= offset``
    (Sutherland-Hodgman against one plane)."""
    side = points @ normal - offset
    out = []
    for k in range(len(points)):
        j = (k + 1) % len(points)
        if side[k] >= 0:
            out.append(points[k])
        if (side[k] >= 0) != (side[j] >= 0):
            out.append(points[k] + side[k] / (side[k] - side[j]) * (points[j] - points[k]))
    return np.array(out).reshape(-1, 3)
