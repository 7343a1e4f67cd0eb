"""vitrina.synth: renders agree with the analytic scene they claim to show.

The geometry checks use signed distance functions written here from the JSON description in
``scene.metadata["primitives"]`` (independently of the module's ray intersection code), and an
independent sphere tracer for "the depth is the *first* surface along the ray".
"""
import dataclasses
import json
import time
import warnings

import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from vitrina.datasets.scene import BACKGROUND, PRODUCT, STAND
from vitrina.synth import PRODUCTS, SynthConfig, capture_cameras, render_dynamic, render_static, render_views

W, H = 64, 48


def _cfg(product="watch", **kw):
    return SynthConfig(product=product, width=W, height=H, n_points=600, **kw)


@pytest.fixture(scope="module")
def static_scenes():
    return {p: render_static(_cfg(p, n_views=6, n_test=2)) for p in PRODUCTS}


@pytest.fixture(scope="module")
def clips():
    cfg = _cfg("watch", shadows=False)
    return cfg, render_dynamic(cfg, n_frames=6), render_dynamic(cfg, n_frames=6, with_product=False)


# ---- an independent description of the scene ------------------------------------------------------
def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _primitives(scene, frame=0):
    """Primitives of one frame from the metadata, product parts turned by that frame's yaw."""
    yaw = scene.metadata["product_yaw"][frame]
    prims = []
    for p in scene.metadata["primitives"]:
        c, r = np.array(p["center"]), np.array(p["rotation"])
        if p["label"] == PRODUCT:
            c, r = _rot_z(yaw) @ c, _rot_z(yaw) @ r
        prims.append((p["kind"], p["label"], c, r, np.array(p["size"])))
    return prims


def _sdf(prim, x):
    """Signed distance (negative inside the solid; for the room, positive inside it) of x (M, 3)."""
    kind, _, c, r, size = prim
    q = (x - c) @ r
    if kind == "cylinder":
        e = np.stack([np.hypot(q[:, 0], q[:, 1]) - size[0], np.abs(q[:, 2]) - size[1]], -1)
    else:
        e = np.abs(q) - size
    d = np.linalg.norm(np.maximum(e, 0), axis=1) + np.minimum(e.max(axis=1), 0)
    return -d if kind == "room" else d


def _backproject(scene, i, rows=None, cols=None):
    o, d = scene.cameras.image_rays(i)
    depth = scene.depths[i].astype(np.float64)
    if rows is not None:
        o, d, depth = o[rows, cols], d[rows, cols], depth[rows, cols]
    return (o + depth[..., None] * d).reshape(-1, 3)


def _sphere_trace(prims, origins, dirs, iterations=600, eps=1e-9):
    """Depth along ``dirs`` (z-depth units) to the first surface of the union of all primitives."""
    scale = np.linalg.norm(dirs, axis=1)
    t = np.zeros(len(origins))
    active = np.arange(len(origins))
    for _ in range(iterations):
        x = origins[active] + t[active, None] * dirs[active]
        dist = np.min([_sdf(p, x) for p in prims], axis=0)
        t[active] += dist / scale[active]
        active = active[dist > eps]
        if not len(active):
            break
    t[active] = np.nan  # did not converge (grazing rays)
    return t


# ---- geometry ------------------------------------------------------------------------------------
@pytest.mark.parametrize("product", PRODUCTS)
def test_depth_backprojects_onto_surface_of_its_label(static_scenes, product):
    scene = static_scenes[product]
    prims = _primitives(scene)
    assert scene.depths.min() > 0.3  # every pixel sees something: the room is closed
    worst = {}
    for i in range(len(scene)):
        x = _backproject(scene, i)
        labels = scene.masks[i].reshape(-1)
        dist = np.abs(np.stack([_sdf(p, x) for p in prims]))  # (K, M)
        for label in (BACKGROUND, STAND, PRODUCT):
            on = np.array([p[1] == label for p in prims])
            sel = labels == label
            worst[label] = max(worst.get(label, 0.0), dist[on][:, sel].min(axis=0).max(initial=0.0))
    assert max(worst.values()) <= 1e-4, worst


@pytest.mark.parametrize("product", PRODUCTS)
def test_depth_is_first_hit_and_labels_match_sphere_tracing(static_scenes, product):
    scene = static_scenes[product]
    prims = _primitives(scene)
    rows, cols = np.meshgrid(np.arange(1, H, 3), np.arange(1, W, 3), indexing="ij")
    for i in (0, 3, 6):
        o, d = (a[rows, cols].reshape(-1, 3) for a in scene.cameras.image_rays(i))
        t = _sphere_trace(prims, o, d)
        ok = np.isfinite(t)
        assert ok.mean() > 0.97
        depth = scene.depths[i, rows, cols].reshape(-1)
        assert np.abs(t[ok] - depth[ok]).max() < 1e-4
        x = o[ok] + t[ok, None] * d[ok]
        nearest = np.argmin(np.abs([_sdf(p, x) for p in prims]), axis=0)
        traced_labels = np.array([p[1] for p in prims])[nearest]
        assert np.mean(traced_labels == scene.masks[i, rows, cols].reshape(-1)[ok]) > 0.995


@pytest.mark.parametrize("product", PRODUCTS)
def test_product_and_stand_visible_and_centre_projects_into_product(static_scenes, product):
    scene = static_scenes[product]
    for i in range(len(scene)):
        mask = scene.masks[i]
        assert (mask == PRODUCT).mean() > 0.02
        assert (mask == STAND).mean() > 0.02
        (u, v), = scene.cameras.project(np.zeros((1, 3)), i)[0]
        assert mask[int(v), int(u)] == PRODUCT  # the origin lies inside a product solid


def test_points_lie_on_surfaces_and_scene_fields(static_scenes):
    scene = static_scenes["bottle"]
    prims = _primitives(scene)
    assert scene.points.shape == (600, 3) and scene.point_colors.shape == (600, 3)
    assert scene.point_colors.dtype == np.uint8
    dist = np.abs(np.stack([_sdf(p, scene.points) for p in prims])).min(axis=0)
    assert dist.max() <= 1e-4
    assert scene.images.shape == (8, H, W, 3) and scene.images.dtype == np.float32
    assert 0.0 <= scene.images.min() and scene.images.max() <= 1.0
    assert scene.format == "synth" and scene.times is None
    assert list(scene.splits["train"]) == list(range(6)) and list(scene.splits["test"]) == [6, 7]
    assert np.all(scene.scene_box[0] <= -0.5) and np.all(scene.scene_box[1] >= 0.5)
    json.dumps(scene.metadata)  # JSON-friendly, so a writer can store it


@pytest.mark.parametrize("pattern", ["ring", "hemisphere"])
def test_capture_cameras_orbit_and_aim_at_product(pattern):
    cfg = SynthConfig(n_views=20, pattern=pattern, n_test=3)
    cams, splits = capture_cameras(cfg)
    assert len(cams) == 23 and len(splits["test"]) == 3
    dist = np.linalg.norm(cams.centers, axis=1)
    assert np.all(np.abs(dist - cfg.radius) < 0.15 * cfg.radius)
    axis = -cams.c2w[:, :3, 2]
    to_origin = -cams.centers / dist[:, None]
    assert np.degrees(np.arccos(np.sum(axis * to_origin, axis=1))).max() < 6.0
    elevation = np.degrees(np.arcsin(cams.centers[:, 2] / dist))
    azimuth = np.sort(np.degrees(np.arctan2(cams.centers[:, 1], cams.centers[:, 0])))
    assert np.diff(np.concatenate([azimuth, azimuth[:1] + 360])).max() < 45  # all around the product
    if pattern == "ring":
        assert np.abs(elevation - cfg.elevation_deg).max() < 10
    else:
        assert elevation.min() < 15 and elevation.max() > 50
    rigid = dataclasses.replace(cfg, jitter=0.0)
    assert np.allclose(np.linalg.norm(capture_cameras(rigid)[0].centers, axis=1), cfg.radius)


# ---- appearance ----------------------------------------------------------------------------------
def test_texture_has_high_frequency_content_everywhere(static_scenes):
    for product, scene in static_scenes.items():
        gray = scene.images.mean(-1)
        gy, gx = np.gradient(gray, axis=(1, 2))
        grad = np.hypot(gx, gy)
        for label in (BACKGROUND, STAND, PRODUCT):
            assert grad[scene.masks == label].mean() > 0.015, (product, label)


def test_sift_finds_many_geometrically_correct_matches():
    pycolmap = pytest.importorskip("pycolmap")
    cfg = SynthConfig(product="box", width=200, height=150, n_views=12, n_points=10)
    scene = render_static(cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        sift = pycolmap.Sift()
    feats = [sift.extract(np.ascontiguousarray(scene.images[i].mean(-1))) for i in (0, 1)]
    assert min(len(k) for k, _ in feats) >= 250
    (kp_a, da), (kp_b, db) = feats
    sim = da.astype(np.float32) @ db.astype(np.float32).T
    ab, ba = sim.argmax(1), sim.argmax(0)
    ia = np.flatnonzero(ba[ab] == np.arange(len(da)))  # mutual nearest neighbours
    uv = kp_a[ia, :2].astype(np.float64)
    rows, cols = np.clip(uv[:, 1].astype(int), 0, 149), np.clip(uv[:, 0].astype(int), 0, 199)
    o, d = scene.cameras.pixel_rays(0, uv)
    uv_b, _ = scene.cameras.project(o + scene.depths[0, rows, cols, None] * d, 1)
    correct = np.linalg.norm(uv_b - kp_b[ab[ia], :2], axis=1) < 2.0
    assert correct.sum() >= 40


def test_specular_highlight_only_on_product():
    cfg = _cfg("bottle", n_views=12)
    cams = capture_cameras(cfg)[0][[0, 7, 8]]
    shiny = render_views(cfg, cams)
    matte = render_views(dataclasses.replace(cfg, specular=0.0), cams)
    diff = np.abs(shiny.images - matte.images).max(-1)
    assert diff[shiny.masks == PRODUCT].max() > 0.2
    # Away from the product's silhouette (anti-aliased pixels mix in product color) nothing changes.
    far = _eroded(shiny.masks != PRODUCT, 1)
    assert diff[far].max() < 1e-6


def test_shadows_only_darken():
    cfg = _cfg("box", n_views=4, antialias=1)  # edge re-sampling would differ between the two
    cams = capture_cameras(cfg)[0]
    lit = render_views(cfg, cams)
    unlit = render_views(dataclasses.replace(cfg, shadows=False), cams)
    darker = unlit.images.mean(-1) - lit.images.mean(-1)
    assert (darker > 0.05).mean() > 0.01
    assert darker.min() > -1e-6


def _eroded(mask, r):
    """Shrink boolean masks ``(N, H, W)`` by ``r`` pixels, diagonals included."""
    return binary_erosion(mask, np.ones((1, 2 * r + 1, 2 * r + 1), dtype=bool), border_value=1)


# ---- dynamic -------------------------------------------------------------------------------------
def test_dynamic_clip_fields(clips):
    cfg, clip, empty = clips
    assert len(clip) == 6 and np.allclose(clip.times, np.linspace(0, 1, 6))
    yaw = np.array(clip.metadata["product_yaw"])
    assert np.allclose(yaw, 2 * np.pi * 0.5 * cfg.duration_s * clip.times)  # 0.5 Hz
    assert clip.metadata["fps"] == pytest.approx(5 / cfg.duration_s)
    assert np.all([(m == PRODUCT).mean() > 0.02 for m in clip.masks])
    # The "SfM" points are all on the static room and stand: a moving product gives none.
    static = [p for p in _primitives(clip) if p[1] != PRODUCT]
    assert np.min([np.abs(_sdf(p, clip.points)) for p in static], axis=0).max() <= 1e-4
    # Cameras move: one per frame, all different.
    assert np.linalg.norm(np.diff(clip.cameras.centers, axis=0), axis=1).min() > 0.1
    lo, hi = (np.percentile(clip.metadata["light_intensity"], q) for q in (0, 100))
    assert lo < 0.8 and hi > 1.2


def test_dynamic_depth_backprojects_with_per_frame_pose(clips):
    _, clip, _ = clips
    for i in range(len(clip)):
        prims = _primitives(clip, i)
        x = _backproject(clip, i)
        labels = clip.masks[i].reshape(-1)
        dist = np.abs(np.stack([_sdf(p, x) for p in prims]))
        own = np.array([[p[1] == lab for p in prims] for lab in (0, 1, 2)])[labels]  # (M, K)
        assert np.where(own.T, dist, np.inf).min(axis=0).max() <= 1e-4


def test_rotation_at_half_hertz_and_light_pulse(clips):
    cfg, clip, _ = clips
    cam = clip.cameras[[0, 0, 0, 0]]
    # 0 s; 0.25 s (45 degrees, the 1 Hz light pulse at its peak); 1 s (half a turn, light back to
    # nominal); 2 s (one full turn).
    r = render_views(cfg, cam, np.array([0.0, 0.25, 1.0, 2.0]) / cfg.duration_s)
    assert np.abs(r.images[3] - r.images[0]).max() < 1e-4 and np.array_equal(r.masks[3], r.masks[0])
    product = (r.masks[0] == PRODUCT) & (r.masks[2] == PRODUCT)
    assert np.abs(r.images[2] - r.images[0]).max(-1)[product].mean() > 0.05
    assert (r.masks[1] != r.masks[0]).mean() > 0.005  # an eighth of a turn changes the silhouette
    room = _eroded((r.masks[:3] == BACKGROUND).all(0)[None], 1)[0]
    assert np.abs(r.images[2] - r.images[0]).max(-1)[room].max() < 1e-5  # same light at 0 s and 1 s
    brighter = r.images[1].mean(-1)[room] / np.maximum(r.images[0].mean(-1)[room], 1e-6)
    assert np.median(brighter) > 1.05


def test_clip_without_product_is_the_same_room(clips):
    _, clip, empty = clips
    assert not np.any(empty.masks == PRODUCT)
    assert np.allclose(empty.cameras.c2w, clip.cameras.c2w) and np.allclose(empty.times, clip.times)
    assert not any(p["label"] == PRODUCT for p in empty.metadata["primitives"])
    away = _eroded(clip.masks != PRODUCT, 1)
    assert np.abs(empty.images - clip.images).max(-1)[away].max() < 1e-6  # shadows off: composable
    assert np.array_equal(empty.masks[away], clip.masks[away])


# ---- the studio set -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def studio():
    return render_static(_cfg("watch", set="studio", n_views=6, n_test=2, elevation_deg=40.0))


def test_studio_set_renders_exact_depth_and_labels(studio):
    assert studio.images.shape == (8, H, W, 3) and studio.masks.shape == studio.depths.shape == (8, H, W)
    assert np.isfinite(studio.depths).all() and studio.depths.min() > 0.3  # the studio is closed too
    for i in range(len(studio)):
        assert all((studio.masks[i] == label).mean() > 0.02 for label in (BACKGROUND, STAND, PRODUCT))
    # the studio's room: walls just outside the camera ring, not the large room's
    room, = [p for p in studio.metadata["primitives"] if p["kind"] == "room"]
    assert room["material"] == "studio" and studio.metadata["config"]["set"] == "studio"
    walls = np.array(room["size"][:2])
    assert np.all(walls > np.linalg.norm(studio.cameras.centers[:, :2], axis=1).max() + 0.2) and walls.max() < 3.2
    prims = _primitives(studio)
    for i in range(len(studio)):
        x = _backproject(studio, i)
        dist = np.abs(np.stack([_sdf(p, x) for p in prims]))
        own = np.array([[p[1] == lab for p in prims] for lab in (0, 1, 2)])[studio.masks[i].reshape(-1)]
        assert np.where(own.T, dist, np.inf).min(axis=0).max() <= 1e-4
    # the background is plain away from the floor's mat around the stand: nothing textured for the
    # environment map to smear
    gray = studio.images.mean(-1)
    grad = np.hypot(*np.gradient(gray, axis=(1, 2)))
    points = np.stack([_backproject(studio, i).reshape(H, W, 3) for i in range(len(studio))])
    far = _eroded((studio.masks == BACKGROUND) & (np.hypot(points[..., 0], points[..., 1]) > 1.9), 1)
    near = (studio.masks == BACKGROUND) & ~far & (points[..., 2] < -1.45)
    assert far.mean() > 0.2 and grad[far].mean() < 0.2 * grad[near].mean()


def test_studio_clip_turns_the_product_in_the_same_set():
    cfg = _cfg("watch", set="studio", shadows=False)
    clip = render_dynamic(cfg, n_frames=4)
    assert clip.images.shape == (4, H, W, 3) and np.isfinite(clip.depths).all() and clip.depths.min() > 0.3
    assert all((m == PRODUCT).mean() > 0.02 and (m == STAND).any() for m in clip.masks)
    assert [p["material"] for p in clip.metadata["primitives"]][0] == "studio"
    for i in range(len(clip)):
        prims = _primitives(clip, i)
        dist = np.abs(np.stack([_sdf(p, _backproject(clip, i)) for p in prims]))
        own = np.array([[p[1] == lab for p in prims] for lab in (0, 1, 2)])[clip.masks[i].reshape(-1)]
        assert np.where(own.T, dist, np.inf).min(axis=0).max() <= 1e-4


def test_studio_capture_registers_in_sfm(tmp_path):
    """The demo's capture (one ring of 20 at 40 degrees): the floor's mat and the stand carry SfM."""
    pytest.importorskip("pycolmap")
    from PIL import Image

    from vitrina.capture import process
    from vitrina.pipeline import DemoConfig
    from vitrina.sfm import pose_errors

    cfg = dataclasses.replace(DemoConfig().synth, n_points=10)
    scene = render_static(cfg)
    (tmp_path / "photos").mkdir()
    for i, image in enumerate(scene.images):
        Image.fromarray(np.round(image * 255).astype(np.uint8)).save(tmp_path / "photos" / f"photo_{i:02d}.png")
    report = process(tmp_path / "photos", tmp_path / "scene", log=lambda *_: None)
    assert report["counts"]["registered"] == len(scene)
    from vitrina.datasets import load

    placed = load(tmp_path / "scene")
    order = [int(name.split("_")[1]) for name in placed.frame_names()]
    assert pose_errors(placed.cameras.c2w, scene.cameras.c2w[order]).summary()["rotation_median_deg"] < 0.5


# ---- config and speed ----------------------------------------------------------------------------
def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="unknown product"):
        SynthConfig(product="car")
    with pytest.raises(ValueError, match="unknown pattern"):
        SynthConfig(pattern="spiral")
    with pytest.raises(ValueError, match="unknown set"):
        SynthConfig(set="beach")


def test_twenty_small_views_render_fast():
    start = time.process_time()
    scene = render_static(SynthConfig(product="watch", width=100, height=75, n_views=20))
    assert len(scene) == 20
    assert time.process_time() - start < 10.0
