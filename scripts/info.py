"""``cmax info PATH [PATH ...]``: what a file of this toolkit holds, without opening it in Python.

Recognised: event files (``.npz`` with t, x, y, p; ``.txt`` / ``.txt.gz`` of lines ``t x y p``), MVSEC data
files (``davis/<camera>/events``), MVSEC ground-truth files (``davis/left/`` depth, flow, pose), result files
(``cmax solve`` / ``predict`` / ``baseline``; their settings with values), checkpoints (``cmax train``, either
network), calibration folders (a ``camchain*.yaml``; an IMU noise yaml beside it is named), evaluation folders
(``metrics.json``), training runs (``checkpoint.pt``), the part files of an unfinished solve / predict
(``RESULT.h5.parts``) or evaluation (``.evaluate_parts``), folders of sequences (``*_data.hdf5``), and DSEC's
optical-flow files: a sequence's ``flow`` folder (``forward/`` PNGs and ``forward_timestamps.txt``), a timestamp
file (``forward_timestamps.txt``, a test sequence's ``.csv``), a 16-bit flow PNG and ``rectify_map.h5``.
:func:`describe` returns the facts as a JSON-able dict, :func:`format_info` as lines for a person. The command
goes on past a path it cannot describe (said on stderr) and then exits with status 2.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

__all__ = ["InfoError", "describe", "format_info", "jsonable"]


class InfoError(ValueError):
    """A path that is none of the kinds :func:`describe` knows (the message says what it looked for)."""


def jsonable(facts):
    """``facts`` as strict JSON values: NaN and inf become None (``json.dumps`` would write ``NaN``)."""
    from cmax.result_file import to_jsonable

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return None if isinstance(v, float) and not np.isfinite(v) else v

    return clean(to_jsonable(facts))


def _span(ts) -> dict:
    ts = np.asarray(ts, dtype=np.float64)
    if ts.size == 0:
        return {"count": 0}
    return {"count": int(ts.size), "first_s": float(ts[0]), "last_s": float(ts[-1])}


def _is_calib_txt(path: Path) -> bool:
    """Whether a .txt that reads as no events is the Event Camera Dataset's calib.txt (4, 8 or 9 numbers)."""
    from eval.calibration import CalibrationError, read_calib_txt

    try:
        read_calib_txt(path, (1, 1))
        return True
    except CalibrationError:
        return False


def _event_file(path: Path, time_unit: str | None = None) -> dict:
    import re

    from cmax.events import EventsError, default_time_unit, event_file_time_dtype, is_event_text, load_event_file

    try:
        ev = load_event_file(path, time_unit=time_unit)
    except EventsError as exc:  # its hint names cmax solve's option: this command has it too
        if is_event_text(path) and _is_calib_txt(path):
            return _calibration(path)
        text = re.sub(r"cmax solve --time-unit( \w+)?", lambda m: f"cmax info --time-unit{m[1] or ''}, as for cmax "
                      "solve", str(exc))
        if text == str(exc):
            raise
        raise EventsError(text) from exc
    n = len(ev)
    out = {"kind": "events", "format": "txt" if is_event_text(path) else "npz", "events": n,
           "sensor_size": None if ev.sensor_size is None else list(ev.sensor_size)}
    if time_unit is not None:
        out["time_unit"] = time_unit
    if n:
        out.update(first_s=float(ev.t[0]), last_s=float(ev.t[-1]), positive_fraction=float(np.mean(ev.p > 0)),
                   max_x=float(ev.x.max()), max_y=float(ev.y.max()))
    out["warnings"] = _rate_warning("t", n, out.get("first_s"), out.get("last_s"),
                                    time_unit or default_time_unit(event_file_time_dtype(path)) or "s",
                                    "give their unit with --time-unit (cmax solve notes it too)")
    return out


def _rate_warning(key: str, n: int, first_s, last_s, unit: str, todo: str) -> list[str]:
    """``["KEY: N events span ...: TODO"]`` where the events come at a mean rate no event camera gives read in
    ``unit`` (:func:`cmax.events.implausible_rate`, the note of ``cmax solve``), else ``[]``."""
    from cmax.events import implausible_rate

    found = None if first_s is None else implausible_rate(n, first_s, last_s, unit)
    return [] if found is None else [f"{key}: {found}: are the times in another unit? {todo}"]


def _dsec_events(path: Path) -> dict:
    """A DSEC ``events.h5`` (:class:`cmax.dsec.DsecEvents`): events, time span on the images' clock, ``t_offset``;
    its errors (a compression filter h5py lacks here, say) name the file."""
    from cmax.dsec import DsecEvents

    with DsecEvents(path) as ev:
        n = ev.num_events
        # the sensor size cmax solve takes: the file's own (cmax convert's attribute), else DSEC's
        out = {"kind": "dsec_events", "events": n, "sensor_size": list(ev.sensor_size),
               "sensor_size_stored": ev.stored_sensor_size is not None, "t_offset_us": ev.t_offset_us}
        if n:
            out.update(first_s=ev.time_s(0), last_s=ev.time_s(n - 1))
    return out


def _looks_like_spans(path: Path) -> bool:
    """Whether a ``.txt``'s first line of values holds 2 or 3 of them (a DSEC timestamp file of any name; an event
    file's hold 4, its ``width height`` header 2 but followed by 4): only the first lines are read."""
    from cmax._text import line_tokens

    try:
        with open(path, encoding="utf-8-sig") as f:
            rows = []
            for line in f:
                tokens = line_tokens(line)
                if tokens:
                    rows.append(len(tokens))
                if len(rows) == 2:
                    break
    except (OSError, UnicodeDecodeError):
        return False
    return bool(rows) and all(n in (2, 3) for n in rows) and (len(rows) == 2 or rows[0] == 3)


def _timestamps(path: Path) -> dict:
    """A DSEC timestamp file (:func:`cmax.dsec.read_window_spans`): its windows, their span and lengths."""
    from cmax.dsec import read_window_spans

    spans = read_window_spans(path)
    length = (spans.to_us - spans.from_us) * 1e-3
    return {"kind": "dsec_timestamps", "windows": len(spans), "first_s": int(spans.from_us.min()) * 1e-6,
            "last_s": int(spans.to_us.max()) * 1e-6, "window_ms_min": float(length.min()),
            "window_ms_max": float(length.max()), "file_index": spans.file_index is not None}


def _flow_png(path: Path) -> dict:
    """A PNG: DSEC's 16-bit flow encoding (valid pixels, flow size) where it is 16-bit RGB, else its shape."""
    from eval.dsec_flow import decode_flow_png
    from eval.png16 import read_png

    a = read_png(path)
    out = {"kind": "png", "shape": list(a.shape), "bit_depth": 16 if a.dtype == np.uint16 else 8}
    if a.ndim == 3 and a.shape[2] == 3 and a.dtype == np.uint16:
        flow, valid = decode_flow_png(a, str(path))
        mag = np.hypot(flow[0], flow[1])[valid]
        out.update(kind="dsec_flow_png", valid_fraction=float(valid.mean()),
                   mean_flow_px=float(mag.mean()) if mag.size else None,
                   max_flow_px=float(mag.max()) if mag.size else None)
    return out


def _flow_gt(path: Path) -> dict:
    """A DSEC sequence's ``flow`` folder (:func:`eval.dsec_flow.find_flow_gt`): its windows and PNGs."""
    from eval.dsec_flow import find_flow_gt

    files, spans = find_flow_gt(path)
    first = _flow_png(files[0])
    return {**_timestamps(spans.path), "kind": "dsec_flow_gt", "pngs": len(files),
            "shape": first["shape"][:2], "first_valid_fraction": first.get("valid_fraction")}


def _rectify_map(path: Path) -> dict:
    """DSEC's ``rectify_map.h5`` (:func:`cmax.dsec.read_rectify_map`): its size and how far it moves pixels."""
    from cmax.dsec import read_rectify_map

    mx, my = read_rectify_map(path)
    h, w = mx.shape
    yy, xx = np.mgrid[0:h, 0:w]
    outside = (mx < -0.5) | (mx > w - 0.5) | (my < -0.5) | (my > h - 0.5)
    shift = float(np.max(np.hypot(mx - xx, my - yy)))
    return {"kind": "dsec_rectify_map", "sensor_size": [h, w], "max_shift_px": shift,
            "outside_fraction": float(outside.mean())}


def _shaped(path: Path, ds: h5py.Dataset, ndim: int, layout: str) -> h5py.Dataset:
    """``ds`` where it has ``ndim`` dimensions, else an :class:`InfoError` naming the file, the key and its
    shape (a damaged or foreign file: not an IndexError)."""
    if ds.ndim != ndim:
        raise InfoError(f"{path}: {ds.name.lstrip('/')}: must have shape {layout}, got {ds.shape}")
    return ds


def _seconds_warning(key: str, ends) -> list[str]:
    """``["KEY: times ...: MVSEC files hold seconds"]`` where the times ``ends`` are not seconds
    (:func:`cmax.mvsec.seconds_problem`, the check ``cmax solve`` refuses such events by), else ``[]``."""
    from cmax.mvsec import seconds_problem

    problem = seconds_problem(ends)
    return [] if problem is None else [f"{key}: {problem}"]


def _narrow_time_warning(key: str, dtype, ends) -> list[str]:
    """``["KEY: times stored as float32 are ... s apart ...; store ... as float64 (cmax solve refuses / warns of
    this file)"]`` where times of a float ``dtype`` narrower than float64 are, at the larger of ``ends``, coarser
    than :class:`cmax.mvsec.MvsecData` takes without a word (its rule, :func:`cmax.events.time_resolution_rule`:
    refused over a millisecond apart, warned of over a microsecond), else ``[]``."""
    from cmax.events import TIME_STEP_ERROR_S, TIME_STEP_WARN_S, float_time_step

    t_max, step = float_time_step(dtype, ends)
    if step <= TIME_STEP_WARN_S:
        return []
    what = "refuses" if step > TIME_STEP_ERROR_S else "warns of"
    return [f"{key}: times stored as {dtype} are {step:.3g} s apart at t = {t_max:.6g} s; store the events as "
            f"float64 (cmax solve {what} this file)"]


def _mvsec_data(path: Path, f: h5py.File) -> dict:
    from cmax.events import mvsec_shape_hint

    cams, warnings = {}, []
    for cam in ("left", "right"):
        group = f.get(f"davis/{cam}")
        if not isinstance(group, h5py.Group) or not isinstance(group.get("events"), h5py.Dataset):
            continue
        ev = group["events"]
        if ev.ndim != 2 or ev.shape[1] != 4:
            raise InfoError(f"{path}: davis/{cam}/events: must have shape (N, 4) [x, y, t, p], got {ev.shape}"
                            f"{mvsec_shape_hint(ev.shape)}")
        entry = {"events": int(ev.shape[0])}
        if ev.dtype.kind != "f":  # (cmax.mvsec.MvsecData's rule: integer times are whole seconds)
            warnings.append(f"davis/{cam}/events: stored as {ev.dtype}, not floating point: the format's are float64 "
                            "(its times in seconds) (cmax solve refuses this file)")
        if ev.shape[0]:
            entry.update(first_s=float(ev[0, 2]), last_s=float(ev[-1, 2]))
            seconds = _seconds_warning(f"davis/{cam}/events", (entry["first_s"], entry["last_s"]))
            warnings += [f"{w} (cmax solve refuses this file)" for w in seconds]
            if not seconds:
                warnings += _rate_warning(f"davis/{cam}/events", entry["events"], entry["first_s"], entry["last_s"],
                                          "s", "MVSEC files hold seconds (cmax solve notes it too)")
            if ev.dtype.kind == "f" and ev.dtype.itemsize < 8:  # (cmax.mvsec.MvsecData's rule for narrow times)
                warnings += _narrow_time_warning(f"davis/{cam}/events", ev.dtype,
                                                 (entry["first_s"], entry["last_s"]))
        if isinstance(group.get("image_raw"), h5py.Dataset):
            img = _shaped(path, group["image_raw"], 3, "(M, H, W)")
            entry["sensor_size"] = [int(v) for v in img.shape[1:3]]
        if isinstance(group.get("image_raw_ts"), h5py.Dataset):
            entry["grayscale_frames"] = int(_shaped(path, group["image_raw_ts"], 1, "(M,)").shape[0])
        entry["imu"] = isinstance(group.get("imu"), h5py.Dataset)
        if entry["imu"] and isinstance(group.get("imu_ts"), h5py.Dataset):
            entry.update(_imu(group["imu"][()], _shaped(path, group["imu_ts"], 1, "(K,)")[()]))
        cams[cam] = entry
    return {"kind": "mvsec_data", "cameras": cams, "warnings": warnings}


def _imu(imu, ts) -> dict:
    """The IMU's sample count, median rate and how long its gyro looks still from the start
    (:func:`cmax.gyro.still_start`: a span for ``cmax solve --gyro-bias still``)."""
    from cmax.gyro import still_start

    ts = np.asarray(ts, dtype=np.float64).ravel()
    out = {"imu_samples": int(ts.size)}
    steps = np.diff(ts)
    if steps.size and np.median(steps) > 0:
        out["imu_rate_hz"] = float(1.0 / np.median(steps))
    imu = np.asarray(imu)
    if imu.ndim == 2 and imu.shape[0] == ts.size:
        out["imu_still_start_s"] = still_start(imu, ts)
    return out


_GT_KEYS = (("depth_image_rect", "depth_image_rect_ts"), ("depth_image_raw", "depth_image_raw_ts"),
            ("flow_dist", "flow_dist_ts"), ("pose", "pose_ts"), ("odometry", "odometry_ts"))


def _mvsec_gt(path: Path, f: h5py.File) -> dict:
    group = f["davis/left"]
    keys, warnings = {}, []
    for key, ts_key in _GT_KEYS:
        if isinstance(group.get(key), h5py.Dataset):
            entry = {"shape": [int(v) for v in group[key].shape]}
            if isinstance(group.get(ts_key), h5py.Dataset):
                entry.update(_span(_shaped(path, group[ts_key], 1, "(M,)")[...]))
                if entry["count"]:
                    warnings += _seconds_warning(f"davis/left/{ts_key}", (entry["first_s"], entry["last_s"]))
            keys[key] = entry
    return {"kind": "mvsec_gt", "keys": keys, "warnings": warnings}


#: A result's settings shown on lines of their own (and as keys of its ``--json`` object): the units of its arrays
#: (``depth_unit`` and ``relative_inverse_depth_unit`` too: they were shown only among the settings) and its network.
_RESULT_FACTS = ("linear_velocity_unit", "inverse_depth_unit", "relative_inverse_depth_unit", "depth_unit",
                 "checkpoint")


def _result(path: Path) -> dict:
    from cmax.result_file import read_result, summarize

    r = read_result(path, load_flow=False, lazy_extras=True)  # (the shapes of the per-window maps only)
    s = summarize(r)
    out = {"kind": "result", "method": r.attrs.get("method"), "windows": len(r),
           "sensor_size": list(r.sensor_size), "ok": s["ok"], "flagged": s["status_counts"],
           "mean_loss_reduction": s["mean_loss_reduction"], "mean_seconds": s["mean_seconds"],
           "extras": {k: list(np.shape(v)) for k, v in r.extras.items()},
           "settings": {k: r.attrs[k] for k in sorted(r.attrs)}}
    if len(r):
        out.update(first_s=float(r.t0_s[0]), last_s=float(r.t1_s[-1]))
    for key in _RESULT_FACTS:
        if key in r.attrs:
            out[key] = r.attrs[key]
    return out


def _checkpoint(path: Path) -> dict:
    from learned.train import CHECKPOINT_FORMAT, CheckpointError, load_checkpoint
    from learned.train_egodepth import CHECKPOINT_FORMAT as EGODEPTH_FORMAT

    try:
        ckpt, network = load_checkpoint(path), "flow"
    except CheckpointError as first:
        try:
            ckpt, network = load_checkpoint(path, EGODEPTH_FORMAT), "egodepth"
        except CheckpointError:
            raise first from None
    config = ckpt.get("config", {})
    out = {"kind": "checkpoint", "network": network, "format": ckpt.get("format", CHECKPOINT_FORMAT),
           "step": ckpt.get("step"), "steps": config.get("steps"), "epoch": ckpt.get("epoch"),
           "resumable": "optimizer" in ckpt, "torch_version": ckpt.get("torch_version"),
           "parameters": int(sum(int(np.prod(v.shape)) for v in ckpt["model"].values()))
           if isinstance(ckpt.get("model"), dict) else None,
           "config": {k: config[k] for k in ("num_events", "crop", "num_bins", "batch_size", "lr", "seed", "data")
                      if k in config}}
    # the inputs' grid, where it is not the raw one (cmax predict warns where it is fed the other)
    for key in ("rectify_maps", "rectify"):
        if config.get(key):
            out["config"][key] = config[key]
    return out


#: Kalibr's imu.yaml keys (the simulator writes them to NAME_calib/imu-NAME.yaml).
_IMU_YAML_KEYS = ("accelerometer_noise_density", "accelerometer_random_walk", "gyroscope_noise_density",
                  "gyroscope_random_walk")


def _imu_yaml(path: Path) -> dict | None:
    """A Kalibr IMU noise file (its four densities at the top level), or None for another YAML."""
    from eval.calibration import CalibrationError, parse_simple_yaml

    try:
        data = parse_simple_yaml(path.read_text(), str(path))
    except (CalibrationError, OSError, UnicodeDecodeError):
        return None
    if not isinstance(data, dict) or not any(k in data for k in _IMU_YAML_KEYS):
        return None
    return {"kind": "imu_noise", **{k: data[k] for k in (*_IMU_YAML_KEYS, "rostopic", "update_rate",
                                                          "simulated_gyro_bias_rad_per_s") if k in data}}


def _calibration(path: Path) -> dict:
    from eval.calibration import _camchain_mapping as camchain_mapping
    from eval.calibration import (
        find_camchain,
        is_calib_txt,
        read_calib_txt,
        read_camchain,
        read_camera,
        rectification_shift_px,
    )

    camchain = find_camchain(path)
    if is_calib_txt(camchain):  # (the Event Camera Dataset's: one camera, no resolution)
        pairs = [("left", read_calib_txt(camchain, (1, 1)))]
    elif "cam1" in camchain_mapping(camchain, ("cam0",))[1]:
        stereo = read_camchain(camchain)
        pairs = [("left", stereo.left), ("right", stereo.right)]
    else:  # a monocular camchain
        pairs = [("left", read_camera(camchain, "cam0"))]
    cams = {}
    for name, cam in pairs:
        entry = {"resolution_wh": None if is_calib_txt(camchain) else [int(v) for v in cam.resolution],
                 "intrinsics": [float(v) for v in cam.intrinsics], "distortion_model": cam.distortion_model,
                 "distortion_coeffs": [float(v) for v in cam.distortion_coeffs],
                 "rectified": cam.projection_matrix is not None}
        if name == "right" and cam.projection_matrix is not None:
            p = np.asarray(cam.projection_matrix, dtype=np.float64)
            entry["baseline_m"] = float(-p[0, 3] / p[0, 0]) if p[0, 0] else None
        shift = None if is_calib_txt(camchain) else rectification_shift_px(cam)  # (does a solve need --rectify?)
        if shift is not None:
            entry["rectification_shift_px"] = {"median": shift[0], "max": shift[1]}
        cams[name] = entry
    folder = camchain.parent
    maps = [name for name in ("left_x", "left_y", "right_x", "right_y") if any(folder.glob(f"*{name}_map.txt"))]
    # the IMU noise yaml beside the camchain (the simulator's imu-NAME.yaml): named, its figures by cmax info FILE
    imu = sorted(p.name for p in folder.glob("*.yaml") if p != camchain and _imu_yaml(p) is not None)
    return {"kind": "calibration", "camchain": str(camchain), "cameras": cams, "rectification_maps": maps,
            "imu_noise": imu}


def _evaluation(path: Path) -> dict:
    try:
        m = json.loads((path / "metrics.json").read_text(encoding="utf-8"))
    except (ValueError, RecursionError) as exc:  # (RecursionError: arrays nested too deep)
        raise InfoError(f"{path / 'metrics.json'}: not JSON ({exc})") from exc
    if not isinstance(m, dict):
        raise InfoError(f"{path / 'metrics.json'}: not an evaluation (a JSON {type(m).__name__}, not an object)")
    from eval.tables import TableError, check_metrics_format

    try:  # (cmax tables' check: another tool's metrics.json, or a newer cmax evaluate's, whose fields may mean else)
        check_metrics_format(path / "metrics.json", m, reader="cmax info reads", verb="describe", hint="")
    except TableError as exc:
        raise InfoError(str(exc)) from exc
    for key in ("sequence_metrics", "files"):
        if not isinstance(m.get(key, {}), dict):
            raise InfoError(f"{path / 'metrics.json'}: not an evaluation ({key} is a JSON "
                            f"{type(m[key]).__name__}, not an object)")
    plain = {k: v for k, v in m.get("sequence_metrics", {}).items() if not isinstance(v, (dict, list))}
    out = {"kind": "evaluation", "method": m.get("method"), "sequence": m.get("sequence"), "dt": m.get("dt"),
           "protocol": m["protocol"].get("name") if isinstance(m.get("protocol"), dict) else m.get("protocol"),
           "pred": m.get("files", {}).get("pred"), "sequence_metrics": plain}
    if not plain and isinstance(m.get("flow_not_evaluated"), dict):  # (it printed an empty "flow:" line)
        counts = m["flow_not_evaluated"].get("status_counts")
        out["flow_not_evaluated"] = dict(counts) if isinstance(counts, dict) else {}
    if isinstance(m.get("egomotion"), dict):
        out["egomotion"] = {k: v for k, v in m["egomotion"].items() if k in ("arpe_deg", "arre_rad", "n_windows")}
    elif isinstance(m.get("rotation"), dict):  # (a rotation result's ARRE, or an egomotion one without ARPE: unsaid)
        out["rotation"] = {k: v for k, v in m["rotation"].items() if k in ("arre_rad", "n_windows")}
    if isinstance(m.get("depth"), dict):
        out["depth_error_m"] = dict(m["depth"])
    if isinstance(m.get("depth_scale_aligned"), dict):  # a monocular depth, scored median-scaled
        out["depth_error_scale_aligned_m"] = dict(m["depth_scale_aligned"])
    return out


def _training_run(path: Path) -> dict:
    """A ``cmax train`` run folder: its checkpoint, its files (not the hidden ones the trainer keeps for itself:
    its lock, ``.train.lock``, and the temporaries ``.NAME.*.tmp`` a killed run leaves, which the next run
    removes: :func:`learned.train.remove_stale_temporaries`, named apart), and who trains in it now."""
    from learned.train import LOCK_NAME

    names = sorted(p.name for p in path.iterdir())
    return {"kind": "training_run", "checkpoint": _checkpoint(path / "checkpoint.pt"),
            "files": [n for n in names if not n.startswith(".")],
            "stale_temporaries": [n for n in names if n.startswith(".") and n.endswith(".tmp")],
            **_in_use(path / LOCK_NAME)}


def _windows_done(path: Path) -> int:
    """The windows an unfinished evaluation's ``windows.jsonl`` holds, by the evaluation's own rule
    (``eval.evaluate._Parts._load``): a line that is a JSON object with ``k``, each window once; a line an
    interruption cut (not JSON) is no finished window."""
    done = set()
    try:
        with open(path, "rb") as fh:
            for line in fh:
                try:
                    rec = json.loads(line)
                except (ValueError, RecursionError):  # (cut by an interruption, or damaged)
                    continue
                if isinstance(rec, dict) and "k" in rec:
                    try:
                        done.add(int(rec["k"]))
                    except (TypeError, ValueError):
                        continue
    except OSError:
        return 0
    return len(done)


def _parts(path: Path) -> dict:
    """An unfinished ``cmax solve`` / ``predict`` run: its windows, how many are done and how many of their part
    files are damaged (empty or truncated: a resume solves them again), as the driver tells them
    (:func:`cmax.driver.check_parts`, which reads every part). Where the manifest holds no usable windows and
    sensor size, the part files are counted as done and ``windows_damaged`` is None (nothing to check them by)."""
    from cmax.driver import check_parts, lock_path_for

    try:
        manifest = json.loads((path / "manifest.json").read_text(encoding="utf-8"))
    except (ValueError, RecursionError) as exc:
        raise InfoError(f"{path / 'manifest.json'}: not JSON ({exc})") from exc
    manifest = manifest if isinstance(manifest, dict) else {}
    windows, attrs, size = manifest.get("windows"), manifest.get("attrs"), manifest.get("sensor_size")
    try:
        done, damaged = check_parts(path, windows, size)
        done, damaged = len(done), len(damaged)
    except (TypeError, ValueError, IndexError):  # (a manifest of no run: windows or sensor size missing)
        done, damaged = sum(1 for _ in path.glob("[0-9]*.npz")), None
    return {"kind": "unfinished_run", "windows": len(windows) if isinstance(windows, list) else None,
            "windows_done": done, "windows_damaged": damaged,
            "method": attrs.get("method") if isinstance(attrs, dict) else None,
            **_in_use(lock_path_for(path.with_name(path.name[:-len(".parts")])))}


def _evaluation_in_use(folder: Path) -> dict:
    """:func:`_in_use` of the lock an evaluation holds in its ``--out`` folder while it runs."""
    from eval.evaluate import LOCK_FILE

    return _in_use(folder / LOCK_FILE)


def _in_use(lock: Path) -> dict:
    """``{"in_use_by": WHO, "lock": LOCK}`` where another process holds the lock file ``lock`` now (a run under
    way: :func:`cmax.locks.held_by`), else ``{"in_use_by": None}`` (a killed run's lock file locks nothing)."""
    from cmax.locks import held_by

    holder = held_by(lock)
    return {"in_use_by": holder, "lock": str(lock)} if holder is not None else {"in_use_by": None}


def describe(path: str | os.PathLike, time_unit: str | None = None) -> dict:
    """The facts of ``path`` (module docstring), with ``path`` and ``kind``. Raises :class:`InfoError` for a
    path of no known kind, and the readers' own errors (naming the file) for a damaged one. ``time_unit``: an
    .npz's unit of t, as ``cmax solve --time-unit`` (None: integers are microseconds, floats seconds)."""
    from cmax.dsec import is_dsec_events, is_dsec_file
    from cmax.events import is_event_text
    from eval.evaluate import PARTS_DIR

    path = Path(path)
    if not path.exists():
        raise InfoError(f"{path}: no such file or folder")
    if path.is_dir() and path.name == PARTS_DIR and not (path / "metrics.json").is_file():
        # an evaluation's per-window cache, named itself: the facts of the evaluation folder it belongs to (it was
        # "a folder without metrics.json ...", though the module docstring names it among the kinds described)
        return describe(path.parent, time_unit)
    if path.is_dir():
        if (path / "metrics.json").is_file():
            facts = {**_evaluation(path), **_evaluation_in_use(path)}
        elif (path / "checkpoint.pt").is_file():
            facts = _training_run(path)
        elif any(path.glob("*camchain*.yaml")) or (path / "calib.txt").is_file():
            facts = _calibration(path)
        elif (path / "manifest.json").is_file() and path.name.endswith(".parts"):
            facts = _parts(path)
        elif (path / ".evaluate_parts").is_dir():
            done = _windows_done(path / ".evaluate_parts" / "windows.jsonl")
            facts = {"kind": "unfinished_evaluation", "windows_done": done, **_evaluation_in_use(path)}
        elif (path / "forward_timestamps.txt").is_file() or (
                path.name == "forward" and (path.parent / "forward_timestamps.txt").is_file()):
            facts = _flow_gt(path)
        elif is_dsec_file(path / "events.h5"):  # (one camera's folder: events/left of a DSEC sequence)
            parts = {"events": (path / "events.h5", _dsec_events),
                     "rectify_map": (path / "rectify_map.h5", _rectify_map), "flow_gt": (path / "flow", _flow_gt)}
            facts = {"kind": "dsec_camera_folder", **{key: {"path": str(p), **read(p)} if p.exists() else None
                                                      for key, (p, read) in parts.items()}}
        elif any(path.glob("*_data.hdf5")):
            names = sorted(p.name[:-len("_data.hdf5")] for p in path.glob("*_data.hdf5"))
            facts = {"kind": "sequences", "sequences": names}
        else:
            raise InfoError(f"{path}: a folder without metrics.json (evaluation), checkpoint.pt (training run), a "
                            "camchain yaml (calibration), part files (an unfinished run) or *_data.hdf5 sequences")
    elif not path.is_file():  # a named pipe or a device: reading it could wait for ever
        raise InfoError(f"{path}: not a regular file or folder")
    elif path.name.lower() == "calib.txt" and _is_calib_txt(path):  # (the Event Camera Dataset's; 4 numbers
        facts = _calibration(path)  # would read as one event too)
    elif (path.name.lower() == "forward_timestamps.txt" or path.suffix.lower() == ".csv"
          or (path.suffix.lower() == ".txt" and _looks_like_spans(path))):  # (DSEC's windows)
        facts = _timestamps(path)
    elif path.name == "metrics.json":  # (an evaluation's file: its folder's facts, as for the folder itself)
        facts = {**_evaluation(path.parent), **_evaluation_in_use(path.parent)}
    elif path.suffix.lower() == ".json":  # (was tried as HDF5: "not an .npz, .txt, .pt, .yaml or HDF5 file")
        raise InfoError(f"{path}: a JSON file that is no evaluation's metrics.json (cmax info reads an evaluation's "
                        "metrics.json, or its folder)")
    elif path.suffix.lower() == ".png":
        facts = _flow_png(path)
    elif path.suffix.lower() == ".npz" or is_event_text(path):
        facts = _event_file(path, time_unit)
    elif path.suffix.lower() in (".pt", ".pth"):
        facts = _checkpoint(path)
    elif path.suffix.lower() in (".yaml", ".yml"):
        facts = _imu_yaml(path) or _calibration(path)
    else:
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            raise InfoError(f"{path}: not an .npz, .txt, .pt, .yaml or readable HDF5 file ({exc})") from exc
        with f:
            if "flow_px_per_s" in f and "status" in f:
                kind = "result"
            elif any(isinstance(f.get(f"davis/{c}/events"), h5py.Dataset) for c in ("left", "right")):
                facts = _mvsec_data(path, f)
                kind = None
            elif isinstance(f.get("davis/left"), h5py.Group):
                facts = _mvsec_gt(path, f)
                kind = None
            elif is_dsec_events(f):
                kind = "dsec"
            elif isinstance(f.get("rectify_map"), h5py.Dataset):
                kind = "rectify_map"
            else:
                raise InfoError(f"{path}: an HDF5 file that is no result file (flow_px_per_s, status), MVSEC "
                                f"data (davis/<camera>/events), ground truth (davis/left/...) or DSEC events "
                                f"(events/x, y, t, p); top-level keys {sorted(f.keys())}")
        if kind == "result":
            facts = _result(path)
        elif kind == "dsec":
            facts = _dsec_events(path)
        elif kind == "rectify_map":
            facts = _rectify_map(path)
    return {"path": str(path), **facts}


def _seconds(entry: dict) -> str:
    if "first_s" not in entry:
        return ""
    return f", {entry['first_s']:.6f}-{entry['last_s']:.6f} s ({entry['last_s'] - entry['first_s']:.3f} s)"


def _count(n, noun: str, plural: str | None = None, thousands: bool = True) -> str:
    """``n`` and the noun in its number: ``"1 event"``, ``"78,830 events"`` (``thousands``: with separators)."""
    number = f"{n:,}" if thousands else f"{n}"
    return f"{number} {noun if n == 1 else plural or noun + 's'}"


def _size(size) -> str:
    return "" if size is None else f", {size[0]} x {size[1]} (H x W)"


def _under_way(facts: dict) -> str:
    return (f"{facts['in_use_by']} holds {facts['lock']}: wait for it to finish (a --resume now would be refused), "
            "or stop it and resume it then")


def format_info(facts: dict) -> list[str]:
    """Lines for a person: the first names the file and its kind, the others are indented."""
    kind, path = facts["kind"], facts["path"]
    if kind == "events":
        unit = f", t read as {facts['time_unit']}" if "time_unit" in facts else ""
        lines = [f"{path}: events ({facts.get('format', 'npz')}{unit})",
                 f"  {_count(facts['events'], 'event')}{_seconds(facts)}{_size(facts['sensor_size'])}"]
        if facts["events"]:
            lines.append(f"  {100 * facts['positive_fraction']:.1f} % positive; largest x {facts['max_x']:g}, "
                         f"y {facts['max_y']:g}")
        return lines + [f"  warning: {w}" for w in facts.get("warnings", [])]
    if kind == "dsec_events":
        whose = "the file's sensor_size attribute" if facts["sensor_size_stored"] else "DSEC's: the file holds none"
        return [f"{path}: DSEC event file", f"  {_count(facts['events'], 'event')}{_seconds(facts)} (t_offset "
                f"{facts['t_offset_us']} us), sensor {facts['sensor_size'][0]} x {facts['sensor_size'][1]} (H x W, "
                f"{whose})"]
    if kind == "dsec_camera_folder":
        lines = [f"{path}: a DSEC camera's folder (events.h5"
                 + (", rectify_map.h5" if facts["rectify_map"] else "") + (", flow/" if facts["flow_gt"] else "")
                 + ")"]
        for entry in (facts["events"], facts["rectify_map"], facts["flow_gt"]):
            if entry is not None:
                lines += ["  " + line for line in format_info(entry)]
        grid = (facts["rectify_map"] or {}).get("sensor_size") or (facts["flow_gt"] or {}).get("shape")
        if grid and list(grid) != list(facts["events"]["sensor_size"]):
            whose = "the events file's" if facts["events"]["sensor_size_stored"] else "DSEC's"
            lines.append(f"  the maps are {grid[0]} x {grid[1]}, not {whose} {facts['events']['sensor_size'][0]} x "
                         f"{facts['events']['sensor_size'][1]}: give cmax solve --sensor-size {grid[0]} {grid[1]}")
        return lines
    if kind in ("dsec_timestamps", "dsec_flow_gt"):
        what = ("DSEC flow GT" if kind == "dsec_flow_gt" else "DSEC timestamp file") + (
            " (with file_index: a test sequence's)" if facts["file_index"] else "")
        lines = [f"{path}: {what}", f"  {_count(facts['windows'], 'window', thousands=False)}{_seconds(facts)}, each "
                 f"{facts['window_ms_min']:.1f}-{facts['window_ms_max']:.1f} ms"]
        if kind == "dsec_flow_gt":
            valid = facts["first_valid_fraction"]
            lines.append(f"  {_count(facts['pngs'], 'flow PNG', thousands=False)} of {facts['shape'][0]} x "
                         f"{facts['shape'][1]} (H x W)"
                         + ("" if valid is None else f"; the first valid on {100 * valid:.1f} % of its pixels"))
        return lines
    if kind == "dsec_flow_png":
        mean = facts["mean_flow_px"]
        return [f"{path}: DSEC flow PNG (16-bit), {facts['shape'][0]} x {facts['shape'][1]} (H x W)",
                f"  valid on {100 * facts['valid_fraction']:.1f} % of its pixels"
                + ("" if mean is None else f"; flow mean {mean:.2f} px, largest {facts['max_flow_px']:.2f} px")]
    if kind == "png":
        channels = facts["shape"][2] if len(facts["shape"]) == 3 else 1
        return [f"{path}: PNG image, {facts['shape'][0]} x {facts['shape'][1]} (H x W), "
                f"{_count(channels, 'channel')} of {facts['bit_depth']} bits (not DSEC's flow encoding, which is "
                "16-bit RGB)"]
    if kind == "dsec_rectify_map":
        return [f"{path}: DSEC rectification map, {facts['sensor_size'][0]} x {facts['sensor_size'][1]} (H x W)",
                f"  moves raw pixels by up to {facts['max_shift_px']:.2f} px; "
                f"{100 * facts['outside_fraction']:.1f} % of them land outside the rectified image"]
    if kind == "mvsec_data":
        lines = [f"{path}: MVSEC data file"]
        for cam, e in facts["cameras"].items():
            extra = ([_count(e["grayscale_frames"], "grayscale frame", thousands=False)]
                     if "grayscale_frames" in e else [])
            if e["imu"]:
                imu = f"IMU ({_count(e['imu_samples'], 'sample')}" if "imu_samples" in e else "IMU"
                if "imu_rate_hz" in e:
                    imu += f", {e['imu_rate_hz']:.0f} Hz"
                still = e.get("imu_still_start_s", 0.0)
                if still > 0:
                    imu += (f"; its gyro looks still for the first {still:g} s: cmax solve --gyro --gyro-bias still 0 "
                            f"{max(still - 0.05, 0.05):g}")
                extra.append(imu + (")" if "imu_samples" in e else ""))
            lines.append(f"  {cam}: {_count(e['events'], 'event')}{_seconds(e)}{_size(e.get('sensor_size'))}"
                         + (f"; {', '.join(extra)}" if extra else ""))
        return lines + [f"  warning: {w}" for w in facts.get("warnings", [])]
    if kind == "mvsec_gt":
        lines = [f"{path}: MVSEC ground truth (davis/left)"]
        for key, e in facts["keys"].items():
            lines.append(f"  {key}: {' x '.join(map(str, e['shape']))}{_seconds(e)}")
        if not facts["keys"]:
            lines.append(f"  none of {', '.join(k for k, _ in _GT_KEYS)}")
        return lines + [f"  warning: {w}" for w in facts.get("warnings", [])]
    if kind == "result":
        flagged = ", ".join(f"{k} {v}" for k, v in sorted(facts["flagged"].items()))
        lines = [f"{path}: result file, " + ("no method attribute" if facts["method"] is None
                                             else f"method {facts['method']}"),
                 f"  {_count(facts['windows'], 'window', thousands=False)}{_seconds(facts)}"
                 f"{_size(facts['sensor_size'])}",
                 f"  ok {facts['ok']}" + (f"; flagged: {flagged}" if flagged else "")]
        if np.isfinite(facts["mean_loss_reduction"]):
            lines.append(f"  mean loss reduction {100 * facts['mean_loss_reduction']:.1f} %, "
                         f"{facts['mean_seconds']:.3g} s per ok window")
        scalars = [name for name, shape in facts["extras"].items() if len(shape) == 1]
        for name, shape in facts["extras"].items():
            if len(shape) > 1:
                lines.append(f"  {name}: {' x '.join(map(str, shape))}")
        if scalars:
            lines.append(f"  one value per window: {', '.join(scalars)}")
        for key in _RESULT_FACTS:
            if key in facts:
                lines.append(f"  {key}: {facts[key]}")
        plain = [f"{k} = {v}" for k, v in facts["settings"].items() if not isinstance(v, (dict, list))]
        nested = [f"{k} ({_count(len(v), 'entry', 'entries')})" for k, v in facts["settings"].items()
                  if isinstance(v, (dict, list))]
        lines.append(f"  settings: {', '.join(plain + nested)}")
        return lines
    if kind in ("checkpoint", "training_run"):
        c = facts if kind == "checkpoint" else facts["checkpoint"]
        head = (f"{path}: {c['network']} network checkpoint" if kind == "checkpoint"
                else f"{path}: training run ({', '.join(facts['files'])})")
        lines = [head, f"  step {c['step']} of {c['steps']}, epoch {c['epoch']}; "
                       + ("resumable" if c["resumable"] else "weights only (not resumable)")
                       + (f"; {_count(c['parameters'], 'parameter')}" if c["parameters"] is not None else "")
                       + (f"; torch {c['torch_version']}" if c["torch_version"] else "")]
        if c["config"]:
            lines.append("  " + ", ".join(f"{k} = {v}" for k, v in c["config"].items()))
        if facts.get("in_use_by"):
            lines.append(f"  in use: {facts['in_use_by']} holds {facts['lock']} (a trainer is running: its "
                         "checkpoint changes as it goes)")
        if facts.get("stale_temporaries"):
            lines.append(f"  {_count(len(facts['stale_temporaries']), 'temporary file')} a killed run left "
                         f"({', '.join(facts['stale_temporaries'])}): the next run removes them")
        return lines
    if kind == "imu_noise":
        lines = [f"{path}: IMU noise (Kalibr's imu.yaml)"]
        for key in (*_IMU_YAML_KEYS, "rostopic", "update_rate", "simulated_gyro_bias_rad_per_s"):
            if key in facts:
                lines.append(f"  {key}: {facts[key]}")
        return lines
    if kind == "calibration":
        maps = facts["rectification_maps"]
        imu = facts["imu_noise"]
        lines = [f"{path}: calibration ({facts['camchain']}; rectification maps: "
                 f"{', '.join(maps) if maps else 'none'}" + (f"; IMU noise: {', '.join(imu)}" if imu else "") + ")"]
        for cam, e in facts["cameras"].items():
            size = ("the events' size" if e["resolution_wh"] is None
                    else f"{e['resolution_wh'][0]} x {e['resolution_wh'][1]} px (W x H)")
            fx, fy, cx, cy = e["intrinsics"]
            model = e.get("distortion_model")
            lines.append(f"  {cam}: {size}, fx {fx:.2f}, fy {fy:.2f}, cx {cx:.2f}, cy {cy:.2f}"
                         + ("" if model is None else ", no distortion" if model == "none" else f", {model} distortion")
                         + "; "
                         + ("rectified" if e["rectified"] else "no rectified projection")
                         + (f", baseline {e['baseline_m']:.4f} m" if e.get("baseline_m") is not None else "")
                         + (f"; the rectification moves a raw pixel by {e['rectification_shift_px']['median']:.2f} px "
                            f"(median), up to {e['rectification_shift_px']['max']:.2f} px"
                            if "rectification_shift_px" in e else ""))
        return lines
    if kind == "evaluation":
        def value(v):
            return "n/a" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)

        def fmt(d):
            return ", ".join(f"{k} {value(v)}" for k, v in d.items())

        lines = [f"{path}: evaluation of {facts['method']} on {facts['sequence']} (dt = {facts['dt']}, protocol "
                 f"{facts['protocol']}; {facts['pred']})", f"  flow: {fmt(facts['sequence_metrics'])}"]
        if "flow_not_evaluated" in facts:
            counts = ", ".join(f"{k}: {v}" for k, v in sorted(facts["flow_not_evaluated"].items()))
            lines[1] = f"  flow: no window could be scored ({counts or 'the result has no windows'})"
        if "egomotion" in facts:
            lines.append(f"  egomotion: {fmt(facts['egomotion'])}")
        if "rotation" in facts:
            lines.append(f"  rotation: {fmt(facts['rotation'])}")
        if "depth_error_m" in facts:
            at = ", ".join(f"{k} m {value(v)}" for k, v in facts["depth_error_m"].items())
            lines.append(f"  depth error (m) at {at}")
        if "depth_error_scale_aligned_m" in facts:
            at = ", ".join(f"{k} m {value(v)}" for k, v in facts["depth_error_scale_aligned_m"].items())
            lines.append(f"  depth error, median-scaled (m) at {at}")
        if facts.get("in_use_by"):
            lines.append(f"  an evaluation into this folder is under way ({facts['in_use_by']} holds {facts['lock']}): "
                         "these are the earlier evaluation's figures until it finishes")
        return lines
    if kind == "unfinished_run":
        total = facts["windows"]
        done = (f"{facts['windows_done']} of {_count(total, 'window', thousands=False)} done" if total is not None
                else f"{_count(facts['windows_done'], 'window', thousands=False)} done")
        damaged = facts.get("windows_damaged")
        if damaged:
            done += f", {damaged} damaged (solved again on --resume)"
        if facts.get("in_use_by"):
            return [f"{path}: part files of a run under way (method {facts['method']}): {done}; {_under_way(facts)}"]
        return [f"{path}: part files of an unfinished run (method {facts['method']}): {done}; run the command again "
                "with --resume to finish it"]
    if kind == "unfinished_evaluation":
        done = f"{_count(facts['windows_done'], 'window', thousands=False)} done"
        if facts.get("in_use_by"):
            return [f"{path}: an evaluation under way: {done}; {_under_way(facts)}"]
        return [f"{path}: an unfinished evaluation: {done}; run cmax evaluate again with --resume to finish it"]
    if kind == "sequences":
        n = len(facts["sequences"])
        return [f"{path}: a folder of {n} sequence{'s' if n != 1 else ''}: {', '.join(facts['sequences'])}"]
    raise InfoError(f"{path}: unknown kind {kind!r}")
