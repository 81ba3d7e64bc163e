"""Event generation from rendered log-intensity frames (a DVS pixel model).

Each pixel keeps a reference log intensity ``L_ref``. Between two render steps (times t0 < t1, log
intensities L0, L1) the log intensity is taken as linear in time; every crossing of
``L_ref + C_on`` (rising) or ``L_ref - C_off`` (falling) emits an event whose time is interpolated
linearly, ``t = t0 + (level - L0) / (L1 - L0) (t1 - t0)``, and moves ``L_ref`` to the level, so several
crossings per step give several events. Thresholds ``C_on``, ``C_off`` vary per pixel (normal, std
``sigma``, clipped at ``min_threshold``). Refractory period: a crossing less than ``refractory_s`` after
the pixel's previous event is not emitted (``L_ref`` still moves, as if the pixel had reset).
Background noise (uniform pixels, Poisson in time, random polarity) and hot pixels (a few pixels
firing at a high Poisson rate) are added independently of the signal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from cmax import _numba_setup  # noqa: F401  (threading layer before any kernel compiles)

__all__ = ["DvsPixels", "noise_events"]


@njit(cache=True, error_model="numpy")
def _count(L1, idx, Lref, Con, Coff):
    n = 0
    for j in range(idx.shape[0]):
        i = idx[j]
        d = L1[j] - Lref[i]
        if d >= Con[i]:
            n += int(d / Con[i]) + 1
        elif -d >= Coff[i]:
            n += int(-d / Coff[i]) + 1
    return n


@njit(cache=True, error_model="numpy")
def _emit(L0, L1, idx, t0, t1, Lref, last_t, Con, Coff, refractory, width, ox, oy, ot, op):
    n = 0
    dt = t1 - t0
    for j in range(idx.shape[0]):
        i = idx[j]
        a = L0[j]
        b = L1[j]
        slope = b - a
        if b - Lref[i] >= Con[i]:
            sign = 1
            c = Con[i]
        elif Lref[i] - b >= Coff[i]:
            sign = -1
            c = Coff[i]
        else:
            continue
        while sign * (b - Lref[i]) >= c:  # every threshold crossed in this step, in order
            lev = Lref[i] + sign * c
            Lref[i] = lev
            tau = (lev - a) / slope if slope != 0.0 else 1.0
            if tau < 0.0:
                tau = 0.0
            elif tau > 1.0:
                tau = 1.0
            te = t0 + tau * dt
            if te - last_t[i] >= refractory:
                last_t[i] = te
                ox[n] = i % width
                oy[n] = i // width
                ot[n] = te
                op[n] = sign
                n += 1
    return n


_ARANGE: dict = {}


def _arange(n: int) -> np.ndarray:
    if n not in _ARANGE:
        _ARANGE.clear()
        _ARANGE[n] = np.arange(n, dtype=np.int64)
    return _ARANGE[n]


@dataclass
class DvsPixels:
    """State of one sensor's pixels.

    Attributes:
        shape: (H, W). L_ref: (H*W,) reference log intensities. last_t: (H*W,) time of the last event.
        C_on, C_off: (H*W,) thresholds (log units). refractory_s: refractory period in seconds.
    """

    shape: tuple[int, int]
    L_ref: np.ndarray
    last_t: np.ndarray
    C_on: np.ndarray
    C_off: np.ndarray
    refractory_s: float

    @classmethod
    def create(cls, L_init: np.ndarray, rng: np.random.Generator, threshold: float = 0.2,
               sigma: float = 0.03, refractory_s: float = 1e-4, min_threshold: float = 0.01,
               t_init: float = 0.0) -> DvsPixels:
        """Pixels starting at log intensity ``L_init`` (H, W), with a random reference in
        ``(L - C_on, L + C_off)`` (so nothing fires at the start) and per-pixel thresholds."""
        L_init = np.asarray(L_init, dtype=np.float64)
        if L_init.ndim != 2:
            raise ValueError(f"L_init must be (H, W), got {L_init.shape}")
        if not (threshold > 0 and sigma >= 0 and refractory_s >= 0 and min_threshold > 0):
            raise ValueError("need threshold > 0, sigma >= 0, refractory_s >= 0, min_threshold > 0")
        n = L_init.size
        con = np.maximum(threshold + sigma * rng.standard_normal(n), min_threshold)
        coff = np.maximum(threshold + sigma * rng.standard_normal(n), min_threshold)
        u = rng.uniform(0.0, 1.0, n)
        L = L_init.ravel()
        L_ref = L - con + u * (con + coff)  # L - L_ref in (-C_off, C_on)
        return cls(L_init.shape, L_ref, np.full(n, t_init - 1e9), con, coff, float(refractory_s))

    def step(self, L0: np.ndarray, L1: np.ndarray, t0: float, t1: float, idx: np.ndarray | None = None):
        """Events of the linear change L0 (t0) -> L1 (t1).

        Args:
            L0, L1: (H, W) float64 log intensities, or (K,) values of the pixels ``idx``.
            t0, t1: times (t1 > t0). idx: optional (K,) flat pixel indices to update (others untouched).

        Returns ``(x int64, y int64, t float64, p int8)`` unsorted (pixel order).
        """
        a = np.ascontiguousarray(L0, dtype=np.float64).ravel()
        b = np.ascontiguousarray(L1, dtype=np.float64).ravel()
        if idx is None:
            if a.shape[0] != self.L_ref.shape[0]:
                raise ValueError("frame size does not match the pixel array")
            idx = _arange(a.shape[0])
        else:
            idx = np.ascontiguousarray(idx, dtype=np.int64)
            if idx.ndim != 1 or a.shape[0] != idx.shape[0]:
                raise ValueError("L0/L1 must hold one value per index in idx")
        if b.shape[0] != a.shape[0]:
            raise ValueError("L0 and L1 differ in size")
        if not t1 > t0:
            raise ValueError(f"need t1 > t0, got {t0}, {t1}")
        cap = _count(b, idx, self.L_ref, self.C_on, self.C_off)
        ox = np.empty(cap, np.int64)
        oy = np.empty(cap, np.int64)
        ot = np.empty(cap, np.float64)
        op = np.empty(cap, np.int8)
        n = _emit(a, b, idx, float(t0), float(t1), self.L_ref, self.last_t, self.C_on, self.C_off,
                  self.refractory_s, self.shape[1], ox, oy, ot, op)
        return ox[:n], oy[:n], ot[:n], op[:n]


def noise_events(rng: np.random.Generator, shape: tuple[int, int], t0: float, t1: float, rate_hz: float,
                 hot_pixels: np.ndarray | None = None, hot_rate_hz: float = 0.0):
    """Background noise in [t0, t1): ``rate_hz`` per pixel, uniform pixels/times, random polarity;
    plus ``hot_pixels`` (K,) flat indices firing at ``hot_rate_hz`` each.

    Returns ``(x, y, t, p)`` as in :meth:`DvsPixels.step`.
    """
    H, W = shape
    dt = t1 - t0
    n = int(rng.poisson(max(rate_hz, 0.0) * H * W * dt)) if rate_hz > 0 else 0
    idx = rng.integers(0, H * W, n)
    if hot_pixels is not None and len(hot_pixels) and hot_rate_hz > 0:
        k = rng.poisson(hot_rate_hz * dt, len(hot_pixels))
        idx = np.concatenate([idx, np.repeat(np.asarray(hot_pixels, np.int64), k)])
    m = idx.shape[0]
    t = t0 + rng.uniform(0.0, 1.0, m) * dt
    p = np.where(rng.uniform(0.0, 1.0, m) < 0.5, 1, -1).astype(np.int8)
    return idx % W, idx // W, t, p
