"""MVSEC ``<sequence>_data.hdf5`` files: a lazy reader and an atomic writer.

Layout (../shared/MVSEC.md section 1), per camera ``C`` in {left, right}:

==================================  ====================  =============================================
key                                 shape, dtype          meaning
==================================  ====================  =============================================
``davis/C/events``                  (N, 4) float64        columns x, y, t [s, absolute], p in {-1, +1}
``davis/C/image_raw``               (M, H, W) uint8       grayscale frames (lzf, chunk (1, H, W))
``davis/C/image_raw_ts``            (M,) float64          frame times [s]
``davis/C/image_raw_event_inds``    (M,) int64            ``searchsorted(t, ts) - 1``: the last event
                                                          before each frame (-1 before the first event)
``davis/C/imu``, ``imu_ts``         (K, 6), (K,) float64  ``[ax, ay, az, wx, wy, wz]`` (optional)
==================================  ====================  =============================================

Sequences hold hundreds of millions of events, so :class:`MvsecData` never reads a whole events
dataset: events are sliced by index and time lookups bisect the time column reading single values,
then one small block.

Window convention: a window ``[t0, t1)`` holds the events with ``t0 <= t < t1``, which are the indices
``searchsorted(t, t0) .. searchsorted(t, t1)``. With MVSEC's ``image_raw_event_inds`` (``inds``) the
window from frame ``i`` to frame ``j`` is therefore ``events[inds[i] + 1 : inds[j] + 1]``. (The slice
``events[inds[i]:inds[j]]`` suggested by the dataset's converters is the same window shifted by one
event: it holds the last event before frame ``i`` and misses the last one before frame ``j``.)
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import h5py
import numpy as np

from .atomic import atomic_path
from .events import (
    Events,
    EventsError,
    _number,
    _sensor_size,
    _time_bound,
    float_time_step,
    from_mvsec,
    implausible_time,
    mvsec_shape_hint,
    time_resolution_rule,
)

__all__ = [
    "DEFAULT_SENSOR_SIZE",
    "MvsecData",
    "MvsecFormatError",
    "seconds_problem",
    "write_mvsec_data",
]

DEFAULT_SENSOR_SIZE = (260, 346)
"""DAVIS 346 (height, width), used when a file has no ``image_raw`` to read the size from."""

_CAMERAS = ("left", "right")
_BISECT_BLOCK = 4096  # bisect on single values down to this many events, then read them at once


class MvsecFormatError(ValueError):
    """An MVSEC file that cannot be used as given; the message names the file and the key."""


def _group_key(camera: str, name: str) -> str:
    return f"davis/{camera}/{name}"


def seconds_problem(ends) -> str | None:
    """Why the times ``ends`` (a key's first and last) are not an MVSEC file's seconds, or None: they lie beyond
    :data:`cmax.events.MAX_GUESSED_TIME_S` read as seconds (microseconds stored, say: every window's timing would
    be a million times too long, its flow as much too slow). ``cmax solve`` refuses such events; ``cmax info``
    warns of them."""
    note = implausible_time(ends, "s")
    return None if note is None else f"times {note}: MVSEC files hold seconds"


def hdf5_kind(f: h5py.File) -> str | None:
    """What an open HDF5 file holds, for error messages: ``"cmax:<format>"`` (a cmax output, by its
    ``format`` attribute), ``"mvsec_data"`` (a camera group with ``events``), ``"mvsec_gt"`` (ground-truth
    keys and no events), or None."""
    fmt = f.attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode(errors="replace")
    if isinstance(fmt, str) and fmt:
        return f"cmax:{fmt}"
    davis = f.get("davis")
    if isinstance(davis, h5py.Group):
        keys = {k for c in davis.values() if isinstance(c, h5py.Group) for k in c.keys()}
        if "events" in keys:
            return "mvsec_data"
        if keys & {"depth_image_rect", "depth_image_raw", "flow_dist", "pose", "odometry"}:
            return "mvsec_gt"
    return None


def kind_hint(f: h5py.File, expected: str) -> str:
    """``"; the file is X, not <expected>"`` where :func:`hdf5_kind` knows the file to be something else,
    else ``""`` (``expected``: ``"mvsec_data"``, ``"mvsec_gt"`` or ``"cmax:<format>"``)."""
    names = {"mvsec_data": "MVSEC event data (*_data.hdf5)", "mvsec_gt": "an MVSEC ground-truth file (*_gt.hdf5)"}
    kind = hdf5_kind(f)
    if kind is None or kind == expected:
        return ""
    what = names.get(kind) or f"a {kind[5:]!r} file (a cmax output)"
    wanted = names.get(expected) or f"a {expected[5:]!r} file"
    return f"; the file is {what}, not {wanted}"


def _kind_hint(f: h5py.File) -> str:
    """What a file that is not MVSEC event data looks like instead (for the error), or ``""``."""
    if hdf5_kind(f) == "mvsec_gt":
        return "; it looks like an MVSEC ground-truth file (*_gt.hdf5): the events are in the *_data.hdf5 file"
    return kind_hint(f, "mvsec_data")


class LazyHdf5:
    """The life of a lazily opened HDF5 reader: opened (and checked by the subclass's ``_check(f)``) on first use
    or by ``with``, closed and reopened at will, closed when collected. Errors are of the class's ``error``,
    naming ``self.path``."""

    error: type[Exception] = ValueError
    path: Path
    _file: h5py.File | None

    def _check(self, f: h5py.File) -> None:
        raise NotImplementedError

    def open(self):
        """Open and check the file (done automatically on first use). Returns self."""
        if self._file is not None:
            return self
        if not self.path.exists():
            raise self.error(f"{self.path}: no such file")
        if not self.path.is_file():
            raise self.error(f"{self.path}: not a regular file")
        try:
            f = h5py.File(self.path, "r")
        except OSError as exc:
            raise self.error(f"{self.path}: cannot open as HDF5 (not an HDF5 file, or truncated): {exc}") from exc
        try:
            self._check(f)
        except BaseException:
            f.close()
            raise
        self._file = f
        return self

    def close(self) -> None:
        """Close the file (it reopens on next use)."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass


class MvsecData(LazyHdf5):
    """Lazy reader of one camera of an MVSEC ``<sequence>_data.hdf5`` file.

    The file is opened on first use (or by ``with MvsecData(...) as data``) and checked then: the
    camera group, ``events`` (N, 4) floating point, and, where present, ``image_raw`` (M, H, W) uint8,
    ``image_raw_ts`` (M,) and ``image_raw_event_inds`` (M,) integer. Instances pickle as
    (path, camera, sensor_size) and reopen the file lazily in the receiving process, so a process pool
    can be handed one without copying any events.

    Args:
        path: the ``.hdf5`` file.
        camera: "left" or "right".
        sensor_size: (H, W) to use; when given and the file has ``image_raw``, it must match the
            frames' size. Default: the frames' size, else the group's ``sensor_size`` attribute, else
            :data:`DEFAULT_SENSOR_SIZE`.

    Raises:
        MvsecFormatError: missing file, not HDF5 / truncated, missing key, wrong shape or dtype, camera
            absent, sensor size that does not match the file (raised when the file is opened).
    """

    def __init__(self, path: str | os.PathLike, camera: str = "left",
                 sensor_size: tuple[int, int] | None = None) -> None:
        if camera not in _CAMERAS:
            raise MvsecFormatError(f"camera must be one of {_CAMERAS}, got {camera!r}")
        self.path = Path(path)
        self.camera = camera
        try:  # (int() truncated a size of (260.7, 346) to 260 x 346, and (0, 0) was "does not match the frames")
            self._requested_size = _sensor_size(sensor_size)
        except EventsError as exc:
            raise MvsecFormatError(f"{self.path}: {exc}") from None
        self._file: h5py.File | None = None
        self._sensor_size: tuple[int, int] | None = None
        self._num_events: int | None = None

    error = MvsecFormatError

    # -- pickling ------------------------------------------------------------------------------------------

    def __getstate__(self) -> dict:
        return {"path": str(self.path), "camera": self.camera, "sensor_size": self._requested_size}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"], state["camera"], state["sensor_size"])

    def __repr__(self) -> str:
        return f"MvsecData({str(self.path)!r}, camera={self.camera!r})"

    def _err(self, name: str, message: str) -> MvsecFormatError:
        return MvsecFormatError(f"{self.path}: {_group_key(self.camera, name)}: {message}")

    def _check(self, f: h5py.File) -> None:
        try:
            group = f.get(f"davis/{self.camera}")
            if group is None or not isinstance(group, h5py.Group):
                present = [c for c in _CAMERAS if isinstance(f.get(f"davis/{c}"), h5py.Group)]
                raise MvsecFormatError(f"{self.path}: camera {self.camera!r} absent (missing group "
                                       f"'davis/{self.camera}'; cameras present: {present}){_kind_hint(f)}")
            ev = group.get("events")
            if not isinstance(ev, h5py.Dataset):
                raise self._err("events", f"missing key (group has {sorted(group.keys())}){_kind_hint(f)}")
            if ev.ndim != 2 or ev.shape[1] != 4:
                raise self._err("events", f"must have shape (N, 4) [x, y, t, p], got {ev.shape}"
                                          f"{mvsec_shape_hint(ev.shape)}")
            if ev.dtype.kind != "f":
                raise self._err("events", f"must be floating point (float64), got {ev.dtype}")
            if ev.shape[0] > 0:
                ends = (ev[0, 2], ev[-1, 2])
                self._check_seconds("events", ends)
            if ev.dtype.itemsize < 8 and ev.shape[0] > 0:
                # a narrower float holds pixel coordinates, but not the times of a long clock (MVSEC's are
                # seconds since 1970: float32 values 128 s apart there)
                self._check_time_resolution("events", ev.dtype, ends, "the events",
                                            "the windows' event timing is lost")
            self._num_events = int(ev.shape[0])
            size = None
            img = group.get("image_raw")
            if img is not None:
                if not isinstance(img, h5py.Dataset) or img.ndim != 3:
                    raise self._err("image_raw", f"must have shape (M, H, W), got "
                                                 f"{getattr(img, 'shape', type(img).__name__)}")
                if img.dtype != np.uint8:
                    raise self._err("image_raw", f"must be uint8, got {img.dtype}")
                size = (int(img.shape[1]), int(img.shape[2]))
            elif "sensor_size" in group.attrs:  # written by write_mvsec_data for a camera without frames
                stored = np.asarray(group.attrs["sensor_size"]).ravel()
                if (stored.shape != (2,) or stored.dtype.kind not in "iuf" or not np.all(np.isfinite(stored))
                        or stored.min() < 1 or not np.all(stored == np.round(stored))):  # (not truncated: 48.5)
                    raise MvsecFormatError(f"{self.path}: davis/{self.camera}: attribute sensor_size must be "
                                           f"(H, W), two positive integers, got {stored.tolist()}")
                size = (int(stored[0]), int(stored[1]))
            if self._requested_size is not None:
                if size is not None and size != self._requested_size:
                    want = self._requested_size
                    raise self._err("image_raw", f"sensor size {want[0]}x{want[1]} (H x W) does not match "
                                                 f"the file's frames, {size[0]}x{size[1]}")
                size = self._requested_size
            self._sensor_size = size if size is not None else DEFAULT_SENSOR_SIZE
            ts = group.get("image_raw_ts")
            inds = group.get("image_raw_event_inds")
            if ts is not None:
                if not isinstance(ts, h5py.Dataset) or ts.ndim != 1 or ts.dtype.kind != "f":
                    raise self._err("image_raw_ts", f"must be (M,) float64, got "
                                                    f"{getattr(ts, 'shape', '?')} {getattr(ts, 'dtype', '')}")
                if ts.dtype.itemsize < 8 and ts.shape[0] > 0:  # (the same rule: the windows' bounds)
                    self._check_time_resolution("image_raw_ts", ts.dtype, (ts[0], ts[-1]), "the frame times",
                                                "the frame windows' bounds are lost")
                if img is not None and ts.shape[0] != img.shape[0]:
                    raise self._err("image_raw_ts", f"has {ts.shape[0]} entries but image_raw has "
                                                    f"{img.shape[0]} frames")
            if inds is not None:
                if not isinstance(inds, h5py.Dataset) or inds.ndim != 1 or inds.dtype.kind not in "iu":
                    raise self._err("image_raw_event_inds", f"must be (M,) int64, got "
                                    f"{getattr(inds, 'shape', '?')} {getattr(inds, 'dtype', '')}")
                if ts is not None and inds.shape[0] != ts.shape[0]:
                    raise self._err("image_raw_event_inds", f"has {inds.shape[0]} entries but image_raw_ts "
                                                            f"has {ts.shape[0]}")
        except OSError as exc:  # a truncated file can open and fail on the first read
            raise MvsecFormatError(f"{self.path}: cannot read (truncated or corrupt HDF5 file): "
                                   f"{exc}") from exc

    def _check_seconds(self, name: str, ends) -> None:
        """MvsecFormatError where the times ``ends`` (the first and last) of ``name`` are not the format's
        seconds (:func:`seconds_problem`)."""
        problem = seconds_problem(ends)
        if problem is not None:
            raise self._err(name, problem)

    def _check_time_resolution(self, name: str, dtype, ends, what: str, lost: str) -> None:
        """MvsecFormatError where times of a float ``dtype`` narrower than float64 are over a millisecond apart at
        the larger of ``ends`` (the first and last time), a warning above a microsecond."""
        t_max, step = float_time_step(dtype, ends)
        text = f"times stored as {dtype} are {step:.3g} s apart at t = {t_max:.6g} s; store {what} as float64"
        time_resolution_rule(step, text, lost, 3, refuse=lambda message: self._err(name, message),
                             warn_prefix=f"{self.path}: {_group_key(self.camera, name)}: ")

    def _dataset(self, name: str) -> h5py.Dataset:
        f = self.open()._file
        ds = f.get(_group_key(self.camera, name))
        if not isinstance(ds, h5py.Dataset):
            raise self._err(name, "missing key")
        return ds

    def _read(self, name: str, selection=()):
        try:
            return self._dataset(name)[selection]
        except OSError as exc:
            raise self._err(name, f"cannot read (truncated or corrupt file): {exc}") from exc

    # -- properties -----------------------------------------------------------------------------------

    @property
    def sensor_size(self) -> tuple[int, int]:
        """(H, W): the size given, else ``image_raw``'s frame size, else the camera group's
        ``sensor_size`` attribute (written by :func:`write_mvsec_data`), else (260, 346)."""
        self.open()
        return self._sensor_size

    @property
    def num_events(self) -> int:
        """Number of events N of this camera."""
        self.open()
        return self._num_events

    def has(self, name: str, camera: str | None = None) -> bool:
        """Whether ``davis/<camera>/<name>`` exists (``camera``: another camera of the file; default this one)."""
        return isinstance(self.open()._file.get(_group_key(camera or self.camera, name)), h5py.Dataset)

    @property
    def image_ts(self) -> np.ndarray:
        """(M,) float64 frame times [s] (``image_raw_ts``)."""
        ts = np.asarray(self._read("image_raw_ts"), dtype=np.float64)
        if ts.size and (not np.all(np.isfinite(ts)) or np.any(np.diff(ts) < 0)):
            raise self._err("image_raw_ts", "must be finite and non-decreasing")
        return ts

    @property
    def image_event_inds(self) -> np.ndarray:
        """(M,) int64 ``image_raw_event_inds``: index of the last event before each frame (-1: none)."""
        return self._event_inds()

    def _event_inds(self, range_checked: bool = True) -> np.ndarray:
        """``image_raw_event_inds`` as int64, checked to be non-decreasing and, where ``range_checked``, to lie in
        [-1, N - 1] (:meth:`frame_windows` checks the indices it uses itself)."""
        inds = np.asarray(self._read("image_raw_event_inds"), dtype=np.int64)
        if inds.size:
            if range_checked and (inds.min() < -1 or inds.max() > self.num_events - 1):
                raise self._err("image_raw_event_inds", f"values must lie in [-1, N-1] = [-1, "
                                f"{self.num_events - 1}], got [{inds.min()}, {inds.max()}]")
            if np.any(np.diff(inds) < 0):
                raise self._err("image_raw_event_inds", "must be non-decreasing")
        return inds

    def images(self, i0: int, i1: int) -> np.ndarray:
        """Frames ``i0:i1`` of ``image_raw``, (k, H, W) uint8."""
        return np.asarray(self._read("image_raw", np.s_[int(i0):int(i1)]))

    def imu(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(``imu`` (K, 6), ``imu_ts`` (K,)) as float64, or None when the file has no IMU data."""
        if not (self.has("imu") and self.has("imu_ts")):
            return None
        ts = self._dataset("imu_ts")
        if ts.dtype.kind == "f" and ts.dtype.itemsize < 8 and ts.ndim == 1 and ts.shape[0]:  # the events' rule
            self._check_time_resolution("imu_ts", ts.dtype, (ts[0], ts[-1]), "the IMU's times",
                                        "the windows' gyro rates are lost")
        imu, ts = self._dataset("imu"), self._dataset("imu_ts")
        # (unchecked, a (K, 3) gyro-only array or a (K, 1) time column reached --gyro's reader, whose error named
        # no file)
        if ts.ndim != 1:
            raise self._err("imu_ts", f"must be 1-D, one time per IMU sample, got shape {ts.shape}")
        if imu.shape != (ts.shape[0], 6):
            raise self._err("imu", f"must have shape ({ts.shape[0]}, 6) (ax, ay, az, wx, wy, wz per imu_ts entry), got "
                            f"{imu.shape}")
        return (np.asarray(self._read("imu"), np.float64), np.asarray(self._read("imu_ts"), np.float64))

    # -- events ---------------------------------------------------------------------------------------

    def events_array(self, i0: int, i1: int) -> np.ndarray:
        """Raw rows ``i0:i1`` of ``events`` as (k, 4) float64 (indices clipped to [0, N])."""
        n = self.num_events
        i0 = min(max(int(i0), 0), n)
        i1 = min(max(int(i1), i0), n)
        if i1 == i0:
            return np.zeros((0, 4), np.float64)
        return np.asarray(self._read("events", np.s_[i0:i1]), dtype=np.float64)

    def events(self, i0: int, i1: int) -> Events:
        """Events ``i0:i1`` as :class:`cmax.events.Events` (checked against :attr:`sensor_size`).

        Raises:
            MvsecFormatError: the rows are not valid events (NaN, unsorted time, bad polarity,
                coordinates outside the sensor); the message names the file, key and index range.
        """
        arr = self.events_array(i0, i1)
        try:
            return from_mvsec(arr, self.sensor_size)
        except EventsError as exc:
            raise self._err("events", f"rows [{int(i0)}, {int(i1)}): {exc}") from exc

    def _time_at(self, i: int) -> float:
        return float(self._read("events", (int(i), 2)))

    def search_time(self, t_s: float) -> int:
        """First event index with ``t >= t_s`` (numpy ``searchsorted(t, t_s, 'left')``), in [0, N].

        Bisects the time column reading single values, then one block of at most 4096 times.
        """
        # (float() read a float32 time at 1.5e9 s, a multiple of 128 s, as it was, and the text "5" as 5 s)
        t_s = _time_bound(t_s, "t_s")
        if np.isnan(t_s):
            raise ValueError("search_time: time is NaN")
        lo, hi = 0, self.num_events  # answer in [lo, hi]
        while hi - lo > _BISECT_BLOCK:
            mid = (lo + hi) // 2
            if self._time_at(mid) < t_s:
                lo = mid + 1
            else:
                hi = mid
        if hi == lo:
            return lo
        block = np.asarray(self._read("events", np.s_[lo:hi, 2]), dtype=np.float64)
        return lo + int(np.searchsorted(block, t_s, side="left"))

    def events_between_times(self, t0_s: float, t1_s: float) -> Events:
        """Events with ``t0_s <= t < t1_s`` (real numbers; float32 ones too coarse for their time are refused, as
        :meth:`cmax.events.Events.slice_time`'s)."""
        t0_s, t1_s = _time_bound(t0_s, "t0_s"), _time_bound(t1_s, "t1_s")
        if t1_s < t0_s:
            raise ValueError(f"window end {t1_s} is before its start {t0_s}")
        return self.events(self.search_time(t0_s), self.search_time(t1_s))

    def count_windows(self, count: int) -> list[tuple[float, float, int, int]]:
        """Consecutive windows of ``count`` events, ``[k count, (k + 1) count)`` for every whole window
        (the remainder at the end is left out), as ``(t0_s, t1_s, e0, e1)`` with ``t0_s`` / ``t1_s`` the
        times of the window's first and last event (the span :class:`learned.dataset.EventWindowDataset`
        gives a sample of ``count`` events)."""
        count = int(count)
        if count < 2:
            raise ValueError(f"count must be >= 2 events, got {count}")
        windows = []
        for k in range(self.num_events // count):
            e0, e1 = k * count, (k + 1) * count
            t0, t1 = self._time_at(e0), self._time_at(e1 - 1)
            if not (np.isfinite(t0) and np.isfinite(t1)):
                # a NaN/inf time at the window's edge: its span from the window's finite times (the window is
                # then flagged invalid_events when solved, as a frame window holding the row is), not a run
                # stopped on window bounds that are no numbers; none finite: no span (zero_duration)
                t = np.asarray(self._read("events", np.s_[e0:e1, 2]), dtype=np.float64)
                t = t[np.isfinite(t)]
                before = windows[-1][1] if windows else 0.0
                t0, t1 = (float(t[0]), float(t[-1])) if t.size else (before, before)
            windows.append((t0, t1, e0, e1))
        return windows

    def frame_windows(self, dt: int = 1, step: int = 1, start: int = 0,
                      stop: int | None = None) -> list[tuple[float, float, int, int]]:
        """Windows from grayscale frame ``i`` to frame ``i + dt``, for ``i = start, start+step, ...``.

        Returns a list of ``(t0_s, t1_s, e0, e1)``: ``t0_s = image_raw_ts[i]``, ``t1_s =
        image_raw_ts[i + dt]`` and the event index range ``e0 = inds[i] + 1``, ``e1 = inds[i + dt] + 1``
        (``inds = image_raw_event_inds``), i.e. the events with ``t0_s <= t < t1_s``. ``stop`` (exclusive,
        default M - dt) bounds the first frame ``i``.

        The stored indices are checked against the event times at up to 9 frames (two single reads
        each). If they disagree (a file whose indices follow another convention), a warning is issued
        and every window's range is found from the event times instead (:meth:`search_time`), so the
        windows always hold exactly the events with ``t0_s <= t < t1_s``.

        ``dt``, ``step``, ``start`` and ``stop`` are integers (a TypeError naming the argument otherwise: int()
        truncated a ``dt`` of 2.5 to 2, and took the text "2" and True as numbers of frames).
        """
        dt, step, start = (_number(v, name, integer=True) for v, name in ((dt, "dt"), (step, "step"),
                                                                           (start, "start")))
        stop = None if stop is None else _number(stop, "stop", integer=True)
        if dt < 1:
            raise ValueError(f"dt must be >= 1 frame, got {dt}")
        if step < 1:
            raise ValueError(f"step must be >= 1 frame, got {step}")
        ts = self.image_ts
        inds = self._event_inds(range_checked=False)
        m = ts.shape[0]
        if inds.shape[0] != m:
            raise self._err("image_raw_event_inds", f"has {inds.shape[0]} entries but image_raw_ts has {m}")
        last = m - dt if stop is None else min(stop, m - dt)
        frames = list(range(max(start, 0), max(last, 0), step))
        if frames:
            # an index outside [-1, N - 1] at a window's frame disagrees too: another convention's (searchsorted(t,
            # ts) is N at a frame after the last event), whose windows come from the event times as any other
            # disagreeing file's (image_event_inds refused the whole file for it)
            needed = sorted({j for i in frames for j in (i, i + dt)})
            outside = [j for j in needed if not -1 <= inds[j] <= self.num_events - 1]
            bad = outside[0] if outside else self._check_inds(ts, inds, sorted({
                frames[0], frames[-1] + dt, *np.linspace(frames[0], frames[-1], 7).astype(int).tolist()}))
            if bad is not None:
                warnings.warn(f"{self.path}: {_group_key(self.camera, 'image_raw_event_inds')}: frame {bad}: "
                              f"index {int(inds[bad])} is not the last event before the frame time "
                              f"{float(ts[bad])!r} (expected searchsorted(t, ts) - 1); finding the windows' events "
                              "from the event times instead", stacklevel=2)
                self._check_sorted_sample()  # searching the times needs them sorted
                inds = inds.copy()
                for j in needed:
                    inds[j] = self.search_time(ts[j]) - 1
        return [(float(ts[i]), float(ts[i + dt]), int(inds[i]) + 1, int(inds[i + dt]) + 1) for i in frames]

    def _check_sorted_sample(self, count: int = 65) -> None:
        """Raise :class:`MvsecFormatError` where the times at ``count`` evenly spaced events decrease (a file
        not sorted by time, whose windows a time search cannot find)."""
        n = self.num_events
        if n < 2:
            return
        idx = np.unique(np.linspace(0, n - 1, min(count, n)).round().astype(np.int64))
        t = np.array([self._time_at(int(i)) for i in idx])
        drop = np.flatnonzero(np.diff(t) < 0)
        if drop.size:
            i, j = int(idx[drop[0]]), int(idx[drop[0] + 1])
            raise self._err("events", f"not sorted by time: t[{i}] = {float(t[drop[0]])!r} > t[{j}] = "
                                      f"{float(t[drop[0] + 1])!r} "
                                      f"({drop.size} of {idx.size - 1} sampled steps go back in time); the "
                                      "windows are cut by time: sort the rows by t (column 2), a stable sort")

    def _check_inds(self, ts: np.ndarray, inds: np.ndarray, frames) -> int | None:
        """The first of ``frames`` whose stored index disagrees with the event times, or None."""
        n = self.num_events
        for i in frames:
            k = int(inds[i])
            ok = (k < 0 or self._time_at(k) < ts[i]) and (k + 1 >= n or self._time_at(k + 1) >= ts[i])
            if not ok:
                return i
        return None


# -- writer -------------------------------------------------------------------------------------------

def _check_camera_arrays(name: str, cam: dict):
    if name not in _CAMERAS:
        raise MvsecFormatError(f"camera must be one of {_CAMERAS}, got {name!r}")
    unknown = set(cam) - {"events", "image_raw", "image_raw_ts", "sensor_size"}
    if unknown:
        raise MvsecFormatError(f"camera {name!r}: unknown entries {sorted(unknown)}")
    if "events" not in cam:
        raise MvsecFormatError(f"camera {name!r}: 'events' is required")
    ev = np.asarray(cam["events"])
    if ev.ndim != 2 or ev.shape[1] != 4:
        raise MvsecFormatError(f"camera {name!r}: events must have shape (N, 4) [x, y, t, p], got {ev.shape}"
                               f"{mvsec_shape_hint(ev.shape)}")
    if ev.dtype.kind not in "fiu":
        raise MvsecFormatError(f"camera {name!r}: events must be numeric, got {ev.dtype}")
    ev = ev.astype(np.float64)
    if not np.all(np.isfinite(ev)):
        raise MvsecFormatError(f"camera {name!r}: events hold NaN/inf")
    if ev.shape[0] > 1 and np.any(np.diff(ev[:, 2]) < 0):
        raise MvsecFormatError(f"camera {name!r}: event times (column 2) are not sorted")
    if ev.shape[0] and not np.all(np.isin(ev[:, 3], (-1.0, 1.0))):
        raise MvsecFormatError(f"camera {name!r}: polarity (column 3) must be -1 or +1")
    img = cam.get("image_raw")
    ts = cam.get("image_raw_ts")
    if img is not None:
        img = np.asarray(img)
        if img.ndim != 3 or img.dtype != np.uint8:
            raise MvsecFormatError(f"camera {name!r}: image_raw must be (M, H, W) uint8, got {img.shape} "
                                   f"{img.dtype}")
    if ts is not None:
        ts = np.asarray(ts, dtype=np.float64)
        if ts.ndim != 1:
            raise MvsecFormatError(f"camera {name!r}: image_raw_ts must be 1-D, got {ts.shape}")
        if not np.all(np.isfinite(ts)) or np.any(np.diff(ts) < 0):
            raise MvsecFormatError(f"camera {name!r}: image_raw_ts must be finite and non-decreasing")
        if img is not None and img.shape[0] != ts.shape[0]:
            raise MvsecFormatError(f"camera {name!r}: {img.shape[0]} frames but {ts.shape[0]} image_raw_ts")
    elif img is not None:
        raise MvsecFormatError(f"camera {name!r}: image_raw given without image_raw_ts")
    size = cam.get("sensor_size")
    if size is not None:
        size = tuple(int(v) for v in size)
        if len(size) != 2 or min(size) < 1:
            raise MvsecFormatError(f"camera {name!r}: sensor_size must be (H, W), got {cam['sensor_size']}")
        if img is not None and size != img.shape[1:]:
            raise MvsecFormatError(f"camera {name!r}: sensor_size {size} differs from the frames' "
                                   f"{img.shape[1:]}")
    if size is not None and ev.shape[0]:
        h, w = size
        xs, ys = ev[:, 0], ev[:, 1]
        if xs.min() < -0.5 or xs.max() > w - 0.5 or ys.min() < -0.5 or ys.max() > h - 0.5:
            raise MvsecFormatError(f"camera {name!r}: event coordinates outside the sensor {h}x{w} (H x W)")
    return ev, img, ts, size


def write_mvsec_data(path: str | os.PathLike, cameras: dict[str, dict],
                     imu: dict[str, dict] | tuple | None = None) -> Path:
    """Write an MVSEC-layout ``<sequence>_data.hdf5`` atomically (temporary file, then ``os.replace``).

    Args:
        path: output file.
        cameras: ``{"left": {"events": (N, 4) [x, y, t, p], "image_raw": (M, H, W) uint8 or None,
            "image_raw_ts": (M,) float64 or None, "sensor_size": (H, W) optional}, "right": {...}}``.
            ``image_raw_event_inds`` is computed as ``searchsorted(t, image_raw_ts) - 1`` whenever
            ``image_raw_ts`` is given (frames may be omitted while keeping their times). ``sensor_size``
            (checked against the frames and the events) is stored as the group attribute
            ``sensor_size``, so a camera without frames still declares its size (an addition to
            MVSEC's layout; MVSEC's own files have frames).
        imu: optional ``(imu (K, 6), imu_ts (K,))`` written to the left camera, or a dict
            ``{camera: (imu, imu_ts)}``.

    Events are stored as (N, 4) float64 (chunked, uncompressed, so slicing stays cheap); images with lzf
    compression and chunks (1, H, W), as MVSEC does.
    """
    path = Path(path)
    if not cameras:
        raise MvsecFormatError("write_mvsec_data: no camera given")
    checked = {name: _check_camera_arrays(name, cam) for name, cam in cameras.items()}
    if imu is None:
        imu_map = {}
    elif isinstance(imu, dict):
        imu_map = dict(imu)
    else:
        imu_map = {"left": imu}
    for cam_name, pair in imu_map.items():
        if cam_name not in checked:
            raise MvsecFormatError(f"imu given for camera {cam_name!r} which has no events")
        values, stamps = (np.asarray(a, np.float64) for a in pair)
        if values.ndim != 2 or values.shape[1] != 6 or stamps.shape != (values.shape[0],):
            raise MvsecFormatError(f"imu must be (K, 6) with imu_ts (K,), got {values.shape} and "
                                   f"{stamps.shape}")
        imu_map[cam_name] = (values, stamps)

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for name, (ev, img, ts, size) in checked.items():
                g = f.create_group(f"davis/{name}")
                if size is not None:
                    g.attrs["sensor_size"] = np.asarray(size, dtype=np.int64)
                chunk_rows = int(min(max(ev.shape[0], 1), 65536))
                g.create_dataset("events", data=ev, chunks=(chunk_rows, 4) if ev.shape[0] else None)
                if img is not None:
                    g.create_dataset("image_raw", data=img, compression="lzf",
                                     chunks=(1, img.shape[1], img.shape[2]) if img.shape[0] else None)
                if ts is not None:
                    g.create_dataset("image_raw_ts", data=ts)
                    inds = np.searchsorted(ev[:, 2], ts, side="left").astype(np.int64) - 1
                    g.create_dataset("image_raw_event_inds", data=inds)
                if name in imu_map:
                    g.create_dataset("imu", data=imu_map[name][0])
                    g.create_dataset("imu_ts", data=imu_map[name][1])
    return path
