"""Metric depth of ``cmax solve --method stereo-egomotion``, each ``--stereo-depth`` method, on simulated stereo.

Usage::

    python benchmarks/stereo_depth.py [--out DIR] [--duration 2] [--seed 1]
                                      [--cases indoor_flying:4 indoor_flying:1 outdoor_driving:1]
                                      [--min-window-events N] [--smooth-velocity SIGMA_S]
                                      [--methods matching scale] [--stereo-depth-sampling pixel|reference]
                                      [--smooth-refine]
                                      [--set FIELD=VALUE ...] [--tag TAG] [--lens pinhole|mvsec]
                                      [--gyro [--gyro-bias WX WY WZ | auto]]
                                      [--imu-noise ideal|mpu6150] [--imu-gyro-bias WX WY WZ]

For each case ``SCENE:DT`` it simulates ``SCENE`` (``cmax simulate``, both cameras, full DAVIS 346
resolution; reused when ``DIR`` already holds it made with the same settings, recorded in
``NAME_simulation.json``; simulated again otherwise), solves its windows of ``DT`` frames
(``--frame-step 4``: 16 windows in 2 s) with ``cmax solve --method stereo-egomotion --stereo-depth M``
for both methods, scores them with ``cmax evaluate --all-windows``, and prints the depth error at 10 m
over the windows the solve reports ``ok`` or, with matching, ``no_motion_depth`` (the monocular solve calls
slow windows ``no_motion``; stereo matching gives them depth all the same).
Beside it: the mean GT depth of the pixels it is measured on (event pixels with GT depth under 10 m,
the depth frames ``cmax evaluate`` uses, of the windows the matching solve scored), the issue's bar
(10 % of that mean), ARPE and ARRE, and the solver's seconds per window (wall time, for scale only: an accuracy
tool, not a speed benchmark). ``--min-window-events N``: the solves get ``cmax solve``'s option of that
name (a window with fewer events is solved on the N events centred on it; its depth is scored at its
own events, as always); their files are named ``..._mweN.h5``. ``--methods``: only these depth methods.
``--set``: ``cmax solve``'s (any solver setting, recorded in the files); ``--stereo-depth-sampling``:
``cmax solve``'s, for the matching method (default: its default; ``reference`` adds ``_dsref`` to the
matching files' names); ``--smooth-refine`` (with ``--smooth-velocity``): ``cmax solve``'s, for the
matching method, the files named ``..._svS_sr...``;
``--tag``: added to the files' names, to keep a variant's files apart from the default's. ``--lens mvsec``:
fisheye recordings (``cmax simulate --lens mvsec``, files ``sim_SCENE_sK_mvsec_*``), solved with ``--rectify``.
``--gyro`` (``--gyro-bias``): ``cmax solve``'s; ``--imu-noise`` / ``--imu-gyro-bias``: ``cmax simulate``'s, the
sequences named ``..._imu-NOISE`` / ``..._gb_WX_WY_WZ`` (the same events as the ideal IMU's).
"""

from __future__ import annotations

import argparse

import numpy as np
from _cases import add_variant_options, out_folder, parse_cases, sequence, sequence_name, solve_and_evaluate, variant

from cmax.mvsec import MvsecData
from cmax.result_file import read_result
from cmax.stereo import DEPTH_METHODS, DEPTH_SAMPLINGS, NO_MOTION_DEPTH
from eval.metrics import event_count_image
from eval.mvsec_gt import MvsecGT

__all__ = ["main", "mean_gt_depth"]


def mean_gt_depth(data: str, gt: str, dt: int, step: int, windows, cap_m: float = 10.0) -> float:
    """Mean over the windows ``windows`` (indices into the ``dt`` / ``step`` frame windows) of the mean GT
    depth at the event pixels with GT in (0, cap_m) (the depth frame nearest each window's start, as
    ``cmax evaluate``; ``depth_image_raw`` where the file has it, the grid of the events, as there)."""
    src = MvsecData(data, "left")
    g = MvsecGT(gt)
    raw = g.has("depth_image_raw")
    dts = g.depth_raw_ts if raw else g.depth_ts
    values = []
    frames = src.frame_windows(dt, step)
    for k in windows:
        t0, _, e0, e1 = frames[k]
        ev = src.events(e0, e1)
        mask = event_count_image(ev.x, ev.y, src.sensor_size) > 0
        depth = g.depth(int(np.argmin(np.abs(dts - t0))), raw=raw)
        with np.errstate(invalid="ignore"):
            keep = mask & np.isfinite(depth) & (depth > 0) & (depth < cap_m)
        values.append(depth[keep].mean())
    return float(np.mean(values))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="stereo_depth_runs", help="folder for the simulations and results")
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--cases", nargs="+", default=["indoor_flying:4", "indoor_flying:1", "outdoor_driving:1"])
    p.add_argument("--methods", nargs="+", choices=DEPTH_METHODS, default=list(DEPTH_METHODS),
                   help="the --stereo-depth methods to run (default: all; the GT mean is measured on "
                        "matching's windows when it runs, else on the first method's)")
    p.add_argument("--stereo-depth-sampling", choices=DEPTH_SAMPLINGS, default=None,
                   help="cmax solve's option of that name, for the matching method (default: its default)")
    p.add_argument("--smooth-refine", action="store_true",
                   help="cmax solve's option of that name (needs --smooth-velocity), for the matching method")
    add_variant_options(p)
    args = p.parse_args(argv)
    extra, tag = variant(args)
    cases = parse_cases(args.cases)
    methods = list(dict.fromkeys(args.methods))
    if args.smooth_refine and (args.smooth_velocity is None or "matching" not in methods):
        raise SystemExit("--smooth-refine needs --smooth-velocity and the matching method")

    def name_tag(method):
        """The result files' suffix: the matching options named in it, so a variant never overwrites the
        default's files."""
        if method != "matching":
            return tag
        out = tag
        if args.smooth_refine:
            out = out.replace(f"_sv{args.smooth_velocity:g}", f"_sv{args.smooth_velocity:g}_sr")
        if args.stereo_depth_sampling == "reference":
            out = "_dsref" + out
        return out

    def sampling(method):
        if method != "matching":
            return []
        return ((["--stereo-depth-sampling", args.stereo_depth_sampling] if args.stereo_depth_sampling else [])
                + (["--smooth-refine"] if args.smooth_refine else []))

    out = out_folder(args.out)
    cols = ([f"{m}: depth error at 10 m" for m in methods] + [f"{m}: ARPE / ARRE" for m in methods]
            + [f"{m}: s/window" for m in methods])
    print("| case | mean GT depth < 10 m | 10 % bar | " + " | ".join(cols) + " |")
    print("|" + "---|" * (3 + 3 * len(methods)))
    for scene, dt in cases:
        name = sequence_name(scene, args.seed, args.lens, args.imu_noise, args.imu_gyro_bias)
        data, gt, calib = sequence(out, scene, args.seed, args.duration, args.lens, args.imu_noise, args.imu_gyro_bias)
        errors, arpes, arres, secs, frames = [], [], [], [], []
        for method in methods:
            pred = out / f"{name}_dt{dt}_{method}{name_tag(method)}.h5"
            m, seconds = solve_and_evaluate(data, gt, pred, dt, [
                "--method", "stereo-egomotion", "--calib", calib, "--frame-step", 4, "--stereo-depth", method,
                *sampling(method), *extra])
            secs.append(seconds / max(1, len(MvsecData(data, "left").frame_windows(dt, 4))))
            errors.append(m.get("depth", {}).get("10", float("nan")))
            frames.append(m.get("depth_details", {}).get("per_threshold", {}).get("10", {}).get("n_frames", 0))
            arpes.append(m.get("egomotion", {}).get("arpe_deg", float("nan")))
            arres.append(m.get("egomotion", {}).get("arre_rad", float("nan")))
        # over the windows the matching solve's depth is scored on (status ok or no_motion_depth)
        first = "matching" if "matching" in methods else methods[0]
        status = np.array(read_result(out / f"{name}_dt{dt}_{first}{name_tag(first)}.h5", load_flow=False).status)
        ok = np.flatnonzero(np.isin(status, ["ok", NO_MOTION_DEPTH]))
        mean = mean_gt_depth(data, gt, dt, 4, ok) if ok.size else float("nan")
        cells = ([f"{e:.3f} m ({n} windows)" for e, n in zip(errors, frames, strict=True)]
                 + [f"{a:.1f} deg / {r:.4f} rad" for a, r in zip(arpes, arres, strict=True)]
                 + [f"{s:.2f}" for s in secs])
        print(f"| {scene} dt = {dt} | {mean:.2f} m | {0.1 * mean:.2f} m | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
