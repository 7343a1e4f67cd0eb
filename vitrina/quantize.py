"""Color and density quantization (paper eqs. 13-16) and its inverse.

Color: each channel is mapped linearly from its [min, max] over the stored voxels onto
``2^bits - 1`` levels (5-6-5 by default, 4-5-4 for the quest2 preset) and packed into one uint16
as ``R << (g + b) | G << b | B``. Density: ``q = round((s^g - min^g) / (max^g - min^g) * 255)``
with gamma ``g = 0.8``, so that low densities (the semi-transparent edges that decide silhouettes)
get finer steps than the interior of opaque parts. View-dependent color (optional): nine
coefficients per voxel, each linear over its own range in 8 bits.
"""
from __future__ import annotations

import numpy as np


def quantize_rgb(rgb: np.ndarray, bits=(5, 6, 5), lo=None, hi=None):
    """``rgb: (..., 3)`` float -> packed ``uint16 (...)``, and the ``(min, max)`` per channel used.

    ``lo``/``hi`` default to the data's own per-channel range (eqs. 13-15).
    """
    rgb = np.asarray(rgb, dtype=np.float64)
    flat = rgb.reshape(-1, 3)
    if lo is None:
        lo = flat.min(0) if len(flat) else np.zeros(3)
    if hi is None:
        hi = flat.max(0) if len(flat) else np.ones(3)
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    levels = (1 << np.asarray(bits)) - 1
    span = np.where(hi > lo, hi - lo, 1.0)
    q = np.clip(np.rint((rgb - lo) / span * levels), 0, levels).astype(np.uint16)
    packed = (q[..., 0] << (bits[1] + bits[2])) | (q[..., 1] << bits[2]) | q[..., 2]
    return packed.astype(np.uint16), (tuple(lo.tolist()), tuple(hi.tolist()))


def dequantize_rgb(packed: np.ndarray, bits, lo, hi) -> np.ndarray:
    """Packed ``uint16 (...)`` -> ``float32 (..., 3)``."""
    p = np.asarray(packed, dtype=np.uint32)
    q = np.stack([(p >> (bits[1] + bits[2])) & ((1 << bits[0]) - 1), (p >> bits[2]) & ((1 << bits[1]) - 1),
                  p & ((1 << bits[2]) - 1)], -1).astype(np.float64)
    levels = (1 << np.asarray(bits)) - 1
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return (lo + q / levels * (hi - lo)).astype(np.float32)


def quantize_density(sigma: np.ndarray, gamma: float = 0.8, lo=None, hi=None):
    """Density ``(...)`` per scene unit, >= 0 -> ``uint8 (...)`` (eq. 16), and the ``(min, max)`` used."""
    s = np.asarray(sigma, dtype=np.float64)
    if lo is None:
        lo = float(s.min()) if s.size else 0.0
    if hi is None:
        hi = float(s.max()) if s.size else 1.0
    glo, ghi = lo ** gamma, hi ** gamma
    span = ghi - glo if ghi > glo else 1.0
    q = np.clip(np.rint((np.clip(s, lo, hi) ** gamma - glo) / span * 255.0), 0, 255).astype(np.uint8)
    return q, (lo, hi)


def dequantize_density(q: np.ndarray, gamma: float, lo: float, hi: float) -> np.ndarray:
    """``uint8 (...)`` -> density ``float32 (...)`` per scene unit. Code 0 decodes to ``lo`` exactly."""
    glo, ghi = lo ** gamma, hi ** gamma
    g = glo + np.asarray(q, dtype=np.float64) / 255.0 * (ghi - glo)
    return (np.maximum(g, 0.0) ** (1.0 / gamma)).astype(np.float32)


VIEW_COEFFICIENTS = 9  # per voxel: a 3-vector per color channel (see docs/asset-format.md, "View-dependent color")
VIEW_CLIP_PERCENT = 0.1  # the range ignores this share of outliers at each end (clipped to it)


def quantize_view(view: np.ndarray, lo=None, hi=None):
    """View-dependence coefficients ``(..., 9)`` float -> ``uint8 (..., 9)``, and the ``(min, max)`` per
    coefficient: linear over the range of the data without the 0.1 % tails at each end (a few barely
    seen voxels with extreme coefficients would otherwise take the 256 codes from everyone else)."""
    v = np.asarray(view, dtype=np.float64)
    flat = v.reshape(-1, VIEW_COEFFICIENTS)
    if lo is None:
        lo = np.percentile(flat, VIEW_CLIP_PERCENT, axis=0) if len(flat) else np.zeros(VIEW_COEFFICIENTS)
    if hi is None:
        hi = np.percentile(flat, 100 - VIEW_CLIP_PERCENT, axis=0) if len(flat) else np.zeros(VIEW_COEFFICIENTS)
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    span = np.where(hi > lo, hi - lo, 1.0)
    q = np.clip(np.rint((v - lo) / span * 255.0), 0, 255).astype(np.uint8)
    return q, (tuple(lo.tolist()), tuple(hi.tolist()))


def dequantize_view(q: np.ndarray, lo, hi) -> np.ndarray:
    """``uint8 (..., 9)`` -> ``float32 (..., 9)``: ``min + q / 255 * (max - min)`` per coefficient."""
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    return (lo + np.asarray(q, dtype=np.float64) / 255.0 * (hi - lo)).astype(np.float32)
