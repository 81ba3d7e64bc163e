"""Whether a depth map has the scene's structure or only a good constant: per-window figures against GT.

Usage::

    python benchmarks/depth_structure.py DATA.hdf5 GT.hdf5 RESULT.h5 [RESULT.h5 ...] [--cutoff 10]

``cmax evaluate``'s depth error at a cutoff is one number per method. A constant depth near the scene's
typical distance can score well on it (the mean-training-depth baseline is weak at 10 m: any nearer
constant beats it). For every ``ok`` window of each result file, on the pixels that hold the window's
events and whose GT depth is below ``--cutoff`` (the pixels ``cmax evaluate`` scores), this prints:

- ``corr``: the median over windows of the correlation of log predicted depth with log GT depth (0: no
  structure, 1: exact up to scale);
- ``error``: the mean absolute depth error (``cmax evaluate``'s figure, over these windows);
- ``oracle constant``: the error of the best constant per window (the GT's median there). This is a GT
  oracle, not a baseline anyone could run: a result below it has real per-pixel structure;
- ``oracle scale``: the error after scaling each window's prediction by its best single factor (the
  median of GT / predicted). This measures the structure apart from the metric scale.

The depth is read from ``depth_m`` (metres, the egodepth network; a file whose ``depth_unit`` attribute says
another unit is refused, as ``cmax evaluate`` refuses it) or ``inverse_depth`` (1/m, the stereo solver); each
window is compared with the GT depth frame nearest its start, as in ``cmax evaluate``. An accuracy tool, not a
speed benchmark: nothing is timed.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from cmax.mvsec import MvsecData
from cmax.result_file import depth_unit_problem, inverse_depth_is_metric, read_result
from eval.mvsec_gt import MvsecGT

__all__ = ["depth_structure", "main"]


def _depth_m(result, key: str, k: int) -> np.ndarray:
    pred = np.asarray(result.extras[key][k], np.float64)
    if key == "inverse_depth":
        with np.errstate(divide="ignore"):
            pred = np.where(pred > 0, 1.0 / pred, np.inf)
    return pred


def depth_structure(data_path, gt_path, result_path, cutoff_m: float = 10.0) -> dict:
    """The figures of the module docstring for one result file: ``{"windows", "corr", "error",
    "oracle_constant", "oracle_scale"}`` (NaN where no window has 20 scored pixels)."""
    r = read_result(result_path, load_flow=False)
    key = next((k for k in ("depth_m", "inverse_depth") if k in r.extras), None)
    if key is None:
        raise ValueError(f"{result_path}: neither 'depth_m' nor 'inverse_depth' (not a metric depth result)")
    if key == "inverse_depth" and not inverse_depth_is_metric(r.attrs):
        if "inverse_depth_unit" in r.attrs:
            raise ValueError(f"{result_path}: its inverse_depth is {r.attrs['inverse_depth_unit']!r}, not metric")
        # (a file without the unit attribute, read as relative by its method or linear_velocity_unit: this was a
        # KeyError on the missing attribute, a traceback)
        raise ValueError(f"{result_path}: its inverse_depth is not metric: the file has no inverse_depth_unit "
                         f"attribute, and its method {r.attrs.get('method')!r} / linear_velocity_unit "
                         f"{r.attrs.get('linear_velocity_unit')!r} say a monocular, relative depth")
    problem = depth_unit_problem(r.attrs) if key == "depth_m" else None
    if problem:  # (as cmax evaluate refuses it)
        raise ValueError(f"{result_path}: {problem}")
    gt = MvsecGT(gt_path)
    dts = gt.depth_ts
    corr, err, const, scaled = [], [], [], []
    with MvsecData(data_path, "left") as data:
        for k in range(len(r)):
            if r.status[k] != "ok":
                continue
            pred = _depth_m(r, key, k)
            g = gt.depth(int(np.argmin(np.abs(dts - r.t0_s[k])))).astype(np.float64)
            ev = data.events(int(r.event_i0[k]), int(r.event_i1[k]))
            mask = np.zeros(g.shape, bool)
            mask[ev.y.astype(np.int64), ev.x.astype(np.int64)] = True
            with np.errstate(invalid="ignore"):
                mask &= np.isfinite(g) & (g > 0) & (g < cutoff_m) & np.isfinite(pred) & (pred > 0)
            if mask.sum() < 20:
                continue
            p, q = pred[mask], g[mask]
            if np.ptp(p) > 0 and np.ptp(q) > 0:
                corr.append(float(np.corrcoef(np.log(p), np.log(q))[0, 1]))
            err.append(float(np.abs(p - q).mean()))
            const.append(float(np.abs(np.median(q) - q).mean()))
            scaled.append(float(np.abs(np.median(q / p) * p - q).mean()))
    nan = float("nan")
    return {"windows": len(err), "corr": float(np.median(corr)) if corr else nan,
            "error": float(np.mean(err)) if err else nan, "oracle_constant": float(np.mean(const)) if const else nan,
            "oracle_scale": float(np.mean(scaled)) if scaled else nan}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", help="*_data.hdf5 (the events of the windows)")
    p.add_argument("gt", help="*_gt.hdf5 with depth_image_rect")
    p.add_argument("results", nargs="+", help="result files with depth_m or inverse_depth")
    p.add_argument("--cutoff", type=float, default=10.0, help="GT depth cutoff in metres (default 10)")
    args = p.parse_args(argv)
    print(f"| result | windows | log-depth corr (median) | error at {args.cutoff:g} m | oracle constant per window | "
          "oracle scale per window |")
    print("|---|---|---|---|---|---|")
    for path in args.results:
        try:
            s = depth_structure(args.data, args.gt, path, args.cutoff)
        except (OSError, ValueError) as exc:  # the readers' errors name the file and key
            print(f"depth_structure.py: error: {exc}", file=sys.stderr)
            return 2
        print(f"| {path} | {s['windows']} | {s['corr']:.2f} | {s['error']:.2f} m | {s['oracle_constant']:.2f} m | "
              f"{s['oracle_scale']:.2f} m |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
