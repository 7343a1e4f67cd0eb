"""The ``transforms.json`` family: nerfstudio (and vitrina's own ``scene/``), instant-ngp, Blender
``transforms_{train,val,test}.json`` and D-NeRF's JSON variant (per-frame ``time``).

All of them store OpenGL camera-to-world ``transform_matrix`` per frame; they differ in how
intrinsics are given (``fl_x``/``camera_angle_x``, global or per frame), in where splits live and in
optional extras. This module reads them all into a :class:`Scene` and writes vitrina's ``scene/``
layout, which is a nerfstudio dataset with three extensions nerfstudio ignores: per-frame
``semantic_path`` (label maps) and ``time``, and a top-level ``vitrina`` block (scene box, depth
scale, label names, background).
"""
from __future__ import annotations

import json
import math
import os
import shutil
import stat
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from vitrina.cameras import Cameras, focal_from_fov
from vitrina.configs import jsonable
from vitrina.datasets.scene import DatasetError, Scene
from vitrina.images import image_size

BLENDER_SPLITS = ("train", "val", "test")
DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
# NeRF-synthetic depth maps store ray distance d as 255 * (1 - d / 8) (0 = background); fitted here by
# multi-view consistency on blender_lego_400 (median reprojection depth error 0.012 units = 1/3 step).
BLENDER_DEPTH_RANGE = 8.0


def read_json(path: Path) -> dict:
    """A JSON file whose root is an object; a missing, non-UTF-8 or malformed one is a :class:`DatasetError`."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):  # a FIFO or /dev/zero would be read forever
            raise DatasetError(f"{path} is not a regular file")
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except FileNotFoundError:
        raise DatasetError(f"not found: {path}") from None
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path} is not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path} is not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except RecursionError:
        raise DatasetError(f"{path} is not usable JSON: nested too deeply") from None
    except OSError as exc:
        raise DatasetError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: the JSON root is {_json_type(data)}; expected an object with \"frames\"")
    return data


def _json_type(value) -> str:
    names = {dict: "an object", list: "a list", str: "a string", bool: "true/false", type(None): "null"}
    return names.get(type(value), "a number")


def _shown(value) -> str:
    text = json.dumps(value) if not isinstance(value, float) else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _number(value, what: str) -> float:
    """A JSON number as float; anything else (a string, null, a list, true) is a :class:`DatasetError`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DatasetError(f"{what} is {_shown(value)}, not a finite number")
    return float(value)


def _count(value, what: str) -> int:
    number = _number(value, what)
    if not number.is_integer() or not 0 < number < 2 ** 31:
        raise DatasetError(f"{what} is {_shown(value)}, not a positive whole number of pixels")
    return int(number)


def _angle(value, what: str) -> float:
    angle = _number(value, what)
    if not 0 < angle < math.pi:
        raise DatasetError(f"{what} is {_shown(value)}, not a field of view between 0 and pi radians")
    return angle


def _text(value, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise DatasetError(f"{what} is {_shown(value)}, not a file path")
    return value


def _object(value, what: str) -> dict:
    if not isinstance(value, dict):
        raise DatasetError(f"{what} is {_json_type(value)}; expected an object")
    return value


def _frames(meta: dict, json_path: Path) -> list[dict]:
    """The ``frames`` list of a transforms file, each an object with a ``file_path``."""
    frames = meta.get("frames")
    if frames is None or frames == []:
        return []
    if not isinstance(frames, list):
        raise DatasetError(f"{json_path}: \"frames\" is {_json_type(frames)}; expected a list of frames")
    for k, frame in enumerate(frames):
        _object(frame, f"{json_path}: frame {k}")
        if "file_path" not in frame:
            raise DatasetError(f"{json_path}: frame {k} has no file_path")
        _text(frame["file_path"], f"{json_path}: frame {k}'s file_path")
    return frames


def _transform_matrix(frame: dict, where: str) -> np.ndarray:
    if "transform_matrix" not in frame:
        raise DatasetError(f"{where} has no transform_matrix")
    value = frame["transform_matrix"]
    rows = value if isinstance(value, list) and all(isinstance(r, list) for r in value) else None
    if rows is None or len(rows) != 4 or any(len(r) != 4 for r in rows):
        shape = f"{len(rows)}x{'/'.join(sorted({str(len(r)) for r in rows}))}" if rows else _json_type(value)
        raise DatasetError(f"{where}: transform_matrix must be 4 rows of 4 numbers, not {shape}")
    return np.array([[_number(v, f"{where}: a transform_matrix entry") for v in r] for r in rows])


def resolve_file(base: Path, rel: str) -> Path:
    """``base / rel``; a path stored without suffix (Blender: ``./train/r_0``) gets its image suffix."""
    try:
        path = (base / rel).resolve() if not os.path.isabs(rel) else Path(rel)
        if path.exists() or path.suffix.lower() in (".png", ".jpg", ".jpeg", ".npy", ".exr"):
            return path
        for suffix in IMAGE_SUFFIXES:
            candidate = path.with_name(path.name + suffix)
            if candidate.exists():
                return candidate
    except (OSError, ValueError) as exc:  # a NUL byte, a name too long for the file system
        raise DatasetError(f"{base}: {_shown(rel)} is not a usable file path ({exc})") from None
    return path


def _frame_cameras(meta: dict, frames: list[dict], image_paths: list[Path], where: Path) -> Cameras:
    """Intrinsics per frame: a frame's own keys override the file's; ``camera_angle_x`` is the fallback."""
    n = len(frames)
    c2w = np.zeros((n, 4, 4))
    fx, fy, cx, cy = (np.zeros(n) for _ in range(4))
    w, h = np.zeros(n, np.int64), np.zeros(n, np.int64)
    dist = np.zeros((n, 6))
    for k, frame in enumerate(frames):
        get = lambda key, default=None: frame.get(key, meta.get(key, default))  # noqa: E731
        label = f"{where}: frame {k} ({frame['file_path']})"
        c2w[k] = _transform_matrix(frame, label)
        if get("w") is not None and get("h") is not None:
            w[k], h[k] = _count(get("w"), f"{label}: w"), _count(get("h"), f"{label}: h")
        else:
            w[k], h[k] = image_size(image_paths[k])
        if get("fl_x") is not None:
            fx[k] = _number(get("fl_x"), f"{label}: fl_x")
            fy[k] = _number(get("fl_y", fx[k]), f"{label}: fl_y")
        elif get("camera_angle_x") is not None:
            fx[k] = focal_from_fov(_angle(get("camera_angle_x"), f"{label}: camera_angle_x"), w[k])
            fy[k] = (focal_from_fov(_angle(get("camera_angle_y"), f"{label}: camera_angle_y"), h[k])
                     if get("camera_angle_y") else fx[k])
        else:
            raise DatasetError(f"{where}: frame {k} has no focal length (fl_x or camera_angle_x)")
        cx[k] = _number(get("cx", w[k] / 2.0), f"{label}: cx")
        cy[k] = _number(get("cy", h[k] / 2.0), f"{label}: cy")
        dist[k] = [_number(get(key, 0.0), f"{label}: {key}") for key in DISTORTION_KEYS]
        model = get("camera_model", "OPENCV")
        if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
            raise DatasetError(f"{where}: camera_model {_shown(model)} is not supported (use OPENCV or PINHOLE)")
    return Cameras(c2w, fx, fy, cx, cy, w, h, dist)


def _optional_paths(frames: list[dict], key: str, base: Path, where: Path) -> list[Path | None] | None:
    paths = [resolve_file(base, _text(f[key], f"{where}: frame {k}'s {key}")) if f.get(key) is not None else None
             for k, f in enumerate(frames)]
    return paths if any(p is not None for p in paths) else None


def _times(frames: list[dict], where: Path) -> np.ndarray | None:
    if not any("time" in f for f in frames):
        return None
    if not all("time" in f for f in frames):
        raise DatasetError(f"{where}: some frames have a 'time' and others do not; give every frame a time")
    return np.array([_number(f["time"], f"{where}: frame {k}'s time") for k, f in enumerate(frames)])


def _semantic_classes(value, where: str) -> dict[int, str]:
    """``{"0": "background", ...}`` -> ``{0: "background", ...}``."""
    classes = {}
    for key, name in _object(value, where).items():
        if not (isinstance(key, str) and key.lstrip("-").isdigit() and 0 <= int(key) <= 255 and isinstance(name, str)):
            raise DatasetError(f"{where}: {_shown(key)}: {_shown(name)} is not a label id 0-255 and its name")
        classes[int(key)] = name
    return classes


def read_nerfstudio(path: Path, background=(1.0, 1.0, 1.0)) -> Scene:
    """A nerfstudio / instant-ngp / vitrina ``transforms.json`` (a file, or the folder holding it)."""
    path = Path(path)
    json_path = path / "transforms.json" if path.is_dir() else path
    base = json_path.parent
    meta = read_json(json_path)
    frames = _frames(meta, json_path)
    if not frames:
        raise DatasetError(f"{json_path} has no frames")
    image_paths = [resolve_file(base, frame["file_path"]) for frame in frames]
    cameras = _frame_cameras(meta, frames, image_paths, json_path)

    splits = {"train": np.arange(len(frames))}
    names = [str(Path(f["file_path"])) for f in frames]
    for split in BLENDER_SPLITS:
        listed = meta.get(f"{split}_filenames")
        if listed is not None:
            if not isinstance(listed, list) or not all(isinstance(p, str) for p in listed):
                raise DatasetError(f"{json_path}: {split}_filenames must be a list of file paths")
            wanted = {str(Path(p)) for p in listed}
            splits[split] = np.array([k for k, n in enumerate(names) if n in wanted], dtype=np.int64)

    extra = _object(meta.get("vitrina", {}), f"{json_path}: \"vitrina\"")
    points = colors = None
    if meta.get("ply_file_path") is not None:
        from vitrina.datasets.points import read_ply

        points, colors = read_ply(base / _text(meta["ply_file_path"], f"{json_path}: ply_file_path"))
    depth_scale = _number(extra.get("depth_scale", meta.get("integer_depth_scale", 1e-3)), f"{json_path}: depth scale")
    if depth_scale <= 0:
        raise DatasetError(f"{json_path}: depth scale {depth_scale:g} is not positive")
    fmt = "vitrina" if extra else ("instant-ngp" if "aabb_scale" in meta or "camera_angle_x" in meta
                                   else "nerfstudio")
    return Scene(
        cameras=cameras,
        image_paths=image_paths,
        mask_paths=_optional_paths(frames, "semantic_path", base, json_path),
        mask_classes=_semantic_classes(extra.get("semantic_classes", {}), f"{json_path}: semantic_classes") or None,
        depth_paths=_optional_paths(frames, "depth_file_path", base, json_path),
        depth_scale=depth_scale,
        times=_times(frames, json_path),
        points=points,
        point_colors=colors,
        splits=splits,
        scene_box=extra.get("scene_box"),
        background=extra.get("background", background),
        format=fmt,
        root=base,
        metadata={k: meta[k] for k in ("applied_transform", "aabb_scale", "scale", "offset") if k in meta}
        | _object(extra.get("metadata", {}), f"{json_path}: vitrina metadata"),
    )


def read_blender(path: Path, background=(1.0, 1.0, 1.0)) -> Scene:
    """Blender ``transforms_{train,val,test}.json`` (NeRF-synthetic; D-NeRF with per-frame ``time``).

    Per-frame ``fl_x, fl_y, cx, cy`` override ``camera_angle_x`` (D-NeRF-style captures mix focal
    lengths). RGBA images are composited onto ``background``. Test depth maps ``<frame>_depth_0001.png``
    and per-object label maps ``<split>/masks/<frame>.png`` (ids in ``class_mapping.json``) are picked up.
    """
    root = Path(path)
    cams, image_paths, depth_paths, mask_paths, times, splits = [], [], [], [], [], {}
    warnings = []
    start = 0
    for split in BLENDER_SPLITS:
        json_path = root / f"transforms_{split}.json"
        if not json_path.exists():
            continue
        meta = read_json(json_path)
        frames = _frames(meta, json_path)
        paths = [resolve_file(root, f["file_path"]) for f in frames]
        if frames and not any(p.exists() for p in paths):  # e.g. a release that ships no val images
            warnings.append(f"split '{split}' skipped: none of its {len(frames)} images exist")
            continue
        cams.append(_frame_cameras(meta, frames, paths, json_path))
        image_paths += paths
        for p in paths:
            depth = p.with_name(p.stem + "_depth_0001.png")
            depth_paths.append(depth if depth.exists() else None)
            mask = p.parent / "masks" / (p.stem + ".png")
            mask_paths.append(mask if mask.exists() else None)
        t = _times(frames, json_path)
        times.append(t if t is not None else np.full(len(frames), np.nan))
        splits[split] = np.arange(start, start + len(frames))
        start += len(frames)
    if not cams:
        raise DatasetError(f"{root} has no transforms_train.json / transforms_val.json / transforms_test.json")
    time_arr = np.concatenate(times)
    classes = None
    if (root / "class_mapping.json").exists():
        classes = _semantic_classes(read_json(root / "class_mapping.json"), f"{root / 'class_mapping.json'}")
    return Scene(
        cameras=Cameras.concat(cams),
        image_paths=image_paths,
        mask_paths=mask_paths if any(mask_paths) else None,
        mask_classes=classes,
        depth_paths=depth_paths if any(depth_paths) else None,
        depth_encoding="blender8",
        times=None if np.all(np.isnan(time_arr)) else np.nan_to_num(time_arr),
        splits=splits,
        # NeRF-synthetic / D-NeRF objects live in [-1.5, 1.5]^3 by construction.
        scene_box=np.array([[-1.5] * 3, [1.5] * 3]),
        background=background,
        format="dnerf" if not np.all(np.isnan(time_arr)) else "blender",
        root=root,
        metadata={"warnings": warnings} if warnings else {},
    )


def decode_blender_depth(raw: np.ndarray, cameras: Cameras, i: int) -> np.ndarray:
    """NeRF-synthetic 8-bit depth PNG -> z-depth ``(H, W)`` in scene units (0 where empty)."""
    value = (raw[..., 0] if raw.ndim == 3 else raw).astype(np.float64)
    distance = BLENDER_DEPTH_RANGE * (1.0 - value / 255.0)
    _, dirs = cameras.image_rays(i)
    z = distance / np.linalg.norm(dirs, axis=-1)  # dirs have unit z-depth, so |dir| = distance per z
    return np.where(value > 0, z, 0.0).astype(np.float32)


# ---- writing vitrina's scene/ ------------------------------------------------------------------

def write_scene(scene: Scene, out_dir: Path, overwrite: bool = False) -> Path:
    """Write ``scene`` as vitrina's ``scene/`` layout (docs/architecture.md, "Run folders and files") and return its path.

    Image files are copied byte for byte; in-memory images become 8-bit PNGs, masks 8-bit label PNGs,
    depth 16-bit PNGs in units of ``depth_scale`` (default millimetres). Everything is written to a
    temporary folder next to ``out_dir`` and renamed into place, so a failure leaves nothing half-done
    and an existing folder is only replaced with ``overwrite=True`` when it is a scene vitrina wrote
    (:func:`vitrina.outputs.check_folder`).
    """
    from vitrina.datasets.points import write_ply
    from vitrina.outputs import check_folder, mark

    out_dir = Path(out_dir)
    check_folder(out_dir, "scene", overwrite, inputs=[scene.root])
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp", dir=out_dir.parent))
    try:
        mark(tmp, "scene")
        cams, names = scene.cameras, scene.frame_names()
        depth_scale = scene.depth_scale if scene.depth_encoding == "mm16" else 1e-3
        frames = []
        for sub in ("images", "masks", "depth"):
            (tmp / sub).mkdir()
        for i, name in enumerate(names):
            if scene.image_paths is not None:
                src = scene.image_paths[i]
                image_rel = f"images/{name}{src.suffix.lower()}"
                shutil.copyfile(src, tmp / image_rel)
            else:
                image_rel = f"images/{name}.png"
                save_png(tmp / image_rel, np.round(np.clip(scene.load_rgba(i), 0, 1) * 255).astype(np.uint8))
            frame = {"file_path": image_rel, "transform_matrix": cams.c2w[i].tolist(),
                     "fl_x": float(cams.fx[i]), "fl_y": float(cams.fy[i]),
                     "cx": float(cams.cx[i]), "cy": float(cams.cy[i]),
                     "w": int(cams.width[i]), "h": int(cams.height[i])}
            frame |= {key: float(v) for key, v in zip(DISTORTION_KEYS, cams.distortion[i])}
            mask = scene.load_mask(i)
            if mask is not None:
                frame["semantic_path"] = f"masks/{name}.png"
                save_png(tmp / frame["semantic_path"], mask)
            depth = scene.load_depth(i)
            if depth is not None:
                frame["depth_file_path"] = f"depth/{name}.png"
                save_png(tmp / frame["depth_file_path"], encode_depth_mm16(depth, depth_scale))
            if scene.times is not None:
                frame["time"] = float(scene.times[i])
            frames.append(frame)
        meta = {"camera_model": "OPENCV", "frames": frames}
        for split, members in scene.splits.items():
            if split in BLENDER_SPLITS:
                meta[f"{split}_filenames"] = [frames[k]["file_path"] for k in members]
        if scene.points is not None and len(scene.points):
            write_ply(tmp / "sparse_pc.ply", scene.points, scene.point_colors)
            meta["ply_file_path"] = "sparse_pc.ply"
        meta["vitrina"] = {
            "version": 1,
            "scene_box": scene.scene_box.tolist(),
            "depth_scale": depth_scale,
            "semantic_classes": {str(k): v for k, v in scene.mask_classes.items()},
            "background": scene.background.tolist(),
            "metadata": jsonable({"source_format": scene.format} | scene.metadata),
        }
        with open(tmp / "transforms.json", "w") as f:
            json.dump(meta, f, indent=2)
        for sub in ("masks", "depth"):
            if not any((tmp / sub).iterdir()):
                (tmp / sub).rmdir()
        replace_dir(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def replace_dir(new: Path, target: Path) -> None:
    """Move ``new`` to ``target``; an existing ``target`` is removed only after the move succeeded."""
    old = None
    if target.exists():
        old = target.with_name(f".{target.name}.old-{os.getpid()}")
        target.rename(old)
    new.rename(target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def encode_depth_mm16(depth: np.ndarray, scale: float = 1e-3) -> np.ndarray:
    """z-depth in scene units -> uint16 in units of ``scale``; 0 stays "unknown", far values clip."""
    return np.clip(np.round(np.asarray(depth, dtype=np.float64) / scale), 0, 65535).astype(np.uint16)


def save_png(path: Path, array: np.ndarray) -> None:
    Image.fromarray(array).save(path)
