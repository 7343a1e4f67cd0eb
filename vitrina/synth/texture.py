"""Procedural, band-limited surface textures of the synthetic scenes.

Every material maps surface points in its primitive's local frame (so textures turn with a rotating
product) to a linear-RGB albedo. Textures are built from multi-octave 3-D value noise and analytic
patterns (dial ticks, print, stitching) so that SIFT finds features at every scale. To keep
renders free of aliasing without supersampling every pixel, each octave and pattern is faded to its
mean where its feature size falls below about two pixel footprints (the world size of one pixel at
the hit point, ``fp``), as a mip-map would.

Shapes: ``p: (M, 3)`` float32 local coordinates (scene units), ``part: (M,)`` the face hit (see
:mod:`vitrina.synth.geometry`), ``fp: (M,)`` float32 footprint (scene units); albedo ``(M, 3)`` float32.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import numpy as np

from vitrina.synth.geometry import mul3

_BITS = 6
_N = 1 << _BITS  # the noise lattice table is periodic every 64 cells along each axis
_MASK = _N - 1
_FIELDS = 16  # independent noise fields (rotation + offset per octave index)


class Noise:
    """Seeded value noise on a 64^3 lattice table; octave ``k`` uses its own rotation and offset so
    that the table's period and the lattice axes never show."""

    def __init__(self, seed: int):
        rng = np.random.default_rng([seed, 0x5EED])
        self.table = rng.random(_N**3, dtype=np.float32)
        q, _ = np.linalg.qr(rng.normal(size=(_FIELDS, 3, 3)))
        self.rotations = q.astype(np.float32)
        self.offsets = rng.uniform(0, _N, (_FIELDS, 3)).astype(np.float32)
        self.hash_seed = int(rng.integers(1, 2**31))

    def value(self, q: np.ndarray) -> np.ndarray:
        """Smoothly interpolated lattice noise at lattice coordinates ``q: (M, 3)`` -> ``(M,)`` in [0, 1]."""
        cell = np.floor(q)
        f = q - cell
        s = f * f * (3.0 - 2.0 * f)  # C1 smoothstep: no lattice creases
        i = cell.astype(np.int32)
        x = ((i[:, 0] & _MASK) << 2 * _BITS, ((i[:, 0] + 1) & _MASK) << 2 * _BITS)
        y = ((i[:, 1] & _MASK) << _BITS, ((i[:, 1] + 1) & _MASK) << _BITS)
        z = (i[:, 2] & _MASK, (i[:, 2] + 1) & _MASK)
        t = self.table
        corner = lambda a, b, c: t[x[a] | y[b] | z[c]]  # noqa: E731
        lerp = lambda a, b, w: a + (b - a) * w  # noqa: E731
        sx, sy, sz = s[:, 0], s[:, 1], s[:, 2]
        x00 = lerp(corner(0, 0, 0), corner(1, 0, 0), sx)
        x10 = lerp(corner(0, 1, 0), corner(1, 1, 0), sx)
        x01 = lerp(corner(0, 0, 1), corner(1, 0, 1), sx)
        x11 = lerp(corner(0, 1, 1), corner(1, 1, 1), sx)
        return lerp(lerp(x00, x10, sy), lerp(x01, x11, sy), sz)

    def fbm(self, p: np.ndarray, freq: float, octaves: int, fp: np.ndarray, field: int = 0,
            gain: float = 0.55) -> np.ndarray:
        """Fractal sum of ``octaves`` noise octaves starting at ``freq`` cycles per unit, doubling each;
        octaves finer than two pixel footprints fade to their mean. ``(M,)``, mean 0.5."""
        total = np.zeros(len(p), dtype=np.float32)
        amp, norm = 1.0, 0.0
        for k in range(octaves):
            f = freq * 2.0**k
            weight = np.clip(1.0 / (f * fp) - 1.0, 0.0, 1.0)  # cell size in footprints, 1 -> 0, 2 -> 1
            norm += amp
            if weight.max() > 0.0:
                j = (field + k) % _FIELDS
                n = self.value(mul3(p, self.rotations[j] * np.float32(f)) + self.offsets[j])
                total += amp * (0.5 + weight * (n - 0.5))
            else:
                total += amp * 0.5
            amp *= gain
        return total / np.float32(norm)

    def hash2(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """A non-periodic integer hash of cell indices ``a, b: (M,)`` -> uniform ``(M,)`` in [0, 1)."""
        h = (a.astype(np.int64) * 0x27D4EB2F + b.astype(np.int64) * 0x165667B1 + self.hash_seed) & 0xFFFFFFFF
        h ^= h >> 15
        h = (h * 0x2C1B3C6D) & 0xFFFFFFFF
        h ^= h >> 12
        h = (h * 0x297A2D39) & 0xFFFFFFFF
        h ^= h >> 15
        return (h.astype(np.float32) / np.float32(2**32)).astype(np.float32)


@lru_cache(maxsize=4)
def noise_for_seed(seed: int) -> Noise:
    return Noise(seed)


# ---- helpers -----------------------------------------------------------------------------------
def _rgb(*hex_colors: str) -> np.ndarray:
    """sRGB hex colors -> linear RGB ``(K, 3)`` float32."""
    srgb = np.array([[int(h[i:i + 2], 16) / 255.0 for i in (1, 3, 5)] for h in hex_colors])
    return (srgb**2.2).astype(np.float32)


def _mix(a, b, w) -> np.ndarray:
    """Per-point blend of colors ``a, b: (3,) or (M, 3)`` by ``w: (M,)`` in [0, 1]."""
    return a + (b - a) * w[:, None]


def _contrast(x, k: float) -> np.ndarray:
    return np.clip(0.5 + (x - 0.5) * k, 0.0, 1.0)


def _cover(signed_distance, fp) -> np.ndarray:
    """Anti-aliased coverage of a shape from its signed distance (negative inside), scene units."""
    return np.clip(0.5 - signed_distance / fp, 0.0, 1.0)


def _fade(size, fp) -> np.ndarray:
    """1 where a feature of ``size`` spans >= 2 footprints, fading to 0 at 1 footprint."""
    return np.clip(size / fp - 1.0, 0.0, 1.0)


def _glyphs(tx: Noise, u, v, cell: float, fp) -> np.ndarray:
    """Text-like ink coverage (M,) on surface coordinates ``u, v``: lines of random 'glyph' bits
    ``cell`` wide, one blank line between text lines; fades to its mean below two footprints."""
    iu, iv = np.floor(u / cell), np.floor(v / cell)
    text_line = (iv % 3) != 2  # two rows of bits per text line, then a gap
    bits = (tx.hash2(iu, iv) > 0.55) & text_line
    mean = 0.3
    return mean + _fade(cell, fp) * (bits - mean)


def _polar(p):
    return np.hypot(p[:, 0], p[:, 1]), np.arctan2(p[:, 1], p[:, 0])


def _ticks(rho, phi, count: int, r0: float, r1: float, half_width: float, fp) -> np.ndarray:
    """Coverage of ``count`` radial ticks between radii r0 and r1 (scene units)."""
    step = 2 * np.pi / count
    arc = rho * np.abs(phi - np.round(phi / step) * step)
    sd = np.maximum(arc - half_width, np.abs(rho - 0.5 * (r0 + r1)) - 0.5 * (r1 - r0))
    return _cover(sd, fp)


def _hand(x, y, angle: float, length: float, half_width: float, fp) -> np.ndarray:
    """Coverage of a watch hand from the dial centre at ``angle`` (radians clockwise from 12 o'clock)."""
    dx, dy = np.sin(angle), np.cos(angle)
    along = np.clip(x * dx + y * dy, 0.0, length)
    dist = np.hypot(x - along * dx, y - along * dy)
    return _cover(dist - half_width, fp)


# ---- materials ---------------------------------------------------------------------------------
_WALLS = _rgb("#c9b8a0", "#8f7a62", "#5a4a3c",  # +x: warm plaster
              "#a9b9c4", "#62788a", "#2e3c48",  # -x: blue-grey plaster
              "#c8c09a", "#7d8a56", "#3f4a2a",  # +y: olive
              "#d2a89a", "#9a5a4c", "#4a2a24",  # -y: terracotta
              "#e6e2da", "#b8b2a6", "#8a8478",  # ceiling
              "#9a7a5a", "#5e4430", "#2c1e14").reshape(6, 3, 3)  # floor: wood-brown tiles


def _room(tx: Noise, p, part, fp):
    pal = _WALLS[part]
    base = _contrast(tx.fbm(p, 0.8, 9, fp), 2.8)
    col = _mix(pal[:, 0], pal[:, 1], base)
    speck = np.clip((tx.fbm(p, 6.0, 4, fp, field=9) - 0.58) * 12.0, 0.0, 1.0)
    col = _mix(col, pal[:, 2], speck)
    floor = part == 5
    if floor.any():  # 0.5-unit tiles with grout and a tone per tile
        q, f = p[floor, :2], fp[floor]
        tone = 0.75 + 0.5 * tx.hash2(np.floor(q[:, 0] / 0.5), np.floor(q[:, 1] / 0.5))
        grout = np.abs(q - 0.5 * np.round(q / 0.5))
        grout = np.minimum(grout[:, 0], grout[:, 1])
        col[floor] = _mix(col[floor] * tone[:, None], _rgb("#1c1812")[0], _cover(grout - 0.008, f))
    return col


# the paper sweep; the floor mat's two tones and its dark and light chips
_STUDIO = _rgb("#e2dfda", "#c8c0b2", "#6e6558", "#2e2a26", "#f4efe6")
# the floor's texture is full within this radius of the stand's axis, plain beyond: small, since a
# field box around the SfM points must hold the whole mat (a larger box has coarser voxels)
STUDIO_MAT = (0.8, 1.25)


def _studio(tx: Noise, p, part, fp):
    col = np.broadcast_to(_STUDIO[0], (len(p), 3)).copy()
    floor = part == 5
    if floor.any():  # a mottled mat around the stand for SfM, faded to the plain paper inside the field's box
        q, f = p[floor], fp[floor]
        inner, outer = STUDIO_MAT
        t = np.clip((outer - np.hypot(q[:, 0], q[:, 1])) / (outer - inner), 0.0, 1.0)
        # no detail finer than about 0.05 units: SIFT finds it at photo scale and the field can hold it
        mat = _mix(_STUDIO[1], _STUDIO[2], _contrast(tx.fbm(q, 3.0, 3, f, field=13), 2.0))
        for k, freq in enumerate((7.0, 12.0)):  # terrazzo chips, dark and light, at two sizes
            chips = np.clip((tx.fbm(q, freq, 2, f, field=14 + k) - 0.6) * 8.0, 0.0, 1.0)
            mat = _mix(mat, _STUDIO[3 + k], chips)
        col[floor] = _mix(col[floor], mat, t * t * (3.0 - 2.0 * t))
    return col


def _stone(tx: Noise, p, part, fp):
    pal = _rgb("#3b3f46", "#7c838c", "#d8d4c8")
    col = _mix(pal[0], pal[1], _contrast(tx.fbm(p, 3.0, 7, fp, field=3), 2.5))
    # Light veins where a coarse (never faded) noise crosses its mean.
    veins = np.clip(1.0 - np.abs(tx.fbm(p, 1.5, 3, fp, field=5) - 0.5) / 0.015, 0.0, 1.0)
    return _mix(col, pal[2], 0.8 * veins)


def _watch_case(tx: Noise, p, part, fp):
    gold = _rgb("#c9a24a", "#8a6a22")
    # Brushed metal: noise stretched around the case (fast along the axis).
    col = _mix(gold[0], gold[1], _contrast(tx.fbm(p * np.float32([1, 1, 12]), 6.0, 5, fp), 2.0))
    front, back = part == 1, part == 2
    if front.any():
        col[front] = _dial(tx, p[front], fp[front])
    if back.any():  # engraved concentric rings on the case back
        rho, _ = _polar(p[back])
        rings = 0.5 + 0.5 * np.cos(2 * np.pi * rho / 0.02) * _fade(0.01, fp[back])
        col[back] = _mix(_rgb("#b8bcc0")[0], _rgb("#585c60")[0], rings)
    return col


def _dial(tx: Noise, p, fp):
    x, y = p[:, 0], p[:, 1]
    rho, phi = _polar(p)
    pal = _rgb("#efe6d2", "#b9a985", "#1b2a4a", "#a8202a")
    col = _mix(pal[0], pal[1], _contrast(tx.fbm(p, 14.0, 5, fp, field=2), 1.8))
    guilloche = 0.5 + 0.5 * np.cos(2 * np.pi * rho / 0.012 + 6 * phi)  # machine-turned rings
    col = _mix(col, pal[1], 0.35 * guilloche * _fade(0.006, fp))
    hours = _ticks(rho, phi, 12, 0.17, 0.235, 0.012, fp)
    ink = np.maximum(hours, _ticks(rho, phi, 60, 0.215, 0.235, 0.003, fp))
    ink = np.maximum(ink, _hand(x, y, np.radians(-60.0), 0.13, 0.011, fp))  # hour hand at 10
    ink = np.maximum(ink, _hand(x, y, np.radians(60.0), 0.2, 0.007, fp))  # minute hand at 2
    logo = (np.abs(x) < 0.07) & (np.abs(y - 0.09) < 0.018)
    ink = np.maximum(ink, logo * _glyphs(tx, x, y, 0.006, fp))
    col = _mix(col, pal[2], ink)
    return _mix(col, pal[3], _hand(x, y, np.radians(150.0), 0.21, 0.003, fp))  # red seconds hand


def _bezel(tx: Noise, p, part, fp):
    rho, phi = _polar(p)
    steel = _rgb("#d0d4d8", "#30343a")
    knurl = 0.5 + 0.5 * np.cos(phi * 120) * _fade(2 * np.pi * 0.29 / 240, fp)
    col = _mix(steel[0], steel[1], 0.6 * knurl * (part == 0) + 0.4 * tx.fbm(p, 20.0, 4, fp))
    return _mix(col, steel[1], _ticks(rho, phi, 60, 0.265, 0.29, 0.004, fp) * (part == 1))


def _crown(tx: Noise, p, part, fp):
    _, phi = _polar(p)
    steel = _rgb("#c8ccd0", "#40444a")
    return _mix(steel[0], steel[1], 0.5 + 0.5 * np.cos(phi * 24) * _fade(0.004, fp))


def _strap(tx: Noise, p, part, fp):
    pal = _rgb("#6b3e22", "#2e170a", "#e8d6b0")
    col = _mix(pal[0], pal[1], _contrast(tx.fbm(p, 25.0, 5, fp, field=7), 2.2))
    # Stitching: dashes along both long edges of the front and back faces.
    dash = np.abs(p[:, 2] - 0.03 * np.round(p[:, 2] / 0.03))
    sd = np.maximum(np.abs(np.abs(p[:, 0]) - 0.1) - 0.004, dash - 0.009)
    return _mix(col, pal[2], _cover(sd, fp) * (part // 2 == 1))


def _glass(tx: Noise, p, part, fp):
    pal = _rgb("#3f7a52", "#173a24", "#f2ead8", "#c8bc9e", "#b0302a", "#1d2a44")
    col = _mix(pal[0], pal[1], _contrast(tx.fbm(p, 9.0, 6, fp, field=4), 2.0))
    rho, phi = _polar(p)
    u, z = 0.2 * phi, p[:, 2]  # arc length around the body, height
    band = (part == 0) & (np.abs(rho - 0.2) < 1e-3) & (z > -0.2) & (z < 0.1)
    if band.any():  # the paper label of the body
        f, ub, zb = fp[band], u[band], z[band]
        lab = _mix(pal[2], pal[3], tx.fbm(p[band], 20.0, 4, f, field=11))
        stripe = _cover(np.abs(zb - 0.055) - 0.012, f) + _cover(np.abs(zb + 0.16) - 0.006, f)
        lab = _mix(lab, pal[4], np.clip(stripe, 0, 1))
        text = (np.abs(zb + 0.06) < 0.07) * _glyphs(tx, ub, zb, 0.008, f)
        col[band] = _mix(lab, pal[5], text)
    return col


def _cap(tx: Noise, p, part, fp):
    rho, phi = _polar(p)
    red = _rgb("#b5232a", "#4a0a0e", "#f0d8a0")
    ridges = (0.5 + 0.5 * np.cos(phi * 48)) * _fade(2 * np.pi * 0.085 / 96, fp) * (part == 0)
    col = _mix(red[0], red[1], 0.5 * ridges + 0.5 * tx.fbm(p, 30.0, 4, fp, field=6))
    top = (part == 1) & (rho < 0.07)
    return _mix(col, red[2], top * _glyphs(tx, rho, phi * 0.05, 0.006, fp))


_PRINT = _rgb("#1f4e8c", "#e8e2d0", "#d99a1e", "#1f4e8c", "#c23a2c", "#2a2a2a")  # per box face
# Per-face layout (logo centre u, v and radius): faces that looked alike would give SfM false matches.
_LOGO = np.array([[0.0, 0.15, 0.08], [0.08, 0.22, 0.05], [-0.1, 0.12, 0.06], [0.05, -0.25, 0.09],
                  [0.1, 0.06, 0.05], [-0.1, -0.05, 0.07]], dtype=np.float32)


def _print(tx: Noise, p, part, fp):
    axis = part // 2
    # The two in-face coordinates of each face.
    u = np.where(axis == 0, p[:, 1], p[:, 0])
    v = np.where(axis == 2, p[:, 1], p[:, 2])
    light, dark = _rgb("#f4efe2", "#141414")
    col = _PRINT[part] * (0.8 + 0.4 * tx.fbm(p, 8.0, 5, fp, field=12))[:, None]
    slope = np.where(part % 2 == 0, 1.0, -1.0)  # stripes lean one way on + faces, the other on - faces
    stripes = _cover(np.abs(((u + slope * v) / 0.05) % 2 - 1) * 0.025 - 0.008, fp)
    col = _mix(col, light, 0.5 * stripes * (v < -0.2))
    logo = _LOGO[part]
    col = _mix(col, light, _cover(np.abs(np.hypot(u - logo[:, 0], v - logo[:, 1]) - logo[:, 2]) - 0.012, fp))
    text = (np.abs(v + 0.05) < 0.1) * _glyphs(tx, u + 10.0 * part, v, 0.012, fp)  # different text per face
    light_face = _PRINT[part].sum(axis=1) > 1.5
    return _mix(col, np.where(light_face[:, None], dark, light), text)


@dataclass(frozen=True)
class Material:
    albedo: Callable  # (Noise, p, part, fp) -> (M, 3) linear RGB
    specular: float = 0.0  # Blinn-Phong weight
    shininess: float = 1.0


MATERIALS = {
    "room": Material(_room),
    "studio": Material(_studio),
    "stone": Material(_stone),
    "watch_case": Material(_watch_case, 0.8, 40.0),
    "bezel": Material(_bezel, 0.7, 50.0),
    "crown": Material(_crown, 0.6, 60.0),
    "strap": Material(_strap, 0.1, 12.0),
    "glass": Material(_glass, 0.8, 40.0),
    "cap": Material(_cap, 0.35, 40.0),
    "print": Material(_print, 0.25, 30.0),
}
