"""The discretized event volume (Zhu et al. 2019, sec. 3.1, eqs. 1-3) in torch, for the network input.

The same definition as :func:`cmax.volume.event_volume` (the tests hold them equal):

    t*_i   = (B - 1) (t_i - t_0) / (t_N - t_0)
    V(x, y, t) = sum_i p_i k_b(x - x_i) k_b(y - y_i) k_b(t - t*_i),   k_b(a) = max(0, 1 - |a|)

(The paper's eq. 1 writes ``(t_i - t_0) / (t_N - t_1)`` with its events numbered 1..N: both ``t_0`` and
``t_1`` are read as the first event's time here, so that t* spans [0, B - 1].) ``t_0`` and ``t_N`` are the
first and last event times of the window unless given; the last event has t* = B - 1 exactly and lands,
whole, in bin B - 1. Weight outside the image (or outside the bins) is dropped, never wrapped.
``split_polarity=True`` gives unsigned counts, bins 0..B-1 for positive and B..2B-1 for negative events.
A window with one event and no bounds has t* = 0 (bin 0).

Accumulation is in float64 by default (``accumulate_dtype``; float32 is faster on a GPU) and the result
is float32, as in ``cmax``. Runs on any device; not differentiable (it is the network's input).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from cmax.events import Events, EventsError, EventValuesError, time_resolution_rule, unsorted_note

from ._checks import nonfinite_names
from .ops import _as_offsets

__all__ = ["batched_event_volume", "event_volume", "event_volume_from_events"]


def _check(x, y, t, p, num_bins, height, width):
    for name, a in (("x", x), ("y", y), ("t", t), ("p", p)):
        if not isinstance(a, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(a).__name__}")
        if a.dim() != 1:
            raise ValueError(f"{name} must be 1-D (N,), got shape {tuple(a.shape)}")
    n = x.shape[0]
    for name, a in (("y", y), ("t", t), ("p", p)):
        if a.shape[0] != n:
            raise ValueError(f"{name} has {a.shape[0]} entries, x has {n}")
    for name, value in (("num_bins", num_bins), ("height", height), ("width", width)):
        if isinstance(value, bool) or not float(value).is_integer():
            raise EventsError(f"{name} must be an integer, got {value!r}")
    if int(num_bins) < 2:
        raise EventsError(f"num_bins must be >= 2, got {num_bins}")
    if int(height) < 1 or int(width) < 1:
        raise EventsError(f"image size must be positive, got {height} x {width}")
    bad = nonfinite_names((("x", x), ("y", y), ("t", t)) + ((("p", p),) if p.is_floating_point() else ()))
    if bad:
        raise EventsError(f"{', '.join(bad)} hold(s) NaN/inf")
    _check_time_resolution("t", t)


def _check_sorted(t64: Tensor, offs: Tensor) -> None:
    """:class:`cmax.events.EventValuesError` where a sample's times go back (steps from one sample's last event to
    the next's first are none of its own). Its default bounds t_0, t_N are its first and last events' times: the
    events of an unsorted sample outside them were dropped, without a word (as were a bin's worth of those of a
    sensor's few-microsecond jitter)."""
    n = t64.shape[0]
    if n < 2:
        return
    steps = torch.diff(t64)
    back = steps < 0
    starts = offs[1:-1]
    starts = starts[(starts > 0) & (starts < n)]
    if starts.numel():
        back[(starts - 1).to(back.device)] = False
    if not bool(back.any()):
        return
    k = int(torch.nonzero(back)[0, 0])
    sample = int(torch.searchsorted(offs, torch.tensor([k], dtype=offs.dtype), right=True)[0]) - 1
    steps_np, back_np = steps.cpu().numpy(), back.cpu().numpy()
    raise EventValuesError(f"t: sample {sample}'s times are not sorted: t[{k}]={float(t64[k])!r} > "
                           f"t[{k + 1}]={float(t64[k + 1])!r} ({unsorted_note(steps_np, back_np)})")


def _check_time_resolution(name: str, t) -> None:
    """The readers' rule for times narrower than float64 (``cmax.events.from_arrays``'s), on a tensor ``t`` of
    seconds (or a window bound): an :class:`EventsError` where its float32 / float16 / bfloat16 values are over
    ``TIME_STEP_ERROR_S`` apart at its largest magnitude, a warning above ``TIME_STEP_WARN_S``. ``torch.tensor``
    of a list of times is float32: at 1.5e9 s its values are 128 s apart, every event at one or two times (a
    window of no duration, or one bin of 128 s), silently."""
    if not (isinstance(t, Tensor) and t.is_floating_point() and t.dtype.itemsize < 8 and t.numel()):
        return
    t_max = float(t.detach().abs().max())
    step = torch.finfo(t.dtype).eps * 2.0 ** (math.frexp(t_max)[1] - 1) if t_max > 0 else 0.0  # (its spacing there)
    what = (f"{name}: times stored as {t.dtype} are {step:.3g} s apart at t = {t_max:.6g}; pass them as float64 "
            "seconds (torch.float64, torch.from_numpy of an Events' t)")
    time_resolution_rule(step, what, "the windows' event timing is lost", 4)


def _per_sample(value, num: int, dtype, device) -> Tensor | None:
    if value is None:
        return None
    if isinstance(value, (np.ndarray, np.floating)):  # (np.float32 bounds: as a tensor's)
        value = torch.from_numpy(np.array(value, ndmin=1))
    if isinstance(value, Tensor):  # (a float32 bound at an absolute time: a multiple of 128 s)
        _check_time_resolution("window bounds", value)
    out = torch.as_tensor(value, dtype=dtype, device=device).reshape(-1)
    if not bool(torch.isfinite(out).all()):
        raise EventsError(f"window bounds must be finite, got {out.tolist()}")
    if out.shape[0] == 1:
        out = out.expand(num)
    if out.shape[0] != num:
        raise ValueError(f"window bounds: expected one value or {num} (one per sample), got {out.shape[0]}")
    return out


def batched_event_volume(x: Tensor, y: Tensor, t: Tensor, p: Tensor, offsets: Tensor | Sequence[int],
                         num_bins: int, height: int, width: int, t0_s=None, t1_s=None,
                         split_polarity: bool = False, accumulate_dtype: torch.dtype = torch.float64) -> Tensor:
    """Event volumes of a batch of windows, (B, C, H, W) float32 with C = num_bins (or 2 num_bins split).

    Args:
        x, y: (N,) pixel coordinates (x = column); t: (N,) time in s (sorted within a sample);
            p: (N,) polarity, positive where > 0 and negative otherwise ({-1, +1}, {0, 1} or bool, as
            :func:`cmax.events.from_arrays` reads it); the samples' events concatenated, all on one device.
        offsets: (B + 1,) sample boundaries: sample b owns events ``offsets[b]:offsets[b + 1]``.
        num_bins: B >= 2 time bins. height, width: image size in pixels.
        t0_s, t1_s: the times mapped to bin 0 and bin B - 1 (a scalar or one per sample); default the
            first and last event of each sample.
        split_polarity: False: signed volume (the paper); True: per-polarity counts.
        accumulate_dtype: dtype of the sums (float64 default; the result is rounded to float32 once).

    Raises:
        EventsError: a zero-duration window with more than one event, bad sizes, NaN/inf coordinates,
            times or bounds, times that go back within a sample (:class:`cmax.events.EventValuesError`).
    """
    _check(x, y, t, p, num_bins, height, width)
    if not (isinstance(accumulate_dtype, torch.dtype) and accumulate_dtype.is_floating_point):
        # (an integer dtype truncated every fractional weight: a volume of zeros)
        raise TypeError(f"accumulate_dtype must be a floating-point torch.dtype, got {accumulate_dtype!r}")
    device = x.device
    nb, h, w = int(num_bins), int(height), int(width)
    hw = h * w
    n = x.shape[0]
    offs = _as_offsets(offsets, n, "cpu")
    if offs.shape[0] < 2 or int(offs[0]) != 0 or int(offs[-1]) != n or bool((torch.diff(offs) < 0).any()):
        raise ValueError(f"offsets must rise from 0 to N={n} with at least one sample, got {offs.tolist()}")
    num = offs.shape[0] - 1
    channels = 2 * nb if split_polarity else nb
    cells = num * channels * hw
    out = torch.zeros(cells, dtype=accumulate_dtype, device=device)
    if n == 0:
        return out.to(torch.float32).view(num, channels, h, w)
    counts = torch.diff(offs)
    t64 = t.to(torch.float64)
    _check_sorted(t64, offs)
    nonempty = counts > 0
    first = offs[:-1].clamp(max=max(n - 1, 0))
    last = (offs[1:] - 1).clamp(min=0)
    t0 = _per_sample(t0_s, num, torch.float64, device)
    t1 = _per_sample(t1_s, num, torch.float64, device)
    t0 = t64[first.to(device)] if t0 is None else t0
    t1 = t64[last.to(device)] if t1 is None else t1
    positive = t1 > t0
    single_default = (counts == 1).to(device) & (t0_s is None) & (t1_s is None)
    bad = ~positive & ~single_default & nonempty.to(device)
    if bool(bad.any()):
        b = int(torch.nonzero(bad)[0, 0])
        raise EventsError(f"zero_duration: window {b} [{float(t0[b])}, {float(t1[b])}] has no positive length "
                          f"({int(counts[b])} events)")
    if t0_s is not None or t1_s is not None:
        # (as cmax.volume.event_volume: bounds that leave a window's every event more than a bin outside them, in
        # microseconds for seconds, say, gave it an all-zero volume without a word)
        spacing = (t1 - t0) / (nb - 1)
        outside = nonempty.to(device) & positive & ((t64[last.to(device)] <= t0 - spacing)
                                                    | (t64[first.to(device)] >= t1 + spacing))
        if bool(outside.any()):
            b = int(torch.nonzero(outside)[0, 0])
            raise EventsError(f"window {b}: its events span [{float(t64[int(first[b])])!r}, "
                              f"{float(t64[int(last[b])])!r}] s, every one more than a bin outside the bounds "
                              f"t0_s, t1_s = [{float(t0[b])!r}, {float(t1[b])!r}] s: its volume would be all zero "
                              "(give the bounds in seconds on the events' clock)")
    duration = torch.where(positive, t1 - t0, torch.ones_like(t1))
    last_bin = torch.where(positive, torch.full_like(t1, float(nb - 1)), torch.zeros_like(t1))
    batch = torch.repeat_interleave(torch.arange(num, device=device), counts.to(device), output_size=n)
    tstar = ((t64 - t0[batch]) / duration[batch]) * last_bin[batch]  # eq. 1
    xf = x.to(torch.float64)
    yf = y.to(torch.float64)
    if split_polarity:
        chan_off = torch.where(p > 0, 0, nb).to(torch.int64)
        wgt = torch.ones(n, dtype=torch.float64, device=device)
    else:
        chan_off = torch.zeros(n, dtype=torch.int64, device=device)
        wgt = torch.where(p > 0, 1.0, -1.0).to(torch.float64)  # any encoding: > 0 positive, else negative
    b0 = torch.floor(tstar)
    x0 = torch.floor(xf)
    y0 = torch.floor(yf)
    ft, fx, fy = tstar - b0, xf - x0, yf - y0
    base = batch * (channels * hw)
    for db in (0, 1):
        bb = b0 + db
        wt = ft if db else 1.0 - ft
        ok_b = (bb >= 0) & (bb <= nb - 1)
        for dy in (0, 1):
            yy = y0 + dy
            wy = fy if dy else 1.0 - fy
            ok_y = ok_b & (yy >= 0) & (yy <= h - 1)
            for dx in (0, 1):
                xx = x0 + dx
                wx = fx if dx else 1.0 - fx
                ok = ok_y & (xx >= 0) & (xx <= w - 1)
                q = (base + (chan_off + torch.where(ok, bb, 0.0).to(torch.int64)) * hw
                     + torch.where(ok, yy, 0.0).to(torch.int64) * w + torch.where(ok, xx, 0.0).to(torch.int64))
                val = torch.where(ok, wgt * wt * wy * wx, 0.0)  # eq. 2, the kernel's product order
                out.index_add_(0, q, val.to(accumulate_dtype))
    return out.to(torch.float32).view(num, channels, h, w)


def event_volume(x: Tensor, y: Tensor, t: Tensor, p: Tensor, num_bins: int, height: int, width: int,
                 t0_s: float | None = None, t1_s: float | None = None, split_polarity: bool = False,
                 accumulate_dtype: torch.dtype = torch.float64) -> Tensor:
    """The event volume of one window, (C, H, W) float32; arguments as :func:`batched_event_volume`."""
    n = x.shape[0] if isinstance(x, Tensor) else 0
    return batched_event_volume(x, y, t, p, [0, n], num_bins, height, width, t0_s, t1_s, split_polarity,
                                accumulate_dtype)[0]


def event_volume_from_events(events: Events, num_bins: int = 9, sensor_size: tuple[int, int] | None = None, *,
                             t0_s: float | None = None, t1_s: float | None = None, split_polarity: bool = False,
                             device: torch.device | str = "cpu") -> Tensor:
    """:func:`event_volume` of a ``cmax.events.Events`` window (the same arguments as
    ``cmax.volume.event_volume``), on ``device``."""
    size = sensor_size if sensor_size is not None else events.sensor_size
    if size is None:
        raise EventsError("sensor_size unknown: pass sensor_size=(height, width)")
    height, width = int(size[0]), int(size[1])
    if events.sensor_size is not None and tuple(events.sensor_size) != (height, width):
        raise EventsError(f"sensor_size {(height, width)} does not match the events' {events.sensor_size}")
    x, y, t, p = (torch.tensor(a, device=device) for a in (events.x, events.y, events.t, events.p))  # a copy
    return event_volume(x, y, t, p, num_bins, height, width, t0_s, t1_s, split_polarity)
