"""Every image file vitrina reads is opened here: its size is checked against a pixel limit from the
header, before any pixel is decoded, and a damaged file becomes one :class:`DatasetError` line.

The limit is ``VITRINA_MAX_PIXELS`` (pixels per image) or :data:`DEFAULT_MAX_PIXELS`.
"""
from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from vitrina.errors import DatasetError

DEFAULT_MAX_PIXELS = 100_000_000
MAX_PIXELS_ENV = "VITRINA_MAX_PIXELS"
# PIL's own bomb check raises before the size can be reported; open_image applies vitrina's limit instead.
Image.MAX_IMAGE_PIXELS = None


def max_pixels() -> int:
    """The pixel limit per image: ``VITRINA_MAX_PIXELS`` when set, else :data:`DEFAULT_MAX_PIXELS`."""
    text = os.environ.get(MAX_PIXELS_ENV)
    if not text:
        return DEFAULT_MAX_PIXELS
    try:
        value = int(float(text))
    except ValueError:
        value = 0
    if value <= 0:
        raise DatasetError(f"{MAX_PIXELS_ENV}={text}: give a positive number of pixels, e.g. 250000000")
    return value


def _megapixels(pixels: float) -> str:
    return f"{pixels / 1e6:.3g} MP"


def _reason(exc: Exception) -> str:
    if isinstance(exc, UnidentifiedImageError):
        return "not an image PIL can decode (a PNG or JPEG), or a damaged one"
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


@contextmanager
def open_image(path: Path, what: str = "image"):
    """The PIL image at ``path``, its header read and its size within :func:`max_pixels`; pixels are
    decoded by the caller inside the ``with``. Any failure is a :class:`DatasetError` naming ``what``."""
    path = Path(path)
    limit = max_pixels()
    try:
        if path.stat().st_size == 0:
            raise DatasetError(f"{what} {path} is an empty file (0 bytes)")
        im = Image.open(path)
    except FileNotFoundError:
        raise DatasetError(f"{what} not found: {path}") from None
    except DatasetError:
        raise
    except Exception as exc:  # PIL raises many types on damaged headers
        raise DatasetError(f"cannot read {what} {path}: {_reason(exc)}") from None
    with im:
        w, h = im.size
        if w <= 0 or h <= 0:
            raise DatasetError(f"{what} {path} declares a size of {w}x{h}")
        if w * h > limit:
            raise DatasetError(f"{what} {path} is {w}x{h} = {_megapixels(w * h)}, above the {_megapixels(limit)} limit "
                               f"(set {MAX_PIXELS_ENV} to raise it)")
        try:
            yield im
        except DatasetError:
            raise
        except Exception as exc:  # decoders raise OSError, ValueError, SyntaxError, ... on damaged data
            raise DatasetError(f"cannot read {what} {path}: {_reason(exc)}") from None


def read_image(path: Path, what: str = "image") -> np.ndarray:
    """An image file as float32 ``(H, W, 3|4)`` in [0, 1]; EXIF orientation applied, 16-bit kept."""
    with open_image(path, what) as im:
        im = ImageOps.exif_transpose(im)
        if im.mode in ("I;16", "I;16B", "I"):
            return (np.asarray(im, dtype=np.float32) / 65535.0)[..., None].repeat(3, -1)
        if im.mode not in ("RGB", "RGBA"):
            im = im.convert("RGBA" if "A" in im.mode or "transparency" in im.info else "RGB")
        return np.asarray(im, dtype=np.float32) / 255.0


def read_raw(path: Path, what: str = "image") -> np.ndarray:
    """An image file's stored values as an array (a label map, a depth map), no conversion."""
    with open_image(path, what) as im:
        return np.asarray(im)


def image_size(path: Path, what: str = "image") -> tuple[int, int]:
    """(width, height) of an image file without decoding its pixels (EXIF rotation applied)."""
    with open_image(path, what) as im:
        w, h = im.size
        # PIL finds a PNG's eXIf chunk only by decoding the pixels; one ahead of them is already in info
        has_exif = im.format != "PNG" or "exif" in im.info
        orientation = im.getexif().get(0x0112, 1) if has_exif else 1
    return (h, w) if orientation in (5, 6, 7, 8) else (w, h)


def to_rgb8(image: np.ndarray) -> np.ndarray:
    """float ``(H, W, 3|4)`` in [0, 1] -> uint8 RGB; transparency becomes white (a studio backdrop)."""
    if image.shape[-1] == 4:
        image = image[..., :3] * image[..., 3:] + (1.0 - image[..., 3:])
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
