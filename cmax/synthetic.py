"""Synthetic windows of events with known flow (for tests, benchmarks and solver tuning).

A textured log-intensity image moves with a known flow field; each pixel emits an event whenever
its log intensity has moved by the contrast threshold ``C`` since its last event (timestamps
interpolated linearly between render steps). Events sit on integer pixel centres, like raw sensor
events. The window is ``[0, 1)`` seconds unless ``duration_s`` says otherwise, so flows given in
pixels per window are also pixels per second for the default duration.

Scenes (all flows in pixels per window, evaluated at the event's pixel ``q``):

* ``translation``: ``f(q) = (u, v)``.
* ``piecewise``: the image is split at a vertical line; each side moves with its own flow.
* ``rotation``: ``f(q) = w * (-(q_y - c_y), q_x - c_x)`` (in-plane rotation about the centre).
* ``object``: a textured disc moving with ``f_obj`` over a background moving with ``f_bg`` (a curved
  motion boundary no patch grid aligns with); an event takes the flow of the layer that caused it.
* ``static``: nothing moves; events come from the texture's brightness slowly flickering (zero flow).

For a pixel-wise field ``f``, the intensity at pixel ``q`` and time ``s`` (in [0, 1]) is
``texture(q - s f(q))``: the event at ``q`` warped back to ``s = 0`` lands on the texture point that
caused it, exactly the warp model of the loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter, map_coordinates

from .events import Events, from_arrays

__all__ = ["SyntheticWindow", "make_texture", "make_window"]


@dataclass(frozen=True)
class SyntheticWindow:
    """Events of one window and their ground truth.

    events: the events (t in [t0_s, t1_s)).
    flow_px_per_s: (2, H, W) dense GT at pixels with events (mean true flow of the events there),
        NaN elsewhere.
    event_flow_px_per_s: (N, 2) true flow of each event.
    """

    events: Events
    t0_s: float
    t1_s: float
    flow_px_per_s: np.ndarray
    event_flow_px_per_s: np.ndarray


def make_texture(shape: tuple[int, int], seed: int = 0, feature_px: float = 4.0,
                 sharpness: float = 4.0) -> np.ndarray:
    """Log intensity (H, W) in about [-1, 1]: smoothed noise through tanh (sharp-edged blobs)."""
    rng = np.random.default_rng(seed)
    noise = gaussian_filter(rng.standard_normal(shape), feature_px, mode="wrap")
    noise /= noise.std() + 1e-12
    return np.tanh(sharpness * noise)


def _sample(texture: np.ndarray, xs: np.ndarray, ys: np.ndarray, margin: int) -> np.ndarray:
    return map_coordinates(texture, [ys + margin, xs + margin], order=1, mode="reflect")


def make_window(scene: str, shape: tuple[int, int] = (260, 346), *, flow=(8.0, -5.0), flow2=(-6.0, 4.0),
                omega: float = 0.08, radius: float = 60.0, contrast: float = 0.2, steps: int = 60,
                duration_s: float = 1.0, t0_s: float = 0.0, seed: int = 0,
                max_events: int | None = None) -> SyntheticWindow:
    """Render one window of events of ``scene`` (see the module docstring) with known flow.

    Args:
        flow, flow2: flows in px per window (translation / left side / background; right side /
            object). omega: rotation in radians per window. radius: object radius in px.
        contrast: threshold C on log intensity. steps: render steps per window.
        max_events: keep only that many events (evenly spread over the window), if more.
    """
    h, w = shape
    rng = np.random.default_rng(seed + 1)
    margin = 64
    tex_bg = make_texture((h + 2 * margin, w + 2 * margin), seed=seed)
    tex_obj = make_texture((h + 2 * margin, w + 2 * margin), seed=seed + 7, feature_px=3.0)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    f1 = np.asarray(flow, dtype=np.float64)
    f2 = np.asarray(flow2, dtype=np.float64)
    if scene == "translation":
        fu, fv = np.full((h, w), f1[0]), np.full((h, w), f1[1])
    elif scene == "piecewise":
        left = xx < w * 0.45
        fu, fv = np.where(left, f1[0], f2[0]), np.where(left, f1[1], f2[1])
    elif scene == "rotation":
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        fu, fv = -omega * (yy - cy), omega * (xx - cx)
    elif scene in ("object", "static"):
        fu, fv = np.full((h, w), f1[0]), np.full((h, w), f1[1])
        if scene == "static":
            fu, fv = np.zeros((h, w)), np.zeros((h, w))
    else:
        raise ValueError(f"unknown synthetic scene {scene!r}")
    centre0 = np.array([w * 0.5, h * 0.5]) - 0.5 * f2

    def render(s: float):
        """Log intensity at time s (fraction of the window) and the flow of the visible layer."""
        img = _sample(tex_bg, xx - s * fu, yy - s * fv, margin)
        lu, lv = fu, fv
        if scene == "object":
            c = centre0 + s * f2
            inside = (xx - c[0]) ** 2 + (yy - c[1]) ** 2 < radius ** 2
            obj = _sample(tex_obj, xx - s * f2[0], yy - s * f2[1], margin)
            img = np.where(inside, obj, img)
            lu, lv = np.where(inside, f2[0], fu), np.where(inside, f2[1], fv)
        elif scene == "static":
            img = img * (1.0 + 0.5 * np.sin(2 * np.pi * s))
        return img, lu, lv

    ref, _, _ = render(0.0)
    ref = ref + rng.uniform(-0.5, 0.5, size=(h, w)) * contrast  # desynchronise pixels
    prev, _, _ = render(0.0)
    ev_x, ev_y, ev_t, ev_p, ev_u, ev_v = [], [], [], [], [], []
    for k in range(1, steps + 1):
        s0, s1 = (k - 1) / steps, k / steps
        cur, lu, lv = render(s1)
        for sign in (1, -1):
            while True:
                level = ref + sign * contrast
                crossed = (sign * (cur - level)) >= 0
                if not crossed.any():
                    break
                iy, ix = np.nonzero(crossed)
                a, b, lvl = prev[iy, ix], cur[iy, ix], level[iy, ix]
                frac = np.clip((lvl - a) / np.where(b != a, b - a, 1.0), 0.0, 1.0)
                ev_x.append(ix)
                ev_y.append(iy)
                ev_t.append(s0 + frac * (s1 - s0))
                ev_p.append(np.full(ix.size, sign, np.int8))
                ev_u.append(lu[iy, ix])
                ev_v.append(lv[iy, ix])
                ref[iy, ix] = lvl
        prev = cur
    if not ev_x:
        raise ValueError(f"scene {scene!r} produced no events; raise the motion or lower the contrast")
    x = np.concatenate(ev_x)
    y = np.concatenate(ev_y)
    t = np.concatenate(ev_t)
    p = np.concatenate(ev_p)
    uv = np.stack([np.concatenate(ev_u), np.concatenate(ev_v)], axis=1)
    order = np.argsort(t, kind="stable")
    if max_events is not None and order.size > max_events:
        order = order[np.linspace(0, order.size - 1, max_events).round().astype(np.int64)]
    x, y, t, p, uv = x[order], y[order], t[order], p[order], uv[order]
    t = np.minimum(t, np.nextafter(1.0, 0.0))
    events = from_arrays(x, y, t0_s + t * duration_s, p, shape, time_unit="s")
    uv_s = uv / duration_s
    dense = np.full((2, h, w), np.nan)
    count = np.bincount(y * w + x, minlength=h * w).astype(np.float64)
    has = count > 0
    for c in range(2):
        s = np.bincount(y * w + x, uv_s[:, c], minlength=h * w)
        d = np.full(h * w, np.nan)
        d[has] = s[has] / count[has]
        dense[c] = d.reshape(h, w)
    return SyntheticWindow(events, float(t0_s), float(t0_s + duration_s), dense, uv_s)
