"""A fuzzing campaign of vitrina's inputs: mutated datasets, photo folders and .vitrina assets, each run
through the CLI as a user would, counted as success / clean error / crash / hang / signal.

    .venv/bin/python bench/fuzz.py [--cases 6000] [--seed 0] [--timeout 60] [--results fuzz.json]
    .venv/bin/python bench/fuzz.py --replay 1234 --into /tmp/case   # rebuild one case, print its command

Campaigns (shares of ``--cases``): ``json`` (random edits of transforms.json values, types and bytes,
nerfstudio / Blender / D-NeRF layouts; ``vitrina info``, a few ``vitrina train --max-steps 2``), ``npz``
(D-NeRF .npz arrays: shapes, dtypes, values, bytes), ``llff-neus`` (poses_bounds.npy, cameras_sphere.npz),
``images`` (bytes of one image / label map / depth map; ``vitrina info``), ``photos`` (photo folders for
``vitrina process``: damaged, foreign, empty, huge-declared, special files), ``asset`` (byte flips,
truncations, length and JSON edits of a small asset; ``vitrina render --orbit 1 --size 32x32`` and
``vitrina export``).

Outcomes: success (exit 0); clean error (non-zero exit, one ``vitrina VERB: error:`` line, no traceback);
messy error (non-zero exit, but more than one error line); crash (an exception escaped
``vitrina.cli.main``: a traceback); hang (over ``--timeout`` s); signal (the interpreter died, e.g.
SIGSEGV). Also counted: cases that touched the user's ``notes.txt`` beside the output.

Cases run in a worker process, many in-process through ``vitrina.cli.main``; the worker reports each on
a pipe and is restarted when it dies, the case that killed it counted as a signal. Every case is rebuilt
from ``(--seed, case id)`` alone, so ``--replay`` reproduces any of them. Writes
``bench/results/<--results>`` (figures, and each crash / hang / signal / messy error with its command).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import traceback
import zlib
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
SENTINEL = "the user's notes, not vitrina's\n"
CAMPAIGNS = {"json": 0.30, "npz": 0.11, "llff-neus": 0.09, "images": 0.10, "photos": 0.16, "asset": 0.24}
OUTCOMES = ("success", "clean error", "messy error", "crash", "hang", "signal")
TRAIN_SHARE = 0.01  # of loadable json / npz cases, also trained for 2 steps (a train costs seconds)
EVIL_NUMBERS = [float("nan"), float("inf"), -float("inf"), 0, -1, 0.5, 1e308, -1e308, 1e-308, 2 ** 31, 2 ** 63,
                -2 ** 63, 10 ** 30, 3, 1e6]
EVIL_VALUES = EVIL_NUMBERS + ["", "wide", None, True, False, [], {}, [1, 2, 3], [[1, 2], [3]], {"a": 1},
                              "../../../../etc/passwd", "/dev/zero", "a\u0000b", "é" * 300, "x" * 5000,
                              np.eye(3).tolist(), np.zeros((4, 4)).tolist(), [[float("nan")] * 4] * 4]
JSON_KEYS = ["w", "h", "fl_x", "fl_y", "cx", "cy", "camera_angle_x", "camera_angle_y", "k1", "k2", "k3", "k4", "p1",
             "p2", "time", "semantic_path", "depth_file_path", "file_path", "transform_matrix", "camera_model",
             "ply_file_path", "train_filenames", "test_filenames", "frames", "vitrina", "scene_box", "background",
             "semantic_classes", "depth_scale", "integer_depth_scale", "aabb_scale"]


# ---- seeds: the small valid inputs every case mutates ----------------------------------------------------
def png_header(width: int, height: int) -> bytes:
    """A PNG declaring ``width x height`` with no pixel data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)) + chunk(b"IEND", b"")


def build_seeds(root: Path) -> None:
    """nerfstudio, Blender, D-NeRF (.json with label maps and times), D-NeRF .npz, LLFF, NeuS, a photo
    folder and a baked-size asset, all tiny, under ``root``."""
    from PIL import Image

    from vitrina.asset import Asset, QuantizedLevel, StaticObject, write_asset
    from vitrina.cameras import CV_TO_GL
    from vitrina.datasets import write_scene
    from vitrina.synth import SynthConfig, render_dynamic, render_static

    scene = render_static(SynthConfig(width=40, height=30, n_views=6, n_test=2, n_points=300))
    write_scene(scene, root / "nerfstudio")
    write_scene(render_dynamic(SynthConfig(width=32, height=24, n_points=200), n_frames=8), root / "dnerf")
    # Blender: per-split files, suffix-less paths, camera_angle_x, RGBA
    blender = root / "blender"
    for split, members in (("train", range(0, 6)), ("test", range(6, 8))):
        (blender / split).mkdir(parents=True)
        frames = []
        for k in members:
            rgba = np.concatenate([scene.images[k], np.ones((30, 40, 1), np.float32)], -1)
            Image.fromarray(np.round(rgba * 255).astype(np.uint8)).save(blender / split / f"r_{k}.png")
            frames.append({"file_path": f"./{split}/r_{k}", "transform_matrix": scene.cameras.c2w[k].tolist()})
        fov = 2 * np.arctan(20 / scene.cameras.fx[0])
        (blender / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": fov, "frames": frames}))
    # D-NeRF npz
    rng = np.random.default_rng(0)
    poses = np.stack([scene.cameras.c2w[k] for k in range(4)])
    (root / "npz").mkdir()
    np.savez(root / "npz" / "clip.npz", images=rng.random((4, 8, 8, 3), dtype=np.float32), poses=poses,
             times=np.linspace(0, 1, 4), focal=np.array(10.0))
    # LLFF: [down, right, back | centre | h, w, f]
    llff = root / "llff"
    (llff / "images").mkdir(parents=True)
    rows = []
    for k in range(3):
        Image.fromarray(np.round(scene.images[k] * 255).astype(np.uint8)).save(llff / "images" / f"im{k}.png")
        c2w = scene.cameras.c2w[k]
        pose = np.stack([-c2w[:3, 1], c2w[:3, 0], c2w[:3, 2], c2w[:3, 3], [30, 40, scene.cameras.fx[k]]], 1)
        rows.append(np.concatenate([pose.reshape(-1), [0.5, 10.0]]))
    np.save(llff / "poses_bounds.npy", np.array(rows))
    # NeuS: world_mat = K [R | t] of the OpenCV world-to-camera
    neus = root / "neus"
    (neus / "image").mkdir(parents=True)
    (neus / "mask").mkdir()
    mats = {}
    for k in range(3):
        Image.fromarray(np.round(scene.images[k] * 255).astype(np.uint8)).save(neus / "image" / f"{k:03d}.png")
        Image.fromarray(((scene.masks[k] > 0) * 255).astype(np.uint8)).save(neus / "mask" / f"{k:03d}.png")
        w2c = np.linalg.inv(scene.cameras.c2w[k] @ CV_TO_GL)
        world = np.eye(4)
        world[:3, :4] = scene.cameras.K(k) @ w2c[:3, :4]
        mats[f"world_mat_{k}"], mats[f"scale_mat_{k}"] = world, np.eye(4)
    np.savez(neus / "cameras_sphere.npz", **mats)
    # photos: too few for SfM, so a case never runs it (process stops at its count check)
    (root / "photos").mkdir()
    for k in range(3):
        image = Image.fromarray(np.round(scene.images[k] * 255).astype(np.uint8))
        image.save(root / "photos" / (f"p{k}.jpg" if k < 2 else f"p{k}.png"))
    # an asset: two LOD levels of random bricks
    levels = []
    for k in range(2):
        dims, brick = (32 >> k,) * 3, 8
        bricks = tuple(-(-d // brick) for d in dims)
        used = rng.random(bricks) < 0.4
        ind = np.full(bricks, -1, np.int32)
        ind[used] = np.arange(used.sum())
        n = int(used.sum())
        levels.append(QuantizedLevel(2.0 / 32 * 2 ** k, (-1.0, -1.0, -1.0), dims, brick, ind,
                                     rng.integers(0, 2 ** 16, (n, brick, brick, brick), dtype=np.uint16),
                                     rng.integers(0, 256, (n, brick, brick, brick), dtype=np.uint8), (5, 6, 5),
                                     (0.1, 0.0, 0.2), (0.9, 1.0, 0.8), 0.8, 0.0, 40.0))
    asset = Asset(((-1.0,) * 3, (1.0,) * 3), (1.0, 1.0, 1.0), StaticObject(levels, [(1.8, 2.2)]), {"fov_deg": 90.0}, {})
    write_asset(root / "asset.vitrina", asset)


# ---- mutations -------------------------------------------------------------------------------------------
def pick(rng, seq):
    return seq[int(rng.integers(0, len(seq)))]


def mutate_bytes(rng, data: bytes) -> bytes:
    """One of: bit flips, a truncation, a run of random / zero bytes, a deletion, an insertion, a duplication."""
    buf = bytearray(data)
    kind = int(rng.integers(0, 7))
    if not buf:
        return bytes(rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8))
    at = int(rng.integers(0, len(buf)))
    if kind == 0:
        for _ in range(int(rng.integers(1, 9))):
            buf[int(rng.integers(0, len(buf)))] ^= 1 << int(rng.integers(0, 8))
    elif kind == 1:
        del buf[at:]
    elif kind == 2:
        n = int(rng.integers(1, 64))
        buf[at:at + n] = bytes(rng.integers(0, 256, n, dtype=np.uint8))
    elif kind == 3:
        buf[at:at + int(rng.integers(1, 256))] = b"\x00" * int(rng.integers(1, 256))
    elif kind == 4:
        del buf[at:at + int(rng.integers(1, 64))]
    elif kind == 5:
        buf[at:at] = bytes(rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8))
    else:
        buf[at:at] = buf[:int(rng.integers(1, 512))]
    return bytes(buf)


def json_paths(value, prefix=()):
    """Every (path, value) of a JSON tree (paths of dict keys and list indices)."""
    yield prefix, value
    if isinstance(value, dict):
        for k, v in value.items():
            yield from json_paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value[:12]):
            yield from json_paths(v, prefix + (i,))


def json_set(doc, path, value):
    if not path:
        return value
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return doc


def evil(rng):
    value = pick(rng, EVIL_VALUES)
    return json.loads(json.dumps(value)) if not isinstance(value, float) else value


def mutate_number(rng, x):
    choice = int(rng.integers(0, 5))
    if choice == 0:
        return x * float(pick(rng, [0, -1, 2, 1.0001, 1e-9, 1e9, 1000.5]))
    if choice == 1:
        return x + float(rng.normal(0, 10 ** rng.uniform(-4, 3)))
    if choice == 2:
        return int(x) if abs(x) < 1e15 else x
    return pick(rng, EVIL_NUMBERS)


def mutate_json_doc(rng, doc):
    """1-3 edits of a parsed transforms.json: a value replaced, a number perturbed, a key deleted or added,
    a pose broken, the frames list reshaped."""
    for _ in range(int(rng.integers(1, 4))):
        paths = list(json_paths(doc))
        kind = int(rng.integers(0, 7))
        path, value = pick(rng, paths)
        if kind == 0:
            doc = json_set(doc, path, evil(rng))
        elif kind == 1:
            numbers = [(p, v) for p, v in paths if isinstance(v, (int, float)) and not isinstance(v, bool)]
            if numbers:
                p, v = pick(rng, numbers)
                doc = json_set(doc, p, mutate_number(rng, v))
        elif kind == 2 and path:
            parent = doc
            for key in path[:-1]:
                parent = parent[key]
            with contextlib.suppress(KeyError, IndexError, TypeError):
                del parent[path[-1]]
        elif kind == 3:
            dicts = [p for p, v in paths if isinstance(v, dict)]
            if dicts:
                p = pick(rng, dicts)
                node = doc
                for key in p:
                    node = node[key]
                node[pick(rng, JSON_KEYS)] = evil(rng) if rng.random() < 0.7 else mutate_number(rng, 1.0)
        elif kind == 4:
            frames = doc.get("frames") if isinstance(doc, dict) else None
            frames = [f for f in frames if isinstance(f, dict)] if isinstance(frames, list) else []
            if frames:
                frame = pick(rng, frames)
                m = np.array(frame.get("transform_matrix", np.eye(4)), dtype=object)
                with contextlib.suppress(Exception):
                    m = np.asarray(m, dtype=np.float64)
                    edit = int(rng.integers(0, 6))
                    if edit == 0:
                        m[:3, :3] *= float(pick(rng, [0.0, 2.0, 1.002, -1.0, 1e-8]))
                    elif edit == 1:
                        m[:3, int(rng.integers(0, 3))] = 0
                    elif edit == 2:
                        m[int(rng.integers(0, 4)), int(rng.integers(0, 4))] = pick(rng, EVIL_NUMBERS)
                    elif edit == 3:
                        m = m[[1, 0, 2, 3]]
                    elif edit == 4:
                        m[:3, 3] *= 1e9
                    else:
                        m = m[:3, :3]
                    frame["transform_matrix"] = m.tolist()
        elif kind == 5:
            frames = doc.get("frames") if isinstance(doc, dict) else None
            if isinstance(frames, list) and frames:
                choice = int(rng.integers(0, 4))
                if choice == 0:
                    frames.append(json.loads(json.dumps(pick(rng, frames))))
                elif choice == 1:
                    del frames[int(rng.integers(0, len(frames))):]
                elif choice == 2:
                    doc["frames"] = {"0": frames[0]}
                else:
                    frames.reverse()
        else:
            doc = pick(rng, [[doc], "frames", 3, None, {"frames": None}]) if rng.random() < 0.2 else doc
    return doc


def encode_json(rng, doc) -> bytes:
    """The document as UTF-8 JSON; sometimes byte-mutated, or in another encoding, or nested too deeply."""
    text = json.dumps(doc)
    choice = rng.random()
    if choice < 0.08:
        return mutate_bytes(rng, text.encode())
    if choice < 0.10:
        return pick(rng, [lambda: text.encode("utf-16"), lambda: b"\xef\xbb\xbf" + text.encode(),
                          lambda: text.encode().replace(b"O", b"\xd6"),
                          lambda: ("[" * 50_000 + "]" * 50_000).encode()])()
    return text.encode()


# ---- cases -----------------------------------------------------------------------------------------------
def build_case(seeds: Path, campaign: str, case_id: int, seed: int, into: Path) -> list[list[str]]:
    """Build case ``case_id`` of ``campaign`` in ``into`` (with the user's notes.txt); return its commands."""
    rng = np.random.default_rng([seed, list(CAMPAIGNS).index(campaign), case_id])
    into.mkdir(parents=True, exist_ok=True)
    (into / "notes.txt").write_text(SENTINEL)
    data = into / "data"
    out = str(into / "out")
    if campaign == "json":
        layout = pick(rng, ["nerfstudio", "nerfstudio", "blender", "dnerf"])
        shutil.copytree(seeds / layout, data)
        files = sorted(data.glob("transforms*.json"))
        target = pick(rng, files)
        target.write_bytes(encode_json(rng, mutate_json_doc(rng, json.loads(target.read_text()))))
        swap_special_file(rng, data)
        return dataset_commands(rng, data, out)
    if campaign == "npz":
        shutil.copytree(seeds / "npz", data)
        mutate_npz(rng, data / "clip.npz")
        return dataset_commands(rng, data / "clip.npz" if rng.random() < 0.5 else data, out)
    if campaign == "llff-neus":
        kind = pick(rng, ["llff", "neus"])
        shutil.copytree(seeds / kind, data)
        mutate_npy_file(rng, data / ("poses_bounds.npy" if kind == "llff" else "cameras_sphere.npz"))
        return [["info", str(data)]]
    if campaign == "images":
        layout = pick(rng, ["nerfstudio", "dnerf", "llff", "neus", "blender"])
        shutil.copytree(seeds / layout, data)
        files = sorted(p for p in data.rglob("*.png"))
        for path in (pick(rng, files) for _ in range(int(rng.integers(1, 3)))):
            mutate_image_file(rng, path)
        return [["info", str(data)]]
    if campaign == "photos":
        shutil.copytree(seeds / "photos", data)
        source = mutate_photo_folder(rng, data)
        return [["process", str(source), "-o", out, "--no-segment"]]
    asset = into / "asset.vitrina"
    asset.write_bytes(mutate_asset(rng, (seeds / "asset.vitrina").read_bytes()))
    if rng.random() < 0.5:
        return [["render", str(asset), "--orbit", "1", "--size", "32x32", "-o", out]]
    return [["export", str(asset), "-o", out + pick(rng, [".ply", ".glb"])]]


def dataset_commands(rng, data: Path, out: str) -> list[list[str]]:
    """``info``; then, for a share of the cases, ``train --max-steps 2`` when info accepted the dataset."""
    commands = [["info", str(data), "--strict" if rng.random() < 0.3 else "--json"]]
    if rng.random() < TRAIN_SHARE:
        commands.append(["train", str(data), "-o", out, "--max-steps", "2", "--priors", "none"])
    return commands


def swap_special_file(rng, data: Path) -> None:
    """Sometimes: a dataset file replaced by a link to a device or a FIFO, or the point cloud's bytes damaged."""
    choice = rng.random()
    if choice > 0.12:
        return
    if choice < 0.04 and (data / "sparse_pc.ply").exists():
        (data / "sparse_pc.ply").write_bytes(mutate_bytes(rng, (data / "sparse_pc.ply").read_bytes()))
        return
    target = pick(rng, sorted(data.glob("transforms*.json")) + sorted(data.rglob("*.png")) + [data / "sparse_pc.ply"])
    target.unlink(missing_ok=True)
    if choice < 0.10:
        os.symlink(pick(rng, ["/dev/zero", "/dev/urandom", "/dev/null", str(data), "/proc/self/mem"]), target)
    else:
        os.mkfifo(target)


def mutate_npz(rng, path: Path) -> None:
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    for _ in range(int(rng.integers(1, 3))):
        key = pick(rng, list(arrays) + ["extra"])
        a = arrays.get(key, np.zeros(3))
        kind = int(rng.integers(0, 8))
        if kind == 0:
            arrays.pop(key, None)
        elif kind == 1 and a.ndim:
            arrays[key] = a[..., 0] if rng.random() < 0.5 else a[None]
        elif kind == 2:
            arrays[key] = a.astype(pick(rng, ["U3", "bool", "int8", "float16", "complex64", "uint64"]))
        elif kind == 3 and a.size:
            a = a.astype(np.float64)
            a.reshape(-1)[int(rng.integers(0, a.size))] = pick(rng, EVIL_NUMBERS)
            arrays[key] = a
        elif kind == 4:
            arrays[key] = a[:int(rng.integers(0, max(len(a), 1) + 1))] if a.ndim else a
        elif kind == 5:
            arrays[key] = np.zeros_like(a)
        elif kind == 6 and a.ndim >= 2:
            arrays[key] = np.swapaxes(a, 0, -1)
        else:
            arrays[key] = a * float(pick(rng, EVIL_NUMBERS[:9]))
    with np.errstate(all="ignore"):
        (np.savez_compressed if rng.random() < 0.3 else np.savez)(path, **arrays)
    if rng.random() < 0.25:
        path.write_bytes(mutate_bytes(rng, path.read_bytes()))


def mutate_npy_file(rng, path: Path) -> None:
    if rng.random() < 0.35:
        path.write_bytes(mutate_bytes(rng, path.read_bytes()))
        return
    if path.suffix == ".npy":
        a = np.load(path)
        edit = int(rng.integers(0, 5))
        if edit == 0:
            a = a[:, :int(rng.integers(0, 17))]
        elif edit == 1:
            a.reshape(-1)[int(rng.integers(0, a.size))] = pick(rng, EVIL_NUMBERS)
        elif edit == 2:
            a = a[:int(rng.integers(0, len(a) + 2))]
        elif edit == 3:
            a = np.concatenate([a, a])
        else:
            a = a.astype(pick(rng, ["U8", "int8", "float16"]))
        with np.errstate(all="ignore"):
            np.save(path, a)
        return
    with np.load(path) as data:
        mats = {k: data[k] for k in data.files}
    key = pick(rng, sorted(mats))
    edit = int(rng.integers(0, 4))
    if edit == 0:
        mats.pop(key)
    elif edit == 1:
        mats[key] = mats[key][:3, :int(rng.integers(1, 5))]
    elif edit == 2:
        mats[key] = mats[key].copy()
        mats[key][int(rng.integers(0, 4)), int(rng.integers(0, 4))] = pick(rng, EVIL_NUMBERS)
    else:
        mats[key] = np.zeros((4, 4))
    np.savez(path, **mats)


def mutate_image_file(rng, path: Path) -> None:
    """Bytes of one PNG: generic byte edits, a new IHDR size (CRC fixed), another format, or empty."""
    data = path.read_bytes()
    kind = int(rng.integers(0, 5))
    if kind == 0 and data[:8] == b"\x89PNG\r\n\x1a\n":
        w, h = (int(pick(rng, [0, 1, 13, 14000, 2 ** 31 - 1, 2 ** 32 - 1, 40, 80])) for _ in range(2))
        ihdr = struct.pack(">II", w, h) + data[24:29]
        data = data[:16] + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr)) + data[33:]
    elif kind == 1:
        data = pick(rng, [b"", b"GIF89a", b"\xff\xd8\xff\xe0" + bytes(20), b"not an image", png_header(14000, 14000)])
    else:
        data = mutate_bytes(rng, data)
    path.write_bytes(data)


def mutate_photo_folder(rng, folder: Path) -> Path:
    """Damage some photos, add foreign or special files; sometimes point at something else entirely."""
    for _ in range(int(rng.integers(1, 4))):
        kind = int(rng.integers(0, 10))
        photos = sorted(p for p in folder.iterdir() if p.is_file() and not p.is_symlink())
        target = pick(rng, photos) if photos else folder / "p0.jpg"
        if kind <= 2:
            if target.exists():
                target.write_bytes(mutate_bytes(rng, target.read_bytes()))
        elif kind == 3:
            (folder / f"huge{rng.integers(0, 99)}.png").write_bytes(png_header(int(pick(rng, [14000, 2 ** 31 - 1, 0])),
                                                                                int(pick(rng, [14000, 1, 2 ** 20]))))
        elif kind == 4:
            (folder / "empty.jpg").write_bytes(b"")
        elif kind == 5:
            (folder / pick(rng, ["notes.jpg", "x.png", "README", "-o.jpg", "ünï côdé.JPG"])).write_text("hello")
        elif kind == 6:
            with contextlib.suppress(OSError):
                os.symlink(pick(rng, ["/dev/zero", "/nonexistent", str(folder), "loop.jpg"]), folder / "link.jpg")
        elif kind == 7:
            with contextlib.suppress(OSError):
                os.mkfifo(folder / "pipe.jpg")
            (folder / "sub.jpg").mkdir(exist_ok=True)
        elif kind == 8:
            target.unlink(missing_ok=True)
        else:
            for p in sorted(folder.iterdir()):
                if p.is_file():
                    p.unlink()
    choice = rng.random()
    if choice < 0.03:
        return folder / "missing"
    if choice < 0.06:
        clip = folder / "clip.mp4"
        clip.write_bytes(bytes(rng.integers(0, 256, 4096, dtype=np.uint8)))
        return clip
    return folder


def mutate_asset(rng, data: bytes) -> bytes:
    """Byte flips (as stored, or with the CRCs recomputed), truncations, length-field edits, JSON edits."""
    json_len = struct.unpack_from("<I", data, 12)[0]
    bin_len = struct.unpack_from("<I", data, 20 + json_len)[0]
    text, binary = data[20:20 + json_len], data[28 + json_len:28 + json_len + bin_len]
    kind = int(rng.integers(0, 6))
    if kind == 0:
        return mutate_bytes(rng, data)
    if kind == 1:  # flip inside a chunk, then reseal: the checks behind the checksums see it
        buf = bytearray(data)
        for _ in range(int(rng.integers(1, 5))):
            buf[int(rng.integers(12, len(buf) - 16))] ^= 1 << int(rng.integers(0, 8))
        return reseal(bytes(buf), json_len, bin_len)
    if kind == 2:
        return data[:int(rng.integers(0, len(data)))]
    if kind == 3:
        buf = bytearray(data)
        field_at = pick(rng, [8, 12, 20 + json_len, 28 + json_len + bin_len])
        old = struct.unpack_from("<I", buf, field_at)[0]
        struct.pack_into("<I", buf, field_at, int(pick(rng, [0, 1, old - 1, old + 1, old + 16, 2 ** 32 - 1])) % 2 ** 32)
        return bytes(buf)
    doc = json.loads(text)
    doc = mutate_json_doc(rng, doc) if kind == 4 else asset_size_edit(rng, doc)
    new_text = json.dumps(doc).encode()
    new_text += b" " * ((-(28 + len(new_text))) % 16)
    return pack(new_text, binary)


def asset_size_edit(rng, doc):
    with contextlib.suppress(Exception):
        level = pick(rng, doc["objects"][0]["levels"])
        key = pick(rng, ["dims", "bricks", "brick_size", "brick_count", "voxel_size", "origin"])
        value = level[key]
        huge = pick(rng, [0, -1, 1, 4096, 4097, 2 ** 16, 2 ** 31, 2 ** 40, float("nan"), 1e-30])
        level[key] = [huge] * 3 if isinstance(value, list) else huge
    return doc


def pack(text: bytes, binary: bytes) -> bytes:
    crc = struct.pack("<I4sII", 8, b"CRC\x00", zlib.crc32(text), zlib.crc32(binary))
    return b"".join([struct.pack("<4sII", b"VTRN", 2, 28 + len(text) + len(binary) + len(crc)),
                     struct.pack("<I4s", len(text), b"JSON"), text, struct.pack("<I4s", len(binary), b"BIN\x00"),
                     binary, crc])


def reseal(data: bytes, json_len: int, bin_len: int) -> bytes:
    text, binary = data[20:20 + json_len], data[28 + json_len:28 + json_len + bin_len]
    return data[:-8] + struct.pack("<II", zlib.crc32(text), zlib.crc32(binary))


# ---- the worker: runs cases in-process, one JSON line each on the protocol pipe ---------------------------
class CaseTimeout(BaseException):
    """Raised by the alarm: a BaseException, so that no ``except Exception`` in vitrina swallows it."""


def classify(rc: int, err: str) -> str:
    if rc == 0:
        return "success"
    errors = [line for line in err.splitlines() if line and not line.startswith(" ")]
    one_line = len(errors) == 1 and errors[0].startswith("vitrina ") and ": error: " in errors[0]
    return "clean error" if one_line or (rc == 2 and errors and errors[-1].startswith("vitrina ")) else "messy error"


def run_command(argv: list[str], timeout: int) -> dict:
    from vitrina.cli import main

    out, err = io.StringIO(), io.StringIO()
    signal.alarm(timeout)
    started = time.perf_counter()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(argv)
            except SystemExit as exc:  # argparse: usage errors
                rc = exc.code if isinstance(exc.code, int) else 1
        outcome = classify(rc, err.getvalue())
        detail = [line for line in err.getvalue().splitlines() if line and not line.startswith(" ")][-3:]
    except CaseTimeout:
        rc, outcome, detail = None, "hang", [f"over {timeout} s"]
    except BaseException:  # noqa: BLE001 - the point: whatever escaped main is a crash to report
        rc, outcome, detail = None, "crash", traceback.format_exc().strip().splitlines()[-8:]
    finally:
        signal.alarm(0)
    return {"argv": argv, "rc": rc, "outcome": outcome, "detail": detail,
            "seconds": round(time.perf_counter() - started, 3)}


def worker(seeds: Path, work: Path, seed: int, timeout: int) -> None:
    import resource

    # above the default --max-memory (half the RAM), so that a refusal there is vitrina's, not this limit's
    limit = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") * 0.6) + (4 << 30)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    protocol = os.fdopen(os.dup(1), "w", buffering=1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # native libraries' prints must not reach the protocol pipe
    os.dup2(devnull, 2)
    import faulthandler

    faulthandler.enable(open(work / f"faults-{os.getpid()}.txt", "w"))

    def on_alarm(signum, frame):
        raise CaseTimeout

    signal.signal(signal.SIGALRM, on_alarm)
    for line in sys.stdin:
        spec = json.loads(line)
        case_dir = work / f"case-{spec['id']}"
        protocol.write(json.dumps({"started": spec["id"]}) + "\n")
        try:
            commands = build_case(seeds, spec["campaign"], spec["id"], seed, case_dir)
        except Exception:  # noqa: BLE001 - a bug of the campaign itself, not of vitrina
            protocol.write(json.dumps({"id": spec["id"], "builder_error": traceback.format_exc()[-600:]}) + "\n")
            shutil.rmtree(case_dir, ignore_errors=True)
            continue
        results = []
        for argv in commands:
            result = run_command(argv, timeout)
            results.append(result)
            if result["outcome"] != "success":
                break
        touched = (case_dir / "notes.txt").read_text() != SENTINEL if (case_dir / "notes.txt").exists() else True
        shutil.rmtree(case_dir, ignore_errors=True)
        protocol.write(json.dumps({"id": spec["id"], "results": results, "sentinel_touched": touched}) + "\n")


# ---- the parent: deals cases, watches the worker, counts ------------------------------------------------
def case_list(n: int) -> list[tuple[int, str]]:
    """``n`` (id, campaign) pairs, the campaigns interleaved by their shares."""
    counts = {name: int(round(share * n)) for name, share in CAMPAIGNS.items()}
    order = sorted(((k + 0.5) / counts[name], name) for name in CAMPAIGNS for k in range(counts[name]))
    return [(i, name) for i, (_, name) in enumerate(order)]


class Worker:
    def __init__(self, seeds: Path, work: Path, seed: int, timeout: int):
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker", str(seeds), "--work", str(work),
                                      "--seed", str(seed), "--timeout", str(timeout)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)

    def send(self, case_id: int, campaign: str) -> None:
        self.proc.stdin.write(json.dumps({"id": case_id, "campaign": campaign}) + "\n")
        self.proc.stdin.flush()

    def receive(self, wait: float) -> dict | None:
        """The worker's next line, None on a timeout; {"died": returncode} when it ended."""
        ready, _, _ = select.select([self.proc.stdout], [], [], wait)
        if not ready:
            return None
        line = self.proc.stdout.readline()
        if not line:
            return {"died": self.proc.wait()}
        return json.loads(line)

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait()


def last_fault(work: Path, pid: int) -> list[str]:
    path = work / f"faults-{pid}.txt"
    return path.read_text().strip().splitlines()[:12] if path.exists() else []


def campaign_run(args) -> dict:
    cases = case_list(args.cases)
    work = Path(tempfile.mkdtemp(prefix="vitrina-fuzz-"))
    seeds = work / "seeds"
    build_seeds(seeds)
    check_seeds(seeds)
    counts = {name: dict.fromkeys(OUTCOMES, 0) for name in CAMPAIGNS}
    commands = {}  # verb -> outcome -> count
    findings, touched, builder_errors, restarts = [], 0, 0, 0
    seconds = []
    started = time.perf_counter()
    worker_ = Worker(seeds, work, args.seed, args.timeout)
    queue = list(cases)
    while queue:
        case_id, campaign = queue.pop(0)
        worker_.send(case_id, campaign)
        outcome_of_case = None
        while outcome_of_case is None:
            message = worker_.receive(args.timeout * 3 + 30)  # the alarm ends slow Python; this, stuck native code
            if message is None or "died" in message:
                dead = worker_.proc.pid
                if message is None:
                    worker_.kill()
                    kind, detail = "hang", ["the worker stopped answering (native code?)"]
                else:
                    code = message["died"]
                    kind = "signal" if code < 0 else "crash"
                    detail = [f"worker exit {code}" + (f" ({signal.Signals(-code).name})" if code < 0 else "")]
                detail += last_fault(work, dead)
                counts[campaign][kind] += 1
                findings.append({"id": case_id, "campaign": campaign, "outcome": kind, "detail": detail,
                                 "replay": replay_line(args, case_id)})
                restarts += 1
                worker_ = Worker(seeds, work, args.seed, args.timeout)
                outcome_of_case = kind
            elif "started" in message:
                continue
            elif "builder_error" in message:
                builder_errors += 1
                outcome_of_case = "builder error"
                findings.append({"id": case_id, "campaign": campaign, "outcome": "builder error",
                                 "detail": message["builder_error"].splitlines()[-3:]})
            else:
                final = message["results"][-1]
                outcome_of_case = final["outcome"]
                counts[campaign][outcome_of_case] += 1
                touched += bool(message["sentinel_touched"])
                for result in message["results"]:
                    verb = result["argv"][0]
                    commands.setdefault(verb, dict.fromkeys(OUTCOMES, 0))[result["outcome"]] += 1
                    seconds.append(result["seconds"])
                if outcome_of_case in ("crash", "hang", "messy error") or message["sentinel_touched"]:
                    findings.append({"id": case_id, "campaign": campaign, "outcome": outcome_of_case,
                                     "command": "vitrina " + " ".join(final["argv"]), "detail": final["detail"],
                                     "sentinel_touched": message["sentinel_touched"],
                                     "replay": replay_line(args, case_id)})
        done = len(cases) - len(queue)
        if done % 250 == 0 or not queue:
            total = {o: sum(c[o] for c in counts.values()) for o in OUTCOMES}
            print(f"  {done}/{len(cases)} cases, {time.perf_counter() - started:.0f} s: "
                  + ", ".join(f"{o} {n}" for o, n in total.items()), flush=True)
    worker_.proc.stdin.close()
    worker_.proc.wait()
    shutil.rmtree(work, ignore_errors=True)
    return {"cases": len(cases), "seed": args.seed, "timeout_s": args.timeout, "counts": counts, "commands": commands,
            "totals": {o: sum(c[o] for c in counts.values()) for o in OUTCOMES},
            "sentinel_touched": touched, "builder_errors": builder_errors, "worker_restarts": restarts,
            "seconds": round(time.perf_counter() - started, 1),
            "median_command_s": round(float(np.median(seconds)), 3) if seconds else None,
            "max_command_s": round(float(np.max(seconds)), 3) if seconds else None,
            "machine": f"{platform.machine()} shared CPU, {os.cpu_count()} cores",
            "load_avg": [round(v, 2) for v in os.getloadavg()], "findings": findings}


def check_seeds(seeds: Path) -> None:
    """Every seed reads cleanly: a case's failure is then its mutation's doing."""
    from vitrina.cli import main

    for name in ("nerfstudio", "blender", "dnerf", "npz", "llff", "neus"):
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
            if main(["info", str(seeds / name), "--strict"]) != 0:
                raise SystemExit(f"seed {name} does not read cleanly: {err.getvalue().strip()}")


def replay_line(args, case_id: int) -> str:
    return f".venv/bin/python bench/fuzz.py --seed {args.seed} --replay {case_id} --into /tmp/fuzz-case-{case_id}"


def replay(args) -> None:
    cases = dict(case_list(args.cases))
    campaign = cases[args.replay]
    seeds = Path(tempfile.mkdtemp(prefix="vitrina-fuzz-seeds-"))
    shutil.rmtree(seeds)
    build_seeds(seeds)
    into = Path(args.into)
    shutil.rmtree(into, ignore_errors=True)
    for argv in build_case(seeds, campaign, args.replay, args.seed, into):
        print("vitrina " + " ".join(argv))
    print(f"(seeds in {seeds})")


def print_table(result: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"bench/fuzz.py: {result['cases']} cases, seed {result['seed']}, {result['seconds']:.0f} s, "
                        f"{result['machine']}")
    table.add_column("campaign")
    for outcome in OUTCOMES:
        table.add_column(outcome, justify="right")
    for name, row in list(result["counts"].items()) + [("total", result["totals"])]:
        table.add_row(name, *(str(row[o]) for o in OUTCOMES))
    console = Console()
    console.print(table)
    verbs = Table(title="by command (every command run; a case stops at its first failing one)")
    verbs.add_column("verb")
    for outcome in OUTCOMES[:4]:
        verbs.add_column(outcome, justify="right")
    for verb, row in sorted(result["commands"].items()):
        verbs.add_row(verb, *(str(row[o]) for o in OUTCOMES[:4]))
    console.print(verbs)
    console.print(f"user file touched: {result['sentinel_touched']}; worker restarts: {result['worker_restarts']}; "
                  f"campaign builder errors: {result['builder_errors']}; command time median "
                  f"{result['median_command_s']} s, max {result['max_command_s']} s")
    for finding in result["findings"][:40]:
        console.print(f"[bold]{finding['outcome']}[/bold] case {finding['id']} ({finding['campaign']}): "
                      f"{finding.get('command', '')}\n    " + "\n    ".join(finding["detail"][-4:]), markup=True,
                      highlight=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=6000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout", type=int, default=60, help="seconds per command before it counts as a hang")
    parser.add_argument("--results", default="fuzz.json")
    parser.add_argument("--replay", type=int, help="rebuild this case id (of --cases, --seed) into --into")
    parser.add_argument("--into", default="/tmp/fuzz-case")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--work", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker(Path(args.worker), Path(args.work), args.seed, args.timeout)
    if args.replay is not None:
        return replay(args)
    result = campaign_run(args)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / args.results).write_text(json.dumps(result, indent=1))
    print_table(result)
    print(f"wrote {RESULTS / args.results}")


if __name__ == "__main__":
    main()
