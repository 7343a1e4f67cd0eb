"""Capture patterns, shading and the public render entry points of :mod:`vitrina.synth`."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np

from vitrina.cameras import Cameras, focal_from_fov, look_at
from vitrina.datasets.scene import BACKGROUND, PRODUCT, Scene
from vitrina.synth.geometry import (PRODUCTS, SETS, Primitive, dot3, local_normals, mul3, scene_primitives,
                                    stand_markers, trace)
from vitrina.synth.texture import MATERIALS, noise_for_seed

SCENE_BOX = np.array([[-0.6, -0.6, -0.6], [0.6, 0.6, 0.6]])  # the product region, scene units
LIGHT_POSITION = np.array([1.8, -2.0, 1.1])  # the point light, world
AMBIENT = 0.35  # so that nothing is black
DIFFUSE = 0.8


@dataclass(frozen=True)
class Lighting:
    """A set's light: ambient plus a point light at ``position`` (diffuse weight ``diffuse``); with a
    ``cone`` (inner, outer half-angle, degrees) it is a spot aimed at the product centre, fading
    smoothly between the two angles; highlights are scaled by ``highlight`` and their shininess by
    ``spread`` (< 1: broader, as from a softbox)."""

    position: tuple
    ambient: float
    diffuse: float
    cone: tuple | None = None
    highlight: float = 1.0
    spread: float = 1.0


LIGHTING = {"room": Lighting(tuple(LIGHT_POSITION.tolist()), AMBIENT, DIFFUSE),
            # a gridded softbox above the product and even fill: its pool of light ends on the floor's
            # mat round the stand, the floor beyond and the walls stay plain
            "studio": Lighting((0.45, -0.75, 3.1), 0.6, 0.55, cone=(7.0, 14.0), highlight=0.6, spread=0.5)}
PATTERNS = ("ring", "hemisphere")
HEMISPHERE_ELEVATIONS_DEG = (5.0, 60.0)
FIRST_AZIMUTH_DEG = -90.0  # view 0 looks at the watch dial (from -y)


@dataclass
class SynthConfig:
    """Everything that defines a synthetic capture (all lengths in scene units, angles in degrees).

    Static captures: ``n_views`` photos on a ``pattern`` ("ring": equal azimuth steps at
    ``elevation_deg``; "hemisphere": a golden-angle spiral from 5 to 60 degrees elevation) at
    ``radius`` from the product centre, each with handheld jitter scaled by ``jitter`` (0 = a rig).
    ``n_test`` extra views, half-way between training views, form the "test" split.

    Dynamic clips: the product turns about +z at ``rotation_hz`` and the light intensity pulses as
    ``1 + pulse_amount * sin(2 pi pulse_hz s)``, ``s`` in seconds; frame time ``t`` in [0, 1] is
    ``s = t * duration_s``. The camera sweeps ``sweep_deg`` of azimuth against the rotation.

    ``antialias``: n x n color samples in pixels on a silhouette or shadow edge (textures are
    band-limited, so other pixels need none); depth and labels always come from the pixel centre.
    ``shadows``: hard shadows from the point light. The product's shadow falls on the stand, so for
    an exact "static room + dynamic product" composition ground truth set it False.
    ``specular``: scales the product's Blinn-Phong highlights (0 = Lambertian everywhere; fine
    texture detail still fades with distance, as a camera's pixels average it).
    ``n_points``: how many exact surface points (with colors) to sample as the sparse cloud.
    ``seed``: camera jitter and textures.
    ``set``: "room" (a large textured room) or "studio" (a plain light room close around, its floor
    textured only near the stand, lit evenly by a softbox; see :data:`LIGHTING`).
    """

    product: str = "watch"
    set: str = "room"
    width: int = 400
    height: int = 300
    n_views: int = 20
    pattern: str = "ring"
    radius: float = 2.2
    elevation_deg: float = 20.0
    fov_deg: float = 60.0  # horizontal field of view, a phone main camera
    jitter: float = 1.0
    n_test: int = 0
    n_points: int = 4000
    antialias: int = 2
    shadows: bool = True
    specular: float = 1.0  # scales every highlight; 0 = a purely Lambertian scene
    seed: int = 0
    duration_s: float = 2.0
    rotation_hz: float = 0.5
    pulse_hz: float = 1.0
    pulse_amount: float = 0.3
    sweep_deg: float = 180.0

    def __post_init__(self):
        if self.product not in PRODUCTS:
            raise ValueError(f"unknown product '{self.product}'; choose one of: {', '.join(PRODUCTS)}")
        if self.set not in SETS:
            raise ValueError(f"unknown set '{self.set}'; choose one of: {', '.join(SETS)}")
        if self.pattern not in PATTERNS:
            raise ValueError(f"unknown pattern '{self.pattern}'; choose one of: {', '.join(PATTERNS)}")
        if self.width < 1 or self.height < 1 or self.n_views < 1 or self.antialias < 1:
            raise ValueError("width, height, n_views and antialias must be positive")


class Renders(NamedTuple):
    """Rendered frames: ``images (N, H, W, 3)`` float32 sRGB in [0, 1], ``depths (N, H, W)`` float32
    z-depth (scene units, > 0 everywhere: the room is closed), ``masks (N, H, W)`` uint8 labels."""

    images: np.ndarray
    depths: np.ndarray
    masks: np.ndarray


# ---- time ----------------------------------------------------------------------------------------
def product_yaw(cfg: SynthConfig, time) -> np.ndarray:
    """Product rotation about +z (radians) at frame time(s) ``time`` in [0, 1]."""
    return 2 * np.pi * cfg.rotation_hz * cfg.duration_s * np.asarray(time, dtype=np.float64)


def light_intensity(cfg: SynthConfig, time) -> np.ndarray:
    """Point-light intensity (1 = nominal) at frame time(s) ``time`` in [0, 1]."""
    seconds = cfg.duration_s * np.asarray(time, dtype=np.float64)
    return 1.0 + cfg.pulse_amount * np.sin(2 * np.pi * cfg.pulse_hz * seconds)


# ---- cameras -------------------------------------------------------------------------------------
def _orbit_cameras(cfg: SynthConfig, azimuth_deg, elevation_deg, rng) -> Cameras:
    """Cameras at the given azimuths/elevations (degrees) on the ``cfg.radius`` sphere, looking at the
    product centre, with handheld jitter (position, aim and roll) drawn from ``rng``."""
    n = len(azimuth_deg)
    j = cfg.jitter
    az = np.radians(np.asarray(azimuth_deg) + rng.normal(0, 2.0 * j, n))
    el = np.radians(np.asarray(elevation_deg) + rng.normal(0, 2.0 * j, n))
    r = cfg.radius * (1 + rng.normal(0, 0.03 * j, n))
    targets = rng.normal(0, 0.03 * j, (n, 3))
    roll = np.radians(rng.normal(0, 2.0 * j, n))
    c2w = np.empty((n, 4, 4))
    for k in range(n):
        eye = r[k] * np.array([np.cos(el[k]) * np.cos(az[k]), np.cos(el[k]) * np.sin(az[k]), np.sin(el[k])])
        c2w[k] = look_at(eye, targets[k])
        c, s = np.cos(roll[k]), np.sin(roll[k])
        c2w[k, :3, :2] = c2w[k, :3, :2] @ np.array([[c, s], [-s, c]])  # roll about the viewing axis
    f = focal_from_fov(np.radians(cfg.fov_deg), cfg.width)
    return Cameras(c2w, f, f, cfg.width / 2, cfg.height / 2, cfg.width, cfg.height)


def capture_cameras(cfg: SynthConfig) -> tuple[Cameras, dict[str, np.ndarray]]:
    """The static capture: ``n_views`` training cameras then ``n_test`` held-out ones, and the splits."""
    rng = np.random.default_rng([cfg.seed, 1])
    n, m = cfg.n_views, cfg.n_test
    # Slot k is training view k; test views sit half-way into m gaps spread around the capture.
    slots = np.concatenate([np.arange(n), (np.arange(m) * n) // max(m, 1) + 0.5])
    if cfg.pattern == "ring":
        az, el = FIRST_AZIMUTH_DEG + 360.0 * slots / n, np.full(n + m, cfg.elevation_deg)
    else:  # golden-angle spiral, uniform in sin(elevation)
        lo, hi = np.sin(np.radians(HEMISPHERE_ELEVATIONS_DEG))
        el = np.degrees(np.arcsin(lo + (hi - lo) * np.clip(slots / max(n - 1, 1), 0, 1)))
        az = FIRST_AZIMUTH_DEG + 137.50776 * slots
    cams = _orbit_cameras(cfg, az, el, rng)
    splits = {"train": np.arange(n)}
    if m:
        splits["test"] = np.arange(n, n + m)
    return cams, splits


def clip_cameras(cfg: SynthConfig, n_frames: int) -> Cameras:
    """One camera per frame of a dynamic clip: a handheld sweep of ``cfg.sweep_deg`` azimuth,
    clockwise (against the product's rotation), bobbing 8 degrees in elevation."""
    rng = np.random.default_rng([cfg.seed, 2])
    t = np.linspace(0.0, 1.0, n_frames)
    az = FIRST_AZIMUTH_DEG + 0.5 * cfg.sweep_deg - cfg.sweep_deg * t
    el = cfg.elevation_deg + 8.0 * np.sin(2 * np.pi * t)
    return _orbit_cameras(cfg, az, el, rng)


# ---- shading -------------------------------------------------------------------------------------
def _shade(prims: list[Primitive], cfg: SynthConfig, intensity: float, origins, dirs, t, index, part, fx):
    """sRGB colors ``(R, 3)`` of camera-ray hits, and whether each hit sees the light ``(R,)``."""
    noise = noise_for_seed(cfg.seed)
    points = origins + t[:, None] * dirs
    view = -dirs / np.sqrt(dot3(dirs, dirs))[:, None]
    albedo = np.empty((len(t), 3), dtype=np.float32)
    normal = np.empty_like(points)
    specular = np.zeros(len(t))
    shininess = np.ones(len(t))
    for k, prim in enumerate(prims):
        sel = np.flatnonzero(index == k)
        if not sel.size:
            continue
        local = prim.to_local(points[sel])
        n_world = mul3(local_normals(prim, local, part[sel]), prim.rotation.T)
        # World size of one pixel at the hit, stretched on surfaces seen at a grazing angle.
        cos = np.abs(dot3(n_world, view[sel]))
        fp = (t[sel] / fx / np.maximum(cos, 0.25)).astype(np.float32)
        mat = MATERIALS[prim.material]
        albedo[sel] = mat.albedo(noise, local.astype(np.float32), part[sel], fp)
        normal[sel] = n_world
        specular[sel], shininess[sel] = mat.specular, mat.shininess
    light = LIGHTING[cfg.set]
    to_light = np.asarray(light.position) - points
    light_dir = to_light / np.sqrt(dot3(to_light, to_light))[:, None]
    n_dot_l = dot3(normal, light_dir)
    lit = n_dot_l > 0
    if cfg.shadows:
        occluders = [p for p in prims if p.label != BACKGROUND]
        idx = np.flatnonzero(lit)
        # Start just off the surface so a ray does not hit its own face; t = 1 is the light.
        t_block, _, _ = trace(occluders, points[idx] + 1e-6 * normal[idx], to_light[idx])
        lit[idx] = t_block >= 1.0
    half = light_dir + view
    half /= np.sqrt(dot3(half, half))[:, None]
    highlight = (cfg.specular * light.highlight) * specular * np.clip(dot3(normal, half), 0, None) ** (
        light.spread * shininess)
    if light.cone is not None:
        axis = -np.asarray(light.position) / np.linalg.norm(light.position)
        inner, outer = np.cos(np.radians(light.cone))
        w = np.clip((dot3(-light_dir, np.broadcast_to(axis, light_dir.shape)) - outer) / (inner - outer), 0.0, 1.0)
        intensity = intensity * w * w * (3.0 - 2.0 * w)
    direct = intensity * lit * np.clip(n_dot_l, 0, None)
    linear = albedo * (light.ambient + light.diffuse * direct)[:, None] + (intensity * lit * highlight)[:, None]
    return np.clip(linear, 0.0, 1.0) ** (1 / 2.2), lit


def _render_camera(prims, cfg: SynthConfig, intensity: float, cameras: Cameras, i: int):
    """One frame: (image (H, W, 3), depth (H, W), labels (H, W)) of camera i."""
    h, w = int(cameras.height[i]), int(cameras.width[i])
    fx = cameras.fx[i]
    o, d = cameras.image_rays(i)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    t, index, part = trace(prims, o, d)
    if not np.all(np.isfinite(t)):
        raise ValueError(f"camera {i} sees outside the room: cameras must be inside it, outside the solids")
    rgb, lit = _shade(prims, cfg, intensity, o, d, t, index, part, fx)
    labels = np.array([p.label for p in prims], dtype=np.uint8)[index]
    if cfg.antialias > 1:  # re-sample pixels on a silhouette, crease or shadow edge
        key = (index * 16 + part * 2 + lit).reshape(h, w)
        edge = np.zeros((h, w), dtype=bool)
        dx, dy = key[:, 1:] != key[:, :-1], key[1:] != key[:-1]
        edge[:, 1:] |= dx
        edge[:, :-1] |= dx
        edge[1:] |= dy
        edge[:-1] |= dy
        rows, cols = np.nonzero(edge)
        n = cfg.antialias
        offsets = (np.arange(n) + 0.5) / n
        su, sv = np.meshgrid(offsets, offsets)
        uv = np.stack([cols[:, None] + su.ravel(), rows[:, None] + sv.ravel()], -1).reshape(-1, 2)
        so, sd = cameras.pixel_rays(i, uv)
        st, sindex, spart = trace(prims, so, sd)
        srgb, _ = _shade(prims, cfg, intensity, so, sd, st, sindex, spart, fx)
        rgb[rows * w + cols] = srgb.reshape(len(rows), n * n, 3).mean(axis=1)
    return rgb.reshape(h, w, 3).astype(np.float32), t.reshape(h, w).astype(np.float32), labels.reshape(h, w)


def render_views(cfg: SynthConfig, cameras: Cameras, time=0.0, with_product: bool = True) -> Renders:
    """Render the scene of ``cfg`` from arbitrary ``cameras`` (all of one size, inside the room).

    ``time``: a frame time in [0, 1] for all cameras, or ``(N,)`` one per camera; it sets the product's
    yaw and the light's intensity. ``with_product=False`` renders the room and stand only.
    """
    n = len(cameras)
    if len(set(cameras.width.tolist())) > 1 or len(set(cameras.height.tolist())) > 1:
        raise ValueError("render_views needs cameras of one image size")
    times = np.broadcast_to(np.asarray(time, dtype=np.float64), (n,))
    frames = []
    for i in range(n):
        prims = scene_primitives(cfg.product, float(product_yaw(cfg, times[i])), with_product, cfg.set)
        frames.append(_render_camera(prims, cfg, float(light_intensity(cfg, times[i])), cameras, i))
    images, depths, masks = (np.stack(x) for x in zip(*frames))
    return Renders(images, depths, masks)


# ---- scenes --------------------------------------------------------------------------------------
def _sample_points(cfg, cameras: Cameras, renders: Renders, exclude_product: bool):
    """Exact surface points seen by the cameras (pixel centres back-projected with their depth), as
    an SfM cloud would give: ``(P, 3)`` world and ``(P, 3)`` uint8 colors."""
    rng = np.random.default_rng([cfg.seed, 3])
    n, h, w = renders.depths.shape
    flat = rng.choice(n * h * w, size=min(cfg.n_points * 2, n * h * w), replace=False)
    if exclude_product:  # a moving product yields no consistent SfM points
        flat = flat[renders.masks.reshape(-1)[flat] != PRODUCT]
    flat = flat[: cfg.n_points]
    frame, pixel = np.divmod(flat, h * w)
    row, col = np.divmod(pixel, w)
    points = np.empty((len(flat), 3))
    for i in np.unique(frame):
        sel = frame == i
        o, d = cameras.pixel_rays(i, np.stack([col[sel] + 0.5, row[sel] + 0.5], -1))
        points[sel] = o + renders.depths[i, row[sel], col[sel], None].astype(np.float64) * d
    colors = np.round(renders.images[frame, row, col] * 255).astype(np.uint8)
    return points, colors


def _metadata(cfg: SynthConfig, kind: str, with_product: bool, times: np.ndarray) -> dict:
    return {"generator": "vitrina.synth", "kind": kind, "config": asdict(cfg), "with_product": with_product,
            "primitives": [p.as_dict() for p in scene_primitives(cfg.product, 0.0, with_product, cfg.set)],
            "product_yaw": product_yaw(cfg, times).tolist(), "light_position": list(LIGHTING[cfg.set].position),
            "light_intensity": light_intensity(cfg, times).tolist(), "markers": stand_markers().tolist(),
            "duration_s": cfg.duration_s, "rotation_hz": cfg.rotation_hz, "pulse_hz": cfg.pulse_hz}


def render_static(cfg: SynthConfig, with_product: bool = True) -> Scene:
    """A phone-like photo capture of the product on its stand (time 0: no rotation, nominal light).

    Frames ``0..n_views-1`` form the "train" split, the ``n_test`` extra views the "test" split.
    ``points`` are ``cfg.n_points`` exact surface points with colors; ``metadata`` holds the config,
    the primitives (``Primitive.as_dict``), the light and the stand's corner markers.
    """
    cameras, splits = capture_cameras(cfg)
    renders = render_views(cfg, cameras, 0.0, with_product)
    points, colors = _sample_points(cfg, cameras, renders, exclude_product=False)
    return Scene(cameras=cameras, images=renders.images, masks=renders.masks, depths=renders.depths,
                 points=points, point_colors=colors, splits=splits, scene_box=SCENE_BOX.copy(),
                 format="synth", metadata=_metadata(cfg, "static", with_product, np.zeros(len(cameras))))


def render_dynamic(cfg: SynthConfig, n_frames: int = 30, with_product: bool = True) -> Scene:
    """A D-NeRF-style clip: ``n_frames`` frames at times ``linspace(0, 1)``, one moving camera each,
    the product turning at ``cfg.rotation_hz`` and the light pulsing (see :class:`SynthConfig`).

    ``with_product=False`` gives the same cameras, times and light without the product, for
    composition. ``metadata["product_yaw"]`` (radians) and ``["light_intensity"]`` are per frame,
    ``["primitives"]`` at time 0 (turn the product ones with ``Primitive.rotated_z``); ``fps`` is
    ``(n_frames - 1) / duration_s``. ``points`` exclude the moving product.
    """
    cameras = clip_cameras(cfg, n_frames)
    times = np.linspace(0.0, 1.0, n_frames)
    renders = render_views(cfg, cameras, times, with_product)
    points, colors = _sample_points(cfg, cameras, renders, exclude_product=True)
    meta = _metadata(cfg, "dynamic", with_product, times)
    meta["fps"] = (n_frames - 1) / cfg.duration_s
    return Scene(cameras=cameras, images=renders.images, masks=renders.masks, depths=renders.depths,
                 times=times, points=points, point_colors=colors, scene_box=SCENE_BOX.copy(),
                 format="synth", metadata=meta)
