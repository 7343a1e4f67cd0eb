"""Writing label maps: into the scene they belong to, or as a new ``scene/`` (docs/architecture.md, "Run folders and files").

Masks are ``masks/<frame name>.png`` (8-bit labels) referenced by each frame's ``semantic_path``.
Nothing a user made is overwritten: an existing mask file is replaced only when an earlier
``vitrina segment`` wrote it (its name is in ``transforms.json`` under ``vitrina.metadata.segment``).
Files are written beside their targets and renamed into place, ``transforms.json`` last.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from vitrina.datasets.scene import SEMANTIC_CLASSES, Scene
from vitrina.configs import jsonable
from vitrina.datasets.transforms import read_json, save_png, write_scene
from vitrina.outputs import check_folder
from vitrina.segment.masks import SegmentError, is_semantic
from vitrina.segment.pipeline import Segmentation

SCENE_FORMATS = ("vitrina", "nerfstudio", "instant-ngp")  # formats whose transforms.json can take masks


def record(seg: Segmentation, files: list[str]) -> dict:
    """What ``transforms.json`` keeps of a segmentation: the report and the files written."""
    return jsonable(seg.report | {"files": files})


def check_destination(scene: Scene, out: Path | None = None, overwrite: bool = False) -> Path | None:
    """Where :func:`save` will write: None for into the scene itself, else ``out``. Raises
    :class:`SegmentError` up front (before any work) when that is impossible or would harm the data."""
    root = scene.root.resolve() if scene.root is not None else None
    if out is None or (root is not None and Path(out).resolve() == root):
        if root is None or scene.format not in SCENE_FORMATS or not (root / "transforms.json").exists():
            raise SegmentError(f"{root or 'this scene'} is a {scene.format} dataset without a transforms.json: "
                               "give -o OUT to write a scene with its masks")
        return None
    out = Path(out)
    target = out.resolve()
    if root is not None and (root.is_relative_to(target) or target.is_relative_to(root)):
        raise SegmentError(f"the output {out} would overlap the dataset {scene.root}; choose a folder outside it")
    return check_folder(out, "scene", overwrite)


def save(scene: Scene, seg: Segmentation, out: Path | None = None, overwrite: bool = False) -> Path:
    """Write ``seg``'s label maps and return the scene folder that references them.

    ``out`` None (or the scene's own folder): into the scene, which must have a ``transforms.json``.
    Otherwise a new ``scene/`` at ``out`` with the segmented views, their images and masks
    (:func:`vitrina.datasets.write_scene`; an existing ``out`` is replaced only with ``overwrite``).
    """
    out = check_destination(scene, out, overwrite)
    if out is None:
        return _save_in_place(scene, seg, scene.root.resolve())
    sub = scene.subset(seg.frames)
    sub.masks, sub.mask_paths, sub.mask_encoding = list(seg.labels), None, "labels"
    sub.mask_classes = dict(SEMANTIC_CLASSES)
    sub.metadata = dict(sub.metadata) | {"segment": record(seg, [f"masks/{n}.png" for n in sub.frame_names()])}
    return write_scene(sub, out, overwrite=overwrite)


def _save_in_place(scene: Scene, seg: Segmentation, root: Path) -> Path:
    json_path = root / "transforms.json"
    meta = read_json(json_path)
    frames = meta["frames"]
    names = scene.frame_names()
    block = meta.get("vitrina") or {"version": 1, "scene_box": scene.scene_box.tolist(),
                                    "depth_scale": scene.depth_scale, "background": scene.background.tolist()}
    previous = set(block.get("metadata", {}).get("segment", {}).get("files", []))
    semantic = is_semantic(scene.mask_classes)
    chosen = {int(i) for i in seg.frames}
    others = [names[i] for i in range(len(scene)) if i not in chosen and frames[i].get("semantic_path")]
    if others and not semantic:
        raise SegmentError(f"{len(others)} other views ({', '.join(others[:3])}...) have masks with classes other "
                           "than background/stand/product: segment every view, or write elsewhere with -o OUT")
    writes = []
    for k, i in enumerate(seg.frames):
        if seg.sources[k] == "dataset" and semantic and frames[i].get("semantic_path"):
            continue  # the scene's own label map stays as it is
        rel = f"masks/{names[i]}.png"
        if (root / rel).exists() and rel not in previous:
            raise SegmentError(f"{root / rel} exists and was not written by vitrina segment; move it away, "
                               "or write elsewhere with -o OUT")
        writes.append((int(i), rel, seg.labels[k]))
    (root / "masks").mkdir(exist_ok=True)
    staged = []
    try:
        for i, rel, labels in writes:
            tmp = root / "masks" / f".{Path(rel).stem}.tmp-{os.getpid()}.png"
            staged.append((tmp, root / rel))
            save_png(tmp, np.ascontiguousarray(labels, dtype=np.uint8))
        for i, rel, _ in writes:
            frames[i]["semantic_path"] = rel
        block["semantic_classes"] = {str(k): v for k, v in SEMANTIC_CLASSES.items()}
        block.setdefault("metadata", {})["segment"] = record(seg, sorted(previous | {rel for _, rel, _ in writes}))
        meta["vitrina"] = block
        tmp_json = root / f".transforms.json.tmp-{os.getpid()}"
        staged.append((tmp_json, json_path))
        tmp_json.write_text(json.dumps(meta, indent=2))
        for tmp, target in staged:  # the masks first, transforms.json last
            os.replace(tmp, target)
    except BaseException:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        raise
    return root
