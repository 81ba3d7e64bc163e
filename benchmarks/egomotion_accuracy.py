"""ARPE / ARRE / flow AEE of ``cmax solve --method rotation|egomotion|stereo-egomotion`` on simulated cases.

Usage::

    python benchmarks/egomotion_accuracy.py [--method egomotion] [--seeds 1 2] [--out DIR] [--duration 2]
        [--cases indoor_flying:4 indoor_flying:1 outdoor_driving:4 outdoor_driving:1]
        [--set FIELD=VALUE ...] [--min-window-events N] [--smooth-velocity SIGMA_S] [--tag TAG]
        [--lens pinhole|mvsec] [--gyro [--gyro-bias WX WY WZ | auto]]
        [--imu-noise ideal|mpu6150] [--imu-gyro-bias WX WY WZ]

For each seed and case ``SCENE:DT`` it simulates ``SCENE`` (``cmax simulate``, both cameras, full DAVIS 346
resolution, ``--duration`` s; reused when ``DIR`` already holds it, made with the same settings, under
the names that ``stereo_depth.py`` uses too: the settings are recorded in ``NAME_simulation.json``, and a
sequence of other settings, or without that record, is simulated again), solves every 4th window of ``DT``
frames with ``cmax solve --method M``
(``--set``, ``--min-window-events`` and ``--smooth-velocity`` passed on), scores it with ``cmax evaluate
--all-windows``, and
prints one row per case: windows ``ok``, ARPE (deg), ARRE (rad), flow AEE (px; ``nan`` where every
window was flagged, so that none could be scored) and the solve's seconds per window (wall time, for
scale only: an accuracy tool, not a speed benchmark); then the mean of each column per seed and over
everything.

Why it exists: the monocular 6-DoF solve moves by several degrees on single cases with any change to its
start (``benchmarks/README.md``), so a change is only worth keeping when it helps on held-out seeds too.
Compare a variant with the default on the same seeds (``--set`` for any solver setting, ``--tag`` to keep
the files apart; ``--min-window-events N`` names them ``..._mweN``), then check it on other seeds
(``--seeds 3 4``). ``--lens mvsec`` runs the same cases on fisheye recordings (``cmax simulate --lens mvsec``,
files ``sim_SCENE_sK_mvsec_*``), solved with ``--rectify``. ``--gyro`` (``--gyro-bias``): ``cmax solve``'s;
``--imu-noise`` / ``--imu-gyro-bias``: ``cmax simulate``'s, the sequences named ``..._imu-NOISE`` / ``..._gb_WX_WY_WZ``
(the same events as the ideal IMU's; only the IMU differs).
"""

from __future__ import annotations

import argparse

import numpy as np
from _cases import add_variant_options, out_folder, parse_cases, sequence, sequence_name, solve_and_evaluate, variant

from cmax.mvsec import MvsecData
from cmax.result_file import read_result

__all__ = ["main"]

METHODS = ("rotation", "egomotion", "stereo-egomotion")
FRAME_STEP = 4


def _mean(values: np.ndarray) -> float:
    """Mean of the finite values (NaN where there are none: the rotation method has no ARPE)."""
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def _number(value) -> float:
    """A metric of metrics.json as a float: NaN where it is missing or null (no window scored)."""
    return float("nan") if value is None else float(value)


def _row(values) -> str:
    return "| " + " | ".join(values) + " |"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--method", choices=METHODS, default="egomotion")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    p.add_argument("--cases", nargs="+",
                   default=["indoor_flying:4", "indoor_flying:1", "outdoor_driving:4", "outdoor_driving:1"])
    p.add_argument("--out", default="egomotion_runs", help="folder for the simulations and results")
    p.add_argument("--duration", type=float, default=2.0)
    add_variant_options(p)
    args = p.parse_args(argv)
    if args.smooth_velocity is not None and args.method == "rotation":
        raise SystemExit("--smooth-velocity applies to --method egomotion|stereo-egomotion (no linear velocity)")
    extra, tag = variant(args)
    cases = parse_cases(args.cases)
    out = out_folder(args.out)
    solve_args = ["--method", args.method, "--frame-step", FRAME_STEP, *extra]
    print(f"cmax solve --method {args.method} " + " ".join(f"--set {s!r}" for s in args.settings)
          + (f" --min-window-events {args.min_window_events}" if args.min_window_events else ""))
    print(_row(["seed", "case", "windows ok", "ARPE deg", "ARRE rad", "flow AEE px", "s / window"]))
    print("|" + "---|" * 7)
    table = []  # (seed, ARPE, ARRE, AEE)
    for seed in args.seeds:
        for scene, dt in cases:
            data, gt, calib = sequence(out, scene, seed, args.duration, args.lens, args.imu_noise, args.imu_gyro_bias)
            name = sequence_name(scene, seed, args.lens, args.imu_noise, args.imu_gyro_bias)
            pred = out / f"{name}_dt{dt}_{args.method}{tag}.h5"
            m, seconds = solve_and_evaluate(data, gt, pred, dt, [*solve_args, "--calib", calib], allow_unscored=True)
            status = read_result(pred, load_flow=False).status
            windows = len(MvsecData(data, "left").frame_windows(dt, FRAME_STEP))
            key = "rotation" if args.method == "rotation" else "egomotion"
            e = m.get(key) or {}
            # NaN where no window was scored (the metric absent, or null in metrics.json)
            arpe, arre = (_number(e.get(k)) for k in ("arpe_deg", "arre_rad"))
            aee = _number((m.get("sequence_metrics") or {}).get("aee"))
            table.append((seed, arpe, arre, aee))
            print(_row([str(seed), f"{scene} dt = {dt}", f"{sum(s == 'ok' for s in status)} / {len(status)}",
                        f"{arpe:.2f}", f"{arre:.4f}", f"{aee:.3f}", f"{seconds / max(1, windows):.2f}"]), flush=True)
    rows = np.array([t[1:] for t in table], dtype=float)
    seeds = np.array([t[0] for t in table])
    for label, keep in [*((f"mean, seed {s}", seeds == s) for s in args.seeds), ("mean", seeds == seeds)]:
        mean = [_mean(rows[keep, j]) for j in range(3)]
        print(_row([label, "", "", f"{mean[0]:.2f}", f"{mean[1]:.4f}", f"{mean[2]:.3f}", ""]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
