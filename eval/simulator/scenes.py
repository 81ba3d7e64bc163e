"""Scenes of textured planar rectangles (world frame: Z up, metres).

A rectangle is ``{p0 + a eu + b ev : 0 <= a <= su, 0 <= b <= sv}`` with orthonormal axes ``eu``,
``ev``; its texture's texel (i, j) covers ``a in [j, j+1) texel``, ``b in [i, i+1) texel``.
Rectangles are two-sided. A rectangle can carry a flashing amplitude: its log intensity gets
``flash_amp * sin(2 pi flash_hz t)`` added (a light flickering on mains power: 120 Hz).

Builders (deterministic per ``numpy.random.Generator``):

* :func:`indoor_room` - a textured box room with boxes and panels (indoor_flying-like);
* :func:`driving_street` - a road with pavements, building facades, parked boxes and poles at many
  depths (outdoor_day-like); its length follows the drive;
* :func:`rotation_room` - walls 3.5-5 m and boxes 2-3 m around the origin (for pure rotation);
* :func:`add_flashing_lights` - adds lamp panels flashing at 120 Hz to a scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .textures import (
    LOG_BRIGHT,
    TextureAtlas,
    facade_texture,
    pack_textures,
    random_rect_texture,
    road_texture,
    uniform_texture,
)

__all__ = [
    "Rect",
    "Scene",
    "SceneBuilder",
    "add_flashing_lights",
    "driving_street",
    "indoor_room",
    "rotation_room",
]

_MAX_TEXELS = 40_000_000


@dataclass(frozen=True)
class Rect:
    """One textured rectangle (see module doc). ``texture`` is a (h, w) float32 log-intensity array."""

    p0: np.ndarray
    eu: np.ndarray
    ev: np.ndarray
    su: float
    sv: float
    texel_m: float
    texture: np.ndarray
    flash_amp: float = 0.0


@dataclass
class Scene:
    """Packed scene for the renderer.

    Attributes:
        planes: (P, 12) float64 rows ``p0(3), eu(3), ev(3), su, sv, texel_m``.
        tex_id: (P,) int64 texture index per plane. flash_amp: (P,) float64 log amplitude.
        atlas: the mipmapped textures. background_log: log intensity where no surface is hit.
        flash_hz: flicker frequency. global_flash_amp: log amplitude added to every pixel.
        hood_from_row: fraction of the image height from which a car hood (fixed to the camera,
            constant ``hood_log``, no depth) covers the image, or None.
    """

    planes: np.ndarray
    tex_id: np.ndarray
    flash_amp: np.ndarray
    atlas: TextureAtlas
    background_log: float = float(np.log(0.8))
    flash_hz: float = 120.0
    global_flash_amp: float = 0.0
    hood_from_row: float | None = None
    hood_log: float = float(np.log(0.1))
    _geometry: dict | None = field(default=None, repr=False, compare=False)

    def geometry(self) -> dict:
        """Cached per-plane geometry: unit normals ``n``, axes ``eu``, ``ev``, origins ``p0`` (P, 3),
        ``n_p0``, ``eu_p0``, ``ev_p0`` (P,) dot products and ``corners`` (P, 4, 3) in polygon order."""
        if self._geometry is None:
            pl = self.planes
            p0, eu, ev = pl[:, 0:3].copy(), pl[:, 3:6].copy(), pl[:, 6:9].copy()
            n = np.cross(eu, ev)
            su, sv = pl[:, 9:10], pl[:, 10:11]
            corners = np.stack([p0, p0 + su * eu, p0 + su * eu + sv * ev, p0 + sv * ev], axis=1)
            self._geometry = {"n": n, "eu": eu, "ev": ev, "p0": p0, "corners": corners,
                              "n_p0": np.einsum("ij,ij->i", n, p0), "eu_p0": np.einsum("ij,ij->i", eu, p0),
                              "ev_p0": np.einsum("ij,ij->i", ev, p0)}
        return self._geometry

    @property
    def num_planes(self) -> int:
        return int(self.planes.shape[0])

    def flash_value(self, t_s: float) -> float:
        """The flicker waveform ``sin(2 pi flash_hz t)`` at relative time t (seconds)."""
        return float(np.sin(2.0 * np.pi * self.flash_hz * t_s))

    @property
    def has_flash(self) -> bool:
        return bool(np.any(self.flash_amp != 0) or self.global_flash_amp != 0)

    @property
    def max_flash_amp(self) -> float:
        return float(np.max(np.abs(self.flash_amp), initial=0.0) + abs(self.global_flash_amp))


@dataclass
class SceneBuilder:
    """Collects rectangles, then :meth:`build` packs them into a :class:`Scene`."""

    rects: list[Rect] = field(default_factory=list)
    background_log: float = float(np.log(0.8))
    hood_from_row: float | None = None

    def add_rect(self, p0, eu, ev, su: float, sv: float, texel_m: float, texture: np.ndarray | None = None,
                 rng: np.random.Generator | None = None, flash_amp: float = 0.0, **tex_kw) -> None:
        """Add a rectangle; without ``texture`` a :func:`random_rect_texture` is drawn from ``rng``."""
        p0, eu, ev = (np.asarray(a, dtype=np.float64).reshape(3) for a in (p0, eu, ev))
        if not (su > 0 and sv > 0 and texel_m > 0):
            raise ValueError(f"rectangle sizes and texel must be > 0, got {su}, {sv}, {texel_m}")
        if abs(np.linalg.norm(eu) - 1) > 1e-9 or abs(np.linalg.norm(ev) - 1) > 1e-9 or abs(eu @ ev) > 1e-9:
            raise ValueError("rectangle axes must be orthonormal")
        h, w = int(np.ceil(sv / texel_m)), int(np.ceil(su / texel_m))
        if texture is None:
            if rng is None:
                raise ValueError("need a texture or an rng")
            texture = random_rect_texture(h, w, rng, **tex_kw)
        self.rects.append(Rect(p0, eu, ev, float(su), float(sv), float(texel_m),
                               np.asarray(texture, np.float32), float(flash_amp)))

    def add_box(self, center, size, rng: np.random.Generator, texel_m: float = 0.01, bottom: bool = False,
                **tex_kw) -> None:
        """Add an axis-aligned box (centre (3,), size (3,) metres): 4 sides and top (and bottom)."""
        c = np.asarray(center, dtype=np.float64)
        sx, sy, sz = (float(s) for s in size)
        lo = c - np.array([sx, sy, sz]) / 2
        X, Y, Z = np.eye(3)
        faces = [
            (lo, X, Z, sx, sz), (lo + [0, sy, 0], X, Z, sx, sz),
            (lo, Y, Z, sy, sz), (lo + [sx, 0, 0], Y, Z, sy, sz),
            (lo + [0, 0, sz], X, Y, sx, sy),
        ]
        if bottom:
            faces.append((lo, X, Y, sx, sy))
        for p0, eu, ev, su, sv in faces:
            self.add_rect(p0, eu, ev, su, sv, texel_m, rng=rng, **tex_kw)

    def build(self, flash_hz: float = 120.0, global_flash_amp: float = 0.0) -> Scene:
        if not self.rects:
            raise ValueError("scene has no rectangles")
        total = sum(r.texture.size for r in self.rects)
        if total > _MAX_TEXELS:
            raise ValueError(f"scene textures too large ({total} texels > {_MAX_TEXELS}); shorten the drive")
        planes = np.array([np.concatenate([r.p0, r.eu, r.ev, [r.su, r.sv, r.texel_m]]) for r in self.rects])
        atlas = pack_textures([r.texture for r in self.rects])
        return Scene(planes, np.arange(len(self.rects), dtype=np.int64),
                     np.array([r.flash_amp for r in self.rects]), atlas, self.background_log,
                     float(flash_hz), float(global_flash_amp), self.hood_from_row)


def _add_room_shell(b: SceneBuilder, lo, hi, rng, texel_m: float) -> None:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    d = hi - lo
    X, Y, Z = np.eye(3)
    kw = dict(min_size=0.1 / texel_m, max_size=1.0 / texel_m, density=0.6, contrast=0.6)
    b.add_rect(lo, X, Y, d[0], d[1], texel_m, rng=rng, **kw)                    # floor
    b.add_rect(lo + [0, 0, d[2]], X, Y, d[0], d[1], texel_m, rng=rng, **kw)     # ceiling
    b.add_rect(lo, X, Z, d[0], d[2], texel_m, rng=rng, **kw)                    # wall y = lo
    b.add_rect(lo + [0, d[1], 0], X, Z, d[0], d[2], texel_m, rng=rng, **kw)     # wall y = hi
    b.add_rect(lo, Y, Z, d[1], d[2], texel_m, rng=rng, **kw)                    # wall x = lo
    b.add_rect(lo + [d[0], 0, 0], Y, Z, d[1], d[2], texel_m, rng=rng, **kw)     # wall x = hi


def indoor_room(rng: np.random.Generator) -> SceneBuilder:
    """Room x in [-4, 7], y in [-3.5, 3.5], z in [0, 3.5] m with boxes and panels at x in [2, 6].

    The indoor trajectory flies around (0, 0, 1.4) looking along +x.
    """
    b = SceneBuilder()
    _add_room_shell(b, (-4.0, -3.5, 0.0), (7.0, 3.5, 3.5), rng, 0.02)
    kw = dict(min_size=3.0, max_size=20.0, density=1.0, contrast=0.6)
    for _ in range(5):
        sx, sy, sz = rng.uniform(0.4, 1.2, 3)
        c = (rng.uniform(2.5, 6.0), rng.uniform(-2.5, 2.5), sz / 2)
        b.add_box(c, (sx, sy, sz), rng, 0.02, **kw)
    X, Y, Z = np.eye(3)
    for _ in range(3):  # free-standing panels facing the camera
        w, h = rng.uniform(0.6, 1.5), rng.uniform(0.6, 1.5)
        p0 = (rng.uniform(2.0, 5.5), rng.uniform(-2.5, 2.5 - w), rng.uniform(0.3, 2.8 - h))
        b.add_rect(p0, Y, Z, w, h, 0.02, rng=rng, **kw)
    return b


def rotation_room(rng: np.random.Generator) -> SceneBuilder:
    """Walls around the origin (camera centre) 3.5-5 m away (x = -4 and 5, y = -3.5 and 4 m), floor at z = -1.4,
    ceiling at z = 2.1, and boxes on the floor whose centres are 2-3 m from the z axis (the camera's depths over
    seeds 0-4: 1.3-6.7 m)."""
    b = SceneBuilder()
    _add_room_shell(b, (-4.0, -3.5, -1.4), (5.0, 4.0, 2.1), rng, 0.02)
    kw = dict(min_size=3.0, max_size=20.0, density=1.0, contrast=0.6)
    for _ in range(6):
        ang = rng.uniform(-np.pi, np.pi)
        r = rng.uniform(2.0, 3.0)
        s = rng.uniform(0.3, 0.8, 3)
        b.add_box((r * np.cos(ang), r * np.sin(ang), -1.4 + s[2] / 2), s, rng, 0.02, **kw)
    return b


def driving_street(rng: np.random.Generator, length_m: float, road_half_width_m: float = 4.0,
                   hood_from_row: float | None = 193.0 / 260.0) -> SceneBuilder:
    """Road along +x from x = -10 to ``length_m`` + 10, pavements, facades and objects at many depths.

    The driving trajectory runs along y = 0 at 1.4 m height; the visible range is about 100 m, so
    ``length_m`` should cover the drive plus that. The car hood covers the image from row 193 of 260
    down (as in MVSEC outdoor_day; ``hood_from_row=None`` for none).
    """
    if not (length_m > 0 and np.isfinite(length_m)):
        raise ValueError(f"length_m must be > 0, got {length_m}")
    b = SceneBuilder(background_log=float(np.log(0.85)), hood_from_row=hood_from_row)
    X, Y, Z = np.eye(3)
    x0, x1 = -10.0, float(length_m) + 10.0
    lat0, lat1 = -24.0, 24.0
    g_tex = 0.04
    h, w = int(np.ceil((lat1 - lat0) / g_tex)), int(np.ceil((x1 - x0) / g_tex))
    b.add_rect((x0, lat0, 0.0), X, Y, x1 - x0, lat1 - lat0, g_tex,
               texture=road_texture(h, w, rng, g_tex, road_half_width_m, lat0))
    f_tex = 0.05
    for side in (-1.0, 1.0):
        x = x0
        while x < x1:
            bw = rng.uniform(6.0, 20.0)
            setback = rng.uniform(7.0, 20.0)
            height = rng.uniform(5.0, 14.0)
            y_face = side * setback
            depth = 6.0
            fw = min(bw, x1 - x)
            hh, ww = int(np.ceil(height / f_tex)), int(np.ceil(fw / f_tex))
            b.add_rect((x, y_face, 0.0), X, Z, fw, height, f_tex, texture=facade_texture(hh, ww, rng, f_tex))
            y_back = y_face + side * depth
            ylo = min(y_face, y_back)
            for xs in (x, x + fw):
                b.add_rect((xs, ylo, 0.0), Y, Z, depth, height, f_tex, rng=rng,
                           min_size=0.2 / f_tex, max_size=2.0 / f_tex, density=0.8, contrast=0.6)
            x += bw
        # parked boxes (cars) and poles along the kerb
        n_obj = int((x1 - x0) / 9.0)
        for _ in range(n_obj):
            xc = rng.uniform(x0, x1)
            if rng.uniform() < 0.5:
                size = (rng.uniform(3.5, 4.8), rng.uniform(1.6, 1.9), rng.uniform(1.3, 1.7))
                yc = side * (road_half_width_m + 0.3 + rng.uniform(0.0, 1.0)) + side * size[1] / 2
            else:
                size = (0.2, 0.2, rng.uniform(2.5, 5.0))
                yc = side * (road_half_width_m + rng.uniform(1.5, 3.5))
            b.add_box((xc, yc, size[2] / 2), size, rng, 0.02, min_size=3.0, max_size=30.0, density=1.5)
    return b


def add_flashing_lights(b: SceneBuilder, rng: np.random.Generator, amp_log: float = 0.35,
                        num_lamps: int = 3) -> None:
    """Add lamp panels (uniform bright, flashing with log amplitude ``amp_log``) to an indoor room.

    Lamps hang in front of the far wall (x = 6.9 m) and under the ceiling ahead of the camera.
    """
    if num_lamps < 1:
        raise ValueError("num_lamps must be >= 1")
    X, Y, Z = np.eye(3)
    bright = LOG_BRIGHT - 2 * abs(amp_log) - 0.05
    for i in range(num_lamps):
        w, h = 0.8, 0.5
        if i % 2 == 0:
            p0 = (6.9, rng.uniform(-2.0, 2.0 - w), rng.uniform(1.0, 2.6 - h))
            b.add_rect(p0, Y, Z, w, h, 0.02, texture=uniform_texture(int(h / 0.02), int(w / 0.02), bright),
                       flash_amp=amp_log)
        else:
            p0 = (rng.uniform(2.5, 5.0), rng.uniform(-1.5, 1.5 - w), 3.45)
            b.add_rect(p0, X, Y, h, w, 0.02, texture=uniform_texture(int(w / 0.02), int(h / 0.02), bright),
                       flash_amp=amp_log)
