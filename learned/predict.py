"""Flow of a trained network (:mod:`learned.train` checkpoint) on the frame windows of an MVSEC-format
file, written as the common result file (:mod:`cmax.result_file`) so that ``cmax evaluate`` scores the
network and the CMax solvers the same way.

Windows: grayscale frame ``i`` to frame ``i + dt`` (:meth:`cmax.mvsec.MvsecData.frame_windows`). The
network sees the ``num_events`` events centred on the window (centred on the event at the window's
mid time; shifted to stay inside the file; all events if the file holds fewer), as in the paper
(Zhu et al. 2019, sec. 4.2: 15000 events indoors, 30000 outdoors; default here the checkpoint's
training N). Input region (``region``):

* ``"crop"`` (default): the central crop of the training size (256 x 256 in the paper); the flow
  outside it is **zero** and the result's attribute ``flow_region`` = ``[x0, y0, w, h]`` says where it
  was predicted (``flow_outside_region = "zero"``);
* ``"full"``: the whole sensor, zero-padded at the bottom / right to a multiple of 16 and the flow
  cropped back (the network is fully convolutional).

Units: the network outputs px per bin over the input events' span ``t_N - t_0`` (first and last of
the N events); px/s is ``(u, v) (B - 1) / (t_N - t_0)`` (the paper's conversion to px over ``dt`` is
this times ``dt``, which the evaluation does with the window length).

Per-window status: ``ok``, ``too_few_events`` (fewer than 2 input events) or ``zero_duration``; flagged
windows have zero flow. ``loss_before`` / ``loss_after`` are NaN (no optimisation); ``seconds`` is the
inference time; ``num_events`` the events of the window itself; extras ``input_t0_s``, ``input_t1_s``,
``input_num_events`` describe the network input.
"""

from __future__ import annotations

import os
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from cmax.driver import DriverError, run_records
from cmax.mvsec import MvsecData
from cmax.result_file import WindowRecord

from ._checks import is_count, is_number
from .train import model_from_checkpoint, read_checkpoint
from .volume import event_volume

__all__ = ["predict", "predict_events", "warn_rectification"]

_REGIONS = ("crop", "full")


def _input_range(n: int, centre: int, count: int) -> tuple[int, int]:
    """Event index range of ``count`` events centred on ``centre``, kept inside ``[0, n)``."""
    if count >= n:
        return 0, n
    i0 = min(max(centre - count // 2, 0), n - count)
    return i0, i0 + count


def window_input(data, t0_s: float, t1_s: float, count: int, centre: int | None = None):
    """The network input of the frame window ``[t0_s, t1_s)``: ``(status, events, (i0, i1))``, the ``count``
    events centred on the window (fewer at the ends of the file). ``status`` is ``"ok"``,
    ``"too_few_events"`` (fewer than 2; ``events`` is None) or ``"zero_duration"`` (the events or the
    window span no time). ``data``: an event source (``num_events``, ``events(i0, i1)``); ``centre``: the index of
    the first event at or after the window's mid time, where the source cannot search its times itself
    (``MvsecData.search_time``)."""
    if centre is None:
        centre = data.search_time(0.5 * (t0_s + t1_s))
    i0, i1 = _input_range(data.num_events, int(centre), count)
    if i1 - i0 < 2:
        return "too_few_events", None, (i0, i1)
    ev = data.events(i0, i1)
    if not float(ev.t[-1]) > float(ev.t[0]) or not t1_s > t0_s:
        return "zero_duration", ev, (i0, i1)
    return "ok", ev, (i0, i1)


def network_input(data, t0_s: float, t1_s: float, count: int, centre: int | None = None, transform=None):
    """``(status, events, extras)`` of a window's network input: :func:`window_input`'s events, passed through
    ``transform`` where given (a rectification: fewer than 2 events kept is ``too_few_events``), and the extras that
    describe them, ``input_t0_s``, ``input_t1_s`` (NaN without events) and ``input_num_events`` (the events the
    network sees); ``zero_duration`` where they span no time. Shared by the predictors."""
    status, ev, (i0, i1) = (window_input(data, t0_s, t1_s, count) if centre is None
                            else window_input(data, t0_s, t1_s, count, centre))
    extras = {"input_t0_s": np.nan, "input_t1_s": np.nan, "input_num_events": i1 - i0}
    if ev is not None and transform is not None:
        ev = transform(ev)
        extras["input_num_events"] = len(ev)  # (the network's input: the events the rectification kept)
        if len(ev) < 2:
            ev, status = None, "too_few_events"
    if ev is not None:
        extras["input_t0_s"], extras["input_t1_s"] = float(ev.t[0]), float(ev.t[-1])
        if status == "ok" and not extras["input_t1_s"] > extras["input_t0_s"]:
            status = "zero_duration"
    return status, ev, extras


def network_record(t0_s: float, t1_s: float, e0: int, e1: int, flow: np.ndarray, status: str, start: float,
                   extras: dict) -> WindowRecord:
    """The result-file row of a network's window (no loss values, no iterations; ``start`` is the
    ``time.perf_counter()`` at which the window's work began)."""
    return WindowRecord(t0_s=t0_s, t1_s=t1_s, flow_px_per_s=flow, loss_before=np.nan, loss_after=np.nan,
                        seconds=time.perf_counter() - start, iterations=0, num_events=e1 - e0, status=status,
                        event_i0=e0, event_i1=e1, extras=extras)


def write_network_result(record_of, windows, out: Path, sensor_size, attrs: dict, specs: dict, resume: bool,
                         progress: bool) -> Path:
    """The predictors' result file from ``record_of(k, window)`` (:func:`cmax.driver.run_records`: a part file
    per window in ``<out>.parts/``, assembled atomically at the end). ``resume``: continue an interrupted run
    with the same checkpoint, data and settings (or keep its finished file); otherwise an existing result and
    parts are replaced. ``specs``: the extra arrays, ``{name: (shape, dtype)}``."""
    try:
        return run_records(record_of, windows, out, sensor_size, attrs=attrs, resume=resume, overwrite=not resume,
                           progress=progress, desc="predict", command="cmax predict", extra_specs=specs).path
    except DriverError as exc:
        raise ValueError(str(exc)) from exc


def check_predict_args(region: str, dt, out, data_file, frame_step=1) -> tuple[int, Path, Path]:
    """``(dt, out, data_file)`` checked (ValueError naming the argument): a known region, a positive whole
    number of frames (NaN and inf were int()'s raw errors), an output that is not the input; and
    ``frame_step`` an integer >= 1 (2.5 was truncated to 2 by the frame windows). Shared by the predictors."""
    if region not in _REGIONS:
        raise ValueError(f"region must be one of {_REGIONS}, got {region!r}")
    if not (is_number(dt) and int(dt) == dt and dt >= 1):
        raise ValueError(f"dt must be a positive number of frames, got {dt!r}")
    if not is_count(frame_step, 1):
        raise ValueError(f"frame_step must be an integer >= 1 (frames), got {frame_step!r}")
    out, data_file = Path(out), Path(data_file)
    if out.resolve() == data_file.resolve():
        raise ValueError("out must not be the input data file")
    return int(dt), out, data_file


def input_count(config: dict, num_events: int | None) -> int:
    """Events per network input: ``num_events``, or the training config's (a ValueError unless an integer >= 2:
    int() truncated 2.5 to 2, and read "600" as 600)."""
    count = config["num_events"] if num_events is None else num_events
    if not is_count(count, 2):
        raise ValueError(f"num_events must be an integer >= 2, got {count!r}")
    return int(count)


def predict(checkpoint: str | os.PathLike, data_file: str | os.PathLike, dt: int, out: str | os.PathLike, *,
            num_events: int | None = None, region: str = "crop", camera: str = "left", frame_step: int = 1,
            device: str = "cpu", progress: bool = True, resume: bool = False) -> Path:
    """Predict the flow of every frame window of ``data_file`` and write the result file ``out``.

    Args:
        checkpoint: a ``checkpoint.pt`` of :func:`learned.train.train`.
        data_file: MVSEC-format ``*_data.hdf5`` (with grayscale frame times and event indices).
        dt: window length in grayscale frames (1 or 4 in the paper). out: the result file (atomic).
        num_events: events per network input (default: the checkpoint's training ``num_events``).
        region: ``"crop"`` (central crop of the training size) or ``"full"`` (see the module docstring).
        camera: ``"left"`` / ``"right"``. frame_step: windows start at frames 0, S, 2S, ...
        device: torch device. progress: a tqdm bar.
        resume: continue an interrupted run (its part files in ``<out>.parts/``) with the same checkpoint,
            data and settings, or keep its finished result; otherwise an existing ``out`` is replaced.

    Returns: the path of the result file.

    Raises:
        learned.train.CheckpointError: a bad checkpoint. ValueError: bad arguments, a crop larger than
        the sensor, a resume of another run (naming the differences). cmax.mvsec.MvsecFormatError: a data
        file that is not MVSEC-format.
    """
    dt, out, data_file = check_predict_args(region, dt, out, data_file, frame_step)
    ckpt, ckpt_sha256 = read_checkpoint(checkpoint)  # (the hash of the bytes loaded: a live run may replace the file)
    model = model_from_checkpoint(ckpt, checkpoint).to(device).eval()
    cfg = ckpt["config"]
    bins = int(ckpt["arch"]["num_bins"])
    count = input_count(cfg, num_events)
    data = MvsecData(data_file, camera).open()
    try:
        r = _region(cfg, region, data.sensor_size, data_file)
        big_h, big_w, x0, y0, ch, cw, in_h, in_w = r.big_h, r.big_w, r.x0, r.y0, r.ch, r.cw, r.in_h, r.in_w
        windows = data.frame_windows(dt, step=frame_step)
        attrs = {"method": "learned_flow", "source_file": str(data_file.resolve()), "camera": camera,
                 "input_format": "mvsec", "windowing": "frames", "dt_frames": dt, "frame_step": int(frame_step),
                 "checkpoint": str(Path(checkpoint).resolve()), "checkpoint_step": int(ckpt["step"]),
                 "checkpoint_sha256": ckpt_sha256,
                 "network": dict(ckpt["arch"]), "input_num_events": count, "region": region,
                 "flow_region": [x0, y0, cw, ch], "flow_outside_region": "zero" if region == "crop" else "none",
                 "network_input_size": [in_h, in_w],
                 "unit_conversion": "px/s = (u, v) * (B - 1) / (t_N - t_0), (u, v) in px per bin"}

        write_network_result(_flow_records(model, data, count, r, bins, device), windows, out, (big_h, big_w), attrs,
                             _SPECS, resume, progress)
    finally:
        data.close()
    return out


_SPECS = {"input_t0_s": ((), np.float64), "input_t1_s": ((), np.float64), "input_num_events": ((), np.int64)}


class _Region:
    """Where the network runs: the sensor (H, W), the input crop's corner (x0, y0) and size (ch, cw), the network
    input's padded size (in_h, in_w)."""

    def __init__(self, big_h, big_w, x0, y0, ch, cw, in_h, in_w) -> None:
        self.big_h, self.big_w, self.x0, self.y0, self.ch, self.cw, self.in_h, self.in_w = (
            big_h, big_w, x0, y0, ch, cw, in_h, in_w)


def _region(cfg: dict, region: str, size, data_file) -> _Region:
    big_h, big_w = (int(v) for v in size)
    if region == "crop":
        ch, cw = int(cfg["crop"][0]), int(cfg["crop"][1])
        if ch > big_h or cw > big_w:
            raise ValueError(f"the checkpoint's crop {ch} x {cw} (H x W) is larger than the sensor of "
                             f"{data_file}, {big_h} x {big_w}; use region='full' (--full-sensor)")
        return _Region(big_h, big_w, (big_w - cw) // 2, (big_h - ch) // 2, ch, cw, ch, cw)
    return _Region(big_h, big_w, 0, 0, big_h, big_w, -(-big_h // 16) * 16, -(-big_w // 16) * 16)


def _flow_records(model, data, count: int, r: _Region, bins: int, device, centres=None, transform=None):
    """``record_of(k, window)`` for :func:`write_network_result`: the network's flow on the ``count`` events
    centred on each window (``centres[k]``: the index :func:`window_input` centres on, where ``data`` cannot search
    its times), each input passed through ``transform`` first where given (a rectification)."""

    def record_of(k: int, window) -> WindowRecord:
        t0, t1, e0, e1 = window.t0_s, window.t1_s, window.e0, window.e1
        start = time.perf_counter()
        flow = np.zeros((2, r.big_h, r.big_w), dtype=np.float32)
        status, ev, extras = network_input(data, t0, t1, count, None if centres is None else centres[k], transform)
        if ev is not None:
            tn0, tn1 = extras["input_t0_s"], extras["input_t1_s"]
            if status == "ok":
                xs = ev.x.astype(np.float32) - np.float32(r.x0)
                ys = ev.y.astype(np.float32) - np.float32(r.y0)
                keep = (xs >= 0) & (xs <= r.cw - 1) & (ys >= 0) & (ys <= r.ch - 1)
                vol = event_volume(torch.from_numpy(xs[keep]), torch.from_numpy(ys[keep]),
                                   torch.from_numpy(ev.t[keep].copy()), torch.from_numpy(ev.p[keep].copy()),
                                   bins, r.in_h, r.in_w, t0_s=tn0, t1_s=tn1)
                with torch.no_grad():
                    uv = model(vol.unsqueeze(0).to(device))[-1][0, :, :r.ch, :r.cw].double().cpu().numpy()
                flow[:, r.y0:r.y0 + r.ch, r.x0:r.x0 + r.cw] = uv * (bins - 1) / (tn1 - tn0)
        return network_record(t0, t1, e0, e1, flow, status, start, extras)

    return record_of


def warn_rectification(checkpoint, config: dict, rectified: bool) -> None:
    """Warn where the events fed to the network are rectified (``cmax predict --rectify-map``) and the checkpoint's
    training samples were not, or the other way round (its config's ``rectify_maps``: ``cmax train
    --rectify-map``): the network then sees inputs of another geometry than it learned on."""
    maps = config.get("rectify_maps")
    trained = isinstance(maps, (list, tuple)) and len(maps) > 0
    if trained and not rectified:
        names = ", ".join(sorted({Path(str(m)).name for m in maps}))
        warnings.warn(f"{checkpoint}: the network was trained on rectified events (DSEC rectify maps: {names}; cmax "
                      "train --rectify-map) and is fed raw ones here; give the sequence's --rectify-map", stacklevel=3)
    elif rectified and not trained:
        warnings.warn(f"{checkpoint}: the network was trained on raw (unrectified) events and is fed rectified ones "
                      "here (--rectify-map); train with cmax train --rectify-map for DSEC's rectified inputs",
                      stacklevel=3)


def predict_events(checkpoint: str | os.PathLike, source, windows, out: str | os.PathLike, *, source_attrs: dict,
                   num_events: int | None = None, region: str = "crop", rectify=None, rectify_attrs=None,
                   device: str = "cpu", progress: bool = True, resume: bool = False) -> Path:
    """The flow network on the given windows of an event file (``cmax predict --data EVENTS --windows ...``: a DSEC
    ``events.h5``, an ``.npz`` or a text file), as :func:`predict` on an MVSEC file's frame windows.

    Args:
        source: the event source (``num_events``, ``events(i0, i1)``, ``sensor_size``; ``windows_at`` or loaded
            events to find each window's centre). windows: its windows (``(t0_s, t1_s, e0, e1)``).
        source_attrs: the input's result attributes (``source_file``, ``input_format``, ``windowing``, ...).
        rectify: raw events -> rectified events on an image of the sensor's size (DSEC's ``rectify_map.h5``:
            ``cmax predict --rectify-map``, :func:`eval.calibration.dsec_rectification`), the flow then on the
            rectified grid; ``rectify_attrs`` say so. A checkpoint trained on rectified events (its config's
            ``rectify_maps``) without it, or one trained on raw events with it, is warned about
            (:func:`warn_rectification`).
        num_events, region, device, progress, resume: as :func:`predict`.
    """
    from cmax.driver import as_windows

    if region not in _REGIONS:
        raise ValueError(f"region must be one of {_REGIONS}, got {region!r}")
    out = Path(out)
    ckpt, ckpt_sha256 = read_checkpoint(checkpoint)
    model = model_from_checkpoint(ckpt, checkpoint).to(device).eval()
    cfg = ckpt["config"]
    bins = int(ckpt["arch"]["num_bins"])
    count = input_count(cfg, num_events)
    warn_rectification(checkpoint, cfg, rectify is not None)
    ws = as_windows(windows)
    r = _region(cfg, region, source.sensor_size, source_attrs.get("source_file"))
    mids = [0.5 * (w.t0_s + w.t1_s) for w in ws]
    if hasattr(source, "windows_at"):  # (a lazy file: one pass over its times for every centre)
        centres = [c[2] for c in source.windows_at([(m, m) for m in mids])]
    else:
        t = source.events(0, source.num_events).t
        centres = [int(i) for i in np.searchsorted(t, mids, side="left")]
    attrs = {"method": "learned_flow", **source_attrs, **(rectify_attrs or {}),
             "checkpoint": str(Path(checkpoint).resolve()), "checkpoint_step": int(ckpt["step"]),
             "checkpoint_sha256": ckpt_sha256, "network": dict(ckpt["arch"]), "input_num_events": count,
             "region": region, "flow_region": [r.x0, r.y0, r.cw, r.ch],
             "flow_outside_region": "zero" if region == "crop" else "none", "network_input_size": [r.in_h, r.in_w],
             "unit_conversion": "px/s = (u, v) * (B - 1) / (t_N - t_0), (u, v) in px per bin"}
    record_of = _flow_records(model, source, count, r, bins, device, centres, rectify)
    return write_network_result(record_of, ws, out, (r.big_h, r.big_w), attrs, _SPECS, resume, progress)
