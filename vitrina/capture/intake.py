"""Photo and video intake, and the per-image checks (blur, exposure, size) that run before SfM.

Every candidate image becomes a :class:`Shot`: an RGB working copy on disk (EXIF orientation
applied, long side at most ``sfm_max_size``) plus the numbers the checks judge it by. Nothing of the
user's is modified; unreadable or foreign files are skipped with a note.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from vitrina.errors import CaptureError, VitrinaError
from vitrina.images import read_image, to_rgb8

PHOTO_SUFFIXES = {".jpg", ".jpeg", ".png"}
VIDEO_SUFFIXES = {".mp4", ".mov", ".m4v"}
# Pixels this close to black or white (8-bit luminance) carry no texture for SIFT to match.
CLIP_LOW, CLIP_HIGH = 3, 252

Log = Callable[[str], None]


@dataclass
class Shot:
    """One candidate image of a capture.

    ``name`` is the output file stem (the photo's stem, or ``frame_NNNNN`` for a video frame);
    ``size`` the (width, height) as shot, after EXIF orientation; ``path`` the working copy;
    ``sharpness`` the variance of the Laplacian of the grey image at the check size (see
    :func:`measure`); ``clipped`` the fraction of pixels at black or white. ``status`` goes
    "usable" -> "dropped" (with ``reason``) or, after SfM, "registered" / "not registered".
    """

    name: str
    source: str
    size: tuple[int, int]
    path: Path
    sharpness: float
    clipped: float
    status: str = "usable"
    reason: str | None = None
    notes: list[str] = field(default_factory=list)


def resize_long_side(image: np.ndarray, max_size: int) -> np.ndarray:
    """``image (H, W, C)`` shrunk (area filter) so its long side is at most ``max_size`` pixels."""
    h, w = image.shape[:2]
    scale = max_size / max(h, w)
    if scale >= 1.0:
        return image
    return cv2.resize(image, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)


def measure(rgb: np.ndarray, check_size: int) -> tuple[float, float]:
    """``rgb (H, W, 3)`` uint8 -> (sharpness, clipped fraction).

    Sharpness is the variance of the Laplacian of the grey image shrunk to ``check_size`` long side:
    blur that survives at the resolution the scene is used at (``--max-size``) is what matters, and
    a common size makes the numbers of one set comparable.
    """
    grey = cv2.cvtColor(resize_long_side(rgb, check_size), cv2.COLOR_RGB2GRAY)
    sharpness = float(cv2.Laplacian(grey, cv2.CV_64F).var())
    clipped = float(np.mean((grey <= CLIP_LOW) | (grey >= CLIP_HIGH)))
    return sharpness, clipped


def _save_working_copy(rgb: np.ndarray, path: Path, sfm_max_size: int) -> None:
    small = resize_long_side(rgb, sfm_max_size)
    if not cv2.imwrite(str(path), cv2.cvtColor(small, cv2.COLOR_RGB2BGR)):
        raise CaptureError(f"cannot write the working copy {path}: is the temporary folder full?")


def read_photos(folder: Path, work_dir: Path, sfm_max_size: int, check_size: int,
                log: Log) -> tuple[list[Shot], list[dict]]:
    """The JPG/PNG photos of ``folder`` (not recursive, sorted by name) -> shots and skipped files.

    Skipped: other files (noted), unreadable images (warned), a second file with an already used stem.
    """
    files = sorted(p for p in Path(folder).iterdir() if p.is_file() and not p.name.startswith("."))
    photos = [p for p in files if p.suffix.lower() in PHOTO_SUFFIXES]
    skipped = [{"file": p.name, "reason": "not a JPG or PNG photo"} for p in files
               if p.suffix.lower() not in PHOTO_SUFFIXES]
    if skipped:
        log(f"skipping {len(skipped)} file(s) that are not JPG/PNG: {', '.join(s['file'] for s in skipped[:5])}"
            + (" ..." if len(skipped) > 5 else ""))
    shots, used = [], {}
    for k, path in enumerate(photos, 1):
        if path.stem in used:
            skipped.append({"file": path.name, "reason": f"same name as {used[path.stem]}; rename one of them"})
            log(f"warning: {path.name} skipped: same name as {used[path.stem]}")
            continue
        try:
            rgb = to_rgb8(read_image(path, "photo"))
        except VitrinaError as exc:
            skipped.append({"file": path.name, "reason": f"unreadable: {exc}"})
            log(f"warning: {path.name} skipped: {exc}")
            continue
        used[path.stem] = path.name
        work = work_dir / f"{path.stem}.png"
        _save_working_copy(rgb, work, sfm_max_size)
        sharpness, clipped = measure(rgb, check_size)
        shots.append(Shot(path.stem, path.name, (rgb.shape[1], rgb.shape[0]), work, sharpness, clipped))
        log(f"read {k}/{len(photos)}: {path.name} ({rgb.shape[1]}x{rgb.shape[0]})")
    return shots, skipped


def read_video(path: Path, work_dir: Path, n_frames: int, sfm_max_size: int, check_size: int,
               log: Log) -> list[Shot]:
    """``n_frames`` frames spread over the clip: the clip is cut into ``n_frames`` equal stretches
    and the sharpest frame of each (highest Laplacian variance) is kept, so motion blur is avoided.

    OpenCV (FFmpeg) decodes the clip and applies its rotation metadata.
    """
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise CaptureError(f"cannot open the video {path}: is it an mp4/mov that FFmpeg can decode?")
    try:
        total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        if total <= 0:  # some containers do not store a frame count: count by decoding headers
            while cap.grab():
                total += 1
            cap.release()
            cap = cv2.VideoCapture(str(path))
        if total <= 0:
            raise CaptureError(f"{path} has no frames that can be decoded")
        best: dict[int, tuple[float, int, np.ndarray]] = {}  # stretch -> (sharpness, frame index, rgb)
        for index in range(total):
            if not cap.grab():
                break
            ok, bgr = cap.retrieve()
            if not ok:
                continue
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            stretch = index * min(n_frames, total) // total
            sharpness, _ = measure(rgb, check_size)
            if stretch not in best or sharpness > best[stretch][0]:
                best[stretch] = (sharpness, index, rgb)
            if index % 50 == 0:
                log(f"scanning video: frame {index + 1}/{total}")
    finally:
        cap.release()
    if not best:
        raise CaptureError(f"{path}: no frame could be decoded; re-encode it as H.264 mp4")
    shots = []
    for _, index, rgb in (best[s] for s in sorted(best)):
        name = f"frame_{index:05d}"  # zero-padded: name order is time order (sequential matching)
        work = work_dir / f"{name}.png"
        _save_working_copy(rgb, work, sfm_max_size)
        sharpness, clipped = measure(rgb, check_size)
        shots.append(Shot(name, f"{path.name} frame {index}", (rgb.shape[1], rgb.shape[0]), work, sharpness, clipped))
    log(f"took {len(shots)} of {total} frames (the sharpest of each stretch)")
    return shots


def check_shots(shots: list[Shot], blur_threshold: float, clipped_threshold: float, drop_blurry: bool) -> None:
    """Judge every shot against the set and mark the ones to drop (``status``, ``reason``) in place.

    - size: a shot whose (width, height) differs from the most common one cannot share the camera.
    - exposure: a clipped fraction above ``clipped_threshold`` and well above the set's median (a
      product on a white sweep clips much of every photo; that is the set, not one bad exposure).
      Judged before blur, because a blown-out photo also has little Laplacian variance.
    - blur: sharpness below ``blur_threshold`` x the median sharpness of the set (relative, because
      absolute Laplacian variance depends on the subject). Dropped when ``drop_blurry``, else noted.
    """
    if not shots:
        return
    common_size, _ = Counter(s.size for s in shots).most_common(1)[0]
    sharp_median = float(np.median([s.sharpness for s in shots])) or 1.0
    clipped_median = float(np.median([s.clipped for s in shots]))
    for shot in shots:
        relative = shot.sharpness / sharp_median
        if shot.size != common_size:
            shot.status, shot.reason = "dropped", (
                f"size {shot.size[0]}x{shot.size[1]} differs from the set's {common_size[0]}x{common_size[1]}: "
                "rotated, cropped or another camera")
        elif shot.clipped > max(clipped_threshold, clipped_median + 0.25):
            shot.status, shot.reason = "dropped", (
                f"badly exposed: {shot.clipped:.0%} of pixels clipped to black or white")
        elif relative < blur_threshold:
            text = f"blurred or featureless: sharpness {relative:.2f} of the set's median"
            if drop_blurry:
                shot.status, shot.reason = "dropped", text
            else:
                shot.notes.append(text)
