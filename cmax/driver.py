"""Run any per-window solver over a sequence of windows: parallel, resumable, fault tolerant.

A *solver* is any picklable callable ``solve(events, t0_s, t1_s, sensor_size) -> result`` (bind its
settings with :func:`functools.partial`, e.g. ``partial(solve_patch_flow, config=cfg)``). The result
must expose ``flow_px_per_s`` (2, H, W) [px/s], ``loss_before``, ``loss_after``, ``iterations``,
``seconds`` and ``status``; ``num_events`` is optional. Any further per-window outputs are stored as
extra arrays of the result file: those returned by a method ``extra_arrays() -> {name: array}`` when
the result has one, otherwise every other field of a dataclass result holding an array or a number
(so a rotation solver returning a dataclass with ``angular_velocity_rad_per_s`` (3,) needs nothing
more). See :func:`result_to_record`. Extras are floats or signed integers: a flagged window's are NaN / -1
in the result file, and a bool or unsigned extra, which has no such value, is the window's ``error``.

An *event source* gives a window's events by index range: ``sensor_size`` (H, W), ``num_events`` and
``events(i0, i1) -> Events``. :class:`InMemorySource` wraps loaded events; ``cmax.mvsec.MvsecData``
reads a file lazily and pickles as its path, so worker processes read only their own windows. A
source may have a ``close()`` method: it is called before worker processes are started, and the source
must then reopen its file lazily (a file handle must not be shared across ``fork``).

:func:`run_windows` processes the windows over ``jobs`` processes. Each finished window is written
atomically as a small part file ``RESULT.h5.parts/<k>.npz``; when all are done the result file
(:mod:`cmax.result_file`) is assembled from the parts into a temporary file and moved into place, and
the parts are removed. An interrupted run keeps its parts; ``resume=True`` reuses them (and an existing
complete result) after checking that they were made with the same windows and settings.

One run at a time writes a result: a run holds the lock file ``RESULT.h5.lock`` (:func:`result_lock`) from its
resume check to the result's final move, and a second run on the same result (a resume, or a fresh run) is
refused at once with :class:`ResultInUseError`, instead of one run removing the parts folder the other still
writes to. The lock goes with the process holding it (a killed run's lock file locks nothing); the run's
worker processes do not take it.

A solver with a ``warm_chain`` ``L`` > 0 (the egomotion solvers' warm start, ``EgomotionConfig.warm_chain``)
starts each window from the one before: the windows are solved in chains ``k // L``, each chain's in order in
one process, and every window but a chain's first is passed window ``k - 1``'s record (read from its part
file) as ``previous``. The answers then do not depend on ``jobs`` or on where a run was interrupted.

Bad windows never stop a run; they are recorded with zero flow, NaN losses and a status:

* ``zero_duration``: ``t1 <= t0``, or all the window's events share one timestamp;
* ``too_few_events``: fewer than ``min_events`` events (checked before the events are read), and always
  fewer than 2;
* ``too_few_pixels`` (the patch and egomotion solvers): the events fall on fewer than ``min_pixels``
  distinct pixels (a hot pixel or a few of them);
* ``invalid_events: <message>``: the window's events hold invalid values
  (:class:`cmax.events.EventValuesError`: NaN/inf, a polarity that is no encoding, times out of
  order), those the driver reads or those the solver reads itself (the stereo solver's right
  window); the message names the file, key and rows where the source does;
* ``error: <ExceptionType>: <message>``: the solver raised (or returned something unusable).

Input that is wrong for the whole run raises :class:`DriverError` (a ``ValueError``) with a clear
message instead: window index ranges outside the source, a sensor size that differs from the
source's, events that cannot be read, or events outside the sensor (the sign of a wrong sensor size).
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import shutil
import signal
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from tqdm import tqdm

from . import interrupts
from .atomic import atomic_path, free_bytes, read_only, refuse_read_only, sweep_once, write_text_atomic
from .events import Events, EventsError, EventValuesError, _time_bound
from .locks import exclusive_lock
from .result_file import ResultFileError, ResultWriter, WindowRecord, read_result, to_jsonable

__all__ = [
    "DriverError",
    "EventSource",
    "InMemorySource",
    "ResultInUseError",
    "RunReport",
    "Window",
    "as_windows",
    "check_parts",
    "lock_path_for",
    "parts_dir_for",
    "result_lock",
    "result_to_record",
    "run_records",
    "run_windows",
    "solve_range",
    "solve_span",
    "solve_window",
    "windows_at",
    "windows_by_count",
    "windows_by_time",
]

_STANDARD_FIELDS = ("t0_s", "t1_s", "flow_px_per_s", "loss_before", "loss_after", "iterations", "seconds",
                    "status", "num_events")
_STATUS_MAX_CHARS = 300


class DriverError(ValueError):
    """Input or files that make the whole run impossible (the message names the problem)."""


class ResultInUseError(DriverError):
    """Another run is writing the result file (:func:`result_lock`); the message names the file and the lock."""


@dataclass(frozen=True)
class Window:
    """One window: time span ``[t0_s, t1_s)`` [s] and the event index range ``e0:e1`` of the source."""

    t0_s: float
    t1_s: float
    e0: int
    e1: int


class EventSource(Protocol):
    """Where a worker gets a window's events (must pickle cheaply for process pools)."""

    @property
    def sensor_size(self) -> tuple[int, int]: ...

    @property
    def num_events(self) -> int: ...

    def events(self, i0: int, i1: int) -> Events: ...


class InMemorySource:
    """An :class:`EventSource` over loaded :class:`~cmax.events.Events` (which need a sensor size)."""

    def __init__(self, events: Events) -> None:
        if not isinstance(events, Events):
            raise DriverError(f"InMemorySource needs cmax.events.Events, got {type(events).__name__}")
        if events.sensor_size is None:
            raise DriverError("events have no sensor size; build them with sensor_size=(H, W)")
        self._events = events

    @property
    def sensor_size(self) -> tuple[int, int]:
        return self._events.sensor_size

    @property
    def num_events(self) -> int:
        return len(self._events)

    def events(self, i0: int, i1: int) -> Events:
        return self._events.slice_index(i0, i1)


POST_PROCESSING_KEY = "post_processing"
"""Result-file attribute (a dict) of what was done to a finished result file after the solve (e.g.
:func:`cmax.velocity_smoothing.smooth_result_velocities`); a resume does not compare it."""


def windows_by_time(events: Events, window_s: float) -> list[Window]:
    """Consecutive windows ``[t_first + k w, t_first + (k+1) w)`` covering all events (w = window_s)."""
    return windows_at(events, events.windows_by_time(window_s))


def windows_at(events: Events, spans) -> list[Window]:
    """The windows of the given ``(t0_s, t1_s)`` spans (each ``t0 < t1``; they may overlap or leave gaps), each
    holding the events ``t0 <= t < t1`` (a timestamp file's windows: :func:`cmax.dsec.read_window_spans`)."""
    spans = [(float(a), float(b)) for a, b in spans]
    if not spans:
        return []
    bounds = np.searchsorted(events.t, np.array([a for a, _ in spans] + [b for _, b in spans]), side="left")
    k = len(spans)
    return [Window(a, b, int(bounds[i]), int(bounds[k + i])) for i, (a, b) in enumerate(spans)]


def windows_by_count(events: Events, count: int) -> list[Window]:
    """Consecutive windows of ``count`` events (the last may be shorter).

    The time span is ``[t of the first event, t of the last event]``: every event of the index range
    belongs to the window (the index range, not the span, decides); a window whose events share one
    timestamp has ``t1 == t0`` and is flagged ``zero_duration``.
    """
    return [Window(float(events.t[i0]), float(events.t[i1 - 1]), i0, i1)
            for i0, i1 in events.windows_by_count(count)]


def _one_line(text: str) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= _STATUS_MAX_CHARS else text[:_STATUS_MAX_CHARS - 3] + "..."


def _extras_of(result) -> dict:
    method = getattr(result, "extra_arrays", None)
    if callable(method):
        extras = dict(method())
    elif dataclasses.is_dataclass(result):
        extras = {}
        for f in dataclasses.fields(result):
            if f.name in _STANDARD_FIELDS:
                continue
            value = getattr(result, f.name)
            if isinstance(value, (np.ndarray, np.generic, int, float)) and not isinstance(value, bool):
                extras[f.name] = value
    else:
        extras = {}
    out = {}
    for name, value in extras.items():
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf":
            raise TypeError(f"extra array {name!r} must be numeric, got dtype {arr.dtype}")
        if arr.dtype.kind in "bu":  # (refused now, not by the result file's writer once every window is solved)
            raise TypeError(f"extra array {name!r} has dtype {arr.dtype}, which the result file cannot mark a "
                            "flagged window in (cmax.result_file); return it as int64 or as a float")
        out[str(name)] = arr
    return out


def result_to_record(result, window: Window, sensor_size: tuple[int, int], num_events: int) -> WindowRecord:
    """Turn a solver's result into a :class:`~cmax.result_file.WindowRecord` (checks the flow shape)."""
    h, w = sensor_size
    flow = np.asarray(result.flow_px_per_s, dtype=np.float32)
    if flow.shape != (2, h, w):
        raise ValueError(f"solver returned flow_px_per_s of shape {flow.shape}, expected (2, {h}, {w})")
    status = str(result.status)
    return WindowRecord(
        t0_s=float(window.t0_s), t1_s=float(window.t1_s), flow_px_per_s=flow,
        loss_before=float(result.loss_before), loss_after=float(result.loss_after),
        seconds=float(result.seconds), iterations=int(result.iterations),
        num_events=int(getattr(result, "num_events", num_events)), status=_one_line(status) or "ok",
        event_i0=int(window.e0), event_i1=int(window.e1), extras=_extras_of(result))


def _flagged(window: Window, sensor_size, status: str, num_events: int, seconds: float) -> WindowRecord:
    h, w = sensor_size
    return WindowRecord(float(window.t0_s), float(window.t1_s), np.zeros((2, h, w), np.float32),
                        float("nan"), float("nan"), float(seconds), 0, int(num_events), status,
                        int(window.e0), int(window.e1), {})


def solve_range(e0: int, e1: int, num_events: int, min_window_events: int = 0) -> tuple[int, int]:
    """The event range ``[e0, e1)`` a window of the events ``[e0, e1)`` is solved on: its own, or with
    ``min_window_events`` > 0 and fewer events than that, the ``min_window_events`` events centred on it
    (kept inside the source's ``num_events``; its own where the source holds fewer)."""
    e0, e1 = int(e0), int(e1)
    if e1 - e0 < min_window_events <= num_events:
        mid = (e0 + e1) // 2
        e0 = min(max(0, mid - min_window_events // 2), num_events - min_window_events)
        e1 = e0 + min_window_events
    return e0, e1


def solve_span(t0_s: float, t1_s: float, events_t: np.ndarray) -> tuple[float, float]:
    """The time span a window ``[t0_s, t1_s)`` is solved over when it is solved on the events of a longer
    range (:func:`solve_range`), whose times are ``events_t``: the window's span widened to hold them."""
    return (min(float(t0_s), float(events_t[0])), max(float(t1_s), float(np.nextafter(events_t[-1], np.inf))))


def solve_window(solver: Callable, source: EventSource, window: Window, sensor_size: tuple[int, int],
                 min_events: int = 1, min_window_events: int = 0, previous: WindowRecord | None = None) -> WindowRecord:
    """Solve one window (or flag it); see the module docstring for the statuses.

    With ``min_window_events`` > 0, a window holding fewer events is solved on the
    ``min_window_events`` events centred on it (as the learned methods read a fixed number of events
    per input, Zhu et al. 2019): the flow in px/s is then estimated over that longer time and
    reported for the window; the record's ``num_events`` counts the events used. A solver with
    ``takes_reference_time`` (the stereo solver, whose depth is that of one time) is then also given the
    window's own start as ``reference_t0_s``. A solver with a ``warm_chain`` > 0 is given ``previous``
    (the previous window's record, or None) as ``previous``.

    Raises:
        DriverError: the window's events cannot be read or are invalid for the sensor size.
    """
    start = time.perf_counter()
    n = int(window.e1) - int(window.e0)
    if not window.t1_s > window.t0_s:
        return _flagged(window, sensor_size, "zero_duration", n, time.perf_counter() - start)
    if n < min_events:
        return _flagged(window, sensor_size, "too_few_events", n, time.perf_counter() - start)
    t0_s, t1_s = float(window.t0_s), float(window.t1_s)
    e0, e1 = solve_range(window.e0, window.e1, source.num_events, min_window_events)
    n = e1 - e0
    try:
        events = source.events(e0, e1)
        if events.sensor_size is None:
            events = dataclasses.replace(events, sensor_size=tuple(sensor_size))
    except (EventsError, OSError, ValueError) as exc:
        # a source may wrap the events' own error (cmax.mvsec names the file, key and rows)
        if _invalid_values(exc):
            return _flagged(window, sensor_size, _one_line(f"invalid_events: {exc}"), n,
                            time.perf_counter() - start)
        raise DriverError(f"events [{window.e0}, {window.e1}) of window [{window.t0_s!r}, {window.t1_s!r}): "
                          f"{exc}") from exc
    if len(events) != n:
        raise DriverError(f"window [{window.t0_s!r}, {window.t1_s!r}): asked for events [{e0}, "
                          f"{e1}) but the source returned {len(events)} (it has {source.num_events})")
    if tuple(events.sensor_size) != tuple(sensor_size):
        raise DriverError(f"the source's events have sensor size {events.sensor_size}, the run uses "
                          f"{tuple(sensor_size)}")
    if n < 2:  # (min_events 0 or 1 let it through: no event or one holds no motion, as the solvers say)
        return _flagged(window, sensor_size, "too_few_events", n, time.perf_counter() - start)
    if events.t[-1] == events.t[0]:
        return _flagged(window, sensor_size, "zero_duration", n, time.perf_counter() - start)
    if (e0, e1) != (int(window.e0), int(window.e1)):  # solved over the events' own time span
        t0_s, t1_s = solve_span(t0_s, t1_s, events.t)
    # a solver whose output refers to a time (the stereo solver's matched depth) is told the window's own
    # start when it is solved on a longer span
    reference = ({"reference_t0_s": float(window.t0_s)}
                 if t0_s != float(window.t0_s) and getattr(solver, "takes_reference_time", False) else {})
    if getattr(solver, "warm_chain", 0) > 0:
        reference["previous"] = previous
    try:
        result = solver(events, t0_s, t1_s, tuple(sensor_size), **reference)
        return result_to_record(result, window, sensor_size, n)
    except Exception as exc:  # a bad window never stops the run
        if interrupts.carries(exc):  # a Ctrl-C inside a compiled kernel: the run stops
            raise KeyboardInterrupt from exc
        # events the solver reads itself (the stereo solver's right window) are the window's events too
        status = _one_line(f"invalid_events: {exc}" if _invalid_values(exc) else f"error: {type(exc).__name__}: {exc}")
        return _flagged(window, sensor_size, status, n, time.perf_counter() - start)


def _invalid_values(exc: BaseException) -> bool:
    """An :class:`~cmax.events.EventValuesError`, or a source's error wrapping one (``cmax.mvsec`` names the
    file, key and rows): the window is ``invalid_events``."""
    return isinstance(exc, EventValuesError) or isinstance(exc.__cause__, EventValuesError)


# -- part files ---------------------------------------------------------------------------------------

def parts_dir_for(out: str | os.PathLike) -> Path:
    """The folder of part files of a result ``out``: ``<out>.parts``."""
    out = Path(out)
    return out.with_name(out.name + ".parts")


def lock_path_for(out: str | os.PathLike) -> Path:
    """The lock file of a result ``out`` while a run writes it: ``<out>.lock`` (:func:`result_lock`)."""
    out = Path(out)
    return out.with_name(out.name + ".lock")


@contextmanager
def result_lock(out: str | os.PathLike, command: str = "cmax solve") -> Iterator[Path | None]:
    """Hold the lock of the result file ``out`` (``<out>.lock``, ``fcntl.flock``: :func:`cmax.locks.exclusive_lock`)
    while the block runs: a second run on ``out`` (from any process, this one's included) is refused with
    :class:`ResultInUseError` naming ``out`` and who holds it. :func:`run_windows` and :func:`run_records` hold
    it themselves (``lock=True``); a caller that writes the result again after them (``cmax solve
    --smooth-velocity``) holds it around both. The lock file is removed as the lock is given up; a killed run's
    stays, locking nothing. Where no lock file can be made beside ``out`` (a read-only mount, a virtual file
    system, a folder not writable) the block runs unlocked: the run's own checks then say why nothing can be
    written there. Yields the lock file's path, or None where unlocked."""
    out = Path(out)
    lock = lock_path_for(out)

    def refused(holder: str, path: Path) -> ResultInUseError:
        return ResultInUseError(f"{out}: another run is writing this result file ({holder} holds {path}); wait for "
                                f"it to finish or stop it, or choose another output (`{command} --out`)")

    if read_only(lock):  # (nor a folder made for it: the run's own check names the mount)
        yield None
        return
    with exclusive_lock(lock.parent, lock.name, refused, unlocked_where_unwritable=True) as path:
        yield path


def _part_path(parts: Path, k: int) -> Path:
    return parts / f"{k:07d}.npz"


def _write_part(parts: Path, k: int, record: WindowRecord) -> None:
    arrays = {name: np.asarray(getattr(record, name)) for name in
              ("t0_s", "t1_s", "flow_px_per_s", "loss_before", "loss_after", "seconds", "iterations",
               "num_events", "event_i0", "event_i1")}
    arrays["status"] = np.asarray(record.status, dtype=np.str_)
    for name, value in record.extras.items():
        arrays[f"extra.{name}"] = np.asarray(value)
    # not flushed to the disk (sync=False: ~10 ms a part, about 10 % of a 30k-event window's solve and over half
    # of a 30 ms one's): a part that a power loss left empty or truncated fails :func:`_valid_part` on resume and
    # its window is solved again; the result file and the manifest are flushed
    with atomic_path(_part_path(parts, k), sync=False) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # uncompressed: deflate saves ~11 % of a float flow at ~24 ms a window


def _read_part(path: Path) -> WindowRecord:
    # (the file opened here: np.load of a path leaves it open where it is no zip, a truncated part)
    with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
        extras = {key[len("extra."):]: z[key] for key in z.files if key.startswith("extra.")}
        return WindowRecord(
            float(z["t0_s"]), float(z["t1_s"]), z["flow_px_per_s"], float(z["loss_before"]),
            float(z["loss_after"]), float(z["seconds"]), int(z["iterations"]), int(z["num_events"]),
            str(z["status"]), int(z["event_i0"]), int(z["event_i1"]), extras)


def _valid_part(path: Path, window: Window, sensor_size) -> bool:
    try:
        rec = _read_part(path)
    except Exception:
        return False
    return (rec.t0_s == window.t0_s and rec.t1_s == window.t1_s and rec.event_i0 == window.e0
            and rec.event_i1 == window.e1 and rec.flow_px_per_s.shape == (2, *sensor_size))


def check_parts(parts: str | os.PathLike, windows, sensor_size) -> tuple[set[int], list[int]]:
    """``(done, damaged)``: the windows (indices into ``windows``, of a run on ``sensor_size``) whose part file in
    the parts folder ``parts`` a resume reuses, and those whose part file it removes and solves again: one that
    cannot be read whole (empty or truncated: a part is not flushed to the disk, see :func:`_write_part`), or that
    holds another window or flow shape. Windows without a part file are in neither. Reads every part (as a resume
    does); ``cmax info`` counts a run's parts with it."""
    parts = Path(parts)
    sensor_size = (int(sensor_size[0]), int(sensor_size[1]))
    done, damaged = set(), []
    for k, w in enumerate(as_windows(windows)):
        path = _part_path(parts, k)
        if path.exists():
            if _valid_part(path, w, sensor_size):
                done.add(k)
            else:
                damaged.append(k)
    return done, damaged


# -- workers --------------------------------------------------------------------------------------------

class _Runner:
    def __init__(self, solver, source, windows, sensor_size, min_events, parts: Path,
                 min_window_events: int = 0) -> None:
        self.solver, self.source, self.windows = solver, source, windows
        self.sensor_size, self.min_events, self.parts = sensor_size, min_events, parts
        self.min_window_events = int(min_window_events)

    def __call__(self, k: int) -> tuple[int, str]:
        record = solve_window(self.solver, self.source, self.windows[k], self.sensor_size, self.min_events,
                              self.min_window_events, self._previous(k))
        _write_part(self.parts, k, record)
        return k, record.status

    def _previous(self, k: int) -> WindowRecord | None:
        """The warm start's previous record: window ``k - 1``'s part where ``k`` is not the first of its chain
        (the chains' windows are solved in order, so it is written already, in this run or an earlier one)."""
        chain = int(getattr(self.solver, "warm_chain", 0))
        if chain <= 0 or k % chain == 0:
            return None
        path = _part_path(self.parts, k - 1)
        return _read_part(path) if path.exists() else None

    def chain(self, ks: list[int]) -> list[tuple[int, str]]:
        """Windows ``ks`` of one warm-start chain, in order."""
        return [self(k) for k in ks]


_WORKER_RUNNER: _Runner | None = None


def _init_worker(runner: _Runner, parent_pid: int | None = None) -> None:
    global _WORKER_RUNNER
    _WORKER_RUNNER = runner
    # a forked worker inherits the command line's SIGTERM handler (cmax.interrupts), which raises
    # KeyboardInterrupt: the pool would catch that as the window's outcome and the worker live on, where the
    # pool's terminate() (a SIGTERM) or a batch system's SIGTERM to every process of the job must end it
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if parent_pid is not None:
        _die_with_parent(parent_pid)


def _die_with_parent(parent_pid: int) -> None:
    """Have the kernel kill this worker when its parent dies (Linux ``PR_SET_PDEATHSIG``): a parent killed
    outright (SIGKILL, the OOM killer) cannot stop its workers, which would wait forever on its queue."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before the call above
        os._exit(1)


def _work(k: int) -> tuple[int, str]:
    return _WORKER_RUNNER(k)


def _work_chain(ks: list[int]) -> list[tuple[int, str]]:
    return _WORKER_RUNNER.chain(ks)


def _mp_context():
    methods = multiprocessing.get_all_start_methods()
    if sys.platform.startswith("linux") and "fork" in methods:
        return multiprocessing.get_context("fork")
    return multiprocessing.get_context("spawn")


# -- the run --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RunReport:
    """What :func:`run_windows` did: the result path, K, windows computed now and reused from before."""

    path: Path
    windows: int
    computed: int
    reused: int
    wall_seconds: float


def as_windows(windows) -> list[Window]:
    """:class:`Window` objects of ``windows`` (Window objects or ``(t0_s, t1_s, e0, e1)`` tuples, such as the rows
    of an (M, 4) array; DriverError naming a bad one): times real numbers, held to the readers' rule for times
    narrower than float64 (:func:`cmax.events._time_bound`: the rows of a float32 array at 1.5e9 s are 128 s
    apart, refused; a microsecond's rounding warned of), indices whole numbers (2.5 was truncated to 2)."""
    out = []
    for i, w in enumerate(windows):
        if isinstance(w, Window):
            t0, t1, e0, e1 = w.t0_s, w.t1_s, w.e0, w.e1
        else:
            try:
                t0, t1, e0, e1 = w
            except (TypeError, ValueError) as exc:
                raise DriverError(f"window {i}: expected Window or (t0_s, t1_s, e0, e1), got {w!r}") from exc
        try:
            times = [_time_bound(v, name) for v, name in ((t0, "t0_s"), (t1, "t1_s"))]
        except (TypeError, EventsError) as exc:
            raise DriverError(f"window {i}: {exc}") from None
        w = Window(times[0], times[1], _window_index(e0, i, "e0"), _window_index(e1, i, "e1"))
        out.append(w)
    return out


def _window_index(value, i: int, name: str) -> int:
    """An event index ``e0`` / ``e1`` of window ``i`` as an int: an integer, or a float of a whole number (a row
    of a float array of windows); anything else a DriverError naming the window."""
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return int(value)
    kind = np.asarray(value).dtype.kind if np.ndim(value) == 0 else ""
    if kind == "f" and np.isfinite(value) and float(value) == round(float(value)):
        if np.asarray(value).dtype.itemsize < 8 and abs(float(value)) > 2 ** 24:  # (float32 rounds indices there)
            raise DriverError(f"window {i}: {name} = {float(value):.0f} is {np.asarray(value).dtype}, which holds no "
                              "index above 2**24 exactly: give the indices as integers (or float64)")
        return int(value)
    raise DriverError(f"window {i}: {name} must be a whole number of events, got {value!r}")


def _with_run_settings(attrs: dict, min_events: int, min_window_events: int) -> dict:
    """``attrs`` with :func:`run_windows`' own settings that change the windows' records, ``min_events`` and
    ``min_window_events``, where they are not the defaults (1 and 0) or ``attrs`` names them already (as the
    command line's do): a resume compares them with the rest (the parts of a run with others were reused).
    DriverError where ``attrs`` names one with another value."""
    for name, value, default in (("min_events", min_events, 1), ("min_window_events", min_window_events, 0)):
        if name in attrs:
            if attrs[name] != value:
                raise DriverError(f"attrs {name} {attrs[name]!r} differs from the run's {name}={value}")
        elif value != default:
            attrs[name] = value
    return attrs


def _normalised(obj):
    try:
        normal = json.loads(json.dumps(to_jsonable(obj), sort_keys=True))
    except ResultFileError as exc:
        raise DriverError(f"attrs: {exc}") from exc
    _require_utf8(normal)
    return normal


def _require_utf8(obj, key: str = "") -> None:
    """DriverError, before any window, where a setting's text is not UTF-8 (a file name in another encoding, which
    Python hands on as lone surrogates): the result file's HDF5 attributes cannot hold it, and the run would fail
    only when it assembles the result, after its last window."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            _require_utf8(v, f"{key}.{k}" if key else str(k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _require_utf8(v, f"{key}[{i}]")
    elif isinstance(obj, str):
        try:
            obj.encode("utf-8")
        except UnicodeEncodeError:
            shown = obj.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
            raise DriverError(f"{key} {shown}: not UTF-8 text (a file name in another encoding?), which the result "
                              "file cannot record; rename it (or link it) to a UTF-8 name") from None


def _differences(a, b, prefix: str = "") -> list[str]:
    """Dotted keys where two settings dicts differ."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return [] if a == b else [prefix or "(value)"]
    out = []
    for key in sorted(set(a) | set(b)):
        name = f"{prefix}.{key}" if prefix else str(key)
        if key not in a or key not in b:
            out.append(name)
        else:
            out += _differences(a[key], b[key], name)
    return out


def _mismatch(old: dict, new: dict) -> str:
    diff = _differences(old, new)
    return ", ".join(diff[:6]) + (" ..." if len(diff) > 6 else "")


def _manifest(windows: list[Window], sensor_size, attrs: dict) -> dict:
    return {"sensor_size": list(sensor_size), "attrs": attrs,
            "windows": [[w.t0_s, w.t1_s, w.e0, w.e1] for w in windows]}


def _open_parts(out: Path, windows: list[Window], sensor_size, attrs: dict, resume: bool, overwrite: bool,
                keep_parts: bool, command: str) -> tuple[Path, set[int]] | None:
    """The parts folder of ``out`` and the windows already done there (the resume / overwrite rules of
    :func:`run_windows`), or None when ``out`` is finished with the same windows and settings (resume)."""
    manifest = _normalised(_manifest(windows, sensor_size, attrs))
    parts = parts_dir_for(out)
    manifest_path = parts / "manifest.json"

    def parts_of_this_run() -> bool:
        try:
            return json.loads(manifest_path.read_text()) == manifest
        except (OSError, ValueError):
            return False

    if out.exists() and not overwrite:
        if not resume:
            raise DriverError(f"{out} exists; use resume to reuse it or overwrite to replace it "
                              f"(`{command} --resume` / `--overwrite`)")
        try:
            done = read_result(out, load_flow=False, extras=())
        except ResultFileError as exc:
            done = None
            unreadable = exc
        if done is not None:
            # (what was done to the finished file afterwards, e.g. cmax solve --smooth-velocity, is no setting)
            # the windows' times and, where the file has them, their event ranges (as the parts' manifest: the
            # same times on other events, an input replaced, are other windows)
            ranges = done.event_i0 is not None and done.event_i1 is not None
            old_windows = zip(done.t0_s.tolist(), done.t1_s.tolist(), *(
                (done.event_i0.tolist(), done.event_i1.tolist()) if ranges else ()), strict=True)
            old = {"attrs": {k: v for k, v in done.attrs.items() if k != POST_PROCESSING_KEY},
                   "sensor_size": list(done.sensor_size), "windows": [list(w) for w in old_windows]}
            new = {"attrs": attrs, "sensor_size": list(sensor_size),
                   "windows": [[w.t0_s, w.t1_s, w.e0, w.e1] if ranges else [w.t0_s, w.t1_s] for w in windows]}
            if old == new:
                if parts.exists() and not keep_parts:
                    shutil.rmtree(parts)
                return None
        # an earlier result of other settings (or an unreadable one) and the parts of an interrupted run
        # with these settings (one started with overwrite): that run continues, and replaces the file at the end
        if not (parts.exists() and parts_of_this_run()):
            if done is None:
                raise DriverError(f"{out} exists but cannot be read ({unreadable}); use overwrite "
                                  f"(`{command} --overwrite`)") from unreadable
            raise DriverError(f"{out} exists and was made with other windows or settings (differences: "
                              f"{_mismatch(old, new)}); use overwrite (`{command} --overwrite`)")

    if parts.is_dir() and not manifest_path.exists() and not any(parts.iterdir()):
        parts.rmdir()  # (a run killed between making the folder and writing its manifest: nothing to resume)
    if parts.exists():
        if overwrite:
            shutil.rmtree(parts)
        elif not resume:
            raise DriverError(f"{parts} holds parts of an unfinished run; use resume to continue it or "
                              f"overwrite to start again (`{command} --resume` / `--overwrite`)")
        else:
            try:
                old = json.loads(manifest_path.read_text())
            except (OSError, ValueError) as exc:
                raise DriverError(f"{manifest_path}: cannot read ({exc}); use overwrite "
                                  f"(`{command} --overwrite`)") from exc
            if old != manifest:
                raise DriverError(f"{parts} holds parts made with other windows or settings (differences: "
                                  f"{_mismatch(old, manifest)}); use overwrite (`{command} --overwrite`)")
    fresh = not parts.exists()
    if fresh:
        _check_space(parts, len(windows), len(windows), sensor_size)
        try:
            parts.mkdir(parents=True)
        except OSError as exc:  # (/proc says ENOENT: the folder it cannot make is named, as such)
            raise OSError(exc.errno, f"{parts}: the run's parts folder cannot be made there "
                                     f"({exc.strerror or exc})") from exc
        write_text_atomic(manifest_path, json.dumps(manifest))

    done_ks, damaged = check_parts(parts, windows, sensor_size)
    for k in damaged:
        path = _part_path(parts, k)
        # stacklevel 3: the caller of run_windows / run_records
        warnings.warn(f"{path}: unreadable or for another window; computing window {k} again", stacklevel=3)
        path.unlink()
    if not fresh:
        _check_space(parts, len(windows) - len(done_ks), len(windows), sensor_size)
    return parts, done_ks


def _check_space(parts: Path, n: int, total: int, sensor_size) -> None:
    """Refuse a run whose ``n`` part files and result file of ``total`` windows (each with at least the
    window's float32 dense flow; both are on the disk while the result is assembled) cannot fit on the disk
    of ``parts``: found before the first window, not when the disk is full."""
    for folder in (parts.parent, parts):  # the room a killed run's temporaries took is free again first
        sweep_once(folder)
    refuse_read_only(parts, "the run's part files and result")
    free = free_bytes(parts)  # (None where it cannot be told, a virtual file system: no check)
    per = 2 * int(sensor_size[0]) * int(sensor_size[1]) * 4
    need = (n + total) * per
    if free is not None and need > free:
        raise DriverError(f"{n} windows to solve and a result of {total} need at least {need / 1e9:.3g} GB for "
                          f"the part files in {parts} and the result (a {sensor_size[0]} x {sensor_size[1]} "
                          f"dense flow each), but the disk has {free / 1e9:.3g} GB free; "
                          + ("use fewer or longer windows, or free space" if n else "free space"))


def _finish(out: Path, parts: Path, windows: list[Window], sensor_size, attrs: dict, keep_parts: bool,
            extra_specs: dict | None = None, progress: bool = False, desc: str = "cmax",
            post: Callable[[Path], object] | None = None) -> None:
    _assemble(out, parts, windows, sensor_size, attrs, extra_specs, progress, desc, post)
    if not keep_parts:
        shutil.rmtree(parts, ignore_errors=True)


def run_windows(solver: Callable, source: EventSource, windows, out: str | os.PathLike, *, jobs: int = 1,
                resume: bool = False, overwrite: bool = False, progress: bool = True, min_events: int = 1,
                sensor_size: tuple[int, int] | None = None, attrs: dict | None = None,
                keep_parts: bool = False, min_window_events: int = 0, lock: bool = True,
                post: Callable[[Path], object] | None = None) -> RunReport:
    """Solve every window and write the result file ``out`` (see the module docstring).

    Args:
        solver: ``solve(events, t0_s, t1_s, sensor_size) -> result`` (picklable when ``jobs > 1`` and
            the platform spawns processes).
        source: an :class:`EventSource`.
        windows: :class:`Window` objects or ``(t0_s, t1_s, e0, e1)`` tuples.
        out: the result file (HDF5). Parts go to ``<out>.parts/``.
        jobs: worker processes (1 = in this process).
        resume: reuse finished parts / a finished result made with the same windows and settings.
        overwrite: replace an existing result (and drop stale parts); otherwise an existing result or
            parts folder is an error.
        progress: show a tqdm progress bar (on stderr).
        min_events: windows with fewer events are flagged ``too_few_events``. Recorded in the result's
            attributes (``min_events``) where it is not 1, so that a resume compares it.
        sensor_size: (H, W); must equal ``source.sensor_size`` when given.
        attrs: settings stored with the result (JSON-able; method, solver settings, source, windowing).
        keep_parts: keep the part files after the result is written.
        min_window_events: solve windows holding fewer events on this many events centred on them
            (see :func:`solve_window`); 0 = off. Recorded in the result's attributes (``min_window_events``)
            where it is not 0; ``attrs`` that name either with another value are refused.
        lock: hold :func:`result_lock` of ``out`` during the run; False only where the caller holds it already.
        post: called with the assembled result file at its temporary path, before it is moved onto ``out``: a
            second pass that rewrites the file in place (``cmax solve --smooth-velocity``), so that ``out`` never
            holds the result without it (a run killed in the pass leaves the earlier file, or none, and the
            parts, for a resume). Not called where a resume finds ``out`` finished already.

    Returns:
        a :class:`RunReport`.

    Raises:
        DriverError: bad arguments, windows outside the source, existing output without
            resume/overwrite, parts or result made with other settings, unreadable/invalid events.
        ResultInUseError: another run is writing ``out`` (:func:`result_lock`).
    """
    start = time.perf_counter()
    out = Path(out)
    if resume and overwrite:
        raise DriverError("choose either resume or overwrite, not both")
    jobs = int(jobs)
    if jobs < 1:
        raise DriverError(f"jobs must be >= 1, got {jobs}")
    min_events = int(min_events)
    if sensor_size is None:
        sensor_size = source.sensor_size
    sensor_size = (int(sensor_size[0]), int(sensor_size[1]))
    if tuple(source.sensor_size) != sensor_size:
        raise DriverError(f"sensor size {sensor_size[0]}x{sensor_size[1]} (H x W) does not match the input's "
                          f"{source.sensor_size[0]}x{source.sensor_size[1]}")
    windows = as_windows(windows)
    n_events = int(source.num_events)
    for i, w in enumerate(windows):
        if not (np.isfinite(w.t0_s) and np.isfinite(w.t1_s)):
            raise DriverError(f"window {i}: times must be finite, got [{w.t0_s}, {w.t1_s})")
        if not 0 <= w.e0 <= w.e1 <= n_events:
            raise DriverError(f"window {i}: event range [{w.e0}, {w.e1}) is not inside the input's "
                              f"{n_events} events")
    attrs = _normalised(_with_run_settings(dict(attrs or {}), min_events, int(min_window_events)))
    with result_lock(out, "cmax solve") if lock else nullcontext():  # from the resume check to the final move
        opened = _open_parts(out, windows, sensor_size, attrs, resume, overwrite, keep_parts, "cmax solve")
        if opened is None:
            return RunReport(out, len(windows), 0, len(windows), time.perf_counter() - start)
        parts, done_ks = opened
        todo = [k for k in range(len(windows)) if k not in done_ks]
        runner = _Runner(solver, source, windows, sensor_size, min_events, parts, min_window_events)
        close = getattr(source, "close", None)
        if jobs > 1 and len(todo) > 1 and callable(close):
            close()  # forked workers must open their own file handles (the source reopens lazily)

        def bar():
            return tqdm(total=len(windows), initial=len(done_ks), disable=not progress, desc="cmax solve",
                        unit="window", file=sys.stderr, dynamic_ncols=True)

        if jobs == 1 or len(todo) <= 1:
            with bar() as progress_bar:
                for k in todo:
                    runner(k)
                    progress_bar.update(1)
                    interrupts.check()  # a Ctrl-C the window's own code lost stops the run here
        else:
            # workers are started (forked) before the progress bar starts its monitor thread
            executor = ProcessPoolExecutor(min(jobs, len(todo)), mp_context=_mp_context(),
                                           initializer=_init_worker, initargs=(runner, os.getpid()))
            try:
                chain = int(getattr(solver, "warm_chain", 0))
                if chain > 0:  # a warm-start chain's windows in order, in one process (each starts from the one before)
                    chains: dict[int, list[int]] = {}
                    for k in todo:
                        chains.setdefault(k // chain, []).append(k)
                    futures = [executor.submit(_work_chain, ks) for ks in chains.values()]
                else:
                    futures = [executor.submit(_work, k) for k in todo]
                with bar() as progress_bar:
                    for future in as_completed(futures):
                        done = future.result()
                        progress_bar.update(len(done) if chain > 0 else 1)
                        interrupts.check()
            except BrokenProcessPool as exc:
                if interrupts.requested():  # the workers died of the Ctrl-C
                    raise KeyboardInterrupt from exc
                raise DriverError(f"a worker process died ({exc}; out of memory?); the finished windows are "
                                  f"kept in {parts}, run again with resume to continue") from exc
            finally:
                executor.shutdown(wait=True, cancel_futures=True)

        _finish(out, parts, windows, sensor_size, attrs, keep_parts, progress=progress, desc="cmax solve", post=post)
        return RunReport(out, len(windows), len(todo), len(done_ks), time.perf_counter() - start)


def run_records(record_of: Callable[[int, Window], WindowRecord], windows, out: str | os.PathLike,
                sensor_size: tuple[int, int], *, attrs: dict | None = None, resume: bool = False,
                overwrite: bool = False, progress: bool = True, desc: str = "windows",
                command: str = "cmax", keep_parts: bool = False, extra_specs: dict | None = None,
                lock: bool = True) -> RunReport:
    """Write the result file ``out`` from ``record_of(k, window)`` for every window not done yet, in this
    process and in order: the part files, resume rules and atomic assembly of :func:`run_windows`, for work
    that is not a per-window solver of the window's own events (a network reading its own input, e.g.
    :func:`learned.predict.predict`). ``command`` names the command in the resume / overwrite hints.
    ``extra_specs`` (``{name: (shape, dtype)}``) declares the records' extra arrays, so that the file has
    them, with those dtypes, even without windows; otherwise they are taken from the parts. ``lock``: as
    :func:`run_windows`'.

    Raises:
        DriverError: as :func:`run_windows` for existing output, parts or results of other settings, or
            another run writing ``out`` (:class:`ResultInUseError`). An
            exception of ``record_of`` propagates, the windows finished before it kept for a resume.
    """
    start = time.perf_counter()
    out = Path(out)
    if resume and overwrite:
        raise DriverError("choose either resume or overwrite, not both")
    sensor_size = (int(sensor_size[0]), int(sensor_size[1]))
    windows = as_windows(windows)
    attrs = _normalised(dict(attrs or {}))
    with result_lock(out, command) if lock else nullcontext():  # from the resume check to the final move
        opened = _open_parts(out, windows, sensor_size, attrs, resume, overwrite, keep_parts, command)
        if opened is None:
            return RunReport(out, len(windows), 0, len(windows), time.perf_counter() - start)
        parts, done_ks = opened
        todo = [k for k in range(len(windows)) if k not in done_ks]
        with tqdm(total=len(windows), initial=len(done_ks), disable=not progress, desc=desc, unit="window",
                  file=sys.stderr, dynamic_ncols=True) as bar:
            for k in todo:
                record = record_of(k, windows[k])
                if (record.t0_s, record.t1_s, record.event_i0, record.event_i1) != (
                        windows[k].t0_s, windows[k].t1_s, windows[k].e0, windows[k].e1):
                    raise DriverError(f"window {k}: the record is for [{record.t0_s}, {record.t1_s}) events "
                                      f"[{record.event_i0}, {record.event_i1}), not for {windows[k]}")
                _write_part(parts, k, record)
                bar.update(1)
                interrupts.check()
        _finish(out, parts, windows, sensor_size, attrs, keep_parts, extra_specs, progress, desc)
        return RunReport(out, len(windows), len(todo), len(done_ks), time.perf_counter() - start)


def _assemble(out: Path, parts: Path, windows: list[Window], sensor_size, attrs: dict,
              extra_specs: dict | None = None, progress: bool = False, desc: str = "cmax",
              post: Callable[[Path], object] | None = None) -> None:
    """The result file from the parts; the extra arrays as ``extra_specs`` declares them (``{name: (shape,
    dtype)}``), else as the parts hold them (their shapes must agree, dtypes are promoted). ``progress``: a bar
    (``desc``, "writing the result") of the windows written: about 10 ms a window at 260 x 346, minutes for the
    frame windows of a long sequence, after the run's own bar has reached its end. ``post``: as
    :func:`run_windows`' (:meth:`~cmax.result_file.ResultWriter.commit`)."""
    specs: dict = {}
    for k in range(len(windows) if extra_specs is None else 0):
        with np.load(_part_path(parts, k), allow_pickle=False) as z:
            for key in z.files:
                if key.startswith("extra."):
                    name, arr = key[len("extra."):], z[key]
                    if name not in specs:
                        specs[name] = (arr.shape, arr.dtype)
                    elif specs[name][0] != arr.shape:
                        raise DriverError(f"the solver returned extra array {name!r} with shape {arr.shape} "
                                          f"in window {k} but {specs[name][0]} before; parts kept in {parts}")
                    else:
                        specs[name] = (arr.shape, np.result_type(specs[name][1], arr.dtype))
    writer = ResultWriter(out, len(windows), sensor_size, attrs, specs if extra_specs is None else extra_specs)
    try:
        with tqdm(total=len(windows), disable=not progress, desc=f"{desc}: writing the result", unit="window",
                  file=sys.stderr, dynamic_ncols=True) as bar:
            for k in range(len(windows)):
                writer.write(k, _read_part(_part_path(parts, k)))
                bar.update(1)
    except BaseException:
        writer.abort()
        raise
    writer.commit(post)
