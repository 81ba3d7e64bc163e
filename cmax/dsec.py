"""DSEC event files (Gehrig et al., RA-L 2021): a lazy reader for ``cmax solve`` and ``cmax info``.

The layout (dsec.ifi.uzh.ch, "Data Format"): one HDF5 file per sequence and camera, ``events.h5``, with

* ``events/x``, ``events/y``: pixel column and row (uint16; the sensor is 480 x 640, not stored in the file);
* ``events/t``: time in microseconds, relative to ``t_offset``;
* ``events/p``: polarity 0 / 1;
* ``t_offset``: microseconds to add to ``t`` to put the events on the images' clock (0 where absent);
* ``ms_to_idx``: the first event index at each millisecond (not needed here, so not read).

This toolkit's addition, not DSEC's: an attribute ``sensor_size`` = ``[H, W]`` (two positive integers) of the
``events`` group, written by ``cmax convert --to dsec`` (:func:`eval.export.export_dsec`) for a sequence of any
sensor (the simulator's 260 x 346, say). :class:`DsecEvents` takes the sensor size from it where none is given,
and DSEC's 480 x 640 (:data:`DSEC_SENSOR_SIZE`) for a file without it (DSEC's own); an explicit size that
differs from the attribute's is used, with a warning.

Beside it (the same page): ``rectify_map.h5``, whose ``rectify_map`` (H, W, 2) float gives each raw pixel's
rectified position (``rectify_map[y, x] = (x_rect, y_rect)``), read by :func:`read_rectify_map`; and, for the
optical-flow benchmark, the windows the flow is given (or asked) for: ``forward_timestamps.txt`` (training
sequences, ``from_timestamp_us, to_timestamp_us`` per line) or the test sequences' ``<sequence>.csv``
(``from_timestamp_us, to_timestamp_us, file_index``), microseconds on the images' clock, read by
:func:`read_window_spans`.

DSEC compresses the arrays with Blosc/ZSTD, an HDF5 filter h5py does not have by itself: the
``hdf5plugin`` package registers it on import, which :class:`DsecEvents` does where it is installed (a file
the filter is missing for is refused with that advice). Instances pickle as (path, sensor_size) and reopen
the file in the receiving process, as :class:`cmax.mvsec.MvsecData` does, so ``--jobs`` copies no events.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ._text import token_lines
from .events import Events, EventsError, _number, _sensor_size, from_arrays, implausible_time, time_windows
from .mvsec import LazyHdf5

__all__ = ["DSEC_SENSOR_SIZE", "SENSOR_SIZE_ATTR", "DsecEvents", "DsecFormatError", "WindowSpans", "is_dsec_events",
           "is_dsec_file", "read_rectify_map", "read_window_spans"]

#: (H, W) of DSEC's event cameras (Prophesee Gen3.1, VGA).
DSEC_SENSOR_SIZE = (480, 640)
#: The attribute of the ``events`` group holding the sensor's ``[H, W]``: this toolkit's addition to DSEC's
#: layout (module docstring), written by :func:`eval.export.export_dsec`.
SENSOR_SIZE_ATTR = "sensor_size"
_KEYS = ("x", "y", "t", "p")
_CHUNK = 1 << 23  # events read at once by the passes over a whole file (8M: 64 MB of float64 times)


class DsecFormatError(EventsError):
    """A DSEC event file that cannot be used as given; the message names the file and the key."""


def _register_filters() -> bool:
    """Import ``hdf5plugin`` where installed (it registers Blosc/ZSTD with HDF5); whether it was."""
    try:
        import hdf5plugin  # noqa: F401
    except ImportError:
        return False
    return True


def is_dsec_events(f: h5py.File) -> bool:
    """Whether an open HDF5 file has DSEC's event layout (a group ``events`` with datasets x, y, t, p)."""
    group = f.get("events")
    return isinstance(group, h5py.Group) and all(isinstance(group.get(k), h5py.Dataset) for k in _KEYS)


def is_dsec_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a regular file that opens as HDF5 with DSEC's event layout (:func:`is_dsec_events`);
    False for anything else, unreadable files and named pipes included (h5py's open would wait for a writer)."""
    path = Path(path)
    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as f:
            return is_dsec_events(f)
    except (OSError, ValueError):
        return False


class DsecEvents(LazyHdf5):
    """Lazy reader of a DSEC ``events.h5`` (module docstring): an event source for :mod:`cmax.driver`.

    Args:
        path: the file.
        sensor_size: (H, W); default the file's ``events`` attribute ``sensor_size`` where it has one (this
            toolkit's addition: module docstring), else :data:`DSEC_SENSOR_SIZE` (DSEC's files store none); an
            explicit one that differs from the attribute's is used, with a warning naming both. Checked against
            the coordinates of every window read.

    Raises:
        DsecFormatError: missing or unreadable file, a missing key, arrays of different lengths or of no
            numeric type, times that are not integers (the format's microseconds) or that lie centuries past now read
            as microseconds (nanoseconds, say), a ``sensor_size`` attribute
            that is not two positive integers, a compression filter h5py lacks here; raised when the file is
            opened (:attr:`sensor_size` opens it where no size was given).
    """

    def __init__(self, path: str | os.PathLike, sensor_size: tuple[int, int] | None = None,
                 _warned: bool = False) -> None:
        self.path = Path(path)
        self._requested_size = _sensor_size(sensor_size)
        self._stored_size: tuple[int, int] | None = None
        self._warned = _warned  # (a size differing from the file's: warned once, not again by each worker)
        self._file: h5py.File | None = None
        self._n = 0
        self._offset_us = 0

    @property
    def sensor_size(self) -> tuple[int, int]:
        """(H, W): the one given, else the file's ``sensor_size`` attribute, else :data:`DSEC_SENSOR_SIZE`."""
        if self._requested_size is not None:
            return self._requested_size
        return self.stored_sensor_size or DSEC_SENSOR_SIZE

    @property
    def stored_sensor_size(self) -> tuple[int, int] | None:
        """The file's ``events`` attribute ``sensor_size`` as (H, W), or None where it has none (DSEC's own files)."""
        self.open()
        return self._stored_size

    error = DsecFormatError

    def open(self) -> DsecEvents:
        """Open and check the file (done on first use; the Blosc filter registered first where
        ``hdf5plugin`` is installed). Returns self."""
        if self._file is None:
            _register_filters()
        return super().open()

    # -- pickling ------------------------------------------------------------------------------------------

    def __getstate__(self) -> dict:
        return {"path": str(self.path), "sensor_size": self._requested_size, "warned": self._warned}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"], state["sensor_size"], state.get("warned", False))

    def __repr__(self) -> str:
        return f"DsecEvents({str(self.path)!r})"

    def _check(self, f: h5py.File) -> None:
        if not is_dsec_events(f):
            group = f.get("events")
            has = sorted(group.keys()) if isinstance(group, h5py.Group) else sorted(f.keys())
            raise DsecFormatError(f"{self.path}: not a DSEC event file (needs datasets events/x, events/y, "
                                  f"events/t, events/p; {'events has' if isinstance(group, h5py.Group) else 'has'} "
                                  f"{has})")
        lengths = {}
        for k in _KEYS:
            ds = f["events"][k]
            if ds.ndim != 1:
                raise DsecFormatError(f"{self.path}: events/{k}: must be 1-D, got shape {ds.shape}")
            if ds.dtype.kind not in ("iu" if k == "t" else "iuf"):
                raise DsecFormatError(f"{self.path}: events/{k}: must be "
                                      f"{'integer microseconds' if k == 't' else 'numeric'}, got {ds.dtype}")
            lengths[k] = ds.shape[0]
        if len(set(lengths.values())) != 1:
            raise DsecFormatError(f"{self.path}: events/x, y, t, p have different lengths {lengths}")
        self._n = lengths["t"]
        offset = f.get("t_offset")
        if offset is not None:
            value = np.asarray(offset[()]) if isinstance(offset, h5py.Dataset) else None
            if value is None or value.size != 1 or value.dtype.kind not in "iu":
                raise DsecFormatError(f"{self.path}: t_offset: must be one integer (microseconds), got "
                                      f"{getattr(value, 'dtype', type(offset).__name__)} of shape "
                                      f"{getattr(value, 'shape', '?')}")
            self._offset_us = int(value.ravel()[0])
        self._stored_size = self._read_stored_size(f["events"])
        if self._n:  # (the first read: where a compression filter is missing, it fails here, once)
            ends = np.concatenate([self._read_raw("t", i, i + 1, f) for i in (0, self._n - 1)])
            # times that are no microseconds (nanoseconds since 1970 written as t): every window's span a thousandth
            # of what was asked, its flow a thousand times too fast, unsaid (cmax.mvsec.seconds_problem's rule)
            note = implausible_time(ends.astype(np.int64) + self._offset_us, "us")
            if note is not None:
                raise DsecFormatError(f"{self.path}: events/t: times (plus t_offset) {note}: a DSEC file's "
                                      "t and t_offset are microseconds: write them in microseconds")

    def _read_stored_size(self, group: h5py.Group) -> tuple[int, int] | None:
        """The ``events`` group's ``sensor_size`` attribute (module docstring), checked; warns (once) where an
        explicit size differs from it."""
        if SENSOR_SIZE_ATTR not in group.attrs:
            return None
        value = np.asarray(group.attrs[SENSOR_SIZE_ATTR])
        if value.shape != (2,) or value.dtype.kind not in "iu" or not (value > 0).all():
            raise DsecFormatError(f"{self.path}: events attribute {SENSOR_SIZE_ATTR}: must be two positive integers "
                                  f"[H, W], got {value.tolist()!r} ({value.dtype})")
        stored = (int(value[0]), int(value[1]))
        if self._requested_size is not None and self._requested_size != stored and not self._warned:
            self._warned = True
            h, w = self._requested_size
            # stacklevel 4: the caller of open() (via LazyHdf5.open and _check)
            warnings.warn(f"{self.path}: sensor size {h} x {w} (H x W) given, but the file's events attribute "
                          f"{SENSOR_SIZE_ATTR} says {stored[0]} x {stored[1]}; using {h} x {w}", stacklevel=4)
        return stored

    def _read_raw(self, key: str, i0: int, i1: int, f: h5py.File | None = None) -> np.ndarray:
        f = f if f is not None else self.open()._file
        try:
            return f["events"][key][i0:i1]
        except OSError as exc:
            text = str(exc)
            if "filter" in text.lower() or "plugin" in text.lower():
                hint = (" (DSEC's files are compressed with Blosc/ZSTD: `pip install hdf5plugin` lets h5py read "
                        "them)" if not _register_filters() else "")
                raise DsecFormatError(f"{self.path}: events/{key}: compressed with a filter h5py cannot read "
                                      f"here{hint}: {text}") from exc
            raise DsecFormatError(f"{self.path}: events/{key}: cannot read (truncated or corrupt file): "
                                  f"{text}") from exc

    # -- the event source ---------------------------------------------------------------------------------

    @property
    def num_events(self) -> int:
        self.open()
        return self._n

    @property
    def t_offset_us(self) -> int:
        """The file's ``t_offset`` (0 where it has none)."""
        self.open()
        return self._offset_us

    def time_s(self, i: int) -> float:
        """The time of event ``i`` in seconds on the images' clock."""
        return float(self.seconds(self._read_raw("t", int(i), int(i) + 1))[0])

    def seconds(self, t_us: np.ndarray) -> np.ndarray:
        """The file's times ``t`` (microseconds before ``t_offset``) as float64 seconds on the images' clock."""
        return (np.asarray(t_us).astype(np.int64) + self._offset_us) * 1e-6

    def events(self, i0: int, i1: int) -> Events:
        """Events ``i0:i1`` (clipped to the file) as :class:`cmax.events.Events` on :attr:`sensor_size`;
        invalid rows are an :class:`EventsError` naming the file and the range."""
        n = self.num_events
        i0 = min(max(int(i0), 0), n)
        i1 = min(max(int(i1), i0), n)
        x, y, t, p = (self._read_raw(k, i0, i1) for k in _KEYS)
        try:
            return from_arrays(x, y, self.seconds(t), p, self.sensor_size, time_unit="s")
        except EventsError as exc:
            hint = (f" (the sensor is taken to be DSEC's, {self.sensor_size[0]} x {self.sensor_size[1]}: give the "
                    "file's size, cmax solve --sensor-size H W)" if self._requested_size is None
                    and self._stored_size is None and "sensor" in str(exc) else "")
            raise DsecFormatError(f"{self.path}: events rows [{i0}, {i1}): {exc}{hint}") from exc

    def _times(self):
        """``(start_index, seconds)`` of the file's times, a chunk at a time, each checked to be in order
        (with the chunk before)."""
        last = None
        for i0 in range(0, self.num_events, _CHUNK):
            t = self._read_raw("t", i0, min(i0 + _CHUNK, self._n)).astype(np.int64)
            steps = np.diff(t) if last is None else np.diff(np.concatenate([[last], t]))
            if steps.size and steps.min() < 0:
                k = int(np.argmax(steps < 0)) + (i0 if last is None else i0 - 1)
                raise DsecFormatError(f"{self.path}: events/t: not sorted (event {k + 1} is earlier than "
                                      f"event {k}); the windows are cut by time: sort the events by t (x, y, p "
                                      "alike), a stable sort")
            last = t[-1]
            yield i0, self.seconds(t)

    def windows_by_time(self, window_s: float) -> list[tuple[float, float, int, int]]:
        """Consecutive windows ``[t_first + k w, t_first + (k + 1) w)`` (``w = window_s``, the spans of
        :func:`cmax.events.time_windows`) with their event index ranges, as ``(t0_s, t1_s, e0, e1)``: one pass
        over the file's times, which also checks their order."""
        n = self.num_events
        if n == 0:
            return []
        return self.windows_at(time_windows(self.time_s(0), self.time_s(n - 1), window_s))

    def windows_at(self, spans) -> list[tuple[float, float, int, int]]:
        """The windows of the given ``(t0_s, t1_s)`` spans (seconds on the images' clock, each ``t0 < t1``; they
        may overlap or leave gaps) with the index ranges of their events ``t0 <= t < t1``, as ``(t0_s, t1_s, e0,
        e1)``: one pass over the file's times, which also checks their order."""
        spans = [(float(a), float(b)) for a, b in spans]
        if not spans:
            return []
        bounds = np.array([a for a, _ in spans] + [b for _, b in spans])
        index = np.zeros(bounds.shape[0], np.int64)
        for _, t in self._times():  # (searchsorted over the whole file, a chunk at a time)
            index += np.searchsorted(t, bounds, side="left")
        k = len(spans)
        return [(a, b, int(index[i]), int(index[k + i])) for i, (a, b) in enumerate(spans)]

    def windows_by_count(self, count: int) -> list[tuple[float, float, int, int]]:
        """Consecutive windows of ``count`` events (the last may be shorter), as ``(t0_s, t1_s, e0, e1)`` with
        the times of each window's first and last event (:func:`cmax.driver.windows_by_count`'s spans); ``count``
        an integer, else a TypeError (as :meth:`cmax.events.Events.windows_by_count`: int() took 2.5 as 2)."""
        count = _number(count, "count", integer=True)
        if count < 1:
            raise DsecFormatError(f"events per window must be >= 1, got {count}")
        out = []
        for i0, t in self._times():
            for e0 in range(-(-i0 // count) * count, i0 + t.shape[0], count):  # (the windows starting here)
                e1 = min(e0 + count, self._n)
                end = self.time_s(e1 - 1) if e1 > i0 + t.shape[0] else t[e1 - 1 - i0]
                out.append((float(t[e0 - i0]), float(end), e0, e1))
        return out


@dataclass(frozen=True)
class WindowSpans:
    """Windows read from a timestamp file (:func:`read_window_spans`): ``from_us``, ``to_us`` (K,) int64
    microseconds, ``file_index`` (K,) int64 or None (the test sequences' file names), ``lines`` (K,) the line
    each came from, ``path`` the file."""

    from_us: np.ndarray
    to_us: np.ndarray
    file_index: np.ndarray | None
    lines: tuple[int, ...]
    path: Path

    def __len__(self) -> int:
        return int(self.from_us.shape[0])

    def seconds(self) -> list[tuple[float, float]]:
        """The spans as ``(t0_s, t1_s)`` float seconds (the result file's ``t0_s`` / ``t1_s``)."""
        return [(int(a) * 1e-6, int(b) * 1e-6) for a, b in zip(self.from_us, self.to_us, strict=True)]


def read_window_spans(path: str | os.PathLike) -> WindowSpans:
    """The windows of a DSEC timestamp file (module docstring): lines ``from_us, to_us`` or ``from_us, to_us,
    file_index`` (whole numbers; commas or whitespace; ``#`` starts a comment, as the files' header line). A
    :class:`DsecFormatError` naming the file and line where a line holds another count of values or values that
    are not whole numbers (or beyond 64 bits, or a negative file_index), a window does not end after it starts,
    the lines mix the two layouts, or there is no window."""
    path = Path(path)
    rows, lines = [], []
    for number, tokens, line in token_lines(path, DsecFormatError):
        if len(tokens) not in (2, 3) or (rows and len(tokens) != len(rows[0])):
            want = f"{len(rows[0])} values, as the lines before" if rows else "2 or 3 values"
            raise DsecFormatError(f"{path}: line {number}: expected 'from_timestamp_us, to_timestamp_us[, "
                                  f"file_index]' ({want}), got {len(tokens)}: {line.strip()[:80]!r}")
        try:
            values = [int(v) for v in tokens]
        except ValueError:
            raise DsecFormatError(f"{path}: line {number}: not whole numbers (microseconds): "
                                  f"{line.strip()[:80]!r}") from None
        if not all(-2**63 <= v < 2**63 for v in values):  # (np.int64's range: beyond it, a bare OverflowError)
            raise DsecFormatError(f"{path}: line {number}: a value beyond 64-bit integers: {line.strip()[:80]!r}")
        if len(values) == 3 and values[2] < 0:
            raise DsecFormatError(f"{path}: line {number}: file_index {values[2]} is negative (it names the PNG, "
                                  f"<file_index:06d>.png)")
        if values[1] <= values[0]:
            raise DsecFormatError(f"{path}: line {number}: the window ends at {values[1]} us, not after its start "
                                  f"{values[0]} us")
        rows.append(values)
        lines.append(number)
    if not rows:
        raise DsecFormatError(f"{path}: no window (lines 'from_timestamp_us, to_timestamp_us[, file_index]')")
    a = np.array(rows, dtype=np.int64)
    return WindowSpans(a[:, 0].copy(), a[:, 1].copy(), a[:, 2].copy() if a.shape[1] == 3 else None, tuple(lines),
                       path)


def read_rectify_map(path: str | os.PathLike, sensor_size: tuple[int, int] | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``(map_x, map_y)``, each (H, W) float64, from DSEC's ``rectify_map.h5`` (its dataset ``rectify_map``, (H, W,
    2): each raw pixel's rectified (x, y)), checked against ``sensor_size`` (H, W) where given. A
    :class:`DsecFormatError` naming the file and key where it is missing, of another shape, or not finite."""
    path = Path(path)
    if path.exists() and not path.is_file():  # (a named pipe: h5py's open waits for a writer, for ever)
        raise DsecFormatError(f"{path}: not a regular file")
    try:
        with h5py.File(path, "r") as f:
            ds = f.get("rectify_map")
            if not isinstance(ds, h5py.Dataset):
                raise DsecFormatError(f"{path}: no dataset rectify_map (DSEC's rectify_map.h5; has {sorted(f.keys())})")
            if ds.ndim != 3 or ds.shape[2] != 2 or ds.dtype.kind not in "iuf":
                raise DsecFormatError(f"{path}: rectify_map: must be (H, W, 2) numbers, got {ds.shape} {ds.dtype}")
            if 0 in ds.shape:  # (a damaged or foreign file: the map of no pixel)
                raise DsecFormatError(f"{path}: rectify_map: empty, shape {ds.shape} (must map every raw pixel: "
                                      "(H, W, 2) with H and W >= 1)")
            a = np.asarray(ds[()], dtype=np.float64)
    except OSError as exc:
        raise DsecFormatError(f"{path}: cannot read as HDF5 ({exc})") from exc
    if sensor_size is not None and tuple(a.shape[:2]) != tuple(int(v) for v in sensor_size):
        raise DsecFormatError(f"{path}: rectify_map is {a.shape[0]} x {a.shape[1]} (H x W), the events' sensor "
                              f"{sensor_size[0]} x {sensor_size[1]}")
    bad = ~np.isfinite(a).all(axis=2)
    if bad.any():
        y, x = np.argwhere(bad)[0]
        raise DsecFormatError(f"{path}: rectify_map holds NaN/inf at {int(bad.sum())} pixel(s) (the first at x = {x}, "
                              f"y = {y})")
    return a[..., 0].copy(), a[..., 1].copy()
