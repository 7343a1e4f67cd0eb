"""Outputs that are safe by construction: every verb checks its ``-o`` here, before any work.

A folder is vitrina's only if it carries vitrina's marker (:data:`MARKER`, written when vitrina makes the
folder; folders from before the marker are known by the files only vitrina writes there, see
:data:`KINDS`). ``--overwrite`` replaces only such a folder of the same kind, holding nothing but what
that kind writes, never the current folder, one above it, or one holding an input. A file output
refuses an existing file unless ``--overwrite``, and even then replaces only a file vitrina wrote
(its format's signature says so). Writes go to a temporary name in the target's folder, then rename.

    out = check_folder(args.out, "run", overwrite, inputs=[data])   # before any work
    ...                                                              # validate inputs, then:
    make_folder(out, "run", replace=True)                            # the old run goes only now
    with atomic_file(path) as tmp: write(tmp)                        # temp name beside path, then rename
"""
from __future__ import annotations

import contextlib
import fnmatch
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from vitrina.errors import VitrinaError

MARKER = ".vitrina-output.json"  # {"kind": ..., "vitrina": version}: this folder is vitrina's
TEMP_PATTERNS = (".*.tmp*", ".*.staging-*", ".*.old-*", ".tmp*")  # vitrina's own half-written names


@dataclass(frozen=True)
class Kind:
    """A kind of output folder: the entries it may hold and, for folders made before the marker existed,
    the file (and the JSON keys in it) that only vitrina writes there."""

    name: str
    entries: tuple[str, ...]  # fnmatch patterns of the top-level names vitrina writes
    legacy: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (file, JSON keys it holds), any of them


KINDS = {k.name: k for k in (
    Kind("scene", ("transforms.json", "capture_report.json", "images", "masks", "depth", "sparse_pc.ply"),
         (("capture_report.json", ("counts",)),)),
    Kind("run", ("config.json", "checkpoints", "metrics.jsonl", "renders", "summary.json"),
         (("config.json", ("data", "train")),)),
    Kind("composition", ("composition.json",), (("composition.json", ("static_run", "dynamic_run")),)),
    Kind("frames", ("*.png", "metrics.json", "render.json"),
         (("metrics.json", ("frames", "psnr")), ("render.json", ("asset", "per_frame")))),
    Kind("chain", ("photos", "scene", "run", "asset.vitrina", "presets", "clip", "dynamic_run", "composition",
                   "composition.vitrina", "markers.json", "report.html", "report.json", "report", "pipeline.json",
                   "pipeline.log"), (("pipeline.json", ("input", "stages")),)),
    Kind("site", ("index.html", "embed.html", "README.txt", "asset.vitrina", "poster.png", "*.js", "*.css",
                  "*.glsl")),  # vitrina publish: the viewer's page files (vitrina/viewer/web) and the asset
    # vitrina batch: the products' chain folders live under products/, so user-chosen names never meet these
    Kind("catalogue", ("catalogue.json", "catalogue.html", "batch.log", "products", "thumbs", "running")),
)}


def folder_kind(path: Path) -> str | None:
    """The kind of vitrina output folder at ``path``, or None when vitrina did not write it."""
    path = Path(path)
    marker = _read_json(path / MARKER)
    if isinstance(marker, dict) and marker.get("kind") in KINDS:
        return marker["kind"]
    for kind in KINDS.values():
        for name, keys in kind.legacy:
            found = _read_json(path / name)
            if isinstance(found, dict) and all(key in found for key in keys):
                return kind.name
    return None


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def foreign_entries(path: Path, kind: str) -> list[str]:
    """Top-level names in the folder at ``path`` that a ``kind`` folder does not write."""
    allowed = (*KINDS[kind].entries, MARKER, *TEMP_PATTERNS)
    return sorted(p.name for p in Path(path).iterdir() if not any(fnmatch.fnmatch(p.name, a) for a in allowed))


def _protected(target: Path, inputs) -> str | None:
    """Why ``target`` (resolved) must never be replaced, or None."""
    cwd = Path.cwd().resolve()
    if target == cwd or cwd.is_relative_to(target):
        return "it is the current folder or one above it"
    if target == Path.home().resolve() or target == Path(target.anchor):
        return "it is a home or root folder"
    for source in inputs:
        if source is not None and Path(source).resolve().is_relative_to(target):
            return f"it holds the input {source}"
    return None


def check_writable(path: Path, what: str) -> None:
    """Fail now, not after the work, when nothing can be written at ``path``: a file on the way, a
    folder that cannot be made or written."""
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise VitrinaError(f"{what} {path}: {probe} is a file, not a folder; choose another path")
    try:
        fd, name = tempfile.mkstemp(prefix=".vitrina-probe-", dir=probe)
        os.close(fd)
        os.unlink(name)
    except OSError as exc:
        raise VitrinaError(f"{what} {path}: cannot write in {probe} ({exc.strerror or exc}); choose another path") from None


def check_folder(path: Path, kind: str, overwrite: bool = False, inputs=(), flag: str = "--overwrite",
                 also: str = "") -> Path:
    """Check the output folder ``path`` of ``kind`` before any work and return it; raise one line when
    it cannot be written, or holds something that ``overwrite`` may not replace. ``flag`` names the
    verb's overwrite option; ``also`` adds to the advice (e.g. " or --resume")."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise VitrinaError(f"-o {path} is a file; give a folder")
    check_writable(path, "-o")
    target = path.resolve()
    for source in inputs:
        if source is not None and target == Path(source).resolve():
            raise VitrinaError(f"-o {path} is the input itself; choose another output folder")
    if not path.exists() or not any(path.iterdir()):
        return path
    if not overwrite:
        raise VitrinaError(f"{path} exists; choose another -o{also}, or pass {flag} to replace it")
    found = folder_kind(path)
    if found is None:
        raise VitrinaError(f"{path} is not a folder vitrina wrote (no {MARKER}); {flag} replaces only vitrina's "
                           "own output: choose another -o")
    if found != kind:
        raise VitrinaError(f"{path} is a vitrina {found} folder, not a {kind}; {flag} will not replace it: "
                           "choose another -o")
    why = _protected(target, inputs)
    if why:
        raise VitrinaError(f"{path} cannot be replaced: {why}; choose another -o")
    foreign = foreign_entries(path, kind)
    if foreign:
        more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        raise VitrinaError(f"{path} holds files vitrina did not write ({', '.join(foreign[:3])}{more}); move them "
                           f"out or choose another -o")
    return path


def mark(path: Path, kind: str) -> None:
    """Write the marker that makes ``path`` (a folder vitrina made) replaceable by ``--overwrite``."""
    from vitrina import __version__

    if kind not in KINDS:
        raise ValueError(f"unknown output kind {kind!r}")
    atomic_text(Path(path) / MARKER, json.dumps({"kind": kind, "vitrina": __version__}) + "\n")


def make_folder(path: Path, kind: str, replace: bool = False) -> Path:
    """Create the output folder (after :func:`check_folder` passed and the inputs were read) and mark it.
    ``replace``: an existing non-empty folder, which :func:`check_folder` proved vitrina's, goes first."""
    path = Path(path)
    if replace and path.exists() and any(path.iterdir()):
        if folder_kind(path) != kind or foreign_entries(path, kind):  # changed since the check: leave it
            raise VitrinaError(f"{path} changed while vitrina worked; choose another -o")
        shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)
    mark(path, kind)
    return path


# ---- files ---------------------------------------------------------------------------------------------

def _is_vitrina_file(path: Path) -> bool:
    """Whether the file at ``path`` is one vitrina wrote, by its format's signature."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
            f.seek(max(0, os.fstat(f.fileno()).st_size - 65536))
            tail = f.read()
    except OSError:
        return False
    suffix = path.suffix.lower()
    if suffix == ".vitrina":
        return head[:4] == b"VTRN"
    if suffix == ".glb":
        return head[:4] == b"glTF" and b'"generator":"vitrina' in head.replace(b" ", b"")
    if suffix == ".ply":
        return head.startswith(b"ply") and b"comment vitrina" in head.split(b"end_header")[0]
    if suffix == ".spz":  # gzip with vitrina's signature as the header's comment (FLG.FCOMMENT)
        return head[:4] == b"\x1f\x8b\x08\x10" and head[10:10 + len(SIGNATURE)] == SIGNATURE.encode()
    if suffix == ".mp4":
        return SIGNATURE.encode() in head or SIGNATURE.encode() in tail
    return False


SIGNATURE = "written by vitrina"  # in the metadata of an MP4, whose format has no magic of vitrina's


def check_file(path: Path, suffixes: tuple[str, ...], overwrite: bool = False, inputs=()) -> Path:
    """Check the output file ``path`` before any work and return it: the right suffix, a writable folder,
    no existing file unless ``overwrite`` (and then only one vitrina wrote), never an input."""
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise VitrinaError(f"-o {path}: give a file name ending in {' or '.join(suffixes)}")
    if path.is_dir():
        raise VitrinaError(f"-o {path} is a folder; give a file name ending in {' or '.join(suffixes)}")
    check_writable(path.parent, "-o")
    for source in inputs:
        if source is not None and path.resolve() == Path(source).resolve():
            raise VitrinaError(f"-o {path} is the input itself; choose another name")
    if path.exists():
        if not overwrite:
            raise VitrinaError(f"{path} exists; choose another name or pass --overwrite")
        if not _is_vitrina_file(path):
            raise VitrinaError(f"{path} is not a file vitrina wrote; --overwrite replaces only vitrina's own "
                               "output: choose another name")
    return path


@contextlib.contextmanager
def atomic_file(path: Path):
    """Yield a temporary path beside ``path`` (same folder, same suffix: writers that go by the name
    still work); on success it is renamed onto ``path``, on any failure or interrupt removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_text(path: Path, text: str) -> None:
    with atomic_file(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
