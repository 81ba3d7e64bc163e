"""The result file of a sequence solve (HDF5), shared by every solver: writer, reader, summary.

One file holds K windows. Datasets (all first dimension K):

=====================  =====================  ==========================================================
key                    shape, dtype           meaning
=====================  =====================  ==========================================================
``t0_s``, ``t1_s``     (K,) float64           window start / end [s] (absolute, as the input's clock)
``flow_px_per_s``      (K, 2, H, W) float32   dense flow (dx, dy) [px/s]; chunked per window, lzf
``loss_before``        (K,) float64           the solver's loss at zero motion (NaN if not solved)
``loss_after``         (K,) float64           the loss at the solution (NaN if not solved)
``seconds``            (K,) float64           solver time for the window [s]
``iterations``         (K,) int64             optimizer iterations
``num_events``         (K,) int64             events the window was solved on: its own range, or with
                                              ``min_window_events`` (:mod:`cmax.driver`) the longer range
                                              centred on it (the learned predictors: its own range; their
                                              input's count is the extra ``input_num_events``)
``status``             (K,) UTF-8 strings     ``ok``, or a short reason: ``too_few_events``,
                                              ``zero_duration``, ``error: <Type>: <message>``, ...
``event_i0/_i1``       (K,) int64             the window's event index range in the input (optional)
any other dataset      (K, ...)               an extra per-window array of the solver (for example
                                              ``patch_flow_px_per_s`` (K, 2, gh, gw) or
                                              ``angular_velocity_rad_per_s`` (K, 3)); listed in the
                                              ``extra_keys`` attribute
=====================  =====================  ==========================================================

An extra holds, for a window without it (a flagged window: the solver did not run), NaN where it is floating
point and -1 where it is a signed integer (:class:`ResultWriter`'s ``fill``). A bool or unsigned extra has no
such value (False / 0 would read as a real answer), so :class:`ResultWriter` refuses one unless its fill is
given explicitly: a solver returns flags and counts as int64 (or floats) instead; none of the built-in ones
returns either dtype, and :mod:`cmax.driver` flags the windows of a solver that does.

Attributes: ``format = "cmax-result"``, ``format_version``, ``attrs_json`` (every setting: method name,
solver settings, source file, windowing options, as JSON, read back exactly) and the same settings
flattened into plain attributes (``solver.patch_size`` ...) for tools such as ``h5dump``. Each dataset of a
known meaning has the attributes ``unit`` and ``description`` (the velocities also ``frame``), so that a tool
reading the file with plain h5py can tell its units and conventions (:func:`dataset_attrs`); no reader needs them.

Every reader refuses a file whose ``format_version`` is newer than :data:`FORMAT_VERSION` (a later cmax's
layout, which this one would misread) or is not a positive integer; a file without the attribute (written by
hand or by another tool) is read as this version, its keys and shapes checked one by one as always.

Files are written to a temporary file in the target folder and moved into place (``os.replace``), so
a reader never sees a half-written result; :class:`ResultWriter` writes window by window, so a result
larger than memory can be assembled.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .atomic import DISK_FULL, commit_temp, discard_temp, make_temp, require_free, sweep_once
from .mvsec import hdf5_kind, kind_hint

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "REQUIRED_KEYS",
    "ResultFileError",
    "ResultWriter",
    "SolveResult",
    "WindowArray",
    "WindowRecord",
    "dataset_attrs",
    "depth_unit_problem",
    "positive_whole",
    "read_result",
    "read_window_array",
    "read_window_flow",
    "summarize",
    "to_jsonable",
    "write_result",
]

FORMAT_NAME = "cmax-result"
FORMAT_VERSION = 1

_SCALAR_KEYS = {
    "t0_s": np.float64, "t1_s": np.float64, "loss_before": np.float64, "loss_after": np.float64,
    "seconds": np.float64, "iterations": np.int64, "num_events": np.int64,
}
_OPTIONAL_KEYS = {"event_i0": np.int64, "event_i1": np.int64}
REQUIRED_KEYS = ("t0_s", "t1_s", "flow_px_per_s", "loss_before", "loss_after", "seconds", "iterations",
                 "num_events", "status")
_RESERVED = set(REQUIRED_KEYS) | set(_OPTIONAL_KEYS)


METRIC_INVERSE_DEPTH_UNIT = "1/m"
"""``inverse_depth_unit`` of a metric ``inverse_depth`` (the stereo solver's)."""
RELATIVE_INVERSE_DEPTH_UNIT = "relative: 1 / (distance per second) at |v| = 1 (monocular; scale unknown)"
"""``inverse_depth_unit`` of the monocular solver's ``inverse_depth`` (:mod:`cmax.egomotion`)."""


def inverse_depth_is_metric(attrs: dict) -> bool:
    """Whether a result file's ``inverse_depth`` is metric (1/m): its ``inverse_depth_unit`` attribute says
    so; without one (a file written by hand, or by the stereo solver before the attribute), unless its
    ``method`` is the monocular ``egomotion`` or its ``linear_velocity_unit`` a unit vector."""
    if "inverse_depth_unit" in attrs:
        return attrs["inverse_depth_unit"] == METRIC_INVERSE_DEPTH_UNIT
    return attrs.get("method") != "egomotion" and not str(attrs.get("linear_velocity_unit", "")).startswith("unit")


def depth_unit_problem(attrs: dict) -> str | None:
    """Why a result's ``depth_m`` cannot be read as metres, the README's unit: its ``depth_unit`` attribute names
    another (a depth in mm was scored as metres, 1000 times off, without a word); None where the attribute says
    ``m`` or is not there."""
    unit = attrs.get("depth_unit")
    if unit is None or unit == "m":
        return None
    return (f"attribute depth_unit is {unit!r}, but depth_m is depth in metres (the README's result file): store "
            "it in metres, depth_unit \"m\"")


#: The camera frame the velocities of a result are in (``frame`` attribute of the velocity datasets).
CAMERA_FRAME = "camera: the camera's own (moving) frame, x right, y down, z forward (optical axis)"
RECTIFIED_FRAME = ("rectified camera: the frame of the calibration's rectified camera, X_rect = R X_cam (R its "
                   "rectification_matrix; the file's rectified_events, calibration_file / calibration)")

_POSE = ("constant over the window; the camera's pose at t1_s in its frame at t0_s, inv(T_world_cam(t0_s)) "
         "T_world_cam(t1_s), is the SE(3) exponential of (w, v) (t1_s - t0_s) (cmax.se3.twist_to_pose)")
_DESCRIPTIONS = {
    "t0_s": ("s", "window start on the input's clock (events t0_s <= t < t1_s)"),
    "t1_s": ("s", "window end on the input's clock (exclusive)"),
    "flow_px_per_s": ("px/s", "(dx, dy) at each pixel (x = column, y = row): the displacement over the window of "
                              "the point at that pixel at t0_s, divided by t1_s - t0_s (times t1_s - t0_s: pixels "
                              "per window)"),
    "loss_before": ("1", "the solver's timestamp loss at zero motion (NaN: not solved)"),
    "loss_after": ("1", "the solver's timestamp loss at its solution (NaN: not solved)"),
    "seconds": ("s", "the solver's time for the window"),
    "iterations": ("1", "optimizer iterations"),
    "num_events": ("1", "events the window was solved on"),
    "status": ("", "ok, or the reason the window was flagged"),
    "event_i0": ("1", "index of the window's first event in the input (-1: not given)"),
    "event_i1": ("1", "index one past the window's last event in the input (-1: not given)"),
    "patch_flow_px_per_s": ("px/s", "the patch solver's flow per patch (dx, dy), as flow_px_per_s"),
    "angular_velocity_rad_per_s": ("rad/s", "the camera's angular velocity (w) in its own frame (attribute frame), "
                                            + _POSE),
    "linear_velocity": (None, "the camera's linear velocity (v) in its own frame (attribute frame), " + _POSE),
    "linear_velocity_per_window": (None, "the solver's own linear_velocity of the window, before --smooth-velocity"),
    "inverse_depth": (None, "1 / depth along the optical axis (z) at each pixel of the flow's grid, of the scene "
                            "the window's events saw (cmax evaluate: against the GT depth frame nearest t0_s)"),
    "relative_inverse_depth": (None, "the monocular inverse depth of the windows the stereo step flagged, as "
                                     "inverse_depth"),
    "depth_m": ("m", "depth along the optical axis (z) at each pixel of the flow's grid (cmax evaluate: against "
                     "the GT depth frame nearest t0_s)"),
}
_UNIT_ATTRS = {"linear_velocity": "linear_velocity_unit", "linear_velocity_per_window": "linear_velocity_unit",
               "inverse_depth": "inverse_depth_unit", "relative_inverse_depth": "relative_inverse_depth_unit"}
_RELATIVE_NOTE = ("; monocular, without scale: 1 / (depth in units of the distance the camera travels in 1 s), i.e. "
                  "|v| / z with |v| the true speed in m/s: divided by that speed it is 1/m")


def dataset_attrs(name: str, attrs: dict) -> dict:
    """The attributes that say what the dataset ``name`` of a result file with the settings ``attrs`` holds
    (``unit``, ``description``; the velocities' ``frame``), so that a tool reading the file with plain h5py
    need not know this module: {} for a name without a known meaning. A unit the settings leave open (a
    ``linear_velocity`` without ``linear_velocity_unit``) is "not stated"."""
    if name not in _DESCRIPTIONS:
        return {}
    unit, text = _DESCRIPTIONS[name]
    if unit is None:
        unit = str(attrs.get(_UNIT_ATTRS[name], "not stated"))
    if name in ("inverse_depth", "relative_inverse_depth") and unit.startswith("relative"):
        text += _RELATIVE_NOTE
    if name == "flow_px_per_s" and attrs.get("flow_grid") == "rectified":
        text += "; on the rectified pixel grid (rectify_map_file)"
    out = {"unit": unit, "description": text}
    if name in ("angular_velocity_rad_per_s", "linear_velocity", "linear_velocity_per_window"):
        out["frame"] = RECTIFIED_FRAME if attrs.get("rectified_events") else CAMERA_FRAME
    return out


class ResultFileError(ValueError):
    """A result file (or data for one) that is missing a key or is inconsistent; names file and key."""


@dataclass(frozen=True, eq=False)
class WindowRecord:
    """One window's row of a result file.

    ``flow_px_per_s`` is (2, H, W) float32 [px/s]; ``extras`` maps names to per-window arrays of fixed
    shape (the solver's extra outputs; see :func:`cmax.driver.result_to_record`).
    """

    t0_s: float
    t1_s: float
    flow_px_per_s: np.ndarray
    loss_before: float
    loss_after: float
    seconds: float
    iterations: int
    num_events: int
    status: str
    event_i0: int = -1
    event_i1: int = -1
    extras: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class SolveResult:
    """A whole result file in memory (see the module docstring for shapes and units).

    ``flow_px_per_s`` is None when read with ``load_flow=False``. ``status`` is a tuple of str.
    """

    t0_s: np.ndarray
    t1_s: np.ndarray
    flow_px_per_s: np.ndarray | None
    loss_before: np.ndarray
    loss_after: np.ndarray
    seconds: np.ndarray
    iterations: np.ndarray
    num_events: np.ndarray
    status: tuple
    sensor_size: tuple[int, int]
    event_i0: np.ndarray | None = None
    event_i1: np.ndarray | None = None
    extras: dict = field(default_factory=dict)
    attrs: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t0_s.shape[0])

    @property
    def ok(self) -> np.ndarray:
        """(K,) bool: windows whose status is ``ok``."""
        return np.array([s == "ok" for s in self.status], dtype=bool)


def to_jsonable(value):
    """Settings as plain JSON values (dicts, lists, numbers, strings, None); numpy values and paths are
    converted, tuples become lists. Anything else raises :class:`ResultFileError`."""
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise ResultFileError(f"attribute value {value!r} ({type(value).__name__}) cannot be stored; "
                          "use numbers, strings, lists or dicts of them")


def _flatten(prefix: str, value, out: dict) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
        return
    if value is None:
        out[prefix] = "None"
    elif isinstance(value, list):
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value) and value:
            out[prefix] = np.asarray(value)
        else:
            out[prefix] = json.dumps(value)
    else:
        out[prefix] = value


class ResultWriter:
    """Writes a result file window by window into a temporary file; :meth:`commit` moves it into place.

    Args:
        path: the final file.
        num_windows: K.
        sensor_size: (H, W) of the flow.
        attrs: settings (JSON-able dict; nested dicts allowed), stored as described in the module doc.
        extra_specs: ``{name: (shape, dtype)}`` of the extra per-window arrays (shape without K).
        fill: ``{name: value}`` fill value of extras for windows that do not have them (default NaN for
            floating dtypes, -1 for signed integers; bool and unsigned extras have no default, which a window's
            real value could not be told from, and are refused here unless ``fill`` names theirs: module
            docstring). A fill the extra's dtype cannot hold is refused.

    Use as a context manager: the file is committed when the block ends normally and the temporary
    file removed when it raises.
    """

    def __init__(self, path: str | os.PathLike, num_windows: int, sensor_size: tuple[int, int],
                 attrs: dict | None = None, extra_specs: dict | None = None,
                 fill: dict | None = None) -> None:
        self.path = Path(path)
        k = int(num_windows)
        if k < 0:
            raise ResultFileError(f"number of windows must be >= 0, got {num_windows}")
        h, w = int(sensor_size[0]), int(sensor_size[1])
        if h < 1 or w < 1:
            raise ResultFileError(f"sensor size must be positive (H, W), got {sensor_size}")
        self.num_windows, self.sensor_size = k, (h, w)
        self.attrs = to_jsonable(dict(attrs or {}))
        self.extra_specs = {}
        fill = dict(fill or {})
        for name, (shape, dtype) in (extra_specs or {}).items():
            if name in _RESERVED or "/" in name or not name:
                raise ResultFileError(f"extra array name {name!r} is reserved or invalid")
            self.extra_specs[name] = (tuple(int(s) for s in shape), np.dtype(dtype))
            _check_fill(name, np.dtype(dtype), fill)
        self._written = np.zeros(k, dtype=bool)
        # (uncompressed: lzf saves little on float flows; HDF5 can crash the process on a full disk); the room a
        # killed run's temporaries took is free again first
        self.path.parent.mkdir(parents=True, exist_ok=True)
        sweep_once(self.path.parent)
        require_free(self.path, k * (2 * h * w * 4 + sum(int(np.prod(shape)) * dt.itemsize
                                                         for shape, dt in self.extra_specs.values())),
                     "the result file (uncompressed)")
        self._tmp = make_temp(self.path)
        try:
            self._f = h5py.File(self._tmp, "w")
            self._create(fill)
        except BaseException:
            self.abort()
            raise

    def _create(self, fill: dict) -> None:
        f, k, (h, w) = self._f, self.num_windows, self.sensor_size
        for name, dtype in {**_SCALAR_KEYS, **_OPTIONAL_KEYS}.items():
            init = np.nan if np.dtype(dtype).kind == "f" else (-1 if name.startswith("event_") else 0)
            f.create_dataset(name, data=np.full(k, init, dtype=dtype))
        f.create_dataset("flow_px_per_s", shape=(k, 2, h, w), dtype=np.float32,
                         chunks=(1, 2, h, w) if k else None, compression="lzf" if k else None,
                         fillvalue=0.0)
        f.create_dataset("status", shape=(k,), dtype=h5py.string_dtype("utf-8"))
        for name, (shape, dtype) in self.extra_specs.items():
            value = fill.get(name, np.nan if dtype.kind in "fc" else -1)
            big = int(np.prod(shape)) >= 4096
            f.create_dataset(name, shape=(k, *shape), dtype=dtype, fillvalue=value,
                             chunks=(1, *shape) if big and k else None,
                             compression="lzf" if big and k else None)
        for name, ds in f.items():
            ds.attrs.update(dataset_attrs(name, self.attrs))
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["attrs_json"] = json.dumps(self.attrs, sort_keys=True)
        f.attrs["extra_keys"] = json.dumps(sorted(self.extra_specs))
        flat: dict = {}
        _flatten("", self.attrs, flat)
        for key, value in flat.items():
            if key in ("format", "format_version", "attrs_json", "extra_keys"):
                raise ResultFileError(f"{self.path}: attribute name {key!r} is reserved (the file's layout "
                                      "attributes: format, format_version, attrs_json, extra_keys)")
            f.attrs[key] = value

    def write(self, k: int, record: WindowRecord) -> None:
        """Store window ``k``."""
        k = int(k)
        if not 0 <= k < self.num_windows:
            raise ResultFileError(f"window index {k} outside [0, {self.num_windows})")
        flow = np.asarray(record.flow_px_per_s)
        if flow.shape != (2, *self.sensor_size):
            raise ResultFileError(f"window {k}: flow_px_per_s has shape {flow.shape}, expected "
                                  f"(2, {self.sensor_size[0]}, {self.sensor_size[1]})")
        f = self._f
        for name in (*_SCALAR_KEYS, *_OPTIONAL_KEYS):
            f[name][k] = getattr(record, name)
        f["flow_px_per_s"][k] = flow.astype(np.float32, copy=False)
        f["status"][k] = str(record.status)
        unknown = set(record.extras) - set(self.extra_specs)
        if unknown:
            raise ResultFileError(f"window {k}: extra arrays {sorted(unknown)} were not declared")
        for name, value in record.extras.items():
            shape, dtype = self.extra_specs[name]
            value = np.asarray(value)
            if value.shape != shape:
                raise ResultFileError(f"window {k}: extra array {name!r} has shape {value.shape}, "
                                      f"expected {shape} (as the other windows)")
            f[name][k] = value.astype(dtype, copy=False)
        self._written[k] = True

    def commit(self, post: Callable[[Path], object] | None = None) -> Path:
        """Close the temporary file and move it into place. Every window must have been written.

        ``post``: called with the closed temporary file before the move, for a second pass that rewrites it in
        place (:func:`update_result` of that path: ``cmax solve --smooth-velocity``), so that the file is never
        seen at its place without it; where ``post`` raises (or the process is killed in it) the temporary file
        is dropped and the earlier file at the place, if any, is untouched."""
        if not self._written.all():
            missing = np.flatnonzero(~self._written)
            self.abort()
            raise ResultFileError(f"{self.path}: windows {missing[:10].tolist()} were never written")
        try:
            self._f.close()  # HDF5 writes what it cached: a full disk shows here
        except Exception as exc:  # noqa: BLE001 - HDF5 reports a failed write as RuntimeError or OSError
            self.abort()
            text = str(exc)
            if any(f"errno = {e}" in text for e in DISK_FULL) or "No space left" in text or "quota" in text.lower():
                raise OSError(errno.ENOSPC, f"No space left on device (or quota) writing {self.path}") from exc
            raise
        try:
            if post is not None:
                post(self._tmp)
            commit_temp(self._tmp, self.path)  # flushed to the disk first: a power loss leaves no empty result
        except BaseException:
            self.abort()
            raise
        self._tmp = None
        return self.path

    def abort(self) -> None:
        """Drop the temporary file."""
        f = getattr(self, "_f", None)
        if f is not None and f.id.valid:
            try:
                f.close()
            except Exception:  # noqa: BLE001 - a file that failed to write: it is dropped all the same
                pass
        discard_temp(self._tmp)
        self._tmp = None

    def __enter__(self) -> ResultWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def _check_fill(name: str, dtype: np.dtype, fill: dict) -> None:
    """ResultFileError for an extra of ``dtype`` whose fill (``fill[name]``, else the default) is missing (bool
    and unsigned: no value tells a window without it from a real answer) or not a value of the dtype."""
    if name not in fill:
        if dtype.kind in "bu":
            raise ResultFileError(
                f"extra array {name!r} has dtype {dtype}, which holds no value for a window without it (a flagged "
                f"window would read as {'False' if dtype.kind == 'b' else '0'}, a real answer); store it as int64 "
                "(-1 there) or as a float (NaN there), or give the writer its fill explicitly")
        return
    value = fill[name]
    try:
        stored = np.asarray(value).astype(dtype)
        ok = np.asarray(value).shape == () and (stored == value or (np.isnan(stored) and np.isnan(value)))
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ResultFileError(f"extra array {name!r}: fill {value!r} is not a value of its dtype {dtype}")


def write_result(path: str | os.PathLike, result: SolveResult) -> Path:
    """Write a whole in-memory :class:`SolveResult` (atomic). (Every window has every extra: a bool or unsigned
    extra needs no fill here, and the writer is given 0, which no window keeps.)"""
    if result.flow_px_per_s is None:
        raise ResultFileError("write_result needs flow_px_per_s (read the result with load_flow=True)")
    k = len(result)
    specs = {n: (np.asarray(v).shape[1:], np.asarray(v).dtype) for n, v in result.extras.items()}
    fill = {n: 0 for n, (_, dtype) in specs.items() if dtype.kind in "bu"}
    with ResultWriter(path, k, result.sensor_size, result.attrs, specs, fill) as writer:
        for i in range(k):
            writer.write(i, WindowRecord(
                float(result.t0_s[i]), float(result.t1_s[i]), result.flow_px_per_s[i],
                float(result.loss_before[i]), float(result.loss_after[i]), float(result.seconds[i]),
                int(result.iterations[i]), int(result.num_events[i]), result.status[i],
                -1 if result.event_i0 is None else int(result.event_i0[i]),
                -1 if result.event_i1 is None else int(result.event_i1[i]),
                {n: np.asarray(v)[i] for n, v in result.extras.items()}))
    return Path(path)


def _version_problem(path: Path, f: h5py.File) -> str | None:
    """Why this cmax cannot read the result file ``f`` by its ``format_version`` attribute, or None (module
    docstring; a file of another kind is left to the missing keys' message, which says what it is)."""
    if "format_version" not in f.attrs or hdf5_kind(f) not in (None, "cmax:" + FORMAT_NAME):
        return None
    return format_version_problem(path, f.attrs["format_version"], FORMAT_VERSION, key="attribute format_version")


def positive_whole(value) -> int | None:
    """``value`` as an int where it is a whole number >= 1 (an int, or an integral float as a JSON or HDF5 reader
    may give one; not a bool, not text), else None: a version or a count read from a file."""
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        return None
    return value


def format_version_problem(path, value, current: int, *, key: str = "format_version",
                           reader: str = "this cmax reads", newer: str = "the file was written by a newer cmax",
                           action: str = "read it with the cmax that wrote it, or a later one") -> str | None:
    """Why a file (``path``) whose ``key`` holds ``value`` cannot be read by a reader of versions up to
    ``current``, or None: the one rule of cmax's versioned outputs (result files, ``metrics.json``). A version
    is a positive integer (a numpy scalar, a one-element array or an integral float are taken as one); a
    newer one is refused; ``reader``, ``newer`` and ``action`` word the message."""
    if isinstance(value, np.ndarray) and value.shape in ((), (1,)):
        value = value.reshape(()).item()
    elif isinstance(value, np.generic):
        value = value.item()
    if positive_whole(value) is None:
        return (f"{path}: {key} is {value!r}, not a format version (a positive integer; {reader} format_version "
                f"{current})")
    value = positive_whole(value)
    if value > current:
        return (f"{path}: format_version {value}: {newer}, and {reader} format_version {current} (at most); "
                f"{action}")
    return None


#: The files (by :func:`_identity`) whose ``format_version`` this process found readable: the per-window readers
#: (:func:`read_window_flow`, called once per window by the evaluation and the teacher datasets) open the file
#: each time, and reading the attributes again took about as long as reading a 260 x 346 window's flow.
_VERSION_READABLE: set = set()
_VERSION_READABLE_MAX = 256


def _identity(f: h5py.File):
    """The open file ``f`` as the file system knows it (device, inode, size, change times), or None where its
    descriptor cannot be had (another HDF5 driver): a file replaced or edited since is another."""
    try:
        st = os.fstat(f.id.get_vfd_handle())
    except (OSError, TypeError, ValueError, AttributeError):
        return None
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns


def _open(path: Path) -> h5py.File:
    """``path`` open for reading; ResultFileError naming it where it is missing, not HDF5, or of a
    ``format_version`` this cmax cannot read (:func:`_version_problem`; checked once per file and change)."""
    if not path.exists():
        raise ResultFileError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ResultFileError(f"{path}: cannot open as HDF5 (not HDF5, or truncated): {exc}") from exc
    try:
        key = _identity(f)
        if key is not None and key in _VERSION_READABLE:
            return f
        problem = _version_problem(path, f)
    except BaseException:
        f.close()
        raise
    if problem:
        f.close()
        raise ResultFileError(problem)
    if key is not None:
        if len(_VERSION_READABLE) >= _VERSION_READABLE_MAX:
            _VERSION_READABLE.clear()
        _VERSION_READABLE.add(key)
    return f


def _plain_attr(value):
    """An HDF5 attribute of a file without ``attrs_json`` (written by hand or by another tool) as a plain value:
    an array as a list, and text stored as fixed-length bytes (what ``np.bytes_``, C and MATLAB writers store)
    as ``str`` (UTF-8), as h5py gives variable-length text: as bytes, an ``inverse_depth_unit`` of ``"1/m"``
    read as a relative depth and an evaluation's ``metrics.json`` could not be written."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, list):
        return [_plain_attr(v) for v in value]
    if isinstance(value, bytes):  # (np.bytes_ too)
        return value.decode("utf-8", errors="replace")
    return value


class WindowArray:
    """A per-window extra array of a result file left on the disk (:func:`read_result`'s ``lazy_extras``):
    ``shape``, ``dtype``, ``ndim`` and ``len()`` are the dataset's, and ``array[k]`` (an integer window index)
    reads window ``k`` alone, in the stored dtype. A dense map per window (the egomotion solvers' (K, H, W)
    ``inverse_depth``, 0.36 MB a window at 260 x 346) is then read one window at a time instead of the whole
    sequence's at once."""

    def __init__(self, path: str | os.PathLike, key: str, shape: tuple, dtype) -> None:
        self.path, self.key = Path(path), str(key)
        self.shape, self.dtype = tuple(int(s) for s in shape), np.dtype(dtype)

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, k) -> np.ndarray:
        if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)):
            raise TypeError(f"{self.path}: {self.key}: a WindowArray is read one window at a time (an integer "
                            f"index), got {k!r}")
        k = int(k)
        if not -self.shape[0] <= k < self.shape[0]:
            raise IndexError(f"{self.path}: {self.key}: window {k} outside [0, {self.shape[0]})")
        try:
            with _open(self.path) as f:
                ds = f.get(self.key)
                if not isinstance(ds, h5py.Dataset) or ds.shape != self.shape:
                    raise ResultFileError(f"{self.path}: {self.key}: missing or of another shape than when the file "
                                          f"was read, {self.shape} (the file was replaced?)")
                return np.asarray(ds[k])
        except OSError as exc:
            raise ResultFileError(f"{self.path}: {self.key}: cannot read window {k} ({exc})") from exc

    def __repr__(self) -> str:
        return f"WindowArray({str(self.path)!r}, {self.key!r}, shape={self.shape}, dtype={self.dtype})"


def read_result(path: str | os.PathLike, load_flow: bool = True, extras=None,
                lazy_extras: bool = False) -> SolveResult:
    """Read and check a result file.

    Args:
        load_flow: also read ``flow_px_per_s`` (K, 2, H, W) into memory (else it is None; see
            :func:`read_window_flow`).
        extras: names of the extra arrays to read (those the file has); default None: all of them.
        lazy_extras: extras of two or more dimensions per window (``(K, H, W)`` and the like: the egomotion
            solvers' dense inverse depth) are :class:`WindowArray` objects, read one window at a time, instead
            of arrays in memory (whose size grows with the sequence: 0.36 MB a window for a 260 x 346 map).

    Raises:
        ResultFileError: not a readable HDF5 file, a ``format_version`` newer than :data:`FORMAT_VERSION` (or
            not a version), a missing key, or arrays whose first dimension is not the same K (the message names
            the file and the key).
    """
    path = Path(path)
    f = _open(path)
    try:
        with f:
            missing = [key for key in REQUIRED_KEYS if not isinstance(f.get(key), h5py.Dataset)]
            if missing:
                raise ResultFileError(f"{path}: missing key(s) {missing} (has {sorted(f.keys())})"
                                      f"{kind_hint(f, 'cmax:' + FORMAT_NAME)}")
            k = int(f["t0_s"].shape[0]) if f["t0_s"].ndim == 1 else -1
            if k < 0:
                raise ResultFileError(f"{path}: t0_s must be 1-D, got shape {f['t0_s'].shape}")
            flow_ds = f["flow_px_per_s"]
            if flow_ds.ndim != 4 or flow_ds.shape[1] != 2 or flow_ds.shape[0] != k:
                raise ResultFileError(f"{path}: flow_px_per_s has shape {flow_ds.shape}, expected "
                                      f"({k}, 2, H, W) for K={k} windows")
            if flow_ds.dtype.kind not in "fiu":  # (read window by window later: a string failed there, unnamed)
                raise ResultFileError(f"{path}: flow_px_per_s must hold numbers (float32 px/s), got {flow_ds.dtype}")
            cols = {}
            for name, dtype in {**_SCALAR_KEYS, **_OPTIONAL_KEYS}.items():
                ds = f.get(name)
                if ds is None and name in _OPTIONAL_KEYS:
                    cols[name] = None
                    continue
                if ds.shape != (k,):
                    raise ResultFileError(f"{path}: {name} has shape {ds.shape}, expected ({k},) "
                                          f"(inconsistent number of windows)")
                try:
                    cols[name] = np.asarray(ds[()], dtype=dtype)
                except (TypeError, ValueError) as exc:
                    raise ResultFileError(f"{path}: {name} must hold {np.dtype(dtype)} numbers, got {ds.dtype} "
                                          f"({exc})") from exc
            if f["status"].shape != (k,):
                raise ResultFileError(f"{path}: status has shape {f['status'].shape}, expected ({k},)")
            if h5py.check_string_dtype(f["status"].dtype) is None:
                raise ResultFileError(f"{path}: status must hold strings (variable-length UTF-8), got "
                                      f"{f['status'].dtype}")
            status = tuple(str(s) for s in f["status"].asstr()[()]) if k else ()
            if "attrs_json" in f.attrs:
                try:
                    attrs = json.loads(f.attrs["attrs_json"])
                except (TypeError, ValueError) as exc:
                    raise ResultFileError(f"{path}: attribute attrs_json is not JSON ({exc})") from exc
                if not isinstance(attrs, dict):
                    raise ResultFileError(f"{path}: attribute attrs_json must be a JSON object, got a JSON "
                                          f"{type(attrs).__name__}")
            else:
                attrs = {key: _plain_attr(v) for key, v in f.attrs.items()}
            wanted = None if extras is None else set(extras)
            extras = {}
            for name, obj in f.items():
                if name in _RESERVED or not isinstance(obj, h5py.Dataset):
                    continue
                if wanted is not None and name not in wanted:
                    continue
                if obj.ndim < 1 or obj.shape[0] != k:
                    raise ResultFileError(f"{path}: extra array {name} has shape {obj.shape}, expected "
                                          f"first dimension {k}")
                extras[name] = (WindowArray(path, name, obj.shape, obj.dtype) if lazy_extras and obj.ndim >= 3
                                else np.asarray(obj[()]))
            try:
                flow = np.asarray(flow_ds[()], dtype=np.float32) if load_flow else None
            except OSError as exc:
                raise ResultFileError(f"{path}: flow_px_per_s: cannot read ({exc})") from exc
            return SolveResult(
                cols["t0_s"], cols["t1_s"], flow, cols["loss_before"], cols["loss_after"], cols["seconds"],
                cols["iterations"], cols["num_events"], status,
                (int(flow_ds.shape[2]), int(flow_ds.shape[3])),
                cols["event_i0"], cols["event_i1"], extras, attrs)
    except OSError as exc:
        raise ResultFileError(f"{path}: cannot read (truncated or corrupt): {exc}") from exc


#: The standard per-window arrays :func:`update_result` may rewrite window by window.
UPDATABLE_ROWS = ("flow_px_per_s", "loss_after")


def update_result(path: str | os.PathLike, extras=None, attrs: dict | None = None, rows=None) -> Path:
    """Replace or add per-window extra arrays (``{name: (K, ...) array}``) and settings (merged into the
    file's ``attrs_json`` and flat attributes) of the result file ``path`` without reading its flow: a
    copy of the file is changed and moved into place (atomic).

    ``rows``: an iterable (a generator, say) of ``(key, k, value)``: window ``k`` of the standard array
    ``key`` (one of :data:`UPDATABLE_ROWS`) replaced, each written to the copy as it comes (so that no more
    than one window's flow need be in memory). ``extras`` may be a callable returning the dict, called
    after ``rows`` is consumed (when the extras depend on what the rows computed).

    ResultFileError naming the file and key for a reserved name, an array of another K, or a row of another
    shape or outside the file; the file is then left as it was."""
    path = Path(path)
    _open(path).close()
    tmp = make_temp(path)
    try:
        shutil.copyfile(path, tmp)
        with h5py.File(tmp, "r+") as f:
            k = int(f["t0_s"].shape[0])
            for key, j, value in (rows or ()):
                if key not in UPDATABLE_ROWS:
                    raise ResultFileError(f"{path}: {key!r} cannot be rewritten by window (only {UPDATABLE_ROWS})")
                ds = f[key]
                value = np.asarray(value, dtype=ds.dtype)
                if not 0 <= int(j) < k or value.shape != ds.shape[1:]:
                    raise ResultFileError(f"{path}: {key}: window {j} of shape {value.shape}; the file has "
                                          f"{k} windows of shape {ds.shape[1:]}")
                ds[int(j)] = value
            if callable(extras):
                extras = extras()
            keys = set(json.loads(f.attrs["extra_keys"])) if "extra_keys" in f.attrs else set()
            for name, value in (extras or {}).items():
                value = np.asarray(value)
                if name in _RESERVED or "/" in name or not name:
                    raise ResultFileError(f"{path}: extra array name {name!r} is reserved or invalid")
                if value.ndim < 1 or value.shape[0] != k:
                    raise ResultFileError(f"{path}: extra array {name} has shape {value.shape}, expected first "
                                          f"dimension {k}")
                if name in f:
                    del f[name]
                f.create_dataset(name, data=value)
                keys.add(name)
            f.attrs["extra_keys"] = json.dumps(sorted(keys))
            old = json.loads(f.attrs["attrs_json"]) if "attrs_json" in f.attrs else {}
            settings = {**old, **to_jsonable(dict(attrs or {}))}
            for name in (extras or {}):  # (a new dataset: its unit and meaning, as the writer gives them)
                f[name].attrs.update(dataset_attrs(name, settings))
            if attrs:
                new = to_jsonable(dict(attrs))
                f.attrs["attrs_json"] = json.dumps(settings, sort_keys=True)
                flat: dict = {}
                _flatten("", new, flat)
                for key, value in flat.items():
                    if key in ("format", "format_version", "attrs_json", "extra_keys"):
                        raise ResultFileError(f"{path}: attribute name {key!r} is reserved (the file's layout "
                                              "attributes: format, format_version, attrs_json, extra_keys)")
                    f.attrs[key] = value
        commit_temp(tmp, path)
    except BaseException:
        discard_temp(tmp)
        raise
    return path


def read_window_flow(path: str | os.PathLike, k: int) -> np.ndarray:
    """Flow of window ``k`` only, (2, H, W) float32 [px/s]."""
    return read_window_array(path, "flow_px_per_s", k)


def read_window_array(path: str | os.PathLike, key: str, k: int) -> np.ndarray:
    """Window ``k`` of the per-window array ``key`` (e.g. ``flow_px_per_s``, or a solver's extra array such
    as ``inverse_depth``) only, as float32; ResultFileError naming the file and key when it is absent."""
    path = Path(path)
    with _open(path) as f:
        ds = f.get(key)
        if not isinstance(ds, h5py.Dataset):
            raise ResultFileError(f"{path}: missing key {key!r}")
        if ds.ndim < 1 or not 0 <= int(k) < ds.shape[0]:
            raise ResultFileError(f"{path}: {key}: window {k} outside [0, {ds.shape[0] if ds.ndim else 0})")
        if ds.dtype.kind not in "fiub":
            raise ResultFileError(f"{path}: {key} must hold numbers, got {ds.dtype}")
        return np.asarray(ds[int(k)], dtype=np.float32)


def summarize(result: SolveResult) -> dict:
    """Counts and means of a result.

    Returns a dict: ``windows`` K, ``ok`` and ``flagged`` counts, ``status_counts`` {status: count} of
    the flagged windows (``error`` and ``invalid_events`` grouped without their messages),
    ``mean_loss_reduction`` = mean over ok windows with ``loss_before > 0`` of ``1 - loss_after /
    loss_before`` (NaN if none), ``mean_seconds`` per ok window (NaN if none), ``first_messages``
    {kind: (window index, status)}: the first window of each kind whose status carries a message,
    ``unchanged`` the ok windows whose ``loss_after`` equals their ``loss_before`` (the patch-flow solver
    returns zero flow, status ``ok``, where no motion explains the events better).
    """
    ok = result.ok
    counts: dict = {}
    first: dict = {}
    for k, s in enumerate(result.status):
        if s != "ok":
            key = s.split(":")[0]  # errors and invalid events grouped without their messages
            counts[key] = counts.get(key, 0) + 1
            if key != s and key not in first:
                first[key] = (k, s)
    before, after = result.loss_before[ok], result.loss_after[ok]
    valid = np.isfinite(before) & np.isfinite(after) & (before > 0)
    reduction = float(np.mean(1.0 - after[valid] / before[valid])) if valid.any() else float("nan")
    seconds = float(np.mean(result.seconds[ok])) if ok.any() else float("nan")
    return {"windows": len(result), "ok": int(ok.sum()), "flagged": int((~ok).sum()),
            "status_counts": counts, "mean_loss_reduction": reduction, "mean_seconds": seconds,
            "first_messages": first, "unchanged": int(np.sum(ok & (result.loss_after == result.loss_before)))}
