"""The event type: a frozen structure of arrays, and converters from common layouts.

Conventions (kept everywhere in the toolkit):

* ``x``, ``y``: float32 pixel coordinates, x = column, y = row. Raw sensor events sit on integer
  pixel centres; rectified events are non-integer.
* ``t``: float64 seconds (absolute; windows normalise time explicitly, see :func:`normalised_time`).
* ``p``: int8 polarity in {-1, +1}.

Events are sorted by time (non-decreasing); every constructor checks it, because window slicing by
time relies on it.
"""

from __future__ import annotations

import gzip
import numbers
import re
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._text import line_tokens

__all__ = [
    "Events",
    "EventValuesError",
    "EventsError",
    "MAX_GUESSED_TIME_S",
    "MAX_WINDOWS",
    "TIME_UNITS",
    "check_events",
    "check_window",
    "default_time_unit",
    "from_arrays",
    "from_mvsec",
    "from_structured",
    "event_file_time_dtype",
    "implausible_rate",
    "implausible_time",
    "is_event_text",
    "load_event_file",
    "load_npz",
    "load_txt",
    "mvsec_shape_hint",
    "npz_time_dtype",
    "time_resolution_rule",
    "time_windows",
    "txt_time_dtype",
    "normalised_time",
    "unsorted_note",
    "without_hot_pixels",
]


#: The most windows :meth:`Events.windows_by_time` makes (a shorter window is refused, not left to fill
#: the memory with window bounds).
MAX_WINDOWS = 10_000_000


class EventsError(ValueError):
    """Raised for event data that cannot be used as given (the message names the problem)."""


class EventValuesError(EventsError):
    """Event values that are wrong where they stand: NaN/inf coordinates or times, a polarity that is no
    encoding, times out of order. A fault of some rows, not of the input's layout or sensor size (a
    sequence run flags the windows holding them and goes on: :mod:`cmax.driver`)."""


@dataclass(frozen=True, eq=False)
class Events:
    """A time-sorted set of events (structure of arrays; read-only arrays).

    Attributes:
        x, y: (N,) float32 pixel coordinates (x = column, y = row).
        t: (N,) float64 timestamps in seconds, non-decreasing.
        p: (N,) int8 polarities in {-1, +1}.
        sensor_size: (height, width) of the sensor, or None when unknown.

    Build one with :func:`from_arrays` (or the other converters), which validate the data; the
    dataclass constructor itself validates too, and keeps ``sensor_size`` as two Python ints. The arrays
    are not copied: the constructor marks the ones given read-only.
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray
    sensor_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "sensor_size", _sensor_size(self.sensor_size))
        _validate(self.x, self.y, self.t, self.p, self.sensor_size)
        for name in ("x", "y", "t", "p"):
            arr = getattr(self, name)
            arr.setflags(write=False)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def __repr__(self) -> str:
        n = len(self)
        span = f"{self.t[0]:.6f}..{self.t[-1]:.6f} s" if n else "empty"
        return f"Events(n={n}, t={span}, sensor_size={self.sensor_size})"

    @property
    def duration_s(self) -> float:
        """Time between the first and the last event (0 for fewer than two events)."""
        return float(self.t[-1] - self.t[0]) if len(self) > 1 else 0.0

    def slice_index(self, start: int, stop: int) -> Events:
        """Events ``start:stop`` (indices clipped to the valid range; integers, else a TypeError)."""
        n = len(self)
        start = min(max(_number(start, "start", integer=True), 0), n)
        stop = min(max(_number(stop, "stop", integer=True), start), n)
        return Events(self.x[start:stop], self.y[start:stop], self.t[start:stop], self.p[start:stop],
                      self.sensor_size)

    def slice_time(self, t0_s: float, t1_s: float) -> Events:
        """Events with ``t0_s <= t < t1_s`` (half open, so consecutive windows never share an event; real numbers,
        else a TypeError)."""
        t0_s, t1_s = _time_bound(t0_s, "t0_s"), _time_bound(t1_s, "t1_s")
        if not (np.isfinite(t0_s) and np.isfinite(t1_s)):
            raise EventsError(f"window bounds must be finite, got [{t0_s}, {t1_s})")
        if t1_s < t0_s:
            raise EventsError(f"window end {t1_s} is before its start {t0_s}")
        i0 = int(np.searchsorted(self.t, t0_s, side="left"))
        i1 = int(np.searchsorted(self.t, t1_s, side="left"))
        return self.slice_index(i0, i1)

    def windows_by_count(self, count: int) -> list[tuple[int, int]]:
        """Consecutive index ranges of ``count`` events each (the last, shorter one is kept; an integer, else a
        TypeError)."""
        count = _number(count, "count", integer=True)
        if count < 1:
            raise EventsError(f"events per window must be >= 1, got {count}")
        n = len(self)
        return [(i, min(i + count, n)) for i in range(0, n, count)]

    def windows_by_time(self, window_s: float) -> list[tuple[float, float]]:
        """Consecutive windows ``[t0, t0 + window_s)`` covering the events from the first one (a real number,
        else a TypeError)."""
        window_s = _window_length(window_s)
        if len(self) == 0:
            return []
        return time_windows(float(self.t[0]), float(self.t[-1]), window_s)


def _window_length(window_s) -> float:
    # (a Python float: an np.float32 length made every bound float32, 128 s apart at 1.5e9 s)
    window_s = _number(window_s, "window_s")
    if not (window_s > 0 and np.isfinite(window_s)):
        raise EventsError(f"window length must be a positive number of seconds, got {window_s}")
    return window_s


def time_windows(start: float, last: float, window_s: float) -> list[tuple[float, float]]:
    """Consecutive windows ``[start + k window_s, start + (k + 1) window_s)`` covering ``[start, last]``, none of
    them empty of that span (:meth:`Events.windows_by_time` of events from ``start`` to ``last``; also for
    readers that know a file's first and last time without holding its events)."""
    window_s = _window_length(window_s)
    start, last = float(start), float(last)
    # the window bounds t0 + k w must rise by a step the times can hold up to the last (float64 seconds:
    # about 2.4e-7 s at 2**30 s, a clock since 1990 in seconds)
    if window_s < 2 * np.spacing(max(abs(start), abs(last))):
        t = max(abs(start), abs(last))
        raise EventsError(f"window length {window_s:.6g} s is below the resolution of the events' times "
                          f"(about {np.spacing(t):.3g} s at t = {t} s)")
    span = (last - start) / window_s
    if span >= MAX_WINDOWS:
        raise EventsError(f"window length {window_s:.6g} s makes {span:.3g} windows of the events' "
                          f"{last - start:.6g} s (at most {MAX_WINDOWS:,}); use a longer window")
    count = max(int(np.floor(span)) + 1, 1)
    # the quotient above is rounded: make the last window [start + (count-1) w, start + count w)
    # really hold the last event (half open), so no event is dropped and none ends up empty
    while start + count * window_s <= last:
        count += 1
    while count > 1 and start + (count - 1) * window_s > last:
        count -= 1
    return [(start + k * window_s, start + (k + 1) * window_s) for k in range(count)]


def _number(value, name: str, integer: bool = False) -> float | int:
    """``value`` as a float (an int where ``integer``); a TypeError naming ``name`` unless it is one real number
    (int, float, numpy scalar or 0-d array, another ``numbers.Real`` such as a Fraction; where ``integer``, an
    integer one). A string or None reached numpy's raw errors, an array its "truth value ... is ambiguous", True
    was taken as 1 and an index of 1.7 as 1."""
    if isinstance(value, int) and not isinstance(value, bool):  # (numpy holds no int beyond 64 bits)
        return value if integer else float(value)
    if not integer and isinstance(value, numbers.Real) and not isinstance(value, bool):  # (a Fraction: numpy's
        return float(value)  # object dtype, refused below as "no real number")
    try:
        ndim = np.ndim(value)
    except ValueError:  # (a ragged sequence)
        ndim = -1
    if ndim == 0 and np.asarray(value).dtype.kind in ("iu" if integer else "iuf"):
        return int(value) if integer else float(value)
    kind = type(value).__name__
    shown = (f"{value!r} ({kind})" if ndim == 0 else f"{kind} of shape {np.shape(value)}" if ndim > 0
             else f"a ragged {kind}")
    raise TypeError(f"{name} must be {'an integer' if integer else 'a real number'}, got {shown}")


def _time_bound(value, name: str) -> float:
    """:func:`_number` of a window bound in seconds, held to the readers' rule for times narrower than float64
    (:func:`_check_time_resolution`): an :class:`EventsError` where a float32 / float16 bound (a numpy scalar,
    or ``torch.tensor(t0)``, float32 by default) is over :data:`TIME_STEP_ERROR_S` from the next value of its
    dtype, a warning above :data:`TIME_STEP_WARN_S`. At 1.5e9 s a float32 bound is 128 s from the next: a
    window rounded to no duration, or one 128 s long that holds the events of 128 s, solved over 128 s."""
    t = _number(value, name)
    if isinstance(value, (int, float)):  # (a Python float is a float64)
        return t
    dtype = np.asarray(value).dtype  # (a 0-d value: _number refused any other)
    if dtype.kind == "f" and dtype.itemsize < 8 and np.isfinite(t):
        step = float(np.spacing(dtype.type(abs(t))))
        what = (f"{name} = {t!r} is {dtype}, whose values are {step:.3g} s apart there; pass it as a float64 "
                "(a Python float, or a float64 array's element)")
        time_resolution_rule(step, what, "the window's bounds are lost", 3)
    return t


def check_events(events, name: str = "events") -> None:
    """TypeError naming ``name`` unless ``events`` is an :class:`Events` (a raw array, or another library's
    event type, reached an attribute the solvers read: an AttributeError deep inside them)."""
    if not isinstance(events, Events):
        hint = " (convert it with cmax.events.from_structured, from_mvsec or from_arrays)" if isinstance(
            events, np.ndarray) else ""
        raise TypeError(f"{name} must be a cmax.events.Events, got {type(events).__name__}{hint}")


def check_window(events: Events, t0_s: float, t1_s: float, sensor_size: tuple[int, int]) -> None:
    """What a solver needs of its window, beyond what :class:`Events` guarantees: finite bounds; events
    inside them (up to 5 % of the window's length either side: a boundary event of an index convention);
    and, for events without a sensor size, coordinates on the ``sensor_size`` (H, W) the solver works on.
    Raises :class:`EventsError` naming the problem (TypeError for ``events`` that are no :class:`Events`, or bounds
    that are no real numbers; a float32 bound too coarse for its time, as :func:`_time_bound`)."""
    check_events(events)
    t0, t1 = _time_bound(t0_s, "t0_s"), _time_bound(t1_s, "t1_s")
    if not (np.isfinite(t0) and np.isfinite(t1)):
        raise EventsError(f"window bounds must be finite, got [{t0_s}, {t1_s}]")
    n = len(events)
    if n == 0 or not t1 > t0:  # no window: the solver flags it zero_duration
        return
    slack = 0.05 * (t1 - t0)
    first, last = float(events.t[0]), float(events.t[-1])
    if first < t0 - slack or last > t1 + slack:
        raise EventsError(f"the events span [{first!r}, {last!r}] s, outside the window [{t0!r}, {t1!r}] s: pass "
                          "the window's own events (Events.slice_time)")
    if events.sensor_size is None:  # the rule events with a sensor size are held to on construction
        h, w = int(sensor_size[0]), int(sensor_size[1])
        if _off_sensor(events.x, events.y, h, w):
            raise EventsError(f"event coordinates x in [{events.x.min()}, {events.x.max()}], y in [{events.y.min()}, "
                              f"{events.y.max()}] lie outside the solver's {h}x{w} sensor"
                              f"{_swapped_size_hint(events.x, events.y, h, w)}")


def normalised_time(t_s: np.ndarray, t0_s: float, t1_s: float) -> np.ndarray:
    """``(t - t0) / (t1 - t0)`` as float64: 0 at the window start, 1 at its end (bounds that are no real numbers:
    a TypeError; a float32 one, as :func:`check_window`)."""
    t0, t1 = _time_bound(t0_s, "t0_s"), _time_bound(t1_s, "t1_s")
    duration = t1 - t0
    if not duration > 0:
        raise EventsError(f"zero_duration: window [{t0_s}, {t1_s}] has no positive length")
    return (np.asarray(t_s, dtype=np.float64) - t0) / duration


def _validate(x, y, t, p, sensor_size) -> None:
    arrays = {"x": x, "y": y, "t": t, "p": p}
    dtypes = {"x": np.float32, "y": np.float32, "t": np.float64, "p": np.int8}
    n = None
    for name, arr in arrays.items():
        if not isinstance(arr, np.ndarray):
            raise EventsError(f"field {name!r} must be a numpy array, got {type(arr).__name__}")
        if arr.ndim != 1:
            raise EventsError(f"field {name!r} must be 1-D, got shape {arr.shape}")
        if arr.dtype != dtypes[name]:
            raise EventsError(f"field {name!r} must be {np.dtype(dtypes[name])}, got {arr.dtype} "
                              "(use cmax.events.from_arrays to convert)")
        if n is None:
            n = arr.shape[0]
        elif arr.shape[0] != n:
            raise EventsError(f"fields have different lengths: x has {n}, {name} has {arr.shape[0]}")
    for name in ("x", "y", "t"):
        if not np.all(np.isfinite(arrays[name])):
            bad = ~np.isfinite(arrays[name])
            first = int(np.argmax(bad))
            raise EventValuesError(f"field {name!r} holds {int(np.count_nonzero(bad))} NaN/inf value(s), the first "
                                   f"at index {first} of these {n} events ({name}[{first}] = "
                                   f"{float(arrays[name][first])}): drop those events (keep = np.isfinite({name})) "
                                   "or mend them")
    if n and not np.all((p == 1) | (p == -1)):
        raise EventValuesError("polarity must be -1 or +1 after conversion")
    if n and n > 1:
        steps = np.diff(t)
        back = steps < 0
        if back.any():
            first = int(np.argmax(back))
            raise EventValuesError(f"timestamps are not sorted: t[{first}]={float(t[first])!r} > "
                                   f"t[{first + 1}]={float(t[first + 1])!r} ({unsorted_note(steps, back)})")
    if sensor_size is not None:  # already two positive ints (_sensor_size)
        h, w = sensor_size
        if n:
            if _off_sensor(x, y, h, w):
                raise EventsError(
                    f"coordinates outside the sensor {h}x{w} (height x width): x in [{x.min()}, {x.max()}], "
                    f"y in [{y.min()}, {y.max()}]{_swapped_size_hint(x, y, h, w)}"
                )


def unsorted_note(steps: np.ndarray, back: np.ndarray | None = None) -> str:
    """How far times whose consecutive differences are ``steps`` go back (``back``: ``steps < 0``), and what to
    do: "3 of 999 steps go back in time, by at most 4e-06 s; sort the events by t (a stable sort, ...)". A
    sensor's timestamps can jitter back by a few microseconds (packets of its readout merged out of order);
    the windows are cut by time, so every reader refuses them rather than cut windows of the wrong events."""
    back = steps < 0 if back is None else back
    count = int(np.count_nonzero(back))
    return (f"{count} of {steps.size} steps go back in time, by at most {float(-steps[back].min()):.3g} s; sort "
            "the events by t, a stable sort keeping equal times in their order: i = np.argsort(t, kind='stable')")


def _off_sensor(x, y, h: int, w: int) -> bool:
    """Whether any coordinate lies off an h x w sensor. Coordinates are pixel centres: a rectified event
    may lie up to half a pixel outside."""
    return bool(x.min() < -0.5 or x.max() > w - 0.5 or y.min() < -0.5 or y.max() > h - 0.5)


def _swapped_size_hint(x, y, h: int, w: int) -> str:
    """Where coordinates off an ``h`` x ``w`` sensor lie on a ``w`` x ``h`` one: a hint that the size was given as
    (width, height) (a DAVIS 346's (346, 260) for its (260, 346)), else ``""``."""
    if h == w or _off_sensor(x, y, w, h):
        return ""
    return (f"; they fit a {w}x{h} sensor: a sensor size is (height, width), rows first: was it given as (width, "
            f"height)? (sensor_size=({w}, {h}); cmax solve --sensor-size {w} {h})")


def _convert_polarity(p) -> np.ndarray:
    p = np.asarray(p)
    if p.dtype == np.bool_:
        return np.where(p, 1, -1).astype(np.int8)
    if p.size == 0:
        return p.astype(np.int8)
    if not np.issubdtype(p.dtype, np.number) or np.issubdtype(p.dtype, np.complexfloating):
        raise EventsError(f"polarity has a non-numeric dtype {p.dtype}")
    if not np.all(np.isfinite(p)):
        raise EventValuesError("polarity holds NaN/inf")
    values = np.unique(p)
    if np.all(np.isin(values, (-1, 1))):
        return p.astype(np.int8)
    if np.all(np.isin(values, (0, 1))):
        return np.where(p > 0, 1, -1).astype(np.int8)
    raise EventValuesError(
        f"polarity values {values[:6].tolist()} are not one of the encodings bool, {{0, 1}} or {{-1, +1}}"
    )


#: Seconds per time unit (``time_unit`` of the readers).
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
#: The latest time, in seconds from 1970 (about the year 5100), that the guessed unit of times without one
#: (integers: microseconds, floats: seconds) may give: beyond it the times are in a finer unit, refused as
#: such (epoch nanoseconds read as microseconds are 1e11 s or more after 1973; a clock in microseconds or
#: seconds stays below it for 3,000 years).
MAX_GUESSED_TIME_S = 1e11
_PLAUSIBLE_TIME_S = 1e10  # (the year 2286: a reading in another unit that lands below it is suggested)
_YEAR_S = 365.25 * 86400.0


def default_time_unit(dtype) -> str | None:
    """The unit the readers take times of ``dtype`` in when no ``time_unit`` is given: ``"us"`` for integers,
    ``"s"`` for floats; None for timedelta64 (which carries its own unit) and what holds no times."""
    dtype = np.dtype(dtype)
    if dtype.kind == "m" or not np.issubdtype(dtype, np.number) or dtype.kind == "c":
        return None
    return "us" if np.issubdtype(dtype, np.integer) else "s"


def npz_time_dtype(path: str | Path) -> np.dtype:
    """The dtype of the ``t`` array of the ``.npz`` at ``path``, read from its header (the array itself is not
    read, except in the rare .npy format 3.0, or where the archive's member is ``t`` rather than ``t.npy``, which
    np.load, and so :func:`load_npz`, reads as well). Errors as :func:`load_npz`'s, naming the file."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            if "t.npy" in archive.namelist():  # (a member "t": np.load's below, not "missing array(s) ['t']")
                with archive.open("t.npy") as fh:
                    version = np.lib.format.read_magic(fh)
                    if version == (1, 0):
                        return np.lib.format.read_array_header_1_0(fh)[2]
                    if version == (2, 0):
                        return np.lib.format.read_array_header_2_0(fh)[2]
        with np.load(path, allow_pickle=False) as data:
            return data["t"].dtype
    except KeyError:
        raise EventsError(f"{path}: missing array(s) ['t']") from None
    except Exception as exc:  # OSError, zipfile.BadZipFile, ValueError, ...
        raise EventsError(f"{path}: cannot read as .npz ({type(exc).__name__}: {exc})") from exc


def _convert_time(t, time_unit: str | None) -> np.ndarray:
    t = np.asarray(t)
    if not np.issubdtype(t.dtype, np.number) or np.issubdtype(t.dtype, np.complexfloating):
        raise EventsError(f"time has a non-numeric dtype {t.dtype}" + (" (complex: a time is a real number)"
                                                                       if t.dtype.kind == "c" else ""))
    if t.dtype.kind == "m":  # timedelta64: numpy counts it an integer, but its values are in its own unit
        if time_unit is not None:
            raise EventsError(f"time is {t.dtype}, which carries its own unit: leave time_unit None (got "
                              f"{time_unit!r})")
        if np.datetime_data(t.dtype)[0] in ("generic", "Y", "M"):  # (no unit, or one of no fixed length)
            raise EventsError(f"time is {t.dtype}: a timedelta64 needs a unit of fixed length (s, ms, us, ns, ...)")
        return t / np.timedelta64(1, "s")  # (NaT: NaN, refused as such by Events)
    guessed = time_unit is None
    if guessed:
        time_unit = default_time_unit(t.dtype)
    scale = TIME_UNITS
    if time_unit not in scale:
        raise EventsError(f"unknown time unit {time_unit!r}; use one of {sorted(scale)}")
    # Integer microseconds: subtract nothing (absolute times stay absolute); float64 keeps
    # microsecond resolution for about 285 years of seconds.
    seconds = t.astype(np.float64) if time_unit == "s" else t.astype(np.float64) * scale[time_unit]
    if guessed:
        _check_guessed_unit(t, time_unit)
    return seconds


def _largest_magnitude(values) -> float | None:
    """The largest ``|v|`` of the finite ``values`` (None where none is), from their minimum and maximum: a
    whole file's times are read once more, not copied (a float64 copy, its absolute value and its finite part
    tripled the reading's memory, and took 20 times its time on integers)."""
    v = np.asarray(values)
    if v.size == 0:
        return None
    if v.dtype.kind in "iu":
        return max(abs(float(v.min())), abs(float(v.max())))
    with warnings.catch_warnings():  # (numpy's "All-NaN slice encountered")
        warnings.simplefilter("ignore", RuntimeWarning)
        lo, hi = float(np.nanmin(v)), float(np.nanmax(v))  # (NaN ignored, and nothing copied)
    if lo != lo:  # all NaN
        return None
    if abs(lo) == np.inf or abs(hi) == np.inf:  # (rare, refused elsewhere: the finite ones, the slow way)
        finite = np.abs(v[np.isfinite(v)].astype(np.float64))
        return float(finite.max()) if finite.size else None
    return max(abs(lo), abs(hi))


def _implausible(values, unit: str):
    """None, or where times ``values`` in ``unit`` reach beyond :data:`MAX_GUESSED_TIME_S` (NaN/inf ignored):
    (their largest magnitude in ``unit``, what that reaches, the coarsest finer unit they read plausibly in or
    None, what they reach in it)."""
    raw = _largest_magnitude(values)
    if raw is None or not raw * TIME_UNITS[unit] > MAX_GUESSED_TIME_S:
        return None
    latest = raw * TIME_UNITS[unit]
    years = latest / _YEAR_S
    reach = f"reach {latest:.3g} s, {f'{years:,.0f}' if years < 1e9 else f'{years:.3g}'} years after 1970"
    finer = [u for u, f in TIME_UNITS.items() if f < TIME_UNITS[unit] and raw * f <= _PLAUSIBLE_TIME_S]
    if not finer:
        return raw, reach, None, ""
    u = max(finer, key=TIME_UNITS.get)
    there = raw * TIME_UNITS[u]
    return raw, reach, u, f"as {u} they reach {there:.6g} s (the year {1970 + there / _YEAR_S:.0f})"


def implausible_time(values, unit: str) -> str | None:
    """Where times ``values`` in ``unit`` reach beyond :data:`MAX_GUESSED_TIME_S`: what they reach and in which
    finer unit they would be plausible ("reach 1.5e+15 s, 47,532,828 years after 1970; as us they reach
    1.5e+09 s (the year 2017)"), else None."""
    found = _implausible(values, unit)
    if found is None:
        return None
    _, reach, u, there = found
    return reach if u is None else f"{reach}; {there}"


#: A whole input's mean event rate (events/s) above which its times are taken to be in a coarser unit than they were
#: read in (seconds read as microseconds: a 0.1 s recording in 1e-7 s); the fastest event cameras peak near 1e9
MAX_EVENT_RATE = 1e10
#: ... and below which, over more than :data:`LONG_SPAN_S` seconds, in a finer one (microseconds stored as floats
#: and read as seconds: a 0.1 s recording of a million events spans 28 hours, at 10 events/s; a camera's own
#: noise gives more)
MIN_EVENT_RATE = 100.0
LONG_SPAN_S = 1e4
_RATE_MIN_EVENTS = 1000  # (fewer: no rule)


def _rate_problem(n: int, span_s: float) -> str | None:
    rate = (n - 1) / span_s
    if rate > MAX_EVENT_RATE:
        return f"more than any event camera records (over {MAX_EVENT_RATE:.0e})"
    if span_s > LONG_SPAN_S and rate < MIN_EVENT_RATE:
        return f"far fewer than any event camera records over {span_s / 3600:.3g} hours"
    return None


def implausible_rate(num_events: int, first_s: float, last_s: float, unit: str = "s") -> str | None:
    """Where ``num_events`` events (at least 1,000) from ``first_s`` to ``last_s`` (seconds, the times having been
    read in ``unit``) come at a mean rate no event camera gives (above :data:`MAX_EVENT_RATE` events/s, or below
    :data:`MIN_EVENT_RATE` over more than :data:`LONG_SPAN_S` s): what they span and the units they would fit
    ("46,372 events span 6e+04 s read as s, 0.773 events/s: far fewer than ...; as ms they span 60 s, ..."),
    else None. Times in a unit other than the one they were read in are otherwise unseen: every window's flow
    is then off by the units' ratio (a million, read as seconds for microseconds), and solved as ok."""
    n, span = int(num_events), float(last_s) - float(first_s)
    if n < _RATE_MIN_EVENTS or not (np.isfinite(span) and span > 0) or unit not in TIME_UNITS:
        return None
    problem = _rate_problem(n, span)
    if problem is None:
        return None
    raw = span / TIME_UNITS[unit]  # (the span in the unit read)
    fits = [f"as {u} they span {raw * f:.3g} s" for u, f in TIME_UNITS.items()
            if u != unit and _rate_problem(n, raw * f) is None]
    return (f"{n:,} events span {span:.3g} s read as {unit}, {(n - 1) / span:.3g} events/s: {problem}"
            + (f"; {', '.join(fits)}" if fits else ""))


def _check_guessed_unit(t: np.ndarray, unit: str) -> None:
    """An :class:`EventsError` where times read in the ``unit`` guessed for their dtype would lie beyond
    :data:`MAX_GUESSED_TIME_S` (integer nanoseconds read as microseconds: centuries past now), naming the
    finer unit they read plausibly in; the caller's ``time_unit`` is then needed."""
    found = _implausible(t, unit)
    if found is None:
        return
    raw, reach, u, there = found
    kind = "integers" if np.issubdtype(t.dtype, np.integer) else "floating-point times"
    hint = (f"; {there}: give the unit (time_unit={u!r}; cmax solve --time-unit {u})" if u is not None
            else "; give their unit (time_unit; cmax solve --time-unit)")
    raise EventsError(f"t: times up to {raw:.6g}, read as {unit} (the unit assumed for {kind}), {reach}: they are "
                      f"in another unit{hint}")


def from_arrays(x, y, t, p, sensor_size: tuple[int, int] | None = None, *,
                time_unit: str | None = None) -> Events:
    """Events from separate arrays, converting dtypes.

    Args:
        x, y: pixel coordinates (any real dtype).
        t: timestamps; integer arrays are taken as microseconds, floating ones as seconds, unless
            ``time_unit`` ("s", "ms", "us", "ns") says otherwise; timedelta64 ones in their own unit.
            Floating-point times narrower than float64 (float32, float16; ``torch.tensor`` of a list is
            float32) are held to the readers' rule: refused where they are over :data:`TIME_STEP_ERROR_S`
            apart at their largest value (an absolute clock: 128 s apart at 1.5e9 s), warned of over
            :data:`TIME_STEP_WARN_S`.
        p: polarity as bool, {0, 1} or {-1, +1}.
        sensor_size: (height, width), checked against the coordinates when given.
    """
    return _from_arrays(x, y, t, p, sensor_size, time_unit, check_resolution=True)


def _from_arrays(x, y, t, p, sensor_size, time_unit: str | None, check_resolution: bool) -> Events:
    """:func:`from_arrays`; ``check_resolution`` False for a reader that made the time-resolution check itself
    (naming its file)."""
    arrays = [np.asarray(a) for a in (x, y, t, p)]
    for name, arr in zip("xytp", arrays, strict=True):
        if arr.ndim != 1:
            hint = ""
            if arr.ndim == 2 and 1 in arr.shape:  # (a column or a row vector: one value per event all the same)
                hint = f" (a {'column' if arr.shape[1] == 1 else 'row'}: store or pass it flat, {name}.ravel())"
            raise EventsError(f"field {name!r} must be 1-D, got shape {arr.shape}{hint}")
    lengths = {len(a) for a in arrays}
    if len(lengths) != 1:
        raise EventsError(f"fields have different lengths: {[len(a) for a in arrays]}")
    for name, arr in zip("xy", arrays[:2], strict=True):
        if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.number) or arr.dtype.kind == "c":
            raise EventsError(f"field {name!r} has a non-numeric dtype {arr.dtype}"
                              + (" (complex: a coordinate is a real number)" if arr.dtype.kind == "c" else ""))
    if check_resolution:  # (float32 seconds of an absolute clock had collapsed into 128 s steps silently)
        _check_time_resolution(None, arrays[2], time_unit)
    xs = arrays[0].astype(np.float32)
    ys = arrays[1].astype(np.float32)
    ts = _convert_time(arrays[2], time_unit)
    ps = _convert_polarity(arrays[3])
    return Events(xs, ys, ts, ps, _sensor_size(sensor_size))


def _sensor_size(sensor_size, name: str = "sensor_size") -> tuple[int, int] | None:
    """``(height, width)`` as two ints, or None; anything but two positive whole numbers is an
    :class:`EventsError` naming the argument ``name`` (not truncated: (60, 80, 3) or (60.7, 80.2) are
    mistakes; nor read from strings or bools: ("60", "80"), (True, 80)). Shared by the image sizes of
    :mod:`cmax.volume` and :mod:`cmax.loss_kernels`."""
    if sensor_size is None:
        return None
    bad = EventsError(f"{name} must be (height, width), two positive integers, got {sensor_size!r}")
    try:
        entries = list(sensor_size)
    except TypeError:
        raise bad from None
    no_size = (str, bytes, bool, np.bool_)  # (float() read "26" as a 2 x 6 sensor, and b"26" is 50 x 54)
    if isinstance(sensor_size, (str, bytes)) or any(isinstance(v, no_size) for v in entries):
        raise bad
    try:
        values = [float(v) for v in entries]
    except (TypeError, ValueError):
        raise bad from None
    if len(values) != 2 or not all(np.isfinite(v) and v >= 1 and v == round(v) for v in values):
        raise bad
    return int(values[0]), int(values[1])


def _whole_size(size) -> tuple[int, int] | None:
    """:func:`_sensor_size`'s ``(height, width)`` of two positive whole numbers, or None for anything else (None
    too): for the callers that raise their own error (a camera's, an image size's)."""
    try:
        return None if size is None else _sensor_size(size)
    except EventsError:
        return None


def mvsec_shape_hint(shape) -> str:
    """``" (transposed: ...)"`` where ``shape`` is that of MVSEC's (N, 4) events stored as (4, N) (one row per
    field, N other than 4), else ``""``: for the errors that refuse the shape."""
    shape = tuple(shape)
    if len(shape) == 2 and shape[0] == 4 and shape[1] != 4:
        return f" (transposed: one row per field x, y, t, p; store its transpose, shape ({shape[1]}, 4))"
    return ""


def from_mvsec(array, sensor_size: tuple[int, int] | None = (260, 346)) -> Events:
    """Events from MVSEC's (N, 4) float64 layout: columns x, y, t [s], p in {-1, +1}. Times that read as
    seconds would lie beyond :data:`MAX_GUESSED_TIME_S` (epoch microseconds, say) are refused, as the MVSEC
    reader refuses them, naming the unit they fit."""
    a = np.asarray(array)
    if a.ndim != 2 or a.shape[1] != 4:
        hint = (" (a structured array: read it with from_structured)" if a.dtype.names is not None
                else mvsec_shape_hint(a.shape))
        raise EventsError(f"MVSEC events must have shape (N, 4) [x, y, t, p], got {a.shape}{hint}")
    if a.dtype.kind in "iuf":
        # (time_unit "s" is the layout's, so from_arrays makes no guess to check: epoch microseconds were taken as
        # seconds, 50 million years after 1970, every window a million times too long)
        note = implausible_time(a[:, 2], "s")
        if note is not None:
            raise EventsError(f"MVSEC events: t (column 2) {note}: the (N, 4) layout holds seconds; convert them, or "
                              "read the columns with from_arrays(x, y, t, p, time_unit=...)")
    return from_arrays(a[:, 0], a[:, 1], a[:, 2], a[:, 3], sensor_size, time_unit="s")


def from_structured(array, sensor_size: tuple[int, int] | None = None, *,
                    time_unit: str | None = None) -> Events:
    """Events from a structured array with fields x, y, t, p (tonic, DSEC, aedat layouts), or from columns by
    name: a mapping of arrays (a dict, a pandas DataFrame, an h5py group such as a DSEC file's ``events``).

    Integer ``t`` is taken as microseconds unless ``time_unit`` says otherwise; polarity may be bool,
    {0, 1} or {-1, +1}. Fields named ``timestamp`` / ``polarity`` are accepted as aliases.
    """
    if not isinstance(array, np.ndarray) and callable(getattr(array, "keys", None)):
        # (a dict, DataFrame or h5py group was read by np.asarray as one object, or a DataFrame as a 2-D array of
        # its columns in their own order: "a plain array", with from_mvsec's fixed x, y, t, p order suggested)
        names = tuple(str(k) for k in array.keys())
        what, get = "columns", lambda name: np.asarray(array[name])
    else:
        a = np.asarray(array)
        names = a.dtype.names
        if names is None:
            raise EventsError("expected a structured array with fields x, y, t, p, or a mapping of them (a dict, "
                              f"a DataFrame); got a plain array of dtype {a.dtype} (use from_mvsec for MVSEC's "
                              "(N, 4) arrays, columns x, y, t, p)")
        what, get = "structured array", lambda name: a[name]
    aliases = {"t": ("t", "timestamp", "ts"), "p": ("p", "polarity", "pol"), "x": ("x",), "y": ("y",)}
    fields = {}
    for key, options in aliases.items():
        found = [o for o in options if o in names]
        if not found:
            raise EventsError(f"{what} lack{'s' if what == 'structured array' else ''} field {key!r} (has "
                              f"{list(names)})")
        fields[key] = get(found[0])
    return from_arrays(fields["x"], fields["y"], fields["t"], fields["p"], sensor_size, time_unit=time_unit)


def load_npz(path: str | Path, sensor_size: tuple[int, int] | None = None, *,
             time_unit: str | None = None) -> Events:
    """Events from an ``.npz`` holding arrays t, x, y, p (integer t = microseconds).

    When ``sensor_size`` is None, a ``sensor_size`` / ``height`` + ``width`` entry in the file is used
    if present; a ``sensor_size`` given that differs from it is used, with a warning naming both (the rule of
    DSEC's reader, :class:`cmax.dsec.DsecEvents`).
    """
    path = _regular_file(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as exc:
        raise EventsError(f"{path}: cannot read ({exc})") from exc
    if head[:2] != b"PK":  # every .npz is a zip archive; np.load would try anything else as a pickle
        raise EventsError(f"{path}: not an .npz file (a zip archive of the arrays t, x, y, p); "
                          + ("it is empty" if not head else f"it starts with {head!r}"))
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in "txyp" if k not in data.files]
            if missing:
                raise EventsError(f"{path}: missing array(s) {missing} (has {data.files}){_npz_layout_hint(data)}")
            arrays = {k: data[k] for k in "txyp"}
            stored, where = None, None
            try:
                if "sensor_size" in data.files:
                    where = "the sensor_size entry"
                    stored = _npz_sensor_size(path, where, data["sensor_size"])
                elif "height" in data.files and "width" in data.files:
                    where = "the height and width entries"
                    stored = _npz_sensor_size(path, where,
                                              np.concatenate([np.ravel(data["height"]), np.ravel(data["width"])]))
            except EventsError:
                if sensor_size is None:
                    raise
                stored = None  # (a bad entry that the size given replaces: used as before, unsaid)
            if sensor_size is None:
                sensor_size = stored
            else:
                _given_size_differs(path, sensor_size, stored, where)
    except EventsError:
        raise
    except Exception as exc:  # zipfile.BadZipFile, EOFError, ValueError, ...
        raise EventsError(f"{path}: cannot read as .npz ({type(exc).__name__}: {exc})") from exc
    _check_time_resolution(path, arrays["t"], time_unit)
    try:
        return _from_arrays(arrays["x"], arrays["y"], arrays["t"], arrays["p"], sensor_size, time_unit,
                            check_resolution=False)
    except EventsError as exc:
        raise EventsError(f"{path}: {exc}") from exc


def _npz_layout_hint(data) -> str:
    """How to read an ``.npz`` (``data``, the open np.load) that lacks some of the arrays t, x, y, p but holds the
    events in another common layout: one structured array of fields x, y, t, p (tonic's), one (N, 4) array (MVSEC's
    x, y, t, p columns), or the columns under :func:`from_structured`'s aliases (``ts``, ``polarity``); else ``""``."""
    names = list(data.files)
    aliases = {"t": ("t", "timestamp", "ts"), "p": ("p", "polarity", "pol"), "x": ("x",), "y": ("y",)}
    if all(any(o in names for o in options) for options in aliases.values()):
        return ("; it holds them under other names: rename them t, x, y, p, or read it with "
                "cmax.events.from_structured(np.load(path))")
    for name in names:
        try:
            a = data[name]
        except Exception:  # (an array np.load cannot read: the layout is not this one)
            continue
        fields = a.dtype.names or ()
        if a.ndim == 1 and all(any(o in fields for o in options) for options in aliases.values()):
            return (f"; {name!r} is a structured array of the events' fields: read it with "
                    f"cmax.events.from_structured(np.load(path)[{name!r}]), or store its fields as arrays t, x, y, p")
        if a.ndim == 2 and a.shape[1] == 4 and a.dtype.kind in "iuf":
            return (f"; {name!r} is an (N, 4) array: if its columns are x, y, t [s], p (MVSEC's layout), read it with "
                    f"cmax.events.from_mvsec(np.load(path)[{name!r}]), or store them as arrays t, x, y, p")
    return ""


def _given_size_differs(path, given, stored, where: str | None) -> None:
    """A warning where the ``sensor_size`` given differs from the one the event file states (``stored``, in
    ``where``), which is then not used: said, as DSEC's reader says it (``cmax solve --sensor-size`` on an .npz or
    a .txt replaced the file's own without a word)."""
    if stored is None:
        return
    try:
        h, w = (int(v) for v in given)
    except (TypeError, ValueError):  # (a bad size: from_arrays names it)
        return
    if (h, w) != tuple(int(v) for v in stored):
        say = "say" if where.endswith("entries") else "says"
        warnings.warn(f"{path}: sensor size {h} x {w} (H x W) given, but {where} {say} {stored[0]} x {stored[1]}; "
                      f"using {h} x {w}", stacklevel=3)


def _regular_file(path) -> Path:
    """``path`` as a Path, or an :class:`EventsError` where it is missing or no regular file (a folder, or a
    named pipe, whose read would wait for a writer)."""
    path = Path(path)
    if not path.exists():
        raise EventsError(f"{path}: no such file")
    if not path.is_file():
        raise EventsError(f"{path}: not a regular file")
    return path


#: Names of event text files (:func:`load_txt`), compared in lower case.
TXT_SUFFIXES = (".txt", ".txt.gz")
_TXT_SCAN_LINES = 1000  # (comment lines read before the first event's, at most, to find the layout)


def is_event_text(path) -> bool:
    """Whether ``path`` is named as an event text file (``.txt`` or ``.txt.gz``)."""
    return str(path).lower().endswith(TXT_SUFFIXES)


def _open_text(path: Path):
    """``path`` opened as UTF-8 text (a byte-order mark, which some Windows editors write, skipped), through gzip
    where its name ends ``.gz`` in any case (numpy's own decompression of a name passed to it looks at a
    lower-case suffix only: "EVENTS.TXT.GZ" was read as text)."""
    if str(path).lower().endswith(".gz"):
        return gzip.open(path, "rt", encoding="utf-8-sig", errors="strict")
    return open(path, encoding="utf-8-sig", errors="strict")


def _txt_layout(path: Path) -> tuple[int, tuple[int, int] | None, bool, str | None]:
    """``(skip, header_size, integer_times, delimiter)`` of an event text file: the lines before its first event
    (comments and the optional ``width height`` line), the (height, width) that line states, whether the first
    event's time is written as an integer (no decimal point or exponent), and "," where that event's values are
    separated by commas (None: whitespace). An :class:`EventsError` naming the file and
    line where the layout is none of :func:`load_txt`'s."""
    size = None
    try:
        with _open_text(path) as fh:
            for k, line in enumerate(fh):
                if k >= _TXT_SCAN_LINES:  # (not "no events": the file goes on past the lines looked at)
                    raise EventsError(f"{path}: no event 't x y p' in its first {_TXT_SCAN_LINES} lines (comments, "
                                      "blank lines and the sensor size line only); put the events after at most "
                                      f"{_TXT_SCAN_LINES - 1} such lines")
                tokens = line_tokens(line)
                if not tokens:
                    continue
                if len(tokens) == 2 and size is None and all(t.isdigit() for t in tokens):
                    size = (int(tokens[1]), int(tokens[0]))  # (the line reads "width height")
                    if min(size) < 1:
                        raise EventsError(f"{path}: line {k + 1}: the sensor size line {line.strip()!r} must give "
                                          "a positive width and height")
                    continue
                if len(tokens) != 4:
                    raise EventsError(f"{path}: line {k + 1}: expected an event 't x y p' (4 values), got "
                                      f"{len(tokens)}: {line.strip()[:80]!r}")
                return k, size, not any(c in tokens[0] for c in ".eEnN"), "," if "," in line.split("#", 1)[0] else None
    except EventsError:
        raise
    except (OSError, EOFError, UnicodeDecodeError, ValueError) as exc:  # (gzip.BadGzipFile is an OSError)
        raise EventsError(f"{path}: cannot read as an event text file ({type(exc).__name__}: {exc})") from exc
    return -1, size, False, None  # no event line


def _bad_txt_line(path: Path, skip: int, integer_times: bool, delimiter: str | None) -> tuple[int, str] | None:
    """``(line number, text)`` (from 1, in the file) of the first event line after the first ``skip`` lines that
    is not four values of :func:`load_txt`'s types, for the message of numpy's error; None where every one is
    (numpy refused the file for another reason) or the file cannot be read again."""
    try:
        with _open_text(path) as fh:
            for k, line in enumerate(fh):
                body = line.split("#", 1)[0]
                if k < skip or not body.strip():
                    continue
                tokens = [t.strip() for t in body.split(delimiter)]
                try:
                    if len(tokens) != 4:
                        raise ValueError
                    (int if integer_times else float)(tokens[0])
                    for token in tokens[1:]:
                        float(token)
                except ValueError:
                    return k + 1, line.strip()
    except (OSError, EOFError, ValueError):
        return None
    return None


def txt_time_dtype(path: str | Path) -> np.dtype:
    """The dtype :func:`load_txt` reads the file's times in: int64 where its first event's time is written as an
    integer, else float64 (what decides their default unit, :func:`default_time_unit`). Reads only the lines up
    to the first event."""
    path = _regular_file(path)
    return np.dtype(np.int64 if _txt_layout(path)[2] else np.float64)


def load_txt(path: str | Path, sensor_size: tuple[int, int] | None = None, *,
             time_unit: str | None = None) -> Events:
    """Events from a text file of one event per line, ``t x y p`` (the layout of the Event Camera Dataset's
    ``events.txt``, Mueggler et al. 2017, which ESIM and rpg_e2vid also write).

    Values are separated by whitespace or commas; text after ``#`` is a comment. An optional line of two
    integers before the first event is the sensor's ``width height`` (rpg_e2vid's header), used when
    ``sensor_size`` is None (one given that differs from it is used, with a warning). Times written as integers
    (the first event's has no decimal point or exponent) are read exactly as int64 and taken as microseconds,
    others as float64 seconds, unless ``time_unit`` says otherwise (the rule of :func:`load_npz`); polarity as
    {0, 1} or {-1, +1}. A name ending ``.gz`` is read through gzip. A file with no event line gives no events.
    """
    path = _regular_file(path)
    skip, header_size, integer_times, delimiter = _txt_layout(path)
    if sensor_size is None:
        sensor_size = header_size
    else:
        _given_size_differs(path, sensor_size, header_size, "its 'width height' first line")
    if skip < 0:
        empty = np.zeros(0)
        return from_arrays(empty, empty, empty, empty, sensor_size, time_unit=time_unit)
    # (x, y as float32, the type Events keeps them in; p too: 20 bytes an event rather than 32)
    dtype = np.dtype([("t", np.int64 if integer_times else np.float64), ("x", np.float32), ("y", np.float32),
                      ("p", np.float32)])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # (numpy's "input contained no data")
            with _open_text(path) as fh:
                rows = np.loadtxt(fh, dtype=dtype, comments="#", delimiter=delimiter, skiprows=skip, ndmin=1)
    except (OSError, EOFError, UnicodeDecodeError) as exc:  # (UnicodeDecodeError is a ValueError: first)
        raise EventsError(f"{path}: cannot read as an event text file ({type(exc).__name__}: {exc})") from exc
    except ValueError as exc:
        hint = (" (times were read as integers, as the first event's is written: write every time alike)"
                if integer_times and "int64" in str(exc) else "")
        text = str(exc).split("; use `usecols`")[0].rstrip(".")  # (numpy's hint is for its own callers)
        line = _bad_txt_line(path, skip, integer_times, delimiter)
        if line is not None:  # (numpy's "row" counts the rows after the first event's, from 0 or 1 by message)
            text = re.sub(r" at row \d+(, column \d+)?$", "", text)
        where = "" if line is None else f"line {line[0]}: "
        quoted = "" if line is None else f": {line[1][:80]!r}"
        raise EventsError(f"{path}: {where}not events 't x y p' (numpy: {text}){hint}{quoted}") from exc
    try:
        return from_arrays(rows["x"], rows["y"], rows["t"], rows["p"], sensor_size, time_unit=time_unit)
    except EventsError as exc:
        raise EventsError(f"{path}: {exc}") from exc


def load_event_file(path: str | Path, sensor_size: tuple[int, int] | None = None, *,
                    time_unit: str | None = None) -> Events:
    """Events from an event file by its name: :func:`load_txt` for ``.txt`` / ``.txt.gz``, else
    :func:`load_npz`."""
    reader = load_txt if is_event_text(path) else load_npz
    return reader(path, sensor_size, time_unit=time_unit)


def event_file_time_dtype(path: str | Path) -> np.dtype:
    """The dtype of an event file's times as its reader takes them (:func:`txt_time_dtype`,
    :func:`npz_time_dtype`), which sets their default unit."""
    return txt_time_dtype(path) if is_event_text(path) else npz_time_dtype(path)


#: float times narrower than float64 more than this far apart (s) at their largest value are refused, more than
#: :data:`TIME_STEP_WARN_S` warned about (an absolute clock in float32 seconds: 128 s apart at 1.5e9 s)
TIME_STEP_ERROR_S = 1e-3
TIME_STEP_WARN_S = 1e-6


def time_resolution_rule(step_s: float, what: str, lost: str, stacklevel: int, refuse=None,
                         warn_prefix: str = "") -> None:
    """The rule for times narrower than float64 whose values are ``step_s`` seconds apart: ``refuse(f"{what}
    ({lost})")`` raised (default :class:`EventsError`) above :data:`TIME_STEP_ERROR_S`, a warning ``f"{warn_prefix}
    {what} for microsecond timing"`` above :data:`TIME_STEP_WARN_S` (``stacklevel`` as the caller's own
    ``warnings.warn`` would take it). One rule for the event readers, the window bounds and the torch volume."""
    if step_s > TIME_STEP_ERROR_S:
        raise (EventsError if refuse is None else refuse)(f"{what} ({lost})")
    if step_s > TIME_STEP_WARN_S:
        warnings.warn(f"{warn_prefix}{what} for microsecond timing", stacklevel=stacklevel + 1)


def float_time_step(dtype, ends, scale: float = 1.0) -> tuple[float, float]:
    """``(t_max, step_s)``: the largest finite ``|end|`` of times stored as the float ``dtype`` (in units of
    ``scale`` seconds) and the spacing of that dtype there, in seconds (0 without a finite end)."""
    ends = np.abs(np.asarray(ends, dtype=np.float64))
    ends = ends[np.isfinite(ends)]
    t_max = float(ends.max()) if ends.size else 0.0
    return t_max, float(np.spacing(np.dtype(dtype).type(t_max))) * float(scale)


def _check_time_resolution(path: Path | None, t: np.ndarray, time_unit: str | None) -> None:
    """The rule :class:`cmax.mvsec.MvsecData` holds its files to, for an ``.npz``'s (``path``; None: arrays
    given to :func:`from_arrays`) floating-point ``t`` narrower than float64: an :class:`EventsError` where its
    values are over :data:`TIME_STEP_ERROR_S` apart at its largest time (every event in one window of no
    duration), a warning above :data:`TIME_STEP_WARN_S`."""
    if not (t.dtype.kind == "f" and t.dtype.itemsize < 8 and t.size):
        return
    scale = TIME_UNITS.get("s" if time_unit is None else time_unit)
    if scale is None:  # (an unknown unit: from_arrays names it)
        return
    t_max, step = float_time_step(t.dtype, [t.min(), t.max()], scale)
    what = (f"t: times stored as {t.dtype} are {step:.3g} s apart at t = {t_max:.6g}"
            f"{'' if time_unit in (None, 's') else ' ' + time_unit}; store them as float64 seconds or integer "
            "microseconds")
    where = "" if path is None else f"{path}: "
    time_resolution_rule(step, where + what, "the windows' event timing is lost", 3 if path is not None else 4)


def _npz_sensor_size(path: Path, what: str, value: np.ndarray) -> tuple[int, int]:
    """The (height, width) a :func:`load_npz` file states in ``what``: two positive whole numbers (not truncated,
    no strings or bools), else an :class:`EventsError` naming the file."""
    a = np.asarray(value)
    if a.shape == (2,) and a.dtype != np.bool_ and np.issubdtype(a.dtype, np.number):
        try:
            return _sensor_size(a)
        except EventsError:
            pass
    shown = repr(a.tolist()) if a.size <= 6 else f"an array of shape {a.shape}"
    raise EventsError(f"{path}: {what} must give the sensor's (height, width) as two positive integers, got "
                      f"{shown} ({a.dtype})")


def distinct_pixels(events: Events, width: int, enough: int) -> int:
    """Distinct pixels (integer parts of ``x``, ``y`` on a sensor ``width`` wide) the events fall on: the
    count of a stride subsample of about 8 ``enough`` events where that reaches ``enough``, else the exact count
    of all events (the solvers' hot-pixel test: cheap on every ordinary window)."""
    n = len(events)
    stride = max(1, n // max(8 * enough, 1))
    for step in ((stride, 1) if stride > 1 else (1,)):
        idx = events.y[::step].astype(np.int64) * width + events.x[::step].astype(np.int64)
        count = int(np.unique(idx).shape[0])
        if count >= enough:
            return count
    return count


def without_hot_pixels(events: Events, width: int, factor: float) -> Events:
    """The events less those of hot pixels: pixels holding more than ``factor`` times the mean count of the
    pixels the window's events fall on (integer parts of ``x``, ``y`` on a sensor ``width`` wide; ``factor``
    0: off, the events as given).

    A pixel that fires regardless of the scene is no motion's image, yet it dominated the timestamp loss: one
    such pixel holding 5 % of a simulated 30 ms window's events (346 x 260) made the patch solver return zero
    flow, and one with 50 % made the egomotion solvers call the window ``no_motion``; without its events the
    same window was solved as before. An ordinary window's busiest pixel holds 4-8 times the mean (the
    simulator's windows and ``tests/data/davis346_sample.npz``'s), so the solvers' default (50) leaves such
    windows as they are. A window whose events all fall on a few pixels keeps them (each holds about the mean)
    and is flagged ``too_few_pixels`` by the solvers as before.
    """
    n = len(events)
    if not factor > 0 or n == 0:
        return events
    idx = events.y.astype(np.int64) * int(width) + events.x.astype(np.int64)
    counts = np.bincount(idx)
    active = int(np.count_nonzero(counts))
    hot = counts > factor * (n / active)
    if not hot.any():
        return events
    keep = ~hot[idx]
    return Events(events.x[keep], events.y[keep], events.t[keep], events.p[keep], events.sensor_size)

