"""MVSEC ground-truth files: ``<sequence>_gt.hdf5`` (reader and writer) and EV-FlowNet's flow ``.npz``.

Layout (MVSEC.md section 2), all under ``davis/left/``:

==========================================  ======================  =========================================
key                                         shape, dtype            meaning
==========================================  ======================  =========================================
``depth_image_rect`` (+ ``_ts``)            (D, H, W) float32       metres, rectified grid; NaN/inf = none
``depth_image_raw`` (+ ``_ts``)             (D, H, W) float32       metres on the raw grid (optional)
``blended_image_rect`` (+ ``_ts``)          (D, H, W, 3) uint8      visualisation (optional)
``pose`` (+ ``_ts``)                        (P, 4, 4) float64       ``T_world_cam`` (loop closed)
``odometry`` (+ ``_ts``)                    (P', 4, 4) float64      ``T_world_cam`` (LOAM, optional)
``flow_dist`` (+ ``_ts``)                   (F, 2, H, W) float64    pixel displacement from ts[i] to ts[i+1];
                                                                    channel 0 = dx, 1 = dy; 0 = no GT
==========================================  ======================  =========================================

Timestamps are float64 seconds (absolute). The reader is lazy: it keeps the HDF5 file open and reads
one frame per call, so memory stays flat on long sequences. EV-FlowNet's ``<seq>_gt_flow_dist.npz``
(keys ``timestamps``, ``x_flow_dist``, ``y_flow_dist``, each (F, H, W)) is read by
:func:`load_evflownet_flow_npz` into an object with the same flow interface as :class:`MvsecGT`.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from cmax.atomic import atomic_path
from cmax.events import _number
from cmax.mvsec import kind_hint

from ._checks import flag, real_array
from .metrics import GT_ROTATION_TOL, MetricsError, _check_rotations

__all__ = [
    "GT_PREFIX",
    "POSE_FRAMES",
    "FlowDistSequence",
    "MvsecGT",
    "MvsecGTError",
    "load_evflownet_flow_npz",
    "write_mvsec_gt",
]

GT_PREFIX = "davis/left"


class MvsecGTError(ValueError):
    """A ground-truth file or array that cannot be used as given (the message names file and key)."""


# --------------------------------------------------------------------------------------------- writer

def _as_ts(name: str, ts, n: int) -> np.ndarray:
    ts = real_array(name, ts, MvsecGTError)
    if ts.ndim != 1 or ts.shape[0] != n:
        raise MvsecGTError(f"{name}: expected shape ({n},) to match its data, got {ts.shape}")
    if not np.all(np.isfinite(ts)):
        raise MvsecGTError(f"{name}: timestamps hold NaN/inf")
    steps = np.flatnonzero(np.diff(ts) <= 0)
    if steps.size:  # (a repeated time, too: the evaluation, the baselines and cmax trajectory refuse those)
        i = int(steps[0])
        raise MvsecGTError(f"{name}: timestamps must be strictly increasing ({steps.size} step(s) repeat or go "
                           f"back; {name}[{i}] = {float(ts[i])!r}, {name}[{i + 1}] = {float(ts[i + 1])!r})")
    return ts


def _rigid_problem(name: str, pose: np.ndarray) -> str | None:
    """Why the finite poses of ``pose`` (P, 4, 4) are not all rigid transforms, or None: a last row other than
    [0, 0, 0, 1], or a rotation part that is not a rotation (orthonormal with det +1, within
    :data:`GT_ROTATION_TOL`). A pose holding NaN/inf is left to the caller (the readers' "no GT
    pose there"). A scaled or reflected matrix is no rotation: scipy's slerp projected a scaled one onto a
    rotation without a word, and raised a bare ValueError naming no file for a reflected one; another last row
    was a bare MetricsError of the pose interpolation."""
    if pose.shape[0] == 0:
        return None
    finite = np.all(np.isfinite(pose), axis=(1, 2))
    row = finite & ~np.all(np.isclose(pose[:, 3, :], [0.0, 0.0, 0.0, 1.0]), axis=1)
    if row.any():
        i = int(np.argmax(row))
        return (f"{name}: the last row of {int(row.sum())} of {row.size} poses is not [0, 0, 0, 1]: {name}[{i}] has "
                f"{pose[i, 3].tolist()}")
    try:
        _check_rotations(name, np.where(finite[:, None, None], pose[:, :3, :3], np.eye(3)), GT_ROTATION_TOL)
    except MetricsError as exc:
        return f"{exc} (the poses' rotation parts)"
    return None


def _check_poses(name: str, pose) -> np.ndarray:
    pose = real_array(name, pose, MvsecGTError)
    if pose.ndim != 3 or pose.shape[1:] != (4, 4):
        raise MvsecGTError(f"{name}: expected shape (P, 4, 4), got {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise MvsecGTError(f"{name}: poses hold NaN/inf")
    problem = _rigid_problem(name, pose)
    if problem:
        raise MvsecGTError(problem)
    return pose


#: ``pose_frame`` attribute values of the pose datasets (:attr:`MvsecGT.pose_frame`).
POSE_FRAMES = ("camera", "rectified")


def write_mvsec_gt(path, *, depth_image_rect, depth_image_rect_ts, pose, pose_ts, flow_dist, flow_dist_ts,
                   odometry=None, odometry_ts=None, depth_image_raw=None, blended_image_rect=None,
                   pose_frame: str | None = None) -> Path:
    """Write ``<seq>_gt.hdf5`` in MVSEC layout, atomically (temporary file in the folder + os.replace).

    Args:
        path: output file.
        depth_image_rect: (D, H, W) depth in metres (converted to float32; NaN/inf mark missing depth).
        depth_image_rect_ts: (D,) seconds.
        pose: (P, 4, 4) ``T_world_cam``; pose_ts: (P,) seconds.
        flow_dist: (F, 2, H, W) pixel displacement from ``flow_dist_ts[i]`` to ``flow_dist_ts[i+1]``
            (float64; 0 = no GT); flow_dist_ts: (F,) seconds.
        odometry, odometry_ts: optional (P', 4, 4) and (P',), written together or not at all.
        depth_image_raw: optional (D, H, W), shares ``depth_image_rect_ts``.
        blended_image_rect: optional (D, H, W, 3) uint8, shares ``depth_image_rect_ts``.
        pose_frame: optional ``"camera"`` or ``"rectified"``, written as the ``pose_frame`` attribute of ``pose``
            and ``odometry``: the frame the poses are of, the camera's own or its rectified one (the simulator's;
            MVSEC's files have no such attribute, and their poses are of the camera's own frame).

    Every ``*_ts`` must be finite and strictly increasing (a repeated time, which the evaluation refuses,
    is refused here, naming the key and the first step).

    Returns:
        The path written.
    """
    path = Path(path)
    if pose_frame is not None and pose_frame not in POSE_FRAMES:
        raise MvsecGTError(f"pose_frame must be one of {POSE_FRAMES} or None, got {pose_frame!r}")
    depth = real_array("depth_image_rect", depth_image_rect, MvsecGTError, dtype=None)
    if depth.ndim != 3:
        raise MvsecGTError(f"depth_image_rect: expected shape (D, H, W), got {depth.shape}")
    depth = depth.astype(np.float32)
    h, w = depth.shape[1:]
    depth_ts = _as_ts("depth_image_rect_ts", depth_image_rect_ts, depth.shape[0])
    pose = _check_poses("pose", pose)
    pose_ts = _as_ts("pose_ts", pose_ts, pose.shape[0])
    flow = real_array("flow_dist", flow_dist, MvsecGTError)
    if flow.ndim != 4 or flow.shape[1] != 2:
        raise MvsecGTError(f"flow_dist: expected shape (F, 2, H, W), got {flow.shape}")
    if flow.shape[2:] != (h, w):
        raise MvsecGTError(f"flow_dist: resolution {flow.shape[2:]} differs from depth_image_rect's {(h, w)}")
    if not np.all(np.isfinite(flow)):
        raise MvsecGTError("flow_dist: holds NaN/inf (use 0 for pixels without GT, as MVSEC does)")
    flow_ts = _as_ts("flow_dist_ts", flow_dist_ts, flow.shape[0])
    datasets: dict[str, np.ndarray] = {
        "depth_image_rect": depth, "depth_image_rect_ts": depth_ts,
        "pose": pose, "pose_ts": pose_ts,
        "flow_dist": flow, "flow_dist_ts": flow_ts,
    }
    if (odometry is None) != (odometry_ts is None):
        raise MvsecGTError("odometry and odometry_ts must be given together")
    if odometry is not None:
        odo = _check_poses("odometry", odometry)
        datasets["odometry"] = odo
        datasets["odometry_ts"] = _as_ts("odometry_ts", odometry_ts, odo.shape[0])
    if depth_image_raw is not None:
        raw = real_array("depth_image_raw", depth_image_raw, MvsecGTError, dtype=np.float32)
        if raw.shape != depth.shape:
            raise MvsecGTError(f"depth_image_raw: shape {raw.shape} differs from depth_image_rect's "
                               f"{depth.shape}")
        datasets["depth_image_raw"] = raw
        datasets["depth_image_raw_ts"] = depth_ts
    if blended_image_rect is not None:
        blended = np.asarray(blended_image_rect)
        if blended.shape != depth.shape + (3,) or blended.dtype != np.uint8:
            raise MvsecGTError(f"blended_image_rect: expected uint8 of shape {depth.shape + (3,)}, "
                               f"got {blended.dtype} {blended.shape}")
        datasets["blended_image_rect"] = blended
        datasets["blended_image_rect_ts"] = depth_ts

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            group = f.require_group(GT_PREFIX)
            for key, arr in datasets.items():
                if arr.ndim >= 3 and arr.shape[0] > 0 and key not in ("pose", "odometry"):
                    group.create_dataset(key, data=arr, chunks=(1,) + arr.shape[1:], compression="lzf")
                else:
                    group.create_dataset(key, data=arr)
                if pose_frame is not None and key in ("pose", "odometry"):
                    group[key].attrs["pose_frame"] = pose_frame
    return path


# --------------------------------------------------------------------------------------------- reader

class MvsecGT:
    """Lazy reader of ``<seq>_gt.hdf5`` (use as a context manager or call :meth:`close`).

    Attributes (read on demand, one frame at a time):
        flow_dist_ts: (F,) float64 seconds; ``flow_dist(i)`` -> (2, H, W) float64 displacement in pixels
            from ``flow_dist_ts[i]`` to ``flow_dist_ts[i+1]``.
        depth_ts: (D,) seconds; ``depth(i)`` -> (H, W) float32 metres (NaN/inf = missing).
        pose_ts: (P,) seconds; ``poses()`` -> (P, 4, 4) ``T_world_cam``; ``odometry()`` likewise.
        sensor_size: (H, W).
    """

    def __init__(self, path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise MvsecGTError(f"{self.path}: ground-truth file not found")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as exc:
            raise MvsecGTError(f"{self.path}: not a readable HDF5 file ({exc})") from exc
        if GT_PREFIX not in self._file:
            hint = kind_hint(self._file, "mvsec_gt") or "; not an MVSEC ground-truth file"
            self._file.close()
            raise MvsecGTError(f"{self.path}: missing group {GT_PREFIX!r}{hint}")
        self._group = self._file[GT_PREFIX]
        self._cache: dict[str, np.ndarray] = {}

    # -- helpers
    def _dataset(self, key: str):
        if key not in self._group:
            raise MvsecGTError(f"{self.path}: missing key {GT_PREFIX}/{key}{kind_hint(self._file, 'mvsec_gt')}")
        return self._group[key]

    def has(self, key: str) -> bool:
        """Whether ``davis/left/<key>`` exists."""
        return key in self._group

    def _ts(self, key: str, data_key: str) -> np.ndarray:
        if key not in self._cache:
            ts = real_array(f"{self.path}: {GT_PREFIX}/{key}", self._dataset(key)[...], MvsecGTError)
            n = self._dataset(data_key).shape[0]
            if ts.ndim != 1 or ts.shape[0] != n:
                raise MvsecGTError(f"{self.path}: {GT_PREFIX}/{key} has shape {ts.shape}, expected ({n},) "
                                   f"to match {GT_PREFIX}/{data_key}")
            ts.setflags(write=False)
            self._cache[key] = ts
        return self._cache[key]

    def _frame(self, key: str, i: int):
        ds = self._dataset(key)
        n = ds.shape[0]
        i = _number(i, "i", integer=True)  # (int() read frame 0.9 as 0, and a string as numpy's bare error)
        if not 0 <= i < n:
            raise MvsecGTError(f"{self.path}: index {i} out of range for {GT_PREFIX}/{key} ({n} frames)")
        return ds[i]

    # -- flow
    @property
    def flow_dist_ts(self) -> np.ndarray:
        return self._ts("flow_dist_ts", "flow_dist")

    def flow_dist(self, i: int) -> np.ndarray:
        """(2, H, W) float64 displacement in pixels from ``flow_dist_ts[i]`` to ``flow_dist_ts[i+1]``."""
        ds = self._dataset("flow_dist")
        if ds.ndim != 4 or ds.shape[1] != 2:
            raise MvsecGTError(f"{self.path}: {GT_PREFIX}/flow_dist has shape {ds.shape}, expected "
                               f"(F, 2, H, W)")
        return real_array(f"{self.path}: {GT_PREFIX}/flow_dist", self._frame("flow_dist", i), MvsecGTError)

    @property
    def n_flow(self) -> int:
        return int(self._dataset("flow_dist").shape[0])

    # -- depth
    @property
    def depth_ts(self) -> np.ndarray:
        return self._ts("depth_image_rect_ts", "depth_image_rect")

    @property
    def depth_raw_ts(self) -> np.ndarray:
        """Timestamps of ``depth_image_raw`` (``depth_image_raw_ts``)."""
        return self._ts("depth_image_raw_ts", "depth_image_raw")

    def depth(self, i: int, *, raw: bool = False) -> np.ndarray:
        """(H, W) float32 depth in metres of frame i (rectified; ``raw=True`` for ``depth_image_raw``)."""
        key = "depth_image_raw" if flag("raw", raw, MvsecGTError) else "depth_image_rect"  # ("no": the raw grid)
        return real_array(f"{self.path}: {GT_PREFIX}/{key}", self._frame(key, i), MvsecGTError, dtype=np.float32)

    @property
    def n_depth(self) -> int:
        return int(self._dataset("depth_image_rect").shape[0])

    # -- poses
    @property
    def pose_ts(self) -> np.ndarray:
        return self._ts("pose_ts", "pose")

    def poses(self) -> np.ndarray:
        """(P, 4, 4) float64 ``T_world_cam`` (loop-closed ``pose``); MvsecGTError naming the file and key where a
        pose without NaN/inf is no rigid transform (a rotation part that is not orthonormal with det +1, within
        1e-4, or a last row other than [0, 0, 0, 1])."""
        return self._read_poses("pose")

    @property
    def odometry_ts(self) -> np.ndarray:
        return self._ts("odometry_ts", "odometry")

    @property
    def pose_frame(self) -> str:
        """The frame ``pose`` is of: its ``pose_frame`` attribute (``"rectified"``: the rectified camera's, as the
        simulator writes), else ``"camera"``: the camera's own frame (MVSEC's files, which state none: "the poses
        are all in camera frame", its maintainers answered in daniilidis-group/mvsec issue #6, read here as the
        calibrated left DAVIS's frame, not its rectified one)."""
        value = self._dataset("pose").attrs.get("pose_frame", "camera")
        value = value.decode() if isinstance(value, bytes) else str(value)
        if value not in POSE_FRAMES:
            raise MvsecGTError(f"{self.path}: {GT_PREFIX}/pose: pose_frame attribute {value!r} is none of "
                               f"{POSE_FRAMES}")
        return value

    def odometry(self) -> np.ndarray:
        """(P', 4, 4) float64 ``T_world_cam`` from LOAM odometry (locally consistent)."""
        return self._read_poses("odometry")

    def _read_poses(self, key: str) -> np.ndarray:
        """The poses of ``key``; an MvsecGTError naming the file and key where a finite pose is no rigid transform
        (:func:`_rigid_problem`; a pose holding NaN/inf is kept: no GT pose there, which the evaluation
        skips)."""
        arr = real_array(f"{self.path}: {GT_PREFIX}/{key}", self._dataset(key)[...], MvsecGTError)
        if arr.ndim != 3 or arr.shape[1:] != (4, 4):
            raise MvsecGTError(f"{self.path}: {GT_PREFIX}/{key} has shape {arr.shape}, expected (P, 4, 4)")
        problem = _rigid_problem(f"{GT_PREFIX}/{key}", arr)
        if problem:
            raise MvsecGTError(f"{self.path}: {problem}")
        return arr

    @property
    def sensor_size(self) -> tuple[int, int]:
        """(H, W) of the GT grids (from flow_dist, else depth); mismatches between them are errors."""
        sizes = {}
        if self.has("flow_dist"):
            sizes["flow_dist"] = tuple(int(s) for s in self._group["flow_dist"].shape[2:4])
        if self.has("depth_image_rect"):
            sizes["depth_image_rect"] = tuple(int(s) for s in self._group["depth_image_rect"].shape[1:3])
        if not sizes:
            raise MvsecGTError(f"{self.path}: missing keys {GT_PREFIX}/flow_dist and "
                               f"{GT_PREFIX}/depth_image_rect")
        if len(set(sizes.values())) > 1:
            raise MvsecGTError(f"{self.path}: mismatched resolution between keys {sizes}")
        return next(iter(sizes.values()))

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> MvsecGT:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"MvsecGT({str(self.path)!r})"


class FlowDistSequence:
    """In-memory GT flow with the same interface as :class:`MvsecGT`'s flow part.

    Attributes:
        flow_dist_ts: (F,) float64 seconds.
        sensor_size: (H, W).
    ``flow_dist(i)`` -> (2, H, W) float64 pixel displacement from ts[i] to ts[i+1].
    """

    def __init__(self, timestamps, x_flow_dist, y_flow_dist, *, source: str = "<arrays>") -> None:
        # (a copy: setflags below made the caller's array read-only)
        ts = real_array(f"{source}: timestamps", timestamps, MvsecGTError).copy()
        # (strings failed at the first flow_dist(i), numpy's bare ValueError; complex ones lost their imaginary
        # part, bools were 0 / 1 px)
        x = real_array(f"{source}: x_flow_dist", x_flow_dist, MvsecGTError, dtype=None)
        y = real_array(f"{source}: y_flow_dist", y_flow_dist, MvsecGTError, dtype=None)
        if x.ndim != 3 or x.shape != y.shape:
            raise MvsecGTError(f"{source}: x_flow_dist {x.shape} and y_flow_dist {y.shape} must "
                               f"both be (F, H, W)")
        if ts.ndim != 1 or ts.shape[0] != x.shape[0]:
            raise MvsecGTError(f"{source}: timestamps has shape {ts.shape}, expected ({x.shape[0]},)")
        # (a NaN passed the order check alone: propagate_flow_gt served a window by the wrong interval)
        steps = int(np.count_nonzero(np.diff(ts) <= 0))
        if steps or not np.all(np.isfinite(ts)):
            raise MvsecGTError(f"{source}: timestamps must be finite and strictly increasing "
                               f"({int(np.sum(~np.isfinite(ts)))} not finite, {steps} steps not increasing)")
        ts.setflags(write=False)
        self.flow_dist_ts = ts
        self._x = x
        self._y = y
        self.source = source

    @property
    def sensor_size(self) -> tuple[int, int]:
        return int(self._x.shape[1]), int(self._x.shape[2])

    @property
    def n_flow(self) -> int:
        return int(self._x.shape[0])

    def flow_dist(self, i: int) -> np.ndarray:
        i = _number(i, "i", integer=True)
        if not 0 <= i < self.n_flow:
            raise MvsecGTError(f"{self.source}: index {i} out of range ({self.n_flow} flow frames)")
        return np.stack([self._x[i], self._y[i]]).astype(np.float64)


def load_evflownet_flow_npz(path) -> FlowDistSequence:
    """Read EV-FlowNet's ``<seq>_gt_flow_dist.npz`` (keys timestamps, x_flow_dist, y_flow_dist; (F, H, W)).

    The arrays are loaded whole (npz members cannot be sliced lazily); convert to the HDF5 layout with
    :func:`write_mvsec_gt` for long sequences.
    """
    path = Path(path)
    if not path.is_file():
        raise MvsecGTError(f"{path}: flow npz not found")
    try:
        npz = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise MvsecGTError(f"{path}: not a readable .npz file ({exc})") from exc
    with npz:
        for key in ("timestamps", "x_flow_dist", "y_flow_dist"):
            if key not in npz.files:
                raise MvsecGTError(f"{path}: missing key {key!r} (has {sorted(npz.files)})")
        return FlowDistSequence(npz["timestamps"], npz["x_flow_dist"], npz["y_flow_dist"], source=str(path))
