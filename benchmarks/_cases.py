"""Shared helpers of the accuracy scripts that solve simulated cases end to end (``stereo_depth.py``,
``egomotion_accuracy.py``): the simulated sequence of a case, and one ``cmax solve`` + ``cmax evaluate
--all-windows`` of it, in process."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import re
import sys
import time
from pathlib import Path

from cmax.atomic import write_text_atomic
from eval.simulator import simulate
from scripts.cli import CliError, _out_folder
from scripts.cli import main as cli

__all__ = ["add_variant_options", "out_folder", "parse_cases", "sequence", "sequence_name", "sequence_settings",
           "solve_and_evaluate", "variant"]


def out_folder(path) -> Path:
    """The scripts' ``--out`` folder, made (with its parents); SystemExit naming ``--out`` where it cannot be one (a
    file, a folder below a file, a folder this user cannot write in: ``cmax``'s rule for an output folder), said
    before anything is simulated, not as a traceback of ``mkdir``."""
    try:
        _out_folder(path, "--out")
    except CliError as exc:
        raise SystemExit(str(exc)) from None
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    return out


def add_variant_options(p: argparse.ArgumentParser) -> None:
    """The options that make a solver variant: ``--min-window-events``, ``--smooth-velocity``, ``--set``,
    ``--gyro`` / ``--gyro-bias`` and ``--tag``."""
    p.add_argument("--min-window-events", type=int, default=0, metavar="N",
                   help="cmax solve's --min-window-events (default 0: off)")
    p.add_argument("--smooth-velocity", type=float, default=None, metavar="SIGMA_S",
                   help="cmax solve's --smooth-velocity (egomotion methods; default off)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="settings",
                   help="cmax solve's --set (repeatable)")
    p.add_argument("--tag", default="", help="added to the result files' names (to keep variants apart)")
    p.add_argument("--gyro", action="store_true",
                   help="cmax solve's --gyro (egomotion methods: the rotation from the simulated IMU)")
    p.add_argument("--gyro-bias", nargs="+", default=None, metavar="WX WY WZ | auto",
                   help="cmax solve's --gyro-bias (with --gyro: a miscalibrated gyroscope, rad/s; or auto)")
    p.add_argument("--imu-noise", choices=("ideal", "mpu6150"), default="ideal",
                   help="the simulated IMU's noise (cmax simulate --imu-noise; default ideal); the sequences of "
                        "another are named ..._imu-NOISE")
    p.add_argument("--imu-gyro-bias", type=float, nargs=3, default=None, metavar=("WX", "WY", "WZ"),
                   help="cmax simulate --imu-gyro-bias (rad/s); the sequences named ..._gb_WX_WY_WZ")
    p.add_argument("--lens", choices=("pinhole", "mvsec"), default="pinhole",
                   help="the simulated cameras' lenses (cmax simulate --lens; default pinhole); mvsec: MVSEC's "
                        "fisheye, the sequences named sim_SCENE_sK_mvsec, solved with --rectify")


def variant(args) -> tuple[list, str]:
    """(the ``cmax solve`` arguments of :func:`add_variant_options`' options, the suffix of the result files'
    names: ``_mweN`` with ``--min-window-events N``, ``_svS`` with ``--smooth-velocity S``, ``_gyro`` with
    ``--gyro`` (``_gyro_BX_BY_BZ`` with a bias), then ``_TAG``); SystemExit naming a bad option."""
    if args.min_window_events < 0:
        raise SystemExit(f"--min-window-events must be >= 0, got {args.min_window_events}")
    if args.tag and not re.fullmatch(r"[A-Za-z0-9_.-]+", args.tag):
        raise SystemExit(f"--tag must be letters, digits, '_', '.' or '-', got {args.tag!r}")
    solve_args = ["--min-window-events", args.min_window_events]
    if getattr(args, "lens", "pinhole") != "pinhole":
        solve_args.append("--rectify")
    smooth = getattr(args, "smooth_velocity", None)
    if smooth is not None:
        solve_args += ["--smooth-velocity", smooth]
    for item in args.settings:
        solve_args += ["--set", item]
    gyro, bias = getattr(args, "gyro", False), getattr(args, "gyro_bias", None)
    if bias is not None and not gyro:
        raise SystemExit("--gyro-bias needs --gyro")
    if bias is not None and bias != ["auto"]:
        try:
            bias = [float(b) for b in bias]
        except ValueError:
            bias = []
        if len(bias) != 3:
            raise SystemExit(f"--gyro-bias takes WX WY WZ (rad/s) or auto, got {' '.join(args.gyro_bias)}")
    if gyro:
        solve_args.append("--gyro")
        if bias is not None:
            solve_args += ["--gyro-bias", *bias]
    gyro_tag = "" if not gyro else "_gyro" + ("_auto" if bias == ["auto"] else
                                               "".join(f"_{float(b):g}" for b in (bias or ())))
    suffix = ((f"_mwe{args.min_window_events}" if args.min_window_events else "")
              + (f"_sv{smooth:g}" if smooth is not None else "") + gyro_tag + (f"_{args.tag}" if args.tag else ""))
    return solve_args, suffix


def parse_cases(cases) -> list[tuple[str, int]]:
    """``[(scene, dt), ...]`` of ``--cases SCENE:DT ...``; SystemExit naming the first that is not a scene of
    ``cmax simulate --list`` and a DT of 1 or 4 (checked before anything is simulated or printed)."""
    from eval.simulator import list_scenes

    out = []
    for case in cases:
        scene, sep, dt = case.partition(":")
        if not sep or dt not in ("1", "4") or scene not in list_scenes():
            raise SystemExit(f"--cases: {case!r} is not SCENE:DT with SCENE one of {', '.join(list_scenes())} "
                             "and DT 1 or 4")
        out.append((scene, int(dt)))
    return out


def sequence_name(scene: str, seed: int, lens: str = "pinhole", imu_noise: str = "ideal", imu_gyro_bias=None) -> str:
    """``sim_{scene}_s{seed}`` (``cmax simulate``'s default name), ``_{lens}`` added for a lens other than the
    pinhole, ``_imu-{imu_noise}`` for an IMU other than the ideal one, ``_gb_WX_WY_WZ`` for a gyro bias."""
    return (f"sim_{scene}_s{seed}" + ("" if lens == "pinhole" else f"_{lens}")
            + ("" if imu_noise == "ideal" else f"_imu-{imu_noise}")
            + ("" if imu_gyro_bias is None else "_gb" + "".join(f"_{float(b):g}" for b in imu_gyro_bias)))


def sequence_settings(scene: str, seed: int, duration_s: float, lens: str = "pinhole", imu_noise: str = "ideal",
                      imu_gyro_bias=None) -> tuple[dict, dict]:
    """(the keyword arguments :func:`sequence` gives ``simulate``, the record of them it keeps beside the
    sequence: ``scene``, ``seed``, ``duration_s`` and every field of the resulting :class:`SimConfig` but
    ``progress``, as JSON reads them back)."""
    from dataclasses import asdict

    from eval.simulator import SimConfig
    from eval.simulator.simulate import IMU_NOISE_PRESETS

    imu = dict(IMU_NOISE_PRESETS[imu_noise])
    if imu_gyro_bias is not None:
        imu["gyro_bias_rad_per_s"] = tuple(float(b) for b in imu_gyro_bias)
    kwargs = {"duration_s": duration_s, "seed": seed, "progress": False, "lens": lens, **imu}
    config = asdict(SimConfig(**{k: v for k, v in kwargs.items() if k not in ("duration_s", "seed")}))
    del config["progress"]
    record = {"scene": scene, "seed": seed, "duration_s": duration_s, "config": config}
    return kwargs, json.loads(json.dumps(record))


def sequence(out: Path, scene: str, seed: int, duration_s: float, lens: str = "pinhole", imu_noise: str = "ideal",
             imu_gyro_bias=None) -> tuple[str, str, str]:
    """(data, GT, calibration folder) of :func:`sequence_name` in ``out`` (both cameras, full DAVIS 346
    resolution, ``lens``, the IMU of ``cmax simulate --imu-noise imu_noise --imu-gyro-bias imu_gyro_bias``),
    simulated when ``out`` does not hold it yet.

    After a simulation its settings (:func:`sequence_settings`) are written beside it, atomically, as
    ``NAME_simulation.json``; a sequence is reused only when its three outputs are there and that record
    equals the settings asked for now. Otherwise (another ``duration_s``, lens or IMU, a simulator whose
    defaults changed, a sequence made before the record existed, an interrupted run) it is simulated again
    under its name, replacing the earlier one, with a line on stderr that says why: the simulation is
    seeded, so the same settings give the same sequence, and a folder never yields figures of a sequence
    other than the one asked for."""
    name = sequence_name(scene, seed, lens, imu_noise, imu_gyro_bias)
    paths = tuple(out / f"{name}_{k}" for k in ("data.hdf5", "gt.hdf5", "calib"))
    kwargs, want = sequence_settings(scene, seed, duration_s, lens, imu_noise, imu_gyro_bias)
    record = out / f"{name}_simulation.json"
    why = _stale(record, want, paths)
    if why:
        if why != "new":
            print(f"simulating {out / name} again: {why}", file=sys.stderr, flush=True)
        # the record goes first, so that a simulation cut short leaves none to vouch for what it replaced
        record.unlink(missing_ok=True)
        simulate(scene, out, name=name, **kwargs)
        write_text_atomic(record, json.dumps(want, indent=1) + "\n")
    return tuple(str(p) for p in paths)


def _stale(record: Path, want: dict, paths) -> str | None:
    """Why the sequence of ``paths`` cannot be reused for the settings ``want`` ("new" where none of it is
    there), or None."""
    if not any(p.exists() for p in (*paths, record)):
        return "new"
    missing = [p.name for p in paths if not p.exists()]
    if missing:
        return f"{', '.join(missing)} missing"
    try:
        have = json.loads(record.read_text())
    except FileNotFoundError:
        return f"{record.name} missing (a sequence made before its settings were recorded, or cut short)"
    except (OSError, ValueError) as e:
        return f"{record.name} unreadable ({e})"
    if not isinstance(have, dict):
        return f"{record.name} holds no settings"
    flat_have, flat_want = _flat(have), _flat(want)
    differ = [f"{k}={flat_have.get(k, '(none)')!r}, asked {flat_want.get(k, '(none)')!r}"
              for k in sorted(set(flat_have) | set(flat_want)) if flat_have.get(k, _NONE) != flat_want.get(k, _NONE)]
    return ("made with " + "; ".join(differ)) if differ else None


_NONE = object()


def _flat(record: dict) -> dict:
    """``record`` with its ``config`` fields brought up a level (``config.lens``, ...)."""
    config = record.get("config")
    out = {k: v for k, v in record.items() if k != "config"}
    if isinstance(config, dict):
        out |= {f"config.{k}": v for k, v in config.items()}
    elif config is not None:
        out["config"] = config
    return out


def solve_and_evaluate(data: str, gt: str, pred: Path, dt: int, solve_args,
                       allow_unscored: bool = False) -> tuple[dict, float]:
    """``cmax solve DATA --out PRED --dt DT --overwrite --no-progress *solve_args``, then ``cmax evaluate
    --all-windows`` of it into ``PRED`` without its suffix + ``_eval``: (its metrics.json, the solve's wall
    seconds). SystemExit naming the case where either command fails; with ``allow_unscored``, an
    evaluation that could score no window (every window flagged) returns its metrics.json all the same
    (without ``sequence_metrics``)."""
    t = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):
        if cli(["solve", data, "--out", str(pred), "--dt", str(dt), "--overwrite", "--no-progress",
                *map(str, solve_args)]) != 0:
            raise SystemExit(f"cmax solve failed on {pred.name}")
        seconds = time.perf_counter() - t
        ev = Path(str(pred.with_suffix("")) + "_eval")
        rc = cli(["evaluate", "--data", data, "--gt", gt, "--pred", str(pred), "--dt", str(dt), "--out", str(ev),
                  "--no-progress", "--all-windows", "--figures", "0"])
    metrics = ev / "metrics.json"
    if rc != 0:
        unscored = rc == 1 and allow_unscored and metrics.is_file() and \
            "sequence_metrics" not in json.loads(metrics.read_text())
        if not unscored:
            raise SystemExit(f"cmax evaluate failed on {pred.name}")
    return json.loads(metrics.read_text()), seconds
