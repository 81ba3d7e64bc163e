"""The discretized event volume (Zhu et al. 2019, sec. 3.1, eqs. 1-3).

    t*_i   = (B - 1) (t_i - t_0) / (t_N - t_0)
    V(x, y, t) = sum_i p_i k_b(x - x_i) k_b(y - y_i) k_b(t - t*_i),   k_b(a) = max(0, 1 - |a|)

``t_0`` and ``t_N`` are the first and last event times unless the window bounds are given. The last
event has t* = B - 1 exactly and lands, whole, in bin B - 1 (a known bug elsewhere drops it).
Weights that fall outside the image are dropped, never wrapped.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from . import _numba_setup
from .events import Events, EventsError, _sensor_size, _time_bound, check_events

__all__ = ["event_volume"]


@njit(cache=True, inline="always")
def _splat_volume_one(buf, b_off, x, y, tstar, w, num_bins, height, width):
    """Add weight ``w`` of one event to ``buf`` (flat, channels offset by ``b_off``)."""
    hw = height * width
    b0 = int(np.floor(tstar))
    ft = tstar - b0
    x0 = int(np.floor(x))
    y0 = int(np.floor(y))
    fx = x - x0
    fy = y - y0
    for db in range(2):
        b = b0 + db
        wt = (1.0 - ft) if db == 0 else ft
        if wt == 0.0 or b < 0 or b >= num_bins:
            continue
        for dy in range(2):
            yy = y0 + dy
            wy = (1.0 - fy) if dy == 0 else fy
            if wy == 0.0 or yy < 0 or yy >= height:
                continue
            for dx in range(2):
                xx = x0 + dx
                wx = (1.0 - fx) if dx == 0 else fx
                if wx == 0.0 or xx < 0 or xx >= width:
                    continue
                buf[b_off + b * hw + yy * width + xx] += w * wt * wy * wx


@njit(cache=True, error_model="numpy")
def _volume_chunk(buf, x, y, t, p, start, stop, t0, t1, num_bins, height, width, split_polarity):
    """Splat events ``start:stop`` into ``buf`` (flat float64).

    In blocks: a branch-free, vectorisable pass computes per event the flat index and the two time
    weights of the common case (integer x, y inside the image, t* below the last bin: two adds);
    the other events go through the general :func:`_splat_volume_one`.
    """
    hw = height * width
    # t* = ((t - t0) / (t1 - t0)) (B - 1): the last event's ratio is exactly 1, so t* = B - 1 exactly
    duration = t1 - t0 if t1 > t0 else 1.0
    last_bin = float(num_bins - 1) if t1 > t0 else 0.0
    block = 2048
    qs = np.empty(block, np.int64)
    w0s = np.empty(block)
    w1s = np.empty(block)
    for b_start in range(start, stop, block):
        m = min(stop, b_start + block) - b_start
        # the block's events as slices indexed from 0: with ``x[b_start + k]`` numba's negative-index
        # wrap-around made LLVM gather the inputs element by element (this pass took twice as long)
        xb = x[b_start:b_start + m]
        yb = y[b_start:b_start + m]
        tb = t[b_start:b_start + m]
        pb = p[b_start:b_start + m]
        for k in range(m):
            tstar = ((tb[k] - t0) / duration) * last_bin
            if split_polarity:
                off = 0 if pb[k] > 0 else num_bins * hw
                w = 1.0
            else:
                off = 0
                w = float(pb[k])
            xf = float(xb[k])
            yf = float(yb[k])
            b0f = np.floor(tstar)
            x0f = np.floor(xf)
            y0f = np.floor(yf)
            ft = tstar - b0f
            b0 = int(b0f)
            x0 = int(x0f)
            y0 = int(y0f)
            ok = ((xf == x0f) & (yf == y0f) & (x0 >= 0) & (x0 < width) & (y0 >= 0) & (y0 < height)
                  & (b0 >= 0) & (b0 < num_bins - 1))
            qs[k] = off + b0 * hw + y0 * width + x0 if ok else -1
            w0s[k] = w * (1.0 - ft)
            w1s[k] = w * ft
        for k in range(m):
            q = qs[k]
            if q >= 0:
                buf[q] += w0s[k]
                buf[q + hw] += w1s[k]
                continue
            i = b_start + k
            tstar = ((t[i] - t0) / duration) * last_bin
            if split_polarity:
                off = 0 if p[i] > 0 else num_bins * hw
                _splat_volume_one(buf, off, float(x[i]), float(y[i]), tstar, 1.0, num_bins, height, width)
            else:
                _splat_volume_one(buf, 0, float(x[i]), float(y[i]), tstar, float(p[i]), num_bins, height, width)


@njit(cache=True, parallel=True)
def _volume_kernel(x, y, t, p, t0, t1, num_bins, height, width, split_polarity, num_threads):
    n = x.shape[0]
    channels = 2 * num_bins if split_polarity else num_bins
    size = channels * height * width
    if num_threads == 1:
        buf = np.zeros(size)
        _volume_chunk(buf, x, y, t, p, 0, n, t0, t1, num_bins, height, width, split_polarity)
        return buf.astype(np.float32).reshape((channels, height, width))
    bufs = np.zeros((num_threads, size), dtype=np.float64)
    chunk = (n + num_threads - 1) // num_threads
    for k in prange(num_threads):
        _volume_chunk(bufs[k], x, y, t, p, k * chunk, min(n, (k + 1) * chunk), t0, t1, num_bins, height, width,
                      split_polarity)
    out = np.zeros(size, dtype=np.float32)
    for j in prange(size):
        s = 0.0
        for k in range(num_threads):
            s += bufs[k, j]
        out[j] = s
    return out.reshape((channels, height, width))


def event_volume(events: Events, num_bins: int = 9, sensor_size: tuple[int, int] | None = None, *,
                 t0_s: float | None = None, t1_s: float | None = None, split_polarity: bool = False,
                 num_threads: int = 1) -> np.ndarray:
    """The discretized event volume of ``events``.

    Args:
        events: the window's events.
        num_bins: B >= 2, the number of time bins.
        sensor_size: (height, width); defaults to ``events.sensor_size``.
        t0_s, t1_s: the time that maps to bin 0 and to bin B - 1; default: the first and last event.
            Events outside [t0, t1] keep only the weight that falls inside the bins; bounds that leave every
            event more than a bin outside (an all-zero volume) are refused. Real numbers (else a TypeError).
        split_polarity: False: one signed volume (B, H, W), weight p_i (the paper). True: unsigned
            counts with separate channels per polarity, (2B, H, W): bins 0..B-1 positive events,
            B..2B-1 negative events.
        num_threads: threads to split the events over (each with its own buffer).

    Returns:
        (B, H, W) or (2B, H, W) float32 (accumulated in float64 per thread, rounded once).

    Raises:
        EventsError: zero-duration window with more than one event, bad sizes (a volume no memory holds).
        MemoryError: naming ``num_bins`` and the sensor size, where the volume's buffers cannot be allocated.
    """
    check_events(events)
    if isinstance(num_bins, bool) or not isinstance(num_bins, (int, np.integer)) or num_bins < 2:
        raise EventsError(f"num_bins must be an integer >= 2, got {num_bins!r}")
    size = sensor_size if sensor_size is not None else events.sensor_size
    if size is None:
        raise EventsError("sensor_size unknown: pass sensor_size=(height, width)")
    height, width = _sensor_size(size)
    if events.sensor_size is not None and tuple(events.sensor_size) != (height, width):
        raise EventsError(f"sensor_size {(height, width)} does not match the events' {events.sensor_size}")
    n = len(events)
    channels = 2 * int(num_bins) if split_polarity else int(num_bins)
    threads = _numba_setup.check_num_threads(num_threads)
    # the kernel's buffers: ``threads`` float64 volumes (one where a single thread) and the float32 result. Their
    # sizes in the kernel's int64 wrapped round beyond 2**63 (2**62 bins of a 4 x 4 sensor: a volume of 0
    # values, written out of bounds: a segfault); numba's own failure named neither argument
    values = channels * height * width
    needed = values * (8 * threads + 4)

    def what() -> str:  # (worded only for an error: the volume of every training sample passes here)
        return (f"num_bins={int(num_bins)}{' (split_polarity: twice the channels)' if split_polarity else ''} on "
                f"the {height}x{width} sensor_size make a volume of {values:,} values ({needed / 2**30:.3g} GiB "
                f"with {threads} thread(s)' buffers)")

    if needed > np.iinfo(np.intp).max:
        raise EventsError(f"{what()}: beyond any memory")
    # (float() read the string "0" as 0 s and True as 1 s; an empty window's are checked too)
    t0 = None if t0_s is None else _time_bound(t0_s, "t0_s")  # (a float32 one: as the solvers' bounds)
    t1 = None if t1_s is None else _time_bound(t1_s, "t1_s")
    if n == 0:
        try:  # (numpy's own MemoryError named neither argument)
            return np.zeros((channels, height, width), dtype=np.float32)
        except MemoryError as exc:
            raise MemoryError(f"{what()}: not enough memory") from exc
    t0 = float(events.t[0]) if t0 is None else t0
    t1 = float(events.t[-1]) if t1 is None else t1
    if not (np.isfinite(t0) and np.isfinite(t1)):
        raise EventsError(f"window bounds must be finite, got [{t0}, {t1}]")
    if not t1 > t0:
        if n == 1 and t0_s is None and t1_s is None:
            t1 = t0  # a single event: t* = 0, bin 0
        else:
            raise EventsError(f"zero_duration: window [{t0}, {t1}] has no positive length ({n} events)")
    else:
        # an event more than one bin outside [t0, t1] puts no weight in the volume: bounds that leave every event
        # there (microseconds for seconds, another clock's times) gave an all-zero volume without a word
        spacing = (t1 - t0) / (int(num_bins) - 1)
        first, last = float(events.t[0]), float(events.t[-1])
        if last <= t0 - spacing or first >= t1 + spacing:
            raise EventsError(f"the events span [{first!r}, {last!r}] s, every one more than a bin outside the bounds "
                              f"t0_s, t1_s = [{t0!r}, {t1!r}] s: the volume would be all zero (give the bounds in "
                              "seconds on the events' clock)")
    try:
        return _volume_kernel(events.x, events.y, events.t, events.p, t0, t1, int(num_bins), height, width,
                              bool(split_polarity), threads)
    except MemoryError as exc:
        raise MemoryError(f"{what()}: not enough memory") from exc
