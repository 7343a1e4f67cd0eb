"""Cameras to render an asset from: an orbit around the scene, or cameras given as JSON."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from vitrina.cameras import Cameras, focal_from_fov, look_at
from vitrina.errors import VitrinaError


def orbit_cameras(box, n: int, width: int = 720, height: int = 860, fov_deg: float = 40.0,
                  elevation_deg: float = 30.0, distance: float | None = None) -> Cameras:
    """``n`` cameras on a circle around the centre of ``box: (2, 3)``, looking at it, +z up.

    ``distance`` (scene units) defaults to where the box's bounding sphere just fits the narrower
    field of view.
    """
    box = np.asarray(box, np.float64).reshape(2, 3)
    centre, radius = box.mean(0), 0.5 * float(np.linalg.norm(box[1] - box[0]))
    fx = focal_from_fov(math.radians(fov_deg), width)
    narrow = 2 * math.atan(0.5 * min(width, height) / fx)
    distance = distance or radius / math.sin(0.5 * narrow)
    elev = math.radians(elevation_deg)
    c2w = []
    for k in range(n):
        az = 2 * math.pi * k / n
        eye = centre + distance * np.array([math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az),
                                            math.sin(elev)])
        c2w.append(look_at(eye, centre))
    return Cameras(np.stack(c2w), fx, fx, width / 2, height / 2, width, height)


def _camera(entry: dict, defaults: dict, where: str) -> tuple[Cameras, str | None]:
    get = lambda key: entry.get(key, defaults.get(key))  # noqa: E731
    matrix = get("transform_matrix") if get("transform_matrix") is not None else get("c2w")
    try:
        c2w = np.asarray(matrix, np.float64).reshape(4, 4) if np.size(matrix) == 16 else \
            np.vstack([np.asarray(matrix, np.float64).reshape(3, 4), [0, 0, 0, 1]])
        w, h = int(get("w")), int(get("h"))
        fx = get("fl_x")
        fx = float(fx) if fx is not None else focal_from_fov(float(get("camera_angle_x")), w)
        fy = float(get("fl_y") if get("fl_y") is not None else fx)
        cx = float(get("cx") if get("cx") is not None else w / 2)
        cy = float(get("cy") if get("cy") is not None else h / 2)
    except (TypeError, ValueError) as exc:
        raise VitrinaError(f"{where}: a camera needs transform_matrix (4x4 camera-to-world, OpenGL), w, h and "
                           f"fl_x or camera_angle_x ({exc})") from None
    if not (np.all(np.isfinite(c2w)) and 0 < w <= 16384 and 0 < h <= 16384 and fx > 0 and fy > 0):
        raise VitrinaError(f"{where}: camera values out of range (size 1..16384 px, focal > 0, finite pose)")
    stem = entry.get("file_path")
    return Cameras(c2w[None], fx, fy, cx, cy, w, h), (Path(stem).stem if stem else None)


def cameras_from_json(spec: str) -> tuple[Cameras, list[str]]:
    """Cameras from a JSON file path or inline JSON text: one camera object, or nerfstudio-style
    ``{"frames": [...], <shared intrinsics>}``. Returns the cameras and an output stem per camera."""
    text = spec
    if not spec.lstrip().startswith("{"):
        try:
            text = Path(spec).read_text()
        except OSError as exc:
            raise VitrinaError(f"cannot read camera file {spec}: {exc.strerror or exc}") from None
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise VitrinaError(f"camera JSON is not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise VitrinaError("camera JSON must be an object (a camera, or {\"frames\": [...]})")
    entries = doc.get("frames", [doc])
    if not isinstance(entries, list) or not entries or not all(isinstance(e, dict) for e in entries):
        raise VitrinaError("camera JSON 'frames' must be a non-empty list of camera objects")
    cams, stems = zip(*(_camera(e, doc, f"camera {k}") for k, e in enumerate(entries)))
    return Cameras.concat(list(cams)), [s or f"camera_{k:03d}" for k, s in enumerate(stems)]
