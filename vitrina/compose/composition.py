"""``vitrina compose``: a composition folder places a dynamic run in a static run's scene.

``COMPOSITION/composition.json`` holds the two runs, the similarity (dynamic capture -> static scene),
the markers and the alignment report; rendering reads the fields of both runs and renders them
jointly (:mod:`vitrina.render.joint`). The dynamic run contributes only its dynamic region: the rest
of its capture (its own copy of the room, say) is the static scene's business.

Markers file (JSON), both captures alike::

    {"static":  [[x, y, z], ...],                                  # >= 4 points in the static scene, or
     "dynamic": {"views": [3, "r_0012"], "uv": [[[u, v], ...], [[u, v], ...]]}}   # clicks in two views

Views are frame indices or frame stems of the run's dataset; clicks are pixels of its images as stored.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from vitrina.compose.align import Similarity, fit_similarity, reprojection_error, triangulate
from vitrina.datasets import Scene, load
from vitrina import runs
from vitrina.errors import VitrinaError
from vitrina.runs import CheckpointMeta, is_dynamic_run
from vitrina.outputs import atomic_file, atomic_text, check_folder, make_folder
from vitrina.render.joint import PlacedField, render_image_joint
from vitrina.train.run import evaluate_frames

SPEC = "composition.json"
CARVE = "carve.npz"  # the static field's cells that hold the product the dynamic run replaces


def is_composition(path: Path) -> bool:
    return (Path(path) / SPEC).exists()


def _run_data(run: Path) -> Path:
    config = Path(run) / "config.json"
    if not config.exists():
        raise VitrinaError(f"{run} is not a run folder (no config.json); train it with vitrina train")
    return Path(json.loads(config.read_text())["data"])


def _frame_index(scene: Scene, view, where: str) -> int:
    names = scene.frame_names()
    if isinstance(view, int) and not isinstance(view, bool) and 0 <= view < len(scene):
        return view
    if isinstance(view, str) and view in names:
        return names.index(view)
    raise VitrinaError(f"markers: {where} view {view!r} is neither a frame index below {len(scene)} nor a frame stem")


def marker_points(entry, scene_of, where: str) -> tuple[np.ndarray, dict[int, np.ndarray] | None]:
    """``(N, 3)`` points of one capture's markers, and its clicks per view when given as clicks.
    ``scene_of()`` loads that capture's scene (only needed for clicks)."""
    if isinstance(entry, list):
        try:
            points = np.asarray(entry, np.float64)
        except (TypeError, ValueError):
            points = np.zeros(0)
        if points.ndim != 2 or points.shape[1] != 3 or not np.isfinite(points).all():
            raise VitrinaError(f"markers: '{where}' must be a list of [x, y, z] points")
        return points, None
    if isinstance(entry, dict) and "views" in entry and "uv" in entry:
        views, uv = entry["views"], entry["uv"]
        if not (isinstance(views, list) and len(views) == 2 and isinstance(uv, list) and len(uv) == 2):
            raise VitrinaError(f"markers: '{where}' clicks need two views and two lists of [u, v]")
        scene = scene_of()
        idx = tuple(_frame_index(scene, v, where) for v in views)
        try:
            clicks = [np.asarray(c, np.float64).reshape(-1, 2) for c in uv]
        except (TypeError, ValueError):
            raise VitrinaError(f"markers: '{where}' clicks must be lists of [u, v] pixels") from None
        return triangulate(scene.cameras, idx, clicks[0], clicks[1]), dict(zip(idx, clicks))
    raise VitrinaError(f"markers: '{where}' must be a list of 3-D points or {{\"views\": [a, b], \"uv\": [...]}}")


def read_markers(path: Path) -> dict:
    try:
        markers = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise VitrinaError(f"no markers file at {path}") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise VitrinaError(f"{path} is not JSON: {exc}") from None
    if not isinstance(markers, dict) or not {"static", "dynamic"} <= set(markers):
        raise VitrinaError(f"{path}: expected {{\"static\": ..., \"dynamic\": ...}} marker lists")
    return markers


def compose_runs(static_run: Path, dynamic_run: Path, markers_path: Path, out: Path, blend: float | None = None,
                 threshold: float | None = None, overwrite: bool = False, carve: bool = False) -> dict:
    """Align the dynamic run to the static one from the markers and write ``out/composition.json``;
    ``carve``: also ``out/carve.npz``, the static scene's own product where the dynamic one goes
    (:func:`carve_region`), removed from the static field whenever the composition is read."""
    static_run, dynamic_run, out = Path(static_run).resolve(), Path(dynamic_run).resolve(), Path(out)
    if is_dynamic_run(static_run) or not (static_run / "checkpoints" / "field.pt").exists():
        raise VitrinaError(f"{static_run} is not a static run (train it without --dynamic)")
    if not is_dynamic_run(dynamic_run):
        raise VitrinaError(f"{dynamic_run} is not a dynamic run (train it with --dynamic)")
    if blend is not None and not 0.0 <= blend <= 1.0:
        raise VitrinaError(f"--blend {blend}: give a weight in [0, 1] (the paper uses 0.95)")
    check_folder(out, "composition", overwrite, inputs=[static_run, dynamic_run, markers_path])
    markers = read_markers(markers_path)
    static_scene = load(_run_data(static_run))
    static_points, static_clicks = marker_points(markers["static"], lambda: static_scene, "static")
    dynamic_points, _ = marker_points(markers["dynamic"], lambda: load(_run_data(dynamic_run)), "dynamic")
    similarity, inliers = fit_similarity(dynamic_points, static_points, threshold)
    placed = similarity.apply(dynamic_points)
    config = json.loads((static_run / "config.json").read_text())
    views = np.asarray(config.get("train_frames") or np.arange(len(static_scene)))
    error = reprojection_error(static_scene.cameras[views], placed[inliers], static_points[inliers],
                               None if static_clicks is None else
                               {int(np.flatnonzero(views == i)[0]): uv[inliers] for i, uv in static_clicks.items()
                                if i in views})
    report = {"static_run": str(static_run), "dynamic_run": str(dynamic_run), "blend": blend,
              "similarity": similarity.as_dict(), "markers": {"static": static_points.tolist(),
                                                              "dynamic": dynamic_points.tolist()},
              "inliers": inliers.tolist(),
              "alignment": {"rms_3d": float(np.sqrt(np.mean(np.sum((placed - static_points)[inliers] ** 2, -1)))),
                            "reprojection": error}}
    carved = carve_region(static_scene, views, similarity, dynamic_run) if carve else None
    if carved is not None:
        report["carve"] = {"fraction": carved.mask.fraction, "file": CARVE}
    make_folder(out, "composition", replace=True)
    if carved is not None:
        with atomic_file(out / CARVE) as tmp:
            np.savez(tmp, box=carved.box.numpy(), occupied=carved.mask.occupied.numpy())
    atomic_text(out / SPEC, json.dumps(report, indent=2))
    return report


def carve_region(scene: Scene, views, similarity: Similarity, dynamic_run: Path, resolution: int = 64):
    """Where the static scene holds the product that the dynamic run replaces: the visual hull of the
    static capture's product label maps (static world, dilated by a cell), kept where the placed
    dynamic region reaches. One product in the composition, not the still one and the moving one."""
    from vitrina.fields.deformation import DynamicRegion, region_from_masks

    if not scene.has_masks:
        raise VitrinaError("--carve needs the static scene's label maps to find its product (vitrina process makes "
                           "them)")
    product = [k for k, name in scene.mask_classes.items() if name == "product"]
    if not product:
        raise VitrinaError("--carve: the static scene's label maps name no 'product' class")
    hull = region_from_masks(scene, views, scene.scene_box, product, resolution, window=2 * len(views))
    if hull is None or not bool(hull.mask.occupied.any()):
        raise VitrinaError("--carve: the static scene's label maps show no product to carve")
    placed, _ = runs.open(dynamic_run).placed()
    centres = hull.mask.cell_centers().double()
    rotation, scale = torch.as_tensor(similarity.rotation), float(similarity.scale)
    in_object = ((centres - torch.as_tensor(similarity.translation)) @ rotation) / scale  # x_o = R^T (x - T) / s
    reached = placed.field.region.contains(in_object.float()).view(hull.mask.occupied.shape)
    return DynamicRegion(hull.box, resolution, hull.mask.occupied & reached)


def _carve(field, path: Path) -> None:
    """The static field's density emptied in ``path``'s carve region (see :func:`carve_region`)."""
    from vitrina.fields.deformation import DynamicRegion
    from vitrina.fields.grid import EMPTY_RAW

    saved = np.load(path)
    region = DynamicRegion(torch.as_tensor(saved["box"]), saved["occupied"].shape[0], torch.as_tensor(saved["occupied"]))
    r = field.resolution
    ticks = torch.linspace(0, 1, r)
    grid = torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).view(-1, 3)
    vertices = field.box[0] + grid * (field.box[1] - field.box[0])
    inside = region.contains(vertices)
    with torch.no_grad():
        field.density.view(-1)[inside] = EMPTY_RAW


def load_composition(path: Path) -> tuple[list[PlacedField], CheckpointMeta, float, float, float | None]:
    """``(placed fields [static, dynamic], the static run's checkpoint metadata (its background), ray
    step, early stop, blend)`` of a composition."""
    path = Path(path)
    try:
        spec = json.loads((path / SPEC).read_text())
    except FileNotFoundError:
        raise VitrinaError(f"{path} is not a composition (no {SPEC}); make one with vitrina compose") from None
    field, occupancy, meta = runs.StaticRun(Path(spec["static_run"]), {}).field(world_space="be composed")
    if "carve" in spec:
        _carve(field, path / spec["carve"]["file"])
    dynamic_run = runs.open(Path(spec["dynamic_run"]))
    if not isinstance(dynamic_run, runs.DynamicRun):
        raise VitrinaError(f"{spec['dynamic_run']} is not a dynamic run (train it with --dynamic)")
    dynamic, _ = dynamic_run.placed()
    dynamic.field.only_region = True
    sim = Similarity.from_dict(spec["similarity"])
    dynamic.scale = sim.scale
    dynamic.rotation = torch.as_tensor(sim.rotation, dtype=torch.float32)
    dynamic.translation = torch.as_tensor(sim.translation, dtype=torch.float32)
    # the finer of the two grids, in world units, sets the step
    step = meta.step_ratio * min(field.voxel_size, sim.scale * dynamic.field.canonical.voxel_size)
    return [PlacedField(field, occupancy), dynamic], meta, step, meta.early_stop, spec["blend"]


def composition_renderer(path: Path, blend: float | None = None):
    """``(cameras, i, time) -> rgb (H, W, 3)``; ``blend`` overrides the composition's own."""
    objects, meta, step, early_stop, own_blend = load_composition(path)
    background = meta.background_model()
    blend = own_blend if blend is None else blend
    return lambda cameras, i, time: render_image_joint(objects, cameras, i, time, step, background, early_stop,
                                                       blend)["rgb"]


def eval_composition(path: Path, data: Path | None, split: str, every: int, out: Path) -> dict:
    """Render every ``every``-th frame of ``split`` of ``data`` (default: the static run's), each at its
    camera and time (0 where the data has no times), to ``out/<frame stem>.png`` + ``metrics.json``."""
    spec = json.loads((Path(path) / SPEC).read_text())
    data = Path(data) if data is not None else _run_data(Path(spec["static_run"]))
    scene = load(data)
    if split not in scene.splits:
        raise VitrinaError(f"no split '{split}' in {data}; it has: {', '.join(scene.splits)}")
    render = composition_renderer(path)
    times = scene.times if scene.times is not None else np.zeros(len(scene))
    frames = scene.splits[split][::max(every, 1)]
    return evaluate_frames(lambda cameras, i: render(cameras, i, float(times[i])), scene, frames, out)
