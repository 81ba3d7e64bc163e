"""Training / evaluation samples of N consecutive events from MVSEC-format HDF5 files (real MVSEC or
the simulator's) or DSEC event files (``events.h5``: :func:`open_event_file`), with the event volume built on
the fly.

Sample indexing: file f with ``n_f`` events holds ``K_f = n_f // N`` samples; sample ``i`` of the
dataset is sample ``k`` of the file it falls in (files in the order given), the events
``start .. start + N`` with ``start = k N`` (``random_start=False``, the default) or
``start = k N + j``, ``j`` drawn in ``[0, n_f - K_f N]`` (``random_start=True``). All draws of sample
``i`` come from ``numpy.random.default_rng([seed, epoch, i])``: deterministic per sample, seed and
epoch (:meth:`EventWindowDataset.set_epoch`), whatever the worker or the order of access.

Crop: a (h, w) window of the sensor, central by default (evaluation), random per sample with
``random_crop=True`` (training). The events inside it (``x0 <= x <= x0 + w - 1``, same for y) are
kept and shifted by the window's origin; the volume (:func:`learned.volume.event_volume`, B bins
spanning ``[t0, t1]`` = the times of the first and last of the N events) is built on the cropped
events, so ``tau = (t - t0) / (t1 - t0)`` of the kept events matches the volume's bins.

A sample (dict): ``volume`` (B, h, w) float32; ``x``, ``y`` (n,) float32 crop coordinates; ``tau``
(n,) float32; ``pol`` (n,) int64 channel (0 positive, 1 negative: the loss op's convention); ``p``
(n,) int8 polarity +-1; ``t0_s``, ``t1_s`` float (absolute seconds); ``crop_origin`` (x0, y0) int64;
``flipped`` (2,) bool (mirrored in x, in y: ``random_flip``); ``file_index``, ``start`` ints; with
``teacher_files`` also ``teacher`` (2, h, w) float32. :func:`collate_event_windows` concatenates the events of a
batch and adds ``offsets`` (B + 1,), the layout the loss op expects.

Rectified events (``rectify_maps``: DSEC's ``rectify_map.h5`` of each ``events.h5``, ``cmax train --rectify-map``):
a sample's N raw events are rectified first by :func:`eval.calibration.dsec_rectification`, the very function
``cmax predict --rectify-map`` passes its inputs through (:func:`learned.predict.network_input`): each raw pixel
to its rectified (x, y), the events the map sends beyond the rectified image (of the sensor's size; more than half
a pixel past its border) dropped. The crop, the volume's span ``[t0, t1]`` (the first and last of the events the
map kept) and ``tau`` are then taken of those, as predict takes them, so the network trains on the inputs it is
fed on DSEC.

Bad event values: each file's events are checked at evenly spaced rows as the dataset opens it
(:func:`check_event_sample`: a file wrong throughout is refused before a run writes anything, without
reading a long recording up front), and every window as it is read (:meth:`cmax.mvsec.MvsecData.events`:
a NaN time or a coordinate outside the sensor between those rows; the trainer stops with
:class:`learned.train.TrainingDataError`, naming the step, file, rows and problem).

DataLoader workers: the files are opened lazily in each process (a reader opened in a parent is not
reused after a fork), and the package sets numba's ``workqueue`` threading layer
(``cmax._numba_setup``), so forked workers survive numba's parallel kernels.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from cmax.mvsec import MvsecData, MvsecFormatError
from cmax.result_file import read_result, read_window_flow
from eval._checks import flag

from ._checks import image_size, is_count
from .ops import offsets_from_sizes
from .volume import event_volume

__all__ = ["EventWindowDataset", "check_event_sample", "collate_event_windows",
           "open_event_file"]

#: Events read from each data file as a dataset opens it (evenly spaced; the first and the last among them).
SAMPLE_CHECK_EVENTS = 65


def open_event_file(path: str | os.PathLike, camera: str = "left"):
    """The lazy reader of a training file: a DSEC ``events.h5`` (:class:`cmax.dsec.DsecEvents`: one camera's file,
    DSEC's 480 x 640 sensor, or the file's own where it holds one, as ``cmax convert --to dsec`` writes; ``camera``
    is not used) or an MVSEC-format file (:class:`cmax.mvsec.MvsecData` of
    ``camera``)."""
    from cmax.dsec import DsecEvents, is_dsec_file

    return DsecEvents(path) if is_dsec_file(path) else MvsecData(path, camera)


def check_event_sample(data: MvsecData, count: int = SAMPLE_CHECK_EVENTS) -> None:
    """Raise :class:`cmax.mvsec.MvsecFormatError`, naming the file, its events key and the row, where one of
    ``count`` evenly spaced events of ``data`` (the first and the last among them) is not a valid event (a
    NaN / inf value, a coordinate outside the sensor, a polarity other than +-1) or where their times go back.

    A check of the whole file at the cost of ``count`` single-row reads, made as a dataset opens its files:
    a file whose events are wrong throughout (a column in other units, unsorted rows) is refused before a run
    writes anything, without reading a long recording up front. A bad row between these is found as its
    window is read (:meth:`cmax.mvsec.MvsecData.events` checks every window it returns; the trainer names
    the step and keeps its last good checkpoint)."""
    n = data.num_events
    if n < 1:
        return
    previous = None
    for i in np.unique(np.linspace(0, n - 1, min(int(count), n)).round().astype(np.int64)).tolist():
        t = float(data.events(i, i + 1).t[0])  # (the row's values checked, the file and rows named)
        if previous is not None and t < previous[1]:
            key = f"davis/{data.camera}/events" if hasattr(data, "camera") else "events/t"  # (a DSEC file's)
            raise MvsecFormatError(f"{data.path}: {key}: not sorted by time: t[{previous[0]}] = "
                                   f"{previous[1]!r} > t[{i}] = {t!r} (MVSEC and DSEC files hold events in time "
                                   "order)")
        previous = (i, t)


class EventWindowDataset(Dataset):
    """Samples of ``num_events`` consecutive events over MVSEC-format files (see the module docstring).

    Args:
        files: one path or a sequence of ``<sequence>_data.hdf5`` paths (or DSEC ``events.h5`` files:
            :func:`open_event_file`).
        num_events: N per sample (the paper: 30000 training, 15000 indoor evaluation).
        crop: (h, w) of the crop window (256 x 256 in the paper); must fit in every file's sensor.
        num_bins: B of the volume. seed: non-negative integer for every draw.
        camera: "left" or "right". random_crop: a random crop per sample instead of the central one.
        random_start: a random start offset per sample within each file's slack.
        random_flip: mirror each sample left-right and / or up-down, each with probability 1/2 (the
            crop's x -> w - 1 - x, y -> h - 1 - y; the flow the loss sees flips with it): the training
            data then hold every motion and its mirror images, so a network cannot lower the loss by
            predicting the data's mean motion whatever its input.
        teacher_files: optional, one result file per data file (same order) of ``cmax solve DATA
            --window-events num_events``: the CMax solver's flow on the windows ``[k N, (k + 1) N)``;
            each sample then also holds ``teacher`` (2, h, w), that flow over the sample's window in
            pixels, cropped and mirrored with the sample (no ground truth: the classical solver's
            estimate, used to bootstrap training; see :func:`learned.losses.teacher_loss`). With
            ``random_start`` a sample starts up to one window after window k; it takes window k's flow.
            With ``rectify_maps``, the teacher's flows must be on the rectified image too (``cmax solve DATA
            --rectify-map MAP --window-events num_events``: the result's ``flow_grid = "rectified"``).
        rectify_maps: optional, one DSEC ``rectify_map.h5`` per data file (same order; DSEC gives one per sequence),
            each data file then a DSEC ``events.h5`` whose samples are rectified by its map
            (:func:`eval.calibration.dsec_rectification`; the module docstring), on the rectified image of the
            sensor's size.

    Raises:
        FileNotFoundError: a file does not exist.
        ValueError: a file with fewer than ``num_events`` events; a crop larger than a sensor; bad
            arguments; a rectify map that is not one per data file, not of its events' sensor size, or given for
            an MVSEC-format file. (cmax.mvsec.MvsecFormatError, a ValueError, for a file that is not MVSEC-format.)
    """

    def __init__(self, files: str | os.PathLike | Sequence[str | os.PathLike], num_events: int = 30000,
                 crop: tuple[int, int] = (256, 256), num_bins: int = 9, seed: int = 0, camera: str = "left",
                 random_crop: bool = False, random_start: bool = False, random_flip: bool = False,
                 teacher_files: Sequence[str | os.PathLike] | None = None,
                 rectify_maps: Sequence[str | os.PathLike] | None = None) -> None:
        if isinstance(files, (str, os.PathLike)):
            files = [files]
        self.files = [Path(f) for f in files]
        if not self.files:
            raise ValueError("EventWindowDataset needs at least one file")
        self.rectify_maps = None
        if rectify_maps is not None:
            if isinstance(rectify_maps, (str, os.PathLike)):
                rectify_maps = [rectify_maps]
            self.rectify_maps = [Path(m) for m in rectify_maps]
            if len(self.rectify_maps) != len(self.files):
                raise ValueError(f"EventWindowDataset: {len(self.rectify_maps)} rectify maps for {len(self.files)} "
                                 "data files (rectify_maps, cmax train --rectify-map: give one rectify_map.h5 per data "
                                 "file, each its sequence's, in the same order)")
        rectifiers = []
        # integers, not passed through int(): 2.5 events were 2, a crop of 64.7 rows 64, "600" was read as 600 and
        # NaN was int()'s raw error
        if not is_count(num_events, 2):
            raise ValueError(f"num_events must be an integer >= 2, got {num_events!r}")
        crop = image_size(crop, "crop")
        if not is_count(num_bins, 2):
            raise ValueError(f"num_bins must be an integer >= 2, got {num_bins!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.num_events = int(num_events)
        self.crop = (int(crop[0]), int(crop[1]))
        self.num_bins = int(num_bins)
        self.seed = int(seed)
        self.camera = camera
        # (bool() took the text "no" as True and 0 / 1 as flags)
        self.random_crop = flag("random_crop", random_crop, ValueError)
        self.random_start = flag("random_start", random_start, ValueError)
        self.random_flip = flag("random_flip", random_flip, ValueError)
        self.epoch = 0
        sizes, counts, slack = [], [], []
        for path in self.files:
            if not path.exists():
                raise FileNotFoundError(f"EventWindowDataset: {path}: no such file")
            data = open_event_file(path, camera)
            try:
                n = data.num_events
                size = data.sensor_size
                if n >= self.num_events:
                    check_event_sample(data)
                if self.rectify_maps is not None:
                    rectifiers.append(_rectifier(self.rectify_maps[len(rectifiers)], path, data))
            finally:
                data.close()
            if n < self.num_events:
                raise ValueError(f"EventWindowDataset: {path} ({camera}) has {n} events, fewer than one sample "
                                 f"of num_events={self.num_events}")
            if self.crop[0] > size[0] or self.crop[1] > size[1]:
                raise ValueError(f"EventWindowDataset: crop {self.crop[0]} x {self.crop[1]} (H x W) is larger than "
                                 f"the sensor of {path}, {size[0]} x {size[1]}")
            k = n // self.num_events
            sizes.append(size)
            counts.append(k)
            slack.append(n - k * self.num_events)
        self.sensor_sizes = sizes  # (rectified: the rectified image's, of the same size)
        self._rectify = rectifiers if self.rectify_maps is not None else None
        self.teacher_files = None
        if teacher_files is not None:
            self.teacher_files = [Path(t) for t in teacher_files]
            if len(self.teacher_files) != len(self.files):
                raise ValueError(f"EventWindowDataset: {len(self.teacher_files)} teacher files for {len(self.files)} "
                                 "data files (give one per data file, in the same order)")
            for path, tpath, k, size in zip(self.files, self.teacher_files, counts, sizes, strict=True):
                _check_teacher(tpath, path, self.num_events, k, size, rectified=self._rectify is not None)
        self._counts = np.asarray(counts, dtype=np.int64)
        self._slack = np.asarray(slack, dtype=np.int64)
        self._cum = np.concatenate([[0], np.cumsum(self._counts)])
        self._readers: dict[int, MvsecData] = {}
        self._pid = None

    def __len__(self) -> int:
        return int(self._cum[-1])

    def set_epoch(self, epoch: int) -> None:
        """Use ``epoch`` in the per-sample draws (random crops / starts change per epoch)."""
        self.epoch = int(epoch)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_readers"] = {}
        state["_pid"] = None
        return state

    def _reader(self, f: int) -> MvsecData:
        pid = os.getpid()
        if self._pid != pid:  # a fresh process (forked worker): never reuse the parent's open files
            self._readers = {}
            self._pid = pid
        r = self._readers.get(f)
        if r is None:
            r = self._readers[f] = open_event_file(self.files[f], self.camera)
        return r

    def _position(self, index: int) -> int:
        """``index`` as a position in ``[0, len)`` (a negative one counts from the end, as a list's)."""
        n = len(self)
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"sample index {index} out of range for {n} samples")
        return i

    def flips(self, index: int) -> tuple[bool, bool]:
        """(mirror x, mirror y) of sample ``index`` (both False without ``random_flip``)."""
        if not self.random_flip:
            return False, False
        # (the position, as locate's draws: a negative index was numpy's "expected non-negative integer")
        rng = np.random.default_rng([self.seed, self.epoch, self._position(index), 1])
        fx, fy = rng.integers(0, 2, size=2)
        return bool(fx), bool(fy)

    def locate(self, index: int) -> tuple[int, int, tuple[int, int]]:
        """(file index, first event index, crop origin (x0, y0)) of sample ``index``."""
        i = self._position(index)
        f = int(np.searchsorted(self._cum, i, side="right") - 1)
        k = i - int(self._cum[f])
        rng = np.random.default_rng([self.seed, self.epoch, i])
        start = k * self.num_events
        if self.random_start and self._slack[f] > 0:
            start += int(rng.integers(0, int(self._slack[f]) + 1))
        big_h, big_w = self.sensor_sizes[f]
        ch, cw = self.crop
        if self.random_crop:
            y0 = int(rng.integers(0, big_h - ch + 1))
            x0 = int(rng.integers(0, big_w - cw + 1))
        else:
            y0, x0 = (big_h - ch) // 2, (big_w - cw) // 2
        return f, start, (x0, y0)

    def __getitem__(self, index: int) -> dict:
        f, start, (x0, y0) = self.locate(index)
        ev = self._reader(f).events(start, start + self.num_events)
        if self._rectify is not None:  # (as predict's network input: the events the map kept, their span)
            ev = self._rectify[f](ev)
            if len(ev) < 2:
                raise ValueError(f"EventWindowDataset: {self.files[f]} events [{start}, {start + self.num_events}): "
                                 f"the rectify map {self.rectify_maps[f]} keeps {len(ev)} of them inside the "
                                 "rectified image; check that it is this sequence's map (rectify_maps, cmax train "
                                 "--rectify-map)")
        t0, t1 = float(ev.t[0]), float(ev.t[-1])
        if not t1 > t0:
            raise ValueError(f"EventWindowDataset: {self.files[f]} events [{start}, {start + self.num_events}) "
                             f"span zero time ({t0} s); use more events per sample")
        ch, cw = self.crop
        xs = ev.x.astype(np.float32) - np.float32(x0)
        ys = ev.y.astype(np.float32) - np.float32(y0)
        keep = (xs >= 0) & (xs <= cw - 1) & (ys >= 0) & (ys <= ch - 1)
        xs, ys = xs[keep], ys[keep]
        flip_x, flip_y = self.flips(index)
        if flip_x:
            xs = np.float32(cw - 1) - xs
        if flip_y:
            ys = np.float32(ch - 1) - ys
        t = ev.t[keep]
        p = ev.p[keep]
        x_t, y_t = torch.from_numpy(xs), torch.from_numpy(ys)
        t_t, p_t = torch.from_numpy(t.copy()), torch.from_numpy(p.copy())
        volume = event_volume(x_t, y_t, t_t, p_t, self.num_bins, ch, cw, t0_s=t0, t1_s=t1)
        extra = {}
        if self.teacher_files is not None:
            k = int(index if index >= 0 else index + len(self)) - int(self._cum[f])
            flow = read_window_flow(self.teacher_files[f], k)[:, y0:y0 + ch, x0:x0 + cw] * np.float32(t1 - t0)
            if flip_x:
                flow = flow[:, :, ::-1] * np.array([-1, 1], dtype=np.float32).reshape(2, 1, 1)
            if flip_y:
                flow = flow[:, ::-1, :] * np.array([1, -1], dtype=np.float32).reshape(2, 1, 1)
            extra["teacher"] = torch.from_numpy(np.ascontiguousarray(flow, dtype=np.float32))
        tau = ((t - t0) / (t1 - t0)).astype(np.float32)
        return {
            "volume": volume,
            "x": x_t,
            "y": y_t,
            "tau": torch.from_numpy(tau),
            "pol": torch.from_numpy((p <= 0).astype(np.int64)),
            "p": p_t,
            "t0_s": t0,
            "t1_s": t1,
            "crop_origin": torch.tensor([x0, y0], dtype=torch.int64),
            "flipped": torch.tensor([flip_x, flip_y], dtype=torch.bool),
            "file_index": f,
            "start": start,
            **extra,
        }

    def __repr__(self) -> str:
        return (f"EventWindowDataset({len(self.files)} files, {len(self)} samples, num_events={self.num_events}, "
                f"crop={self.crop}, num_bins={self.num_bins}, random_crop={self.random_crop}, "
                f"random_start={self.random_start}, random_flip={self.random_flip}, seed={self.seed})")


_EVENT_KEYS = ("x", "y", "tau", "pol", "p")


def _rectifier(map_path: Path, data_path: Path, data):
    """:func:`eval.calibration.dsec_rectification` of ``map_path`` for the open data file ``data`` (at
    ``data_path``): a ValueError naming the option where the data file is not DSEC's, or the map is missing,
    unreadable or of another size."""
    from cmax.dsec import DsecEvents, DsecFormatError
    from eval.calibration import dsec_rectification

    where = "rectify_maps (cmax train --rectify-map)"
    if not isinstance(data, DsecEvents):
        raise ValueError(f"EventWindowDataset: {where}: {map_path} is given for {data_path}, an MVSEC-format file; a "
                         "rectify map applies to DSEC events.h5 files (an MVSEC file's events are trained on as "
                         "stored, as cmax predict feeds them)")
    if not map_path.is_file():
        raise FileNotFoundError(f"EventWindowDataset: {where}: {map_path}: no such file (DSEC's rectify_map.h5 of "
                                f"{data_path})")
    try:
        return dsec_rectification(map_path, data.sensor_size)
    except DsecFormatError as exc:
        raise ValueError(f"EventWindowDataset: {where} of {data_path}: {exc}") from exc


def _check_teacher(tpath: Path, data_path: Path, num_events: int, count: int, size,
                   owner: str = "EventWindowDataset", solve_options: str = "", rectified: bool | None = None) -> None:
    """A teacher result file must be ``cmax solve data_path --window-events num_events`` (ValueError;
    ``owner`` names the dataset class, ``solve_options`` the command's other options in the message); with
    ``rectified`` True its flow on the rectified grid (``flow_grid = "rectified"``, ``--rectify-map``), with False
    not (None: not checked)."""
    command = f"cmax solve {data_path}{solve_options} --window-events {num_events}"
    try:
        r = read_result(tpath, load_flow=False, extras=())  # (its settings and windows: no extra is read)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{owner}: teacher file {tpath}: {exc}") from exc
    a = r.attrs
    if a.get("windowing") != "events" or int(a.get("window_events", -1)) != num_events:
        raise ValueError(f"{owner}: teacher file {tpath} holds windows "
                         f"{a.get('windowing')!r} / {a.get('window_events')} events; expected windows of "
                         f"num_events={num_events} events ({command})")
    if len(r) < count or tuple(r.sensor_size) != tuple(size):
        raise ValueError(f"{owner}: teacher file {tpath} has {len(r)} windows of {r.sensor_size}; "
                         f"{data_path} needs {count} of {tuple(size)} ({command})")
    src = a.get("source_file")
    if src is not None and Path(src).name != data_path.name:
        raise ValueError(f"{owner}: teacher file {tpath} was solved on {src}, not {data_path}")
    on_rectified = a.get("flow_grid") == "rectified"
    if rectified is not None and on_rectified != rectified:
        raise ValueError(f"{owner}: teacher file {tpath} holds flows on the "
                         f"{'rectified' if on_rectified else 'raw'} grid, the samples are "
                         f"{'rectified' if rectified else 'raw'} events"
                         + (f" (solve it with --rectify-map, the data file's map: cmax solve {data_path} --rectify-map "
                            f"MAP --window-events {num_events})" if rectified else
                            " (the teacher was solved with --rectify-map: train with cmax train --rectify-map too, or "
                            "solve it again without)"))


def collate_event_windows(samples: Sequence[dict]) -> dict:
    """Batch of samples of :class:`EventWindowDataset`: ``volume`` (B, num_bins, h, w) stacked; ``x``,
    ``y``, ``tau``, ``pol``, ``p`` concatenated (N,) with ``offsets`` (B + 1,) int64 (sample b owns
    events ``offsets[b]:offsets[b + 1]``); ``t0_s``, ``t1_s`` (B,) float64; ``crop_origin`` (B, 2);
    ``file_index``, ``start`` (B,) int64."""
    if len(samples) == 0:
        raise ValueError("collate_event_windows needs at least one sample")
    shapes = {tuple(s["volume"].shape) for s in samples}
    if len(shapes) != 1:
        raise ValueError(f"collate_event_windows: volumes of different shapes {sorted(shapes)}")
    out = {"volume": torch.stack([s["volume"] for s in samples])}
    for key in _EVENT_KEYS:
        out[key] = torch.cat([s[key] for s in samples])
    out["offsets"] = offsets_from_sizes([s["x"].shape[0] for s in samples])
    out["t0_s"] = torch.tensor([s["t0_s"] for s in samples], dtype=torch.float64)
    out["t1_s"] = torch.tensor([s["t1_s"] for s in samples], dtype=torch.float64)
    out["crop_origin"] = torch.stack([s["crop_origin"] for s in samples])
    if all("teacher" in s for s in samples):
        out["teacher"] = torch.stack([s["teacher"] for s in samples])
    if all("flipped" in s for s in samples):
        out["flipped"] = torch.stack([s["flipped"] for s in samples])
    out["file_index"] = torch.tensor([s["file_index"] for s in samples], dtype=torch.int64)
    out["start"] = torch.tensor([s["start"] for s in samples], dtype=torch.int64)
    return out
