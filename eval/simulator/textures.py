"""Procedural textures (log intensity) with sharp edges, and their mipmap packing for the renderer.

Textures hold natural-log intensity on a texel grid (intensity in (0, 1], so values <= 0). They are
drawn from a ``numpy.random.Generator`` only, so a seed fixes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "LOG_DARK",
    "LOG_BRIGHT",
    "TextureAtlas",
    "pack_textures",
    "random_rect_texture",
    "facade_texture",
    "road_texture",
    "uniform_texture",
]

#: Darkest and brightest log intensities used by the texture generators.
LOG_DARK = float(np.log(0.06))
LOG_BRIGHT = float(np.log(0.92))


def _check_size(h: int, w: int) -> tuple[int, int]:
    h, w = int(h), int(w)
    if h < 1 or w < 1:
        raise ValueError(f"texture size must be positive, got {h} x {w}")
    return h, w


def random_rect_texture(h: int, w: int, rng: np.random.Generator, density: float = 1.0,
                        min_size: float = 4.0, max_size: float = 60.0, contrast: float = 1.0,
                        base: float | None = None) -> np.ndarray:
    """(h, w) float32 log intensity: overlapping axis-aligned rectangles of random grey levels.

    ``density`` is the expected number of rectangles per ``max_size**2`` texels (times ~3);
    sizes are log-uniform in [min_size, max_size] texels. ``contrast`` scales the spread of the
    levels around their mid value. Edges are one texel sharp.
    """
    h, w = _check_size(h, w)
    if density < 0 or contrast < 0 or not (0 < min_size <= max_size):
        raise ValueError("density, contrast must be >= 0 and 0 < min_size <= max_size")
    mid = 0.5 * (LOG_DARK + LOG_BRIGHT)
    half = 0.5 * (LOG_BRIGHT - LOG_DARK) * contrast
    level0 = mid + half * (rng.uniform(-1, 1) if base is None else base)
    tex = np.full((h, w), level0, dtype=np.float32)
    n = int(rng.poisson(3.0 * density * h * w / max_size**2 + 1.0))
    lo, hi = np.log(min_size), np.log(max_size)
    sw = np.exp(rng.uniform(lo, hi, n))
    sh = np.exp(rng.uniform(lo, hi, n)) * np.exp(rng.uniform(-0.5, 0.5, n))
    x0 = rng.uniform(-max_size / 2, w, n)
    y0 = rng.uniform(-max_size / 2, h, n)
    lv = mid + half * rng.uniform(-1.0, 1.0, n)
    for i in range(n):
        xa, ya = max(0, int(x0[i])), max(0, int(y0[i]))
        xb, yb = min(w, int(x0[i] + sw[i]) + 1), min(h, int(y0[i] + sh[i]) + 1)
        if xb > xa and yb > ya:
            tex[ya:yb, xa:xb] = lv[i]
    return tex


def uniform_texture(h: int, w: int, level: float) -> np.ndarray:
    """(h, w) float32 constant log intensity."""
    h, w = _check_size(h, w)
    return np.full((h, w), level, dtype=np.float32)


def facade_texture(h: int, w: int, rng: np.random.Generator, texel_m: float) -> np.ndarray:
    """A building facade: a wall tone, random rectangles, and a grid of dark/bright windows."""
    tex = random_rect_texture(h, w, rng, density=0.6, min_size=0.2 / texel_m, max_size=2.0 / texel_m,
                              contrast=0.5)
    pitch_x = rng.uniform(2.0, 4.0) / texel_m
    pitch_y = rng.uniform(2.5, 3.5) / texel_m
    ww = pitch_x * rng.uniform(0.35, 0.6)
    wh = pitch_y * rng.uniform(0.35, 0.55)
    ox, oy = rng.uniform(0, pitch_x), rng.uniform(0.8 / texel_m, pitch_y)
    nx, ny = int(w / pitch_x) + 1, int(h / pitch_y) + 1
    lv = rng.uniform(LOG_DARK, 0.5 * (LOG_DARK + LOG_BRIGHT), (ny, nx))
    for j in range(ny):
        for i in range(nx):
            xa, ya = int(ox + i * pitch_x), int(oy + j * pitch_y)
            xb, yb = min(w, int(xa + ww)), min(h, int(ya + wh))
            if xb > xa and yb > ya:
                tex[ya:yb, xa:xb] = lv[j, i]
    return tex


def road_texture(h: int, w: int, rng: np.random.Generator, texel_m: float, road_half_width_m: float,
                 lateral_origin_m: float) -> np.ndarray:
    """Ground texture: rows run along the road (u axis = +x world, v axis = lateral).

    Asphalt (low-contrast small patches), dashed centre line and solid edge lines, and textured
    pavements outside ``|lateral| > road_half_width_m``. ``lateral_origin_m`` is the lateral
    coordinate of texel row 0.
    """
    tex = random_rect_texture(h, w, rng, density=2.0, min_size=0.15 / texel_m, max_size=1.2 / texel_m,
                              contrast=0.35, base=-0.3)
    lat = lateral_origin_m + (np.arange(h) + 0.5) * texel_m
    pave = np.abs(lat) > road_half_width_m
    if pave.any():
        side = random_rect_texture(h, w, rng, density=1.5, min_size=0.3 / texel_m,
                                   max_size=1.5 / texel_m, contrast=0.7)
        tex[pave] = side[pave]
    line_w = max(1, int(round(0.15 / texel_m)))
    bright = np.float32(np.log(0.85))
    for edge in (-road_half_width_m + 0.3, road_half_width_m - 0.3):
        r = int((edge - lateral_origin_m) / texel_m)
        if 0 <= r < h:
            tex[r:r + line_w, :] = bright
    r = int((0.0 - lateral_origin_m) / texel_m)
    dash, gap = int(3.0 / texel_m), int(6.0 / texel_m)
    if 0 <= r < h:
        for c in range(int(rng.uniform(0, dash + gap)) - (dash + gap), w, dash + gap):
            tex[r:r + line_w, max(0, c):max(0, c + dash)] = bright
    return tex


@dataclass(frozen=True)
class TextureAtlas:
    """Mipmap pyramids of several textures packed in one flat buffer (for the numba renderer).

    Attributes:
        data: flat float32 buffer of every level of every texture (row-major).
        offset, height, width: (T, L) int64 per texture and level (unused levels repeat the last).
        num_levels: (T,) int64 levels per texture (level 0 = full resolution; level l averages
            2^l x 2^l texels).
    """

    data: np.ndarray
    offset: np.ndarray
    height: np.ndarray
    width: np.ndarray
    num_levels: np.ndarray


def _downsample(a: np.ndarray) -> np.ndarray:
    h, w = a.shape
    if h % 2:
        a = np.concatenate([a, a[-1:]], axis=0)
    if w % 2:
        a = np.concatenate([a, a[:, -1:]], axis=1)
    return (0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2])).astype(np.float32)


def pack_textures(textures: list[np.ndarray], max_levels: int = 12) -> TextureAtlas:
    """Build mipmaps (2 x 2 box averages of log intensity) and pack them into a :class:`TextureAtlas`."""
    if not textures:
        raise ValueError("need at least one texture")
    pyramids = []
    for i, t in enumerate(textures):
        t = np.asarray(t, dtype=np.float32)
        if t.ndim != 2 or t.size == 0 or not np.all(np.isfinite(t)):
            raise ValueError(f"texture {i} must be a finite, non-empty 2-D array")
        levels = [t]
        while len(levels) < max_levels and min(levels[-1].shape) > 1:
            levels.append(_downsample(levels[-1]))
        pyramids.append(levels)
    L = max(len(p) for p in pyramids)
    T = len(pyramids)
    offset = np.zeros((T, L), np.int64)
    height = np.zeros((T, L), np.int64)
    width = np.zeros((T, L), np.int64)
    chunks, pos = [], 0
    for i, levels in enumerate(pyramids):
        for j in range(L):
            lev = levels[min(j, len(levels) - 1)]
            if j < len(levels):
                offset[i, j] = pos
                chunks.append(lev.ravel())
                pos += lev.size
            else:
                offset[i, j] = offset[i, len(levels) - 1]
            height[i, j], width[i, j] = lev.shape
    return TextureAtlas(np.concatenate(chunks).astype(np.float32), offset, height, width,
                        np.array([len(p) for p in pyramids], np.int64))
