"""DSEC's optical-flow benchmark (Gehrig et al., RA-L 2021, dsec.ifi.uzh.ch): its files, and results scored on them.

The files (the dataset's "Data Format" and "Optical Flow Submission Format" pages):

* the GT of a training sequence: ``flow/forward/NNNNNN.png``, one per line of ``flow/forward_timestamps.txt``
  (``from_timestamp_us, to_timestamp_us``, microseconds on the images' clock), the PNGs in name order; each is a
  16-bit three-channel PNG on the rectified image of the left event camera (480 x 640): the displacement from
  the first time to the second, ``flow_x = (R - 2**15) / 128``, ``flow_y = (G - 2**15) / 128`` px, and ``B``
  1 where the pixel has GT, 0 where not;
* a submission: for a test sequence's ``<sequence>.csv`` (``from_timestamp_us, to_timestamp_us, file_index``),
  one such PNG per line named ``<file_index>.png`` (six digits), the forward flow of that window (its third
  channel is written 1).

PNGs are read and written by :mod:`eval.png16`. A result is scored on the GT's windows: each GT window takes
the result's window with the same span (to the microsecond, as ``cmax solve --windows forward_timestamps.txt``
makes them), whose displacement is its ``flow_px_per_s`` times the window's length. The result's flow must be
on the rectified grid (``cmax solve --rectify-map rectify_map.h5``: its ``flow_grid`` attribute). On each GT
window's valid pixels:

* EPE, the mean endpoint error (px);
* 1PE, 2PE, 3PE: the percentage of pixels whose endpoint error is above 1, 2, 3 px;
* AE: the mean angle (degrees) between the space-time vectors ``(u, v, 1)`` of the prediction and the GT (Barron
  et al. 1994; the angular error of the Middlebury benchmark, Baker et al. 2011).

Each is reported two ways, named: ``pooled`` (over every valid pixel of every window) and ``window_mean`` (the
mean of the per-window figures). Which of the two DSEC's own evaluation server uses is not stated on its pages
(its code is not public): compare with published tables accordingly.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path

import numpy as np

from cmax.atomic import write_text_atomic
from cmax.dsec import DsecFormatError, WindowSpans, read_window_spans
from cmax.result_file import read_result, read_window_flow

from .png16 import PngError, read_png, write_png

__all__ = ["FLOW_OFFSET", "FLOW_SCALE", "DsecFlowError", "decode_flow_png", "encode_flow_png", "evaluate_dsec_flow",
           "find_flow_gt", "flow_errors", "read_flow_png", "sequence_of_flow_gt", "write_flow_png",
           "write_submission"]

#: DSEC's flow PNG encoding: ``value = flow_px * FLOW_SCALE + FLOW_OFFSET``.
FLOW_SCALE = 128.0
FLOW_OFFSET = 2 ** 15
#: The span of a result window and of a GT window must agree to this (microseconds).
SPAN_TOL_US = 1
_THRESHOLDS_PX = (1, 2, 3)


class DsecFlowError(ValueError):
    """DSEC flow files or a result that cannot be used as given; the message names the file."""


def encode_flow_png(flow, valid=None) -> np.ndarray:
    """(H, W, 3) uint16 of a displacement field ``flow`` (2, H, W) px in DSEC's encoding (module docstring);
    ``valid`` (H, W) bool, default every finite pixel. Values beyond the encoding's +-256 px are clipped to it, with
    a warning; non-finite pixels are written invalid with zero flow."""
    f = np.asarray(flow, dtype=np.float64)
    if f.ndim != 3 or f.shape[0] != 2:
        raise DsecFlowError(f"flow must be (2, H, W), got shape {f.shape}")
    finite = np.all(np.isfinite(f), axis=0)
    ok = finite if valid is None else (np.asarray(valid, dtype=bool) & finite)
    if ok.shape != f.shape[1:]:
        raise DsecFlowError(f"valid must be (H, W) = {f.shape[1:]}, got {ok.shape}")
    code = np.rint(np.where(finite, f, 0.0) * FLOW_SCALE) + FLOW_OFFSET
    clipped = int(np.count_nonzero((code < 0) | (code > 65535)))
    if clipped:
        warnings.warn(f"{clipped} flow value(s) beyond DSEC's PNG range (+-256 px) clipped to it", stacklevel=2)
    out = np.empty(f.shape[1:] + (3,), dtype=np.uint16)
    out[..., :2] = np.clip(code, 0, 65535).astype(np.uint16).transpose(1, 2, 0)
    out[..., 2] = ok
    return out


def decode_flow_png(image: np.ndarray, name: str = "the PNG") -> tuple[np.ndarray, np.ndarray]:
    """``(flow (2, H, W) float32 px, valid (H, W) bool)`` of a DSEC flow PNG's (H, W, 3) uint16 samples."""
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint16:
        raise DsecFlowError(f"{name}: a DSEC flow PNG is 16-bit RGB (H, W, 3), got {a.shape} {a.dtype}")
    flow = (a[..., :2].astype(np.float32) - np.float32(FLOW_OFFSET)) / np.float32(FLOW_SCALE)
    return np.ascontiguousarray(flow.transpose(2, 0, 1)), a[..., 2] > 0


def read_flow_png(path) -> tuple[np.ndarray, np.ndarray]:
    """``(flow (2, H, W) float32 px, valid (H, W) bool)`` of a DSEC flow PNG (module docstring)."""
    try:
        return decode_flow_png(read_png(path), str(path))
    except PngError as exc:
        raise DsecFlowError(str(exc)) from exc


def write_flow_png(path, flow, valid=None) -> Path:
    """A displacement field (2, H, W) px written as a DSEC flow PNG (:func:`encode_flow_png`), atomically."""
    write_png(path, encode_flow_png(flow, valid))
    return Path(path)


def find_flow_gt(path) -> tuple[list[Path], WindowSpans]:
    """The GT flow PNGs and their windows, in order, from a training sequence's ``flow`` folder (holding
    ``forward/`` and ``forward_timestamps.txt``), its ``forward`` folder (the timestamps beside it) or the
    timestamps file (``forward/`` beside it). A :class:`DsecFlowError` naming what is missing, or where the
    counts of PNGs and windows differ."""
    p = Path(path)
    if p.is_file():
        stamps, pngs = p, p.parent / "forward"
    elif (p / "forward_timestamps.txt").is_file():
        stamps, pngs = p / "forward_timestamps.txt", p / "forward"
    elif p.name == "forward" and (p.parent / "forward_timestamps.txt").is_file():
        stamps, pngs = p.parent / "forward_timestamps.txt", p
    else:
        raise DsecFlowError(f"{p}: no forward_timestamps.txt in it or beside it (give a DSEC sequence's flow "
                            "folder, which holds forward/ and forward_timestamps.txt)")
    if not pngs.is_dir():
        raise DsecFlowError(f"{pngs}: no such folder (the GT flow PNGs of {stamps})")
    files = sorted(pngs.glob("*.png"))
    try:
        spans = read_window_spans(stamps)
    except DsecFormatError as exc:
        raise DsecFlowError(str(exc)) from exc
    if len(files) != len(spans):
        raise DsecFlowError(f"{pngs}: {len(files)} PNG(s), but {stamps} lists {len(spans)} window(s): one PNG per "
                            "window, in name order")
    return files, spans


def flow_errors(pred_px, gt_px, valid) -> dict:
    """Per-pixel sums of one window on its ``valid`` pixels: ``{"n", "epe_sum", "ae_sum_deg", "over_1", ...}``
    (:func:`evaluate_dsec_flow` turns them into figures)."""
    du, dv = pred_px[0] - gt_px[0], pred_px[1] - gt_px[1]
    ee = np.hypot(du, dv)[valid].astype(np.float64)
    u, v = pred_px[0][valid].astype(np.float64), pred_px[1][valid].astype(np.float64)
    ug, vg = gt_px[0][valid].astype(np.float64), gt_px[1][valid].astype(np.float64)
    cos = (u * ug + v * vg + 1.0) / np.sqrt((u * u + v * v + 1.0) * (ug * ug + vg * vg + 1.0))
    ae = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    out = {"n": int(ee.size), "epe_sum": float(ee.sum()), "ae_sum_deg": float(ae.sum())}
    for c in _THRESHOLDS_PX:
        out[f"over_{c}"] = int(np.count_nonzero(ee > c))
    return out


def _figures(sums: dict) -> dict:
    n = sums["n"]
    out = {"epe_px": sums["epe_sum"] / n, "ae_deg": sums["ae_sum_deg"] / n}
    for c in _THRESHOLDS_PX:
        out[f"{c}pe_percent"] = 100.0 * sums[f"over_{c}"] / n
    return out


def _result_windows(pred) -> dict:
    """``{(t0_us, t1_us): k}`` of a result's windows (their spans rounded to the microsecond)."""
    return {(round(float(a) * 1e6), round(float(b) * 1e6)): k
            for k, (a, b) in enumerate(zip(pred.t0_s, pred.t1_s, strict=True))}


def _matching_window(index: dict, a_us: int, b_us: int):
    for da in range(-SPAN_TOL_US, SPAN_TOL_US + 1):
        for db in range(-SPAN_TOL_US, SPAN_TOL_US + 1):
            k = index.get((a_us + da, b_us + db))
            if k is not None:
                return k
    return None


def _rectified_result(pred, pred_path) -> None:
    if pred.attrs.get("flow_grid") != "rectified":
        warnings.warn(f"{pred_path}: not solved on the rectified grid (no flow_grid = 'rectified': cmax solve "
                      "--rectify-map rectify_map.h5); DSEC's GT is on the rectified image, so a raw-grid flow is "
                      "scored off by the lens's distortion", stacklevel=3)


def _cropped_result(pred, pred_path) -> None:
    """Warn where the result's flow covers only part of the image, its ``flow_region`` (``cmax predict``'s central
    crop, zero outside it: ``flow_outside_region = "zero"``): the GT's pixels outside it are scored (and a
    submission written) as zero flow, as ``cmax evaluate`` warns on MVSEC. A ``flow_region`` that is not four
    numbers is a :class:`DsecFlowError`."""
    box = pred.attrs.get("flow_region")
    if box is None or pred.attrs.get("flow_outside_region") != "zero":
        return
    values = list(np.ravel(box)) if isinstance(box, (list, tuple, np.ndarray)) else []
    if len(values) != 4 or not all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
                                   and math.isfinite(v) for v in values):
        raise DsecFlowError(f"{pred_path}: attribute flow_region is {box!r}, not four numbers (x0, y0, w, h)")
    x0, y0, w, h = (int(v) for v in values)
    big_h, big_w = (int(v) for v in pred.sensor_size)
    if x0 > 0 or y0 > 0 or x0 + w < big_w or y0 + h < big_h:
        warnings.warn(f"{pred_path}: the flow covers only its flow_region (x0, y0, w, h) = ({x0}, {y0}, {w}, {h}) of "
                      f"the {big_h} x {big_w} image, zero outside it (cmax predict's central crop): the GT's pixels "
                      "there count as zero flow; predict with --full-sensor", stacklevel=3)


def sequence_of_flow_gt(timestamps: Path) -> str:
    """The sequence a GT's ``forward_timestamps.txt`` belongs to, by DSEC's layout
    (``train_optical_flow/<sequence>/flow/``) or ``cmax convert``'s (``<sequence>/events/left/flow/``)."""
    folder = Path(timestamps).resolve().parent
    if folder.name == "flow":
        folder = folder.parent
    if folder.name in ("left", "right") and folder.parent.name == "events":
        folder = folder.parent.parent
    return folder.name


def evaluate_dsec_flow(pred_path: str | os.PathLike, gt: str | os.PathLike, out: str | os.PathLike | None = None,
                       ok_only: bool = False, figures_dir: str | os.PathLike | None = None,
                       figure_count: int = 6, sequence: str | None = None) -> dict:
    """EPE, 1PE-3PE and AE (module docstring) of the result file ``pred_path`` on the DSEC GT ``gt`` (a sequence's
    ``flow`` folder: :func:`find_flow_gt`); written as JSON to ``out`` (atomically) when given. Every GT window is
    scored where the result has its span (a flagged window with the zero flow it holds, as a submission would
    carry it; ``ok_only``: the ``ok`` windows only). Returns ``{"pred", "gt", "n_gt_windows", "n_scored",
    "missing", "pooled": {...}, "window_mean": {...}, "per_window": [...]}``; a :class:`DsecFlowError` where no GT
    window has a result window, or where a scored window's flow is NaN/inf on a pixel with GT. ``figures_dir``: also
    draw ``figure_count`` scored windows spread over the sequence there (:func:`eval.figures.save_flow_error_figure`,
    ``window_KKKKK.png``; listed as ``"figures"``). ``sequence``: the name ``cmax tables`` shows (default: the
    GT's sequence folder, :func:`sequence_of_flow_gt`); ``method`` is the result's."""
    files, spans = find_flow_gt(gt)
    pred = read_result(pred_path, load_flow=False, lazy_extras=True)
    _rectified_result(pred, pred_path)
    _cropped_result(pred, pred_path)
    index = _result_windows(pred)
    matched = [(i, _matching_window(index, int(a), int(b))) for i, (a, b) in enumerate(zip(spans.from_us, spans.to_us,
                                                                                          strict=True))]
    missing = [i for i, k in matched if k is None]
    pairs = [(i, k) for i, k in matched if k is not None and (not ok_only or pred.status[k] == "ok")]
    if not pairs:
        why = ("none of them is ok" if len(missing) < len(spans) else
               f"the result's {len(pred)} windows ({pred.t0_s[0] if len(pred) else '-'} s ...) have none of the GT's "
               f"spans ({int(spans.from_us[0])} to {int(spans.to_us[0])} us ...): solve with --windows "
               f"{spans.path}")
        raise DsecFlowError(f"{pred_path}: no window to score on {spans.path}: {why}")
    if isinstance(figure_count, bool) or not isinstance(figure_count, (int, np.integer)) or figure_count < 0:
        raise DsecFlowError(f"figure_count must be an integer >= 0, got {figure_count!r}")
    drawn = set()
    if figures_dir is not None and figure_count:
        drawn = {int(j) for j in np.unique(np.linspace(0, len(pairs) - 1, min(figure_count, len(pairs))).round())}
        Path(figures_dir).mkdir(parents=True, exist_ok=True)
    total = {"n": 0, "epe_sum": 0.0, "ae_sum_deg": 0.0, **{f"over_{c}": 0 for c in _THRESHOLDS_PX}}
    per_window, means, figures_written = [], [], []
    for j, (i, k) in enumerate(pairs):
        gt_flow, valid = read_flow_png(files[i])
        flow = np.asarray(read_window_flow(pred_path, k), dtype=np.float64)
        if flow.shape != gt_flow.shape:
            raise DsecFlowError(f"{pred_path}: window {k}'s flow is {flow.shape[1]} x {flow.shape[2]} (H x W), the GT "
                                f"{files[i]} {gt_flow.shape[1]} x {gt_flow.shape[2]}")
        disp = flow * (float(pred.t1_s[k]) - float(pred.t0_s[k]))
        bad = valid & ~np.all(np.isfinite(disp), axis=0)
        if bad.any():  # (NaN made EPE and AE NaN, and 1PE-3PE counted the pixel as within every threshold)
            y, x = np.argwhere(bad)[0]
            raise DsecFlowError(f"{pred_path}: window {k}'s flow is NaN/inf at {int(bad.sum())} pixel(s) with GT in "
                                f"{files[i]} (the first at x = {x}, y = {y}): no score can be given")
        s = flow_errors(disp, gt_flow, valid)
        record = {"gt_index": i, "gt_file": files[i].name, "k": int(k), "status": pred.status[k],
                  "n_valid": s["n"]}
        if s["n"]:
            figures = _figures(s)
            record.update(figures)
            means.append(figures)
            for key in total:
                total[key] += s[key]
        per_window.append(record)
        if j in drawn:
            from .figures import save_flow_error_figure

            name = Path(figures_dir) / f"window_{k:05d}.png"
            epe = f"EPE {record['epe_px']:.3f} px" if s["n"] else "no valid GT pixel"
            save_flow_error_figure(name, gt_flow, disp, valid, title=f"window {k} ({pred.status[k]}), GT "
                                   f"{files[i].name}, {1e3 * (float(pred.t1_s[k]) - float(pred.t0_s[k])):.1f} ms: "
                                   f"{epe}")
            figures_written.append(str(name))
    if sequence is None:
        sequence = sequence_of_flow_gt(spans.path)
    result = {"pred": str(pred_path), "gt": str(gt), "protocol": "dsec_forward",
              "method": str(pred.attrs.get("method") or Path(pred_path).stem), "sequence": sequence,
              "n_gt_windows": len(spans),
              "n_scored": len(means), "missing": [files[i].name for i in missing], "ok_only": bool(ok_only)}
    if not means:
        raise DsecFlowError(f"{gt}: no GT window with a result window has a valid GT pixel")
    result["pooled"] = _figures(total)
    result["window_mean"] = {key: float(np.mean([m[key] for m in means])) for key in means[0]}
    result["per_window"] = per_window
    if figures_written:
        result["figures"] = figures_written
    if out is not None:
        write_text_atomic(out, json.dumps(result, indent=2) + "\n")
    return result


def write_submission(pred_path: str | os.PathLike, windows: str | os.PathLike, out_dir: str | os.PathLike) -> dict:
    """A test sequence's submission folder ``out_dir``: for each line of ``windows`` (its ``<sequence>.csv``,
    ``from_timestamp_us, to_timestamp_us, file_index``) the result's window of that span, its displacement written
    as ``<file_index:06d>.png`` (module docstring). A :class:`DsecFlowError`, before anything is written, where the
    file has no file_index column or repeats one, the result lacks a window, or ``out_dir`` holds PNGs the file
    does not name. Returns ``{"written", "flagged", "out"}``."""
    try:
        spans = read_window_spans(windows)
    except DsecFormatError as exc:
        raise DsecFlowError(str(exc)) from exc
    if spans.file_index is None:
        raise DsecFlowError(f"{windows}: no file_index column (a test sequence's .csv lists 'from_timestamp_us, "
                            "to_timestamp_us, file_index')")
    names, first = np.unique(spans.file_index, return_index=True)
    if names.size < len(spans):  # (two windows would be written to one PNG, the first lost without a word)
        j = int(np.setdiff1d(np.arange(len(spans)), first)[0])
        i = int(np.flatnonzero(spans.file_index == spans.file_index[j])[0])
        raise DsecFlowError(f"{windows}: line {spans.lines[j]} repeats file_index {int(spans.file_index[j])} of line "
                            f"{spans.lines[i]}: each window is written to its own <file_index>.png")
    pred = read_result(pred_path, load_flow=False, lazy_extras=True)
    _rectified_result(pred, pred_path)
    _cropped_result(pred, pred_path)
    index = _result_windows(pred)
    ks = [_matching_window(index, int(a), int(b)) for a, b in zip(spans.from_us, spans.to_us, strict=True)]
    lacking = [j for j, k in enumerate(ks) if k is None]
    if lacking:
        j = lacking[0]
        raise DsecFlowError(f"{pred_path}: has no window for {len(lacking)} of the {len(spans)} lines of {windows} "
                            f"(the first, line {spans.lines[j]}: {int(spans.from_us[j])} to {int(spans.to_us[j])} us): "
                            f"solve with --windows {windows}")
    out = Path(out_dir)
    targets = {f"{int(i):06d}.png" for i in spans.file_index}
    foreign = sorted(p.name for p in out.glob("*.png") if p.name not in targets) if out.is_dir() else []
    if foreign:  # (another sequence's, or another csv's: the folder would not be this csv's submission)
        raise DsecFlowError(f"{out}: holds {len(foreign)} PNG(s) that {windows} does not name (the first "
                            f"{foreign[0]}): a sequence's submission folder holds its PNGs only; choose another "
                            "folder or remove them")
    out.mkdir(parents=True, exist_ok=True)
    written, flagged = [], 0
    for j, k in enumerate(ks):
        duration = float(pred.t1_s[k]) - float(pred.t0_s[k])
        flow = np.asarray(read_window_flow(pred_path, k), dtype=np.float64) * duration
        flagged += pred.status[k] != "ok"
        written.append(write_flow_png(out / f"{int(spans.file_index[j]):06d}.png", flow,
                                      np.ones(flow.shape[1:], dtype=bool)))
    return {"written": [str(p) for p in written], "flagged": flagged, "out": str(out)}
