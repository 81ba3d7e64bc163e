"""The ``cmax`` command line: ``cmax <command> ...`` (``cmax --help`` lists the commands).

Commands are registered in :data:`COMMANDS` as ``(name, add_arguments, run)``; adding one is a new
entry. Errors from bad input print one line ``cmax: error: ...`` and exit with status 2. A Ctrl-C (status 130)
or a SIGTERM (status 143: ``kill``, a batch system's time limit; :mod:`cmax.interrupts`) stops a command with
one line saying what was kept and how to continue.

``cmax solve EVENTS --out RESULT.h5`` solves per-patch flow on every window of EVENTS:

* an MVSEC ``*_data.hdf5``: windows from grayscale frame i to i + dt (``--dt``), ``--camera``;
* an event file, an ``.npz`` with arrays t, x, y, p or a text file of lines ``t x y p`` (``.txt``,
  ``.txt.gz``: the Event Camera Dataset's ``events.txt``; :func:`cmax.events.load_txt`): consecutive
  windows of ``--window-ms`` (default 30) or of ``--window-events`` events. Its sensor size comes from
  ``--sensor-size``, the file, or else the largest coordinates (reported); its integer t is microseconds,
  floating-point t seconds, unless
  ``--time-unit s|ms|us|ns`` says otherwise (times that would lie centuries past now are refused).

``--method rotation|egomotion|stereo-egomotion --calib DIR_or_YAML`` solves egomotion instead
(:mod:`cmax.egomotion`, :mod:`cmax.stereo`): the result file gains ``angular_velocity_rad_per_s``,
``linear_velocity`` and ``inverse_depth`` (monocular: relative, |v| = 1, ``inverse_depth_unit`` says so;
stereo: metric, 1/m, from the right camera of the same MVSEC file), which ``cmax evaluate`` scores
(the monocular depth after a per-window median scale alignment);
``--flicker-filter [--flicker-hz HZ]`` drops flickering pixels' events first (:mod:`cmax.flicker`);
``--calib``: Kalibr camchain cameras with equidistant, radtan or no distortion; for the monocular methods an
entry without rectification_matrix / projection_matrix is its undistorted camera (R = I, P = [K | 0]);
``--rectify`` solves on events rectified with the calibration folder's maps (computed from the calibration
where the folder has none), the dense outputs on the raw grid (:mod:`cmax.rectified`);
``--rigid-init flow|sweep`` picks the start of the 6-DoF solve (:class:`cmax.egomotion.EgomotionConfig`);
``--warm-start [L]`` also starts each window from the previous one's answer, in chains of L windows
(``EgomotionConfig.warm_chain``; :mod:`cmax.driver` runs each chain in order in one process);
``--stereo-depth matching|scale`` how stereo-egomotion makes depth and speed metric (:mod:`cmax.stereo`);
``--stereo-right-weight W`` the right window's weight in its motion refinement (default 1; 0: left only);
``--no-static-depth`` leaves its windows without motion without depth (default: ``no_motion_depth``);
``--stereo-match-window rows|square`` its matching windows (:data:`cmax.stereo.MATCH_WINDOWS`; default rows);
``--stereo-depth-sampling pixel|reference`` where its refinement reads each event's depth (default pixel);
``--stereo-max-offset-ms MS`` the clock offset of the two cameras' event rates it refuses (default 40;
:mod:`cmax.stereo_sync`).
``--set FIELD=VALUE`` (repeatable) sets any field of the method's config (``PatchFlowConfig`` /
``EgomotionConfig``), the value a Python literal; it is recorded in the result file's solver settings.

``cmax evaluate --data D --gt G --pred RESULT.h5 --dt 1|4 [--protocol evflownet|standard] --out DIR``
scores a result file against MVSEC ground truth (:func:`eval.evaluate.evaluate_flow`): writes
``DIR/metrics.json`` and ``DIR/figures/``; ``--resume`` continues an interrupted run.

``cmax evaluate-dsec-flow --pred RESULT.h5 --gt FLOW_DIR`` scores a flow result on DSEC's optical-flow GT (EPE,
1PE-3PE, AE: :mod:`eval.dsec_flow`); the result solved on DSEC's windows and rectified grid, ``cmax solve events.h5
--windows forward_timestamps.txt --rectify-map rectify_map.h5``. ``cmax export-dsec-flow --pred RESULT.h5 --windows
SEQUENCE.csv --out DIR`` writes a test sequence's submission PNGs.

``cmax tables DIR [DIR ...] [--format markdown|latex] [--published] [--out FILE]`` prints the paper's
tables from the ``metrics.json`` files under the folders (:func:`eval.tables.tables_from_dirs`);
``--sequences SEQ ...`` makes the flow table's columns other sequences (simulated ones, say).

``cmax simulate SCENE --out DIR [--name N] [--duration S] [--seed K]`` writes a simulated sequence in
MVSEC layout (:func:`eval.simulator.simulate`); ``cmax simulate --list`` lists the scenes.

``cmax train --data FILE [FILE ...] --out RUN_DIR [--config cfg.toml] [--resume] [--steps N]`` trains the
flow network (:func:`learned.train.train`); ``cmax predict --checkpoint C --data D --dt 1|4 --out
RESULT.h5`` writes its flow as a result file (:func:`learned.predict.predict`) for ``cmax evaluate``.

``cmax info PATH [PATH ...] [--json] [--time-unit s|ms|us|ns]`` says what a file or folder of the toolkit holds
(:mod:`scripts.info`).
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import math
import os
import signal
import sys
import warnings
from functools import partial
from pathlib import Path

import numpy as np

from cmax import interrupts
from cmax.atomic import DISK_FULL, read_only
from cmax.driver import (
    DriverError,
    InMemorySource,
    as_windows,
    parts_dir_for,
    result_lock,
    run_windows,
    windows_at,
    windows_by_count,
    windows_by_time,
)
from cmax.dsec import is_dsec_file
from cmax.egomotion import RIGID_INITS
from cmax.events import (
    TIME_UNITS,
    EventsError,
    default_time_unit,
    event_file_time_dtype,
    implausible_rate,
    is_event_text,
    load_event_file,
)
from cmax.mvsec import MvsecData, MvsecFormatError
from cmax.patch_flow import PatchFlowConfig, solve_patch_flow
from cmax.result_file import (
    METRIC_INVERSE_DEPTH_UNIT,
    RELATIVE_INVERSE_DEPTH_UNIT,
    ResultFileError,
    read_result,
    read_window_flow,
    summarize,
)
from cmax.stereo import DEPTH_METHODS, DEPTH_SAMPLINGS, MATCH_WINDOWS
from cmax.stereo_sync import SYNC_TOLERANCE_S, check_stereo_sync, event_span, sync_note
from eval.evaluate import EvaluationError, evaluate_flow
from eval.protocols import PROTOCOLS
from eval.tables import (
    DEPTH_SEQUENCES,
    EGOMOTION_SEQUENCES,
    FLOW_SEQUENCES,
    TableError,
    load_results,
    results_tables,
    tables_from_dirs,
    write_text_atomic,
)

__all__ = ["COMMANDS", "CliError", "build_parser", "main"]

_MVSEC_SUFFIXES = (".hdf5", ".h5")
_INPUT_ERRORS = (EventsError, MvsecFormatError, DriverError, ResultFileError, EvaluationError, TableError,
                 OSError)


class CliError(ValueError):
    """Bad command-line input (printed as one line)."""


# -- solve ----------------------------------------------------------------------------------------------

def _add_solve(p: argparse.ArgumentParser) -> None:
    p.add_argument("events", metavar="EVENTS", help="MVSEC *_data.hdf5, an .npz with arrays t, x, y, p, or a text file "
                   "(.txt, .txt.gz) of lines 't x y p' (the Event Camera Dataset's events.txt)")
    p.add_argument("--out", required=True, metavar="RESULT.h5", help="result file (HDF5) to write")
    p.add_argument("--dt", type=int, choices=(1, 4), default=None,
                   help="MVSEC: window from grayscale frame i to i+dt (default 1)")
    p.add_argument("--frame-step", type=int, default=None, metavar="S",
                   help="MVSEC: first frames of the windows are 0, S, 2S, ... (default 1)")
    p.add_argument("--camera", choices=("left", "right"), default=None, help="MVSEC camera (default left)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--window-ms", type=float, default=None, metavar="MS",
                       help="event file (.npz, .txt): window length in milliseconds (default 30)")
    group.add_argument("--window-events", type=int, default=None, metavar="N",
                       help="windows of N events instead (either input: instead of the frame windows of an MVSEC "
                            "file or the --window-ms windows of an event file)")
    group.add_argument("--windows", default=None, metavar="TIMESTAMPS",
                       help="event file (.npz, .txt, DSEC events.h5): the windows listed in a text file, lines "
                            "'from_us, to_us[, file_index]' in microseconds on the events' clock (DSEC's "
                            "forward_timestamps.txt, or a test sequence's <sequence>.csv; # starts a comment); they "
                            "may overlap or leave gaps")
    p.add_argument("--jobs", type=int, default=1, metavar="J", help="worker processes (default 1)")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted run / reuse finished windows")
    p.add_argument("--overwrite", action="store_true", help="replace an existing result")
    p.add_argument("--patch-size", type=int, default=None, metavar="PX",
                   help=f"--method patch: patch size in pixels (default {PatchFlowConfig.patch_size})")
    p.add_argument("--min-window-events", type=int, default=0, metavar="N",
                   help="solve a window holding fewer than N events on the N events centred on it "
                        "(the flow in px/s is then estimated over that longer time); default 0: off")
    p.add_argument("--sensor-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="sensor height and width: an event file's (default: an .npz's sensor_size or height and width "
                        "entries, a .txt's 'width height' first line, else its largest coordinates, with a note; one "
                        "that differs from the file's is used, with a warning); checked against an MVSEC file's own")
    p.add_argument("--time-unit", choices=tuple(TIME_UNITS), default=None,
                   help="event file (.npz, .txt): the unit of its t (default: integers microseconds, floating-point "
                        "values seconds; times that read as centuries past now in that unit are refused, naming the "
                        "one they fit)")
    p.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    p.add_argument("--figure", default=None, metavar="FIG.png",
                   help="write a before/after figure of warped events for a few windows")
    p.add_argument("--method", choices=SOLVE_METHODS, default="patch",
                   help="patch: per-patch flow (default); rotation: angular velocity; egomotion: angular and "
                        "linear velocity (direction, |v| = 1) with per-patch relative inverse depth; "
                        "stereo-egomotion: the same made metric with the right camera (MVSEC input)")
    p.add_argument("--calib", default=None, metavar="DIR_or_YAML",
                   help="camera calibration (Kalibr camchain .yaml, or a folder holding one camchain*.yaml; pinhole "
                        "cameras with equidistant, radtan or no distortion); required by the egomotion methods. An "
                        "entry without rectification_matrix / projection_matrix is, for rotation and egomotion, its "
                        "undistorted camera (R = identity, P = [K | 0]); stereo-egomotion needs both cameras' "
                        "rectification")
    p.add_argument("--flicker-filter", action="store_true",
                   help="drop events of pixels firing periodically (flickering lights) before solving")
    p.add_argument("--flicker-hz", type=float, default=None, metavar="HZ",
                   help="the flicker frequency for --flicker-filter (default: detected per window); the light's "
                        "own: a lamp on 50 Hz mains flickers at 100 Hz (at 50 its events cancel, none are dropped)")
    p.add_argument("--rectify", action="store_true",
                   help="egomotion methods: rectify the events with the calibration folder's maps "
                        "(<scene>_{left,right}_{x,y}_map.txt; computed from the calibration, with a note, where the "
                        "folder holds none) before solving, the dense outputs returned on the raw pixel grid (real "
                        "cameras with lens distortion; the simulator's maps are the identity)")
    p.add_argument("--rectify-map", default=None, metavar="RECTIFY_MAP.h5",
                   help="--method patch: rectify the events by DSEC's rectify_map.h5 (each raw pixel's rectified x, "
                        "y) and solve on the rectified image, where DSEC's optical-flow GT is: the flow is returned "
                        "there (events whose rectified position falls outside the image are dropped)")
    p.add_argument("--rectify-canvas", choices=("image", "covering"), default="image",
                   help="with --rectify: solve on the rectified image (default), or on a larger canvas that "
                        "holds every raw pixel's rectified point (a fisheye's periphery, whose events the "
                        "image drops: better flow and depth there, the motion sometimes worse; 1.3-2x slower)")
    p.add_argument("--smooth-velocity", type=float, default=None, metavar="SIGMA_S",
                   help="egomotion / stereo-egomotion: replace each ok window's linear velocity by the Gaussian-"
                        "weighted mean (sigma SIGMA_S seconds, e.g. 0.1) over the ok windows around it "
                        "(cmax.velocity_smoothing; the solver's own kept as linear_velocity_per_window; the "
                        "rotation, flow and depth are each window's own); default off")
    p.add_argument("--smooth-refine", action="store_true",
                   help="with --smooth-velocity, stereo-egomotion (matching): the mean is only a start; each ok "
                        "window's motion is refined again on its own loss from it (its matched depth fixed) and "
                        "kept where that loss is at most 2 %% above its own solution's; the rotation, loss and "
                        "flow of those windows change too (cmax.velocity_smoothing)")
    p.add_argument("--rigid-init", choices=RIGID_INITS, default=None,
                   help="start of the 6-DoF solve (egomotion methods): flow (default: a rigid fit to the "
                        "window's patch flow) or sweep (the rotation solve, then a plane sweep)")
    p.add_argument("--warm-start", type=int, nargs="?", const=16, default=None, metavar="L",
                   help="egomotion / stereo-egomotion: also solve each window from the previous window's answer "
                        "and keep the lower objective (1.6-1.8 times the time); windows in chains of L (default "
                        "16), the first of each cold, so --jobs and --resume give the same answers "
                        "(EgomotionConfig.warm_chain); default off")
    p.add_argument("--stereo-depth", choices=DEPTH_METHODS, default=None,  # (None: matching; given, it is checked)
                   help="stereo-egomotion: matching (default: dense disparity by matching the left and right "
                        "motion-compensated event images) or scale (one speed, then a per-patch factor, on the "
                        "monocular depth)")
    p.add_argument("--stereo-right-weight", type=float, default=None, metavar="W",
                   help="stereo-egomotion (matching): weight of the right window's timestamp loss in the motion "
                        "refinement on the matched depth (default 1: both cameras alike; 0: the left window only)")
    p.add_argument("--no-static-depth", action="store_true",
                   help="stereo-egomotion (matching): leave the windows without motion (no_motion) without depth "
                        "(default: the matched depth of their unwarped events, status no_motion_depth)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="settings",
                   help="a solver setting, repeatable: a field of the method's config (cmax.patch_flow."
                        "PatchFlowConfig for --method patch, cmax.egomotion.EgomotionConfig for the others), "
                        "the value a Python literal, e.g. --set eps=0.02 --set 'rigid_max_iter=(50, 30)'; "
                        "applied after the other options, recorded in the result's solver settings")
    p.add_argument("--stereo-match-window", choices=tuple(MATCH_WINDOWS), default=None,
                   help="stereo-egomotion (matching): the stereo matching windows; rows (default: 15 x 23 px, the "
                        "first shiftable window moving along the row only) or square (23 x 23 px, square shifts "
                        "of 11 and 17 px: the matcher before 2026-12-14)")
    p.add_argument("--stereo-depth-sampling", choices=DEPTH_SAMPLINGS, default=None,
                   help="stereo-egomotion (matching): where the motion refinement reads each event's inverse depth "
                        "off the matched map; pixel (default: at the event's own pixel) or reference (where the "
                        "matching's flow put the event at the map's time)")
    p.add_argument("--gyro", action="store_true",
                   help="egomotion / stereo-egomotion: take each window's angular velocity from the file's "
                        "gyroscope (davis/<camera>/imu, its mean over the window, turned into the camera frame "
                        "by the calibration's T_cam_imu and, with --rectify, its rectification), held fixed: "
                        "only the linear velocity and the depth are solved (cmax.gyro); windows the IMU "
                        "does not cover are flagged no_gyro (a run in which it covers none exits 1)")
    p.add_argument("--imu", default=None, metavar="IMU.txt",
                   help="with --gyro: read the gyroscope from a text file of lines 't ax ay az gx gy gz' (seconds on "
                        "the events' clock, rad/s; the Event Camera Dataset's imu.txt) instead of the MVSEC file's "
                        "davis/<camera>/imu (any EVENTS input)")
    p.add_argument("--gyro-imu", choices=("left", "right"), default=None,
                   help="with --gyro: the DAVIS whose IMU is read (davis/<gyro-imu>/imu; default the solved "
                        "camera's). Kalibr's camchain-imucam gives every camera's T_cam_imu relative to the one "
                        "IMU it was calibrated with: for --camera right on such a calibration, name that IMU")
    p.add_argument("--gyro-bias", nargs="+", action=_Greedy, default=None,
                   metavar=_Forms("WX WY WZ | auto | still T0 T1"),
                   help="with --gyro: the gyroscope's bias in rad/s (IMU frame), subtracted (default 0); auto: "
                        f"estimated first, as the median difference between the gyro and the method's own "
                        f"solve of the angular velocity on {GYRO_BIAS_WINDOWS} windows spread over the run; "
                        "still T0 T1: the gyro's mean over T0..T1 s from its first sample, a span the camera is "
                        "known to stand still in (MVSEC's indoor_flying starts on the floor)")
    p.add_argument("--gyro-max-gap-ms", type=float, default=None, metavar="MS",
                   help="with --gyro: windows that meet a gap of more than MS ms between two gyro samples (an IMU "
                        "dropout) are flagged no_gyro, not given the straight line across it (default "
                        "50; inf: no limit)")
    p.add_argument("--stereo-max-offset-ms", type=float, default=None, metavar="MS",
                   help="stereo-egomotion: refuse a file whose right camera's event rate clearly follows the "
                        "left's more than MS ms apart (a clock offset; cmax.stereo_sync; default "
                        f"{SYNC_TOLERANCE_S * 1e3:g}; inf: no check)")


#: ``cmax solve --method`` choices.
SOLVE_METHODS = ("patch", "rotation", "egomotion", "stereo-egomotion")
#: Windows ``cmax solve --gyro --gyro-bias auto`` solves without the gyro to estimate its bias.
GYRO_BIAS_WINDOWS = 32


def _camchain_path(calib: str) -> Path:
    """The calibration file of ``--calib``: a camchain yaml (the file, or a folder's), or an Event Camera Dataset
    ``calib.txt`` as it is."""
    from eval.calibration import CalibrationError, find_camchain, is_calib_txt

    if is_calib_txt(calib):
        if not Path(calib).is_file():
            raise CliError(f"--calib: {calib}: no such calibration file")
        return Path(calib)
    try:
        return find_camchain(calib)
    except CalibrationError as exc:
        raise CliError(f"--calib: {exc}") from exc


def _setting_item(item: str, option: str, owner: str, fields) -> tuple[str, str]:
    """``(FIELD, VALUE text)`` of an ``option FIELD=VALUE`` item, CliError naming the item where it has no ``=`` or
    no field of ``owner``'s ``fields`` (listed in the message)."""
    name, sep, text = item.partition("=")
    name = name.strip()
    if not sep or not name:
        raise CliError(f"{option} {item!r}: expected FIELD=VALUE")
    if name not in fields:
        raise CliError(f"{option} {item!r}: {owner} has no field {name!r}; its fields: {', '.join(fields)}")
    return name, text


def _with_settings(config, settings):
    """``config`` (a frozen config dataclass) with the ``--set FIELD=VALUE`` items applied (CliError naming
    the item for an unknown field, a value that is not a Python literal, or one the config rejects)."""
    if not settings:
        return config
    fields = {f.name for f in dataclasses.fields(config)}
    changes = {}
    for item in settings:
        name, text = _setting_item(item, "--set", type(config).__name__, sorted(fields))
        default = getattr(config, name)
        try:
            value = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            if not isinstance(default, str):
                raise CliError(f"--set {item!r}: {text!r} is not a Python literal "
                               f"(the field's current value is {default!r})") from None
            value = text.strip()  # a bare word for a text field: --set rigid_init=sweep
        if isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if type(value) is not type(default) and not (isinstance(default, tuple) and isinstance(value, tuple)):
            raise CliError(f"--set {item!r}: {name} takes a {type(default).__name__} (now {default!r}), "
                           f"got {type(value).__name__}")
        changes[name] = value
    try:
        return dataclasses.replace(config, **changes)
    except (ValueError, TypeError) as exc:
        raise CliError(f"--set: {exc}") from exc


def _set_item(settings, name: str):
    """The ``--set`` item that sets the field ``name`` (the last of them, which wins), or None."""
    for item in reversed(settings):
        if item.partition("=")[0].strip() == name:
            return item
    return None


def _given_as(args, name: str, option: str) -> str:
    """How the command line gave the config field ``name``: ``--set 'name=VALUE'`` where a --set item set it
    (the settings are applied after the other options), else its own ``option`` -- for an error that names
    what the user typed."""
    item = _set_item(args.settings, name)
    return option if item is None else f"--set {item!r}"


def _check_warm_chain(args, chain: int, given: str) -> None:
    """The warm start's checks, of ``--warm-start L`` and of ``--set warm_chain=L`` alike (``given`` names
    which): the egomotion methods only, chains of L >= 2 windows."""
    if args.method not in ("egomotion", "stereo-egomotion"):
        raise CliError(f"{given} applies to --method egomotion|stereo-egomotion")
    if chain < 2:
        raise CliError(f"{given}: warm-start chains of L >= 2 windows (each chain's first is solved cold), got "
                       f"{chain}")


def _check_patch_size(args, config, sensor_size) -> None:
    """The patch size against the sensor, of ``--patch-size`` and of ``--set patch_size=...`` alike; for the
    egomotion methods' flow start, ``--set init_patch_size=...`` (its patch-flow solve's patches)."""
    h, w = sensor_size
    if args.method == "patch" and config.patch_size > max(h, w):
        given = _given_as(args, "patch_size", f"--patch-size {config.patch_size}")
        raise CliError(f"{given} is larger than the {h} x {w} sensor")
    # (taken before: one patch, fewer than the rigid fit's 6, so every window fell back to the sweep unsaid)
    if (args.method in ("egomotion", "stereo-egomotion") and config.rigid_init == "flow"
            and config.init_patch_size > max(h, w)):
        given = _given_as(args, "init_patch_size", f"init_patch_size {config.init_patch_size}")
        raise CliError(f"{given} is larger than the {h} x {w} sensor (the flow start's patches: with one patch "
                       "every window would fall back to the sweep; --rigid-init sweep starts there)")


def _solver_config(args):
    """The method's config (``PatchFlowConfig`` / ``EgomotionConfig``) of the options and the ``--set`` items
    (applied after them), a field set either way checked by its option's check (:func:`_check_warm_chain`,
    rigid_init's method; the patch size needs the sensor: :func:`_check_patch_size`). ``--method rotation``
    refuses a ``--set`` of the fields only the rigid solves read (``cmax.egomotion.RIGID_FIELDS``)."""
    if args.warm_start is not None:  # (before the patch method's return: it refuses --warm-start too)
        _check_warm_chain(args, int(args.warm_start), "--warm-start")
    if args.method == "patch":
        try:  # (past PatchFlowConfig's bound, 65536 px, its ValueError was a traceback: the sensor is checked later)
            config = PatchFlowConfig() if args.patch_size is None else PatchFlowConfig(patch_size=int(args.patch_size))
        except ValueError as exc:
            raise CliError(f"--patch-size {args.patch_size}: {exc}") from exc
        return _with_settings(config, args.settings)
    from cmax.egomotion import EgomotionConfig

    config = EgomotionConfig() if args.rigid_init is None else EgomotionConfig(rigid_init=args.rigid_init)
    if args.warm_start is not None:
        config = dataclasses.replace(config, warm_chain=int(args.warm_start))
    config = _with_settings(config, args.settings)
    item = _set_item(args.settings, "warm_chain")
    if item is not None and config.warm_chain != 0:  # (0: off, the config's default)
        _check_warm_chain(args, config.warm_chain, f"--set {item!r}")
    if args.method not in ("egomotion", "stereo-egomotion"):  # (--rigid-init's check, of every rigid field)
        from cmax.egomotion import RIGID_FIELDS

        for name in RIGID_FIELDS:
            item = _set_item(args.settings, name)
            if item is not None:
                also = ", as --rigid-init" if name == "rigid_init" else ""
                raise CliError(f"--set {item!r} applies to --method egomotion|stereo-egomotion{also} (a field of "
                               f"their rigid solve: --method {args.method} does not read it)")
    return config


def _egomotion_solver(args, source, config=None):
    """(solver, attrs) of an egomotion ``--method``; checks the calibration against the events. ``config``:
    the method's :func:`_solver_config` (made here if None)."""
    from cmax.camera import CameraError
    from cmax.egomotion import EgomotionSolver, RotationSolver
    from cmax.flicker import FlickerFiltered
    from cmax.rectified import RectifiedEventSource, RectifiedSolver
    from cmax.stereo import StereoEgomotionSolver
    from eval.calibration import (
        CalibrationError,
        calibration_fingerprint,
        covering_canvas,
        is_calib_txt,
        raw_depth_ratio,
        read_calib_txt,
        read_camchain,
        read_camera,
        rectify_events,
    )

    if args.calib is None:
        raise CliError(f"--method {args.method} needs --calib (the rectified camera calibration)")
    path = _camchain_path(args.calib)
    try:
        camera_name = getattr(args, "camera", None) or "left"
        key = "cam1" if camera_name == "right" else "cam0"
        if is_calib_txt(path):  # (the Event Camera Dataset's calib.txt: one camera, of the events' size)
            if args.method == "stereo-egomotion":
                raise CliError(f"--calib {path}: a calib.txt calibrates one camera; --method stereo-egomotion needs "
                               "a stereo camchain yaml (both cameras' rectification)")
            calib = _monocular_rectified(read_calib_txt(path, source.sensor_size), "calib.txt")
        elif args.method == "stereo-egomotion":
            stereo = read_camchain(path)
            _require_stereo_rectification(stereo)
            calib = stereo.left
        else:  # one camera: the calibration needs no other, nor a rectification (R = I, P = [K | 0] then)
            calib = _monocular_rectified(read_camera(path, key), key)
        cam = _pinhole(calib, key)
        cam.check_sensor_size(source.sensor_size)
        # the rectification maps, read (or computed) once (both cameras' for the stereo solver)
        maps = (_rectification_maps(path, calib, stereo.right if args.method == "stereo-egomotion" else None,
                                    camera_name, tuple(source.sensor_size)) if args.rectify else None)
        if not args.rectify:
            _note_distortion(calib)
        # the rectified canvas: the image itself, or one holding every raw pixel's rectified point, on which
        # the cameras' principal points move by the offset
        offset, canvas = (0, 0), None
        if maps is not None and args.rectify_canvas == "covering":
            pairs = [(maps.left_x, maps.left_y)] + ([(maps.right_x, maps.right_y)] if maps.right_x is not None
                                                    else [])
            offset, canvas = covering_canvas(*pairs)

        def on_canvas(c):
            return c if canvas is None else dataclasses.replace(c, cx=c.cx + offset[0], cy=c.cy + offset[1],
                                                                sensor_size=canvas)

        cam = on_canvas(cam)
        config = _solver_config(args) if config is None else config
        # (the files' contents too: a resume of a run whose calibration was edited in place is refused, as
        # cmax train's; the path alone let the finished windows and the new ones differ in camera)
        attrs = {"solver": config.to_attrs(), "calibration_file": str(path.resolve()),
                 "calibration_files": calibration_fingerprint(path)}
        gyro, estimate = _gyro_rotation(args, source, calib, camera_name) if args.gyro else (None, {})
        if gyro is not None:
            where = ({"imu_file": str(Path(args.imu).resolve())} if getattr(args, "imu", None) is not None
                     else {"imu_camera": args.gyro_imu or camera_name})
            attrs["rotation_source"] = {**gyro.settings(), **where, **estimate}
        if args.method == "rotation":
            solver = RotationSolver(cam, config)
        elif args.method == "egomotion":
            solver = EgomotionSolver(cam, config, rotation_source=gyro)
            attrs["linear_velocity_unit"] = "unit vector (direction only; monocular scale |v| = 1)"
            attrs["inverse_depth_unit"] = RELATIVE_INVERSE_DEPTH_UNIT
        else:
            if not isinstance(source, MvsecData) or camera_name != "left":
                raise CliError("--method stereo-egomotion needs an MVSEC file and the left camera (the right "
                               "camera's events come from the same file)")
            right_cam = on_canvas(_pinhole(stereo.right, "cam1"))
            right = MvsecData(source.path, "right", tuple(source.sensor_size))
            _check_right_events(right, source, SYNC_TOLERANCE_S if args.stereo_max_offset_ms is None
                                else args.stereo_max_offset_ms * 1e-3)
            if maps is not None:
                right = RectifiedEventSource(right, partial(rectify_events, map_x=maps.right_x, map_y=maps.right_y,
                                                            offset=offset, canvas_size=canvas))
            extra = {} if args.stereo_right_weight is None else {"refine_right_weight": args.stereo_right_weight}
            if args.no_static_depth:
                extra["static_depth"] = False
            if args.stereo_match_window is not None:
                extra["match_radius"], extra["match_shift_window"] = MATCH_WINDOWS[args.stereo_match_window]
            if args.stereo_depth_sampling is not None:
                extra["refine_depth_sampling"] = args.stereo_depth_sampling
            solver = StereoEgomotionSolver(cam, right_cam, right, config, depth_method=args.stereo_depth or "matching",
                                           rotation_source=gyro, **extra)
            attrs["stereo"] = solver.settings()
            attrs["linear_velocity_unit"] = "m/s"
            attrs["inverse_depth_unit"] = METRIC_INVERSE_DEPTH_UNIT
            attrs["relative_inverse_depth_unit"] = RELATIVE_INVERSE_DEPTH_UNIT + " (windows the stereo step flagged)"
            attrs["baseline_m"] = right_cam.baseline_m
        if maps is not None:
            mx, my = (maps.right_x, maps.right_y) if camera_name == "right" else (maps.left_x, maps.left_y)
            # the depth as the raw camera's z, where the raw grid's GT (depth_image_raw) is
            solver = RectifiedSolver(solver, partial(rectify_events, map_x=mx, map_y=my, offset=offset,
                                                     canvas_size=canvas), mx, my,
                                     raw_depth_ratio(calib, mx, my) if calib.rectification_matrix is not None
                                     and calib.projection_matrix is not None else None, camera=cam,
                                     offset=offset, canvas_size=canvas)
            attrs["rectified_events"] = True
            if maps.computed:  # (not for map files: --resume of earlier results still matches)
                attrs["rectification_maps"] = "computed from the calibration"
            if canvas is not None:  # (not for the image itself: --resume of earlier results still matches)
                attrs["rectified_canvas"] = {"offset_px": list(offset), "size": list(canvas),
                                             "kind": args.rectify_canvas}
    except (CameraError, CalibrationError) as exc:
        raise CliError(_calib_error(path, exc)) from exc
    if args.flicker_filter:  # on the raw events: flicker is a property of raw pixels
        solver = FlickerFiltered(solver, args.flicker_hz)
    return solver, attrs


def _gyro_rotation(args, source, calib, camera_name: str):
    """(The :class:`cmax.gyro.GyroRotation` of ``--gyro``, what the result records of its bias estimate): the
    camera's IMU samples of the MVSEC file, turned into the frame the solver estimates in (``T_cam_imu`` of
    the camera's calibration entry, identity where it has none, with a note; with ``--rectify`` its
    rectification rotation too), with Kalibr's ``timeshift_cam_imu`` and ``--gyro-bias`` (``still T0 T1``:
    estimated here)."""
    from cmax.gyro import GyroError, GyroRotation

    imu_name = args.gyro_imu or camera_name
    imu_file = getattr(args, "imu", None)
    if imu_file is not None:
        from cmax.gyro import read_imu_txt

        try:
            imu = read_imu_txt(imu_file)
        except GyroError as exc:
            raise CliError(f"--imu: {exc}") from exc
        imu_where = f"--imu {imu_file}"
    elif not isinstance(source, MvsecData):
        raise CliError(f"--gyro needs an MVSEC file with the camera's IMU (davis/{imu_name}/imu, imu_ts), or the "
                       f"IMU's samples in a text file (--imu IMU.txt); {args.events} is not an MVSEC file")
    elif imu_name == camera_name:
        imu = source.imu()
    else:  # another DAVIS's IMU, on the same clock (MVSEC's cameras are hardware-synchronised)
        try:
            with MvsecData(source.path, camera=imu_name) as other:
                imu = other.imu()
        except MvsecFormatError as exc:
            raise CliError(f"--gyro-imu {imu_name}: {exc}") from exc
    if imu_file is None:
        imu_where = f"{source.path}: davis/{imu_name}/imu, imu_ts"
    if imu is None:
        other = "right" if imu_name == "left" else "left"
        hint = (f" (davis/{other}/imu is there: --gyro-imu {other} reads it, for a calibration whose T_cam_imu is "
                f"relative to that IMU)" if source.has("imu", other) else "")
        raise CliError(f"--gyro: {source.path} has no davis/{imu_name}/imu and imu_ts{hint}")
    key = "cam1" if camera_name == "right" else "cam0"
    T = calib.extras.get("T_cam_imu")
    if T is None:
        print(f"cmax: note: --gyro: the calibration's {key} has no T_cam_imu; the IMU is taken to be in the "
              "camera's frame (right for the simulator's files, which before 2026-12-15 had none; a real "
              "camera's IMU needs the camchain-imucam's T_cam_imu)", file=sys.stderr)
        R = np.eye(3)
    else:
        try:
            R = np.asarray(T, dtype=np.float64)[:3, :3]
        except (ValueError, TypeError, IndexError) as exc:
            raise CliError(f"--calib: {key}.T_cam_imu is not a 4 x 4 transform: {exc}") from exc
    if args.rectify:
        if calib.rectification_matrix is None:
            raise CliError(f"--gyro with --rectify needs {key}'s rectification_matrix (the rectified frame's "
                           "rotation) in the calibration")
        R = np.asarray(calib.rectification_matrix, dtype=np.float64) @ R
    shift = calib.extras.get("timeshift_cam_imu", 0.0)
    try:
        shift = float(shift)
    except (TypeError, ValueError):
        shift = math.nan
    if not math.isfinite(shift):
        raise CliError(f"--calib: {key}.timeshift_cam_imu must be a finite number of seconds, got "
                       f"{calib.extras.get('timeshift_cam_imu')!r}")
    try:  # the calibration's rotation on its own, so that its error names the calibration, not the IMU's file
        GyroRotation(np.zeros((2, 3)), [0.0, 1.0], rotation=R)
    except GyroError as exc:
        raise CliError(f"--calib: {key}.T_cam_imu" + (" (with the rectification_matrix)" if args.rectify else "")
                       + f" is no rotation: {exc}") from exc
    still = isinstance(args.gyro_bias, list) and args.gyro_bias[:1] == ["still"]
    # auto: estimated once the solver is made; still: from the samples, below
    bias = None if args.gyro_bias == ["auto"] or still else args.gyro_bias
    try:
        gyro = GyroRotation(imu[0], imu[1], rotation=R, bias=bias, time_shift_s=shift,
                            **({} if getattr(args, "gyro_max_gap_ms", None) is None
                               else {"max_gap_s": args.gyro_max_gap_ms * 1e-3}))
        if still:
            t0, t1 = args.gyro_bias[1:]
            bias, spread, n = gyro.still_bias(t0, t1)
            gyro = gyro.with_bias(bias)
    except (GyroError, TypeError, ValueError) as exc:
        raise CliError(f"--gyro: {imu_where}: {exc}") from exc
    if still:
        print(f"cmax: note: --gyro-bias still: {np.array2string(bias, precision=5)} rad/s (IMU frame), the mean of "
              f"{n} gyro samples over {t0:g}-{t1:g} s (their spread {spread:.4f} rad/s: a camera that moved there "
              "gives a wrong bias)", file=sys.stderr)
        return gyro, {"gyro_bias_estimate": {"still_span_s": [t0, t1], "samples": n,
                                             "sample_spread_rad_per_s": spread}}
    return gyro, {}


def _mono_core(solver):
    """The :class:`cmax.egomotion.EgomotionSolver` inside ``solver`` (through the flicker and rectification
    wrappers' ``.solver``, and the stereo solver's ``.mono``), which holds the rotation source."""
    from cmax.egomotion import EgomotionSolver

    while not isinstance(solver, EgomotionSolver):
        solver = solver.mono if hasattr(solver, "mono") else solver.solver
    return solver


def _estimate_gyro_bias(args, solver, source, windows, min_events: int) -> dict:
    """``--gyro-bias auto``: :data:`GYRO_BIAS_WINDOWS` windows spread over the run solved without the gyro
    (the method's own angular velocity), the gyro's bias estimated from them (:func:`cmax.gyro.estimate_bias`)
    and set on the solver's gyro; returns what the result's ``rotation_source`` records of it."""
    from tqdm import tqdm

    from cmax.driver import Window, solve_range, solve_span, solve_window
    from cmax.gyro import GyroError, estimate_bias

    if args.method == "egomotion":
        print("cmax: note: --gyro-bias auto with --method egomotion: the monocular solve's rotation is rough (on "
              "the simulated drives the estimate was 0.03-0.36 rad/s off over 16 windows, against 0.003-0.015 with "
              "stereo-egomotion, and with a 0.027 rad/s bias it scored worse than the biased gyro left as it was; "
              "benchmarks/README.md): prefer stereo-egomotion or a known --gyro-bias", file=sys.stderr)
    core = _mono_core(solver)
    gyro = core.rotation_source
    picks = np.unique(np.linspace(0, len(windows) - 1, min(GYRO_BIAS_WINDOWS, len(windows))).round().astype(int))
    picked = [windows[i] if isinstance(windows[i], Window) else Window(*windows[i]) for i in picks]
    if picked and not any(gyro.covers(w.t0_s, w.t1_s) for w in picked):  # (before solving them: none can be used)
        raise CliError(f"--gyro-bias auto: the IMU's samples cover none of the {len(picked)} windows it would solve "
                       f"without the gyro: {_spans_text(gyro, [w.t0_s for w in picked], [w.t1_s for w in picked])}")
    spans, rates = [], []
    core.rotation_source = None
    try:
        for w in tqdm(picked, desc="gyro bias: solving without the gyro", unit="window", leave=False,
                      disable=args.no_progress):
            rec = solve_window(solver, source, w, tuple(source.sensor_size), min_events, int(args.min_window_events))
            if rec.status == "ok":
                # the span the rate was solved over (longer than the window with --min-window-events)
                e0, e1 = solve_range(w.e0, w.e1, source.num_events, int(args.min_window_events))
                spans.append((w.t0_s, w.t1_s) if (e0, e1) == (w.e0, w.e1)
                             else solve_span(w.t0_s, w.t1_s, source.events(e0, e1).t))
                rates.append(rec.extras["angular_velocity_rad_per_s"])
    finally:
        core.rotation_source = gyro
    try:
        bias, stderr, _ = estimate_bias(gyro, spans, np.array(rates).reshape(-1, 3), with_error=True)
    except GyroError as exc:
        raise CliError(f"--gyro-bias auto: {exc} (of the {picks.size} windows solved without the gyro, "
                       f"{len(spans)} were ok)") from exc
    core.rotation_source = gyro.with_bias(bias)
    print(f"cmax: note: --gyro-bias auto: {np.array2string(bias, precision=5)} rad/s (IMU frame, standard error "
          f"{stderr:.4f} rad/s), from {len(spans)} of {picks.size} windows solved without the gyro", file=sys.stderr)
    return {"gyro_bias_rad_per_s": bias.tolist(),
            "gyro_bias_estimate": {"windows_used": len(spans), "windows_solved": int(picks.size),
                                   "standard_error_rad_per_s": stderr}}


def _note_distortion(calib) -> None:
    """A note when the calibration is of a lens with distortion (``eval.calibration.distortion_note``): the
    solver would model raw pixels as rectified ones, and ``--rectify`` is what such a camera needs (on the
    simulator's fisheye the monocular ARPE went from 57 to 89 deg without it)."""
    from eval.calibration import distortion_note

    note = distortion_note(calib)
    if note:
        print(f"cmax: note: {note}; pass --rectify (with the calibration folder's maps, or maps computed from the "
              "calibration where it has none)", file=sys.stderr)


def _rectification_maps(path: Path, calib, right, camera_name: str, sensor_size):
    """``--rectify``'s maps (``eval.calibration.RectificationMaps``, with ``computed``): the calibration folder's map
    files where it has any (MVSEC's, the simulator's; ``calibration_maps``, its errors), else computed from the
    calibration itself (``computed_rectification_maps``), with a note. ``calib``: the solved camera's entry;
    ``right``: cam1's for the stereo solver, else None."""
    from eval.calibration import (
        RectificationMaps,
        calibration_maps,
        computed_rectification_maps,
        has_calibration_maps,
    )

    if has_calibration_maps(path):
        return calibration_maps(path, need_right=right is not None or camera_name == "right", sensor_size=sensor_size)
    print(f"cmax: note: --rectify: {path.parent} holds no rectification maps (<scene>_left_x_map.txt ...); they are "
          f"computed from the calibration (its {calib.distortion_model} distortion and rectification)", file=sys.stderr)
    key = "cam1" if camera_name == "right" else "cam0"
    mx, my = computed_rectification_maps(calib, key)
    if right is not None:
        return RectificationMaps(mx, my, *computed_rectification_maps(right, "cam1"), computed=True)
    # one camera: its maps where the solve reads them (the right slots too for --camera right; a covering canvas
    # then holds that camera's points alone)
    return RectificationMaps(mx, my, mx, my, computed=True) if camera_name == "right" else RectificationMaps(
        mx, my, computed=True)


def _monocular_rectified(calib, key: str):
    """``calib`` (camchain entry ``key``) for a one-camera solve: where it has no ``rectification_matrix`` and no
    ``projection_matrix`` (a plain Kalibr calibration), its rectified camera is the undistorted one, R = identity
    and P = [K | 0] (``CameraCalibration.with_monocular_rectification``), with a note saying so."""
    done = calib.with_monocular_rectification()
    if done is not calib:
        print(f"cmax: note: --calib: {key} has no rectification_matrix / projection_matrix (a monocular "
              "calibration): its rectified camera is taken to be the undistorted one, R = identity, P = [K | 0]",
              file=sys.stderr)
    return done


def _require_stereo_rectification(stereo) -> None:
    """A CalibrationError naming the camera unless both of ``stereo`` have a ``rectification_matrix`` and a
    ``projection_matrix``: the stereo solver needs their common rectified frame and cam1's baseline, which the
    monocular convention (R = identity, P = [K | 0]) would make 0."""
    from eval.calibration import CalibrationError

    for key, cam in (("cam0", stereo.left), ("cam1", stereo.right)):
        missing = [name for name in ("rectification_matrix", "projection_matrix") if getattr(cam, name) is None]
        if missing:
            raise CalibrationError(f"{key} has no {' / '.join(missing)}: --method stereo-egomotion needs the stereo "
                                   "rectification of both cameras (their common rectified frame, the baseline from "
                                   "cam1's projection_matrix), as Kalibr's stereo calibration with rectification "
                                   "gives it; a baseline is never assumed")


def _pinhole(calib, key: str):
    """The rectified camera of ``calib`` (camchain entry ``key``), its errors naming the entry."""
    from cmax.camera import CameraError, PinholeCamera

    try:
        return PinholeCamera.from_calibration(calib)
    except CameraError as exc:
        raise CameraError(f"{key}: {exc}") from exc


def _calib_error(path: Path, exc: Exception) -> str:
    """``--calib PATH: <message>``, without the path twice where the message names it already."""
    text = str(exc)
    return f"--calib: {text}" if str(path) in text else f"--calib {path}: {text}"


def _check_right_events(right: MvsecData, left: MvsecData, max_offset_s: float) -> None:
    """CliError unless the file has the right camera's events, over the left camera's time (their spans
    overlap) and on its clock (checked once, before any window: without them every stereo window would
    fail; :func:`cmax.stereo_sync.check_stereo_sync`)."""
    try:
        try:
            n = right.num_events
        except MvsecFormatError as exc:
            raise CliError(f"--method stereo-egomotion needs the right camera's events: {exc}") from exc
        if n == 0:
            raise CliError(f"--method stereo-egomotion needs the right camera's events: {right.path}: "
                           "davis/right/events holds no events")
        (l0, l1), (r0, r1) = event_span(left), event_span(right)
        if r1 < l0 or r0 > l1:  # every window would be flagged no_right_events (and the clock check skipped)
            raise CliError(f"--method stereo-egomotion: {right.path}: davis/right/events span [{r0:.6f}, {r1:.6f}] "
                           f"s, {left.path}: davis/left/events [{l0:.6f}, {l1:.6f}] s: the cameras share no time "
                           "(the right camera of another recording, or on another clock); no window would have "
                           "right events")
        try:
            est = check_stereo_sync(left, right, max_offset_s)
        except MvsecFormatError as exc:
            raise CliError(f"--method stereo-egomotion: {exc} (--stereo-max-offset-ms)") from exc
        if math.isfinite(max_offset_s):
            print(f"cmax: note: {sync_note(est, max_offset_s)}", file=sys.stderr)
    finally:
        right.close()  # the solver's workers reopen their files lazily
        left.close()


def _check_solve_args(args) -> None:
    if args.window_ms is not None and not (math.isfinite(args.window_ms) and args.window_ms > 0):
        raise CliError(f"--window-ms must be a positive number of milliseconds, got {args.window_ms}")
    if args.window_events is not None and args.window_events < 1:
        raise CliError(f"--window-events must be >= 1, got {args.window_events}")
    if args.jobs < 1:
        raise CliError(f"--jobs must be >= 1, got {args.jobs}")
    if args.patch_size is not None and args.method != "patch":  # (it was ignored there)
        raise CliError("--patch-size applies to --method patch (the egomotion methods' depth grids are "
                       "EgomotionConfig.depth_patch_sizes: --set depth_patch_sizes=...)")
    if args.patch_size is not None and args.patch_size < 1:
        raise CliError(f"--patch-size must be >= 1, got {args.patch_size}")
    if args.min_window_events < 0:
        raise CliError(f"--min-window-events must be >= 0, got {args.min_window_events}")
    # (past int64 each was taken, and the whole run failed at its end: h5py's TypeError writing the attribute)
    from cmax._config import INT64_BOUND

    for option, value in (("--window-events", args.window_events), ("--min-window-events", args.min_window_events),
                          ("--frame-step", args.frame_step)):
        if value is not None and value > INT64_BOUND[0]:
            raise CliError(f"{option} must be at most {INT64_BOUND[0]} ({INT64_BOUND[1]}), got {value}")
    if args.frame_step is not None and args.frame_step < 1:
        raise CliError(f"--frame-step must be >= 1, got {args.frame_step}")
    if args.sensor_size is not None and min(args.sensor_size) < 1:
        raise CliError(f"--sensor-size must be two positive integers H W, got {args.sensor_size}")
    if args.resume and args.overwrite:
        raise CliError("--resume and --overwrite exclude each other")
    if args.figure is not None and Path(args.figure).suffix.lower() != ".png":
        raise CliError(f"--figure must name a .png file, got {args.figure!r}")
    _out_file(args.figure, "--figure", "solve.png")
    if Path(args.out).resolve() == Path(args.events).resolve():
        raise CliError("--out must not be the input file")
    _out_file(args.out)
    if not (args.resume or args.overwrite):  # (before the calibration and the stereo clock check are read)
        _refuse_in_use(args.out, "cmax solve")
        if Path(args.out).exists():
            raise CliError(f"{args.out} exists; use resume to reuse it or overwrite to replace it "
                           "(`cmax solve --resume` / `--overwrite`)")
        if parts_dir_for(args.out).exists():
            raise CliError(f"{parts_dir_for(args.out)} holds parts of an unfinished run; use resume to continue "
                           "it or overwrite to start again (`cmax solve --resume` / `--overwrite`)")
    if args.method == "patch" and args.calib is not None:
        raise CliError("--calib applies to the egomotion methods (--method rotation|egomotion|stereo-egomotion)")
    if args.rigid_init is not None and args.method not in ("egomotion", "stereo-egomotion"):
        raise CliError("--rigid-init applies to --method egomotion|stereo-egomotion")
    if args.gyro and args.method not in ("egomotion", "stereo-egomotion"):
        raise CliError("--gyro applies to --method egomotion|stereo-egomotion (the rotation solve would only "
                       "return the gyroscope's rate)")
    if args.gyro_imu is not None and not args.gyro:
        raise CliError("--gyro-imu needs --gyro")
    if args.imu is not None and not args.gyro:
        raise CliError("--imu needs --gyro")
    if args.imu is not None and args.gyro_imu is not None:
        raise CliError("--imu names the IMU's file; --gyro-imu, an MVSEC file's DAVIS: give one")
    if args.gyro_max_gap_ms is not None:
        if not args.gyro:
            raise CliError("--gyro-max-gap-ms needs --gyro")
        if not args.gyro_max_gap_ms > 0:  # (inf: no limit)
            raise CliError(f"--gyro-max-gap-ms must be a positive number of milliseconds (inf: no limit), got "
                           f"{args.gyro_max_gap_ms}")
    if args.gyro_bias is not None:
        if not args.gyro:
            raise CliError("--gyro-bias needs --gyro")
        if args.gyro_bias != ["auto"]:
            still = args.gyro_bias[0] == "still"
            try:
                values = [float(b) for b in args.gyro_bias[1:] if still] or [float(b) for b in args.gyro_bias]
            except ValueError:
                values = []
            if still and (len(values) != 2 or not all(math.isfinite(b) for b in values)
                          or not 0 <= values[0] < values[1]):
                raise CliError(f"--gyro-bias still takes T0 T1, seconds from the IMU's first sample with "
                               f"0 <= T0 < T1, got {' '.join(args.gyro_bias[1:]) or 'nothing'}")
            if not still and (len(values) != 3 or not all(math.isfinite(b) for b in values)):
                raise CliError(f"--gyro-bias must be three finite rad/s values, auto or still T0 T1, got "
                               f"{' '.join(args.gyro_bias)}")
            args.gyro_bias = ["still", *values] if still else values
    if args.smooth_velocity is not None:
        if args.method not in ("egomotion", "stereo-egomotion"):
            raise CliError("--smooth-velocity applies to --method egomotion|stereo-egomotion (the methods with a "
                           "linear velocity)")
        if not (math.isfinite(args.smooth_velocity) and args.smooth_velocity > 0):
            raise CliError(f"--smooth-velocity must be a positive number of seconds, got {args.smooth_velocity}")
    if args.smooth_refine:
        if args.smooth_velocity is None:
            raise CliError("--smooth-refine needs --smooth-velocity SIGMA_S (the mean it starts from)")
        if args.method != "stereo-egomotion" or args.stereo_depth not in (None, "matching"):
            raise CliError("--smooth-refine applies to --method stereo-egomotion --stereo-depth matching (the "
                           "monocular velocities are directions only)")
        if args.rectify or args.flicker_filter:
            raise CliError("--smooth-refine does not combine with " + ("--rectify" if args.rectify else
                                                                       "--flicker-filter"))
    if args.stereo_depth is not None and args.method != "stereo-egomotion":  # (matching too, the default's name)
        raise CliError("--stereo-depth applies to --method stereo-egomotion")
    for given, flag in ((args.stereo_right_weight is not None, "--stereo-right-weight"),
                        (args.no_static_depth, "--no-static-depth"),
                        (args.stereo_match_window is not None, "--stereo-match-window"),
                        (args.stereo_depth_sampling is not None, "--stereo-depth-sampling")):
        if given and (args.method != "stereo-egomotion" or args.stereo_depth not in (None, "matching")):
            raise CliError(f"{flag} applies to --method stereo-egomotion --stereo-depth matching")
    if args.stereo_max_offset_ms is not None:
        if args.method != "stereo-egomotion":
            raise CliError("--stereo-max-offset-ms applies to --method stereo-egomotion")
        if not args.stereo_max_offset_ms > 0:
            raise CliError(f"--stereo-max-offset-ms must be > 0 (inf: no check), got {args.stereo_max_offset_ms}")
    if args.stereo_right_weight is not None and not (math.isfinite(args.stereo_right_weight)
                                                     and args.stereo_right_weight >= 0):
        raise CliError(f"--stereo-right-weight must be a finite weight >= 0, got {args.stereo_right_weight}")
    if args.flicker_hz is not None and not (math.isfinite(args.flicker_hz) and args.flicker_hz > 0):
        raise CliError(f"--flicker-hz must be a positive frequency, got {args.flicker_hz}")
    if args.flicker_hz is not None and not args.flicker_filter:
        raise CliError("--flicker-hz needs --flicker-filter")
    if args.rectify and args.method == "patch":
        raise CliError("--rectify applies to the egomotion methods (--method rotation|egomotion|stereo-egomotion)")
    if args.rectify_canvas != "image" and not args.rectify:
        raise CliError("--rectify-canvas needs --rectify")
    if args.rectify_map is not None and args.method != "patch":
        raise CliError("--rectify-map applies to --method patch (the egomotion methods rectify with the calibration: "
                       "--calib ... --rectify)")


def _note_flow_at_bound(result, bound_px) -> None:
    """A note on stderr where ``ok`` windows of a patch-flow result have patches whose flow reached the solver's
    bound (``canvas_margin_px`` px per window): their flow was clipped there, and the fix is a larger margin."""
    from cmax.patch_flow import patches_at_flow_bound

    flows = result.extras.get("patch_flow_px_per_s")
    if flows is None or len(result) == 0:
        return
    at = np.where(result.ok, patches_at_flow_bound(flows, result.t0_s, result.t1_s, bound_px), 0)
    if at.any():
        k = int(np.flatnonzero(at)[0])
        print(f"cmax: note: {int(np.count_nonzero(at))} of {int(result.ok.sum())} ok windows have patches whose "
              f"flow reached the solver's bound of {bound_px:g} px per window (the first, window {k}: {int(at[k])} "
              f"of {flows[k, 0].size} patches); their flow may be larger than solved. Solve again with a wider "
              f"bound: --set canvas_margin_px=M (up to 2048; M px of canvas on each side, more time per window)",
              file=sys.stderr)


def _open_input(args):
    """(source, windows, input attrs, note) for the EVENTS argument."""
    path = Path(args.events)
    suffix = path.suffix.lower()
    if suffix in _MVSEC_SUFFIXES and is_dsec_file(path):
        return _open_dsec(args, path)
    if suffix in _MVSEC_SUFFIXES:
        if args.time_unit is not None:
            raise CliError("--time-unit applies to event files (.npz, .txt; an MVSEC file's times are float seconds)")
        for flag, value in (("--window-ms", args.window_ms), ("--windows", args.windows)):
            if value is not None:
                raise CliError(f"an MVSEC file is split at its grayscale frames (--dt) or into windows of "
                               f"--window-events events; {flag} applies to event files (.npz, .txt, DSEC events.h5)")
        camera = args.camera or "left"
        data = MvsecData(path, camera, None if args.sensor_size is None else tuple(args.sensor_size)).open()
        if args.window_events is not None:
            for flag, value in (("--dt", args.dt), ("--frame-step", args.frame_step)):
                if value is not None:
                    raise CliError(f"{flag} applies to frame windows, not to --window-events")
            if args.window_events < 2:  # (a window spans its first to its last event's time)
                raise CliError(f"--window-events on an MVSEC file must be >= 2 (a window runs from its first to "
                               f"its last event's time), got {args.window_events}")
            windows = data.count_windows(args.window_events)
            attrs = {"input_format": "mvsec", "camera": camera, "windowing": "events",
                     "window_events": int(args.window_events)}
            return data, windows, attrs, None
        dt = args.dt or 1
        step = args.frame_step or 1
        for key in ("image_raw_ts", "image_raw_event_inds"):
            if not data.has(key):
                raise MvsecFormatError(f"{path}: davis/{camera}/{key}: missing key "
                                       "(needed for frame windows)")
        windows = _frame_windows(data, path, camera, dt, step)
        attrs = {"input_format": "mvsec", "camera": camera, "windowing": "frames", "dt_frames": dt,
                 "frame_step": step}
        return data, windows, attrs, None
    text = is_event_text(path)
    if suffix == ".npz" or text:
        kind = "a text file" if text else "an .npz"
        for flag, value in (("--dt", args.dt), ("--camera", args.camera), ("--frame-step", args.frame_step)):
            if value is not None:
                raise CliError(f"{flag} applies to MVSEC .hdf5 input, not to {kind}")
        note = None
        events = load_event_file(path, None if args.sensor_size is None else tuple(args.sensor_size),
                                 time_unit=args.time_unit)
        if events.sensor_size is None:
            if len(events) == 0:
                raise CliError(f"{path}: no events")
            size = (int(math.ceil(float(events.y.max()) + 0.5)), int(math.ceil(float(events.x.max()) + 0.5)))
            events = load_event_file(path, size, time_unit=args.time_unit)
            note = (f"sensor size {size[0]}x{size[1]} (H x W) inferred from the largest coordinates; "
                    "give --sensor-size to set it")
        windows, attrs = _event_file_windows(args, partial(windows_by_count, events), partial(windows_by_time, events),
                                             partial(windows_at, events))
        # (only a unit other than the one the file's times are read in anyway: a resume of a run that gave none
        # matches one that gives that unit, and the other way round)
        if args.time_unit is not None and args.time_unit != default_time_unit(event_file_time_dtype(path)):
            attrs["time_unit"] = args.time_unit
        return InMemorySource(events), windows, {"input_format": "txt" if text else "npz", **attrs}, note
    raise CliError(f"EVENTS must be an MVSEC *_data.hdf5 (.hdf5, .h5), an .npz with t, x, y, p, or a text file "
                   f"(.txt, .txt.gz) of lines 't x y p'; "
                   f"got {str(path)!r}")


def _time_unit_note(args, source, input_attrs: dict) -> str | None:
    """A note where the input's events come at a mean rate no event camera gives, read in the unit they were
    (:func:`cmax.events.implausible_rate`: float microseconds read as seconds, seconds given --time-unit us), else
    None. Unseen, every window's flow was off by the units' ratio (a million) and solved as ok."""
    n = source.num_events
    if n < 2:
        return None
    try:
        first, last = float(source.events(0, 1).t[0]), float(source.events(n - 1, n).t[0])
    except (EventsError, ValueError, OSError):  # (an invalid first or last row: its window is flagged)
        return None
    fmt = input_attrs.get("input_format")
    if fmt in ("npz", "txt"):
        unit = args.time_unit or default_time_unit(event_file_time_dtype(args.events))
        todo = (f"t was read as {unit}, as --time-unit said: give the unit it is in" if args.time_unit else
                f"t was read as {unit} (the default for {'integers' if unit == 'us' else 'floating-point times'}): "
                "give its unit with --time-unit")
    elif fmt == "mvsec":
        unit, todo = "s", "an MVSEC file holds seconds (davis/<camera>/events column 2): convert its times"
    else:
        unit, todo = "us", "a DSEC file's t and t_offset are microseconds: convert them"
    found = implausible_rate(n, first, last, unit or "s")
    return None if found is None else f"the events' times: {found}; check their unit: {todo}"


def _open_dsec(args, path: Path):
    """(source, windows, input attrs, note) for a DSEC ``events.h5`` (:mod:`cmax.dsec`)."""
    from cmax.dsec import DSEC_SENSOR_SIZE, DsecEvents

    for flag, value in (("--dt", args.dt), ("--camera", args.camera), ("--frame-step", args.frame_step),
                        ("--time-unit", args.time_unit)):
        if value is not None:
            what = "DSEC's times are microseconds" if flag == "--time-unit" else "a DSEC file has no frame windows"
            raise CliError(f"{flag} does not apply to a DSEC event file ({what})")
    size = None if args.sensor_size is None else tuple(args.sensor_size)
    source = DsecEvents(path, size).open()
    note = None
    if size is None and source.stored_sensor_size is None:  # (a file of cmax convert holds its own: cmax.dsec)
        note = (f"sensor size {DSEC_SENSOR_SIZE[0]}x{DSEC_SENSOR_SIZE[1]} (H x W), DSEC's (the file holds none); "
                "give --sensor-size for another")
    windows, attrs = _event_file_windows(args, source.windows_by_count, source.windows_by_time, source.windows_at)
    return source, windows, {"input_format": "dsec", **attrs}, note


def _event_file_windows(args, by_count, by_time, at):
    """(windows, attrs) of an event file: ``by_count(N)`` for ``--window-events N``, ``at(spans)`` for ``--windows
    TIMESTAMPS`` (:func:`cmax.dsec.read_window_spans`), else ``by_time(seconds)`` for ``--window-ms`` (default 30)."""
    if args.window_events is not None:
        return by_count(args.window_events), {"windowing": "events", "window_events": int(args.window_events)}
    if args.windows is not None:
        from cmax.dsec import read_window_spans

        spans = read_window_spans(args.windows)
        windows = at(spans.seconds())
        if all(w.e1 <= w.e0 for w in as_windows(windows)):  # (every window would be flagged too_few_events)
            span = f"({spans.from_us.min()} to {spans.to_us.max()} us)"
            which = (f"its one window {span} holds no" if len(spans) == 1
                     else f"none of its {len(spans)} windows {span} holds an")
            raise CliError(f"--windows {args.windows}: {which} event of {args.events}: are the two on one clock (DSEC: "
                           "the events' t plus t_offset, microseconds)?")
        return windows, {"windowing": "list", "windows_file": str(Path(args.windows).resolve())}
    window_ms = 30.0 if args.window_ms is None else float(args.window_ms)
    return by_time(window_ms * 1e-3), {"windowing": "time", "window_ms": window_ms}


def _frame_windows(data: MvsecData, path, camera: str, dt: int, step: int = 1) -> list:
    """The frame windows of an open MVSEC file; none is an error naming the file's frame count."""
    windows = data.frame_windows(dt, step=step)
    if not windows:
        raise CliError(f"{path}: its {data.image_ts.shape[0]} grayscale frames (davis/{camera}/image_raw_ts) "
                       f"make no window of dt = {dt} frames (a window needs dt + 1 frames)")
    n = data.num_events
    if n and all(w[3] <= w[2] for w in windows):  # (every window would be flagged too_few_events)
        first, last = float(data.events(0, 1).t[0]), float(data.events(n - 1, n).t[0])
        span = f"(davis/{camera}/image_raw_ts, {windows[0][0]:.3f} to {windows[-1][1]:.3f} s)"
        which = (f"its one frame window {span} holds no" if len(windows) == 1
                 else f"none of its {len(windows)} frame windows {span} holds an")
        raise CliError(f"{path}: {which} event (davis/{camera}/events: "
                       f"{n} from {first:.3f} to {last:.3f} s): the frame times and the event times are on "
                       "different clocks or in different units")
    return windows


class _NeighbourRefiner:
    """``refine(k, omega, velocity)`` for :func:`cmax.velocity_smoothing.smooth_result_velocities`: window
    ``k`` of the finished run ``path`` refined by the stereo ``solver`` from that start, on the events the
    run solved it on (:func:`cmax.driver.solve_range`) and its matched depth from the file. With
    ``refine_depth_sampling="reference"`` the depth is read by the window's flow in the file (the solve's
    refined one: the monocular flow it was matched with is not kept). A window whose own refinement the
    solver rejected (``stereo_motion_refined`` 0: it kept the monocular motion, whose loss its ``loss_after``
    is) takes the pass's 2 % too, not the solver's 1 %: measured, the solver's rule there made ARPE, ARRE
    and flow AEE worse (``benchmarks/README.md``). It pickles (the pass's worker processes get copies)."""

    def __init__(self, solver, source, windows, path, min_window_events: int) -> None:
        from cmax.driver import as_windows

        self.solver, self.source, self.path = solver, source, str(path)
        self.windows, self.min_window_events = as_windows(windows), int(min_window_events)

    def __call__(self, k: int, omega, velocity):
        from cmax.driver import solve_range, solve_span
        from cmax.result_file import read_window_array

        win = self.windows[k]
        e0, e1 = solve_range(win.e0, win.e1, self.source.num_events, self.min_window_events)
        events = self.source.events(e0, e1)
        t0_s, t1_s = float(win.t0_s), float(win.t1_s)
        if (e0, e1) != (int(win.e0), int(win.e1)):
            t0_s, t1_s = solve_span(t0_s, t1_s, events.t)
        rho = read_window_array(self.path, "inverse_depth", k)
        flow = (read_window_array(self.path, "flow_px_per_s", k) if self.solver.refine_depth_sampling == "reference"
                else None)
        return self.solver.refine_window(events, t0_s, t1_s, rho, omega, velocity, reference_t0_s=float(win.t0_s),
                                         depth_flow=flow)


def _run_solve(args) -> int:
    _check_solve_args(args)
    config = _solver_config(args)  # (before the input is read: its errors are the command line's)
    source, windows, input_attrs, note = _open_input(args)
    if note:
        print(f"cmax: note: {note}", file=sys.stderr)
    rate_note = _time_unit_note(args, source, input_attrs)
    if rate_note:
        print(f"cmax: note: {rate_note}", file=sys.stderr)
    if len(windows) == 0:
        raise CliError(f"{args.events}: no window to solve ({source.num_events} events"
                       + (f", fewer than --window-events {args.window_events})" if args.window_events else ")"))
    _check_patch_size(args, config, source.sensor_size)
    if int(args.min_window_events) > source.num_events:
        print(f"cmax: note: --min-window-events {args.min_window_events} is more than the input's "
              f"{source.num_events} events: every window is solved on all of them", file=sys.stderr)
    if len(windows) > 100_000:
        print(f"cmax: note: {len(windows)} windows (one part file each until the run ends); check the window "
              "options' units (--window-ms is in milliseconds)", file=sys.stderr)
    figure_steps = []  # (--figure's events as the solver is given them: the flicker removed, rectified)
    if args.method == "patch":
        solver = partial(solve_patch_flow, config=config)
        rectified = {}
        if args.rectify_map is not None:
            solver, rectified = _on_rectified_grid(solver, args.rectify_map, source.sensor_size)
            figure_steps.append(solver.rectify)
        if args.flicker_filter:
            from cmax.flicker import FlickerFiltered

            solver = FlickerFiltered(solver, args.flicker_hz)
            figure_steps.insert(0, solver.kept)  # (on the raw events, before the rectification)
        method_attrs = {"method": "patch_flow", "solver": config.to_attrs(), **rectified}
        min_events = config.min_events
    else:
        solver, method_attrs = _egomotion_solver(args, source, config)
        if args.flicker_filter:  # (the outermost wrapper; the dense outputs are on the raw grid)
            figure_steps.append(solver.kept)
        # the table row's name: a gyro-aided solve is another method than the vision one
        method_attrs["method"] = args.method.replace("-", "_") + ("_gyro" if args.gyro else "")
        min_events = method_attrs["solver"]["min_events"]
        if args.gyro and args.gyro_bias == ["auto"]:
            method_attrs["rotation_source"].update(_estimate_gyro_bias(args, solver, source, windows, min_events))
    if args.flicker_filter:
        method_attrs["flicker_filter"] = "detected" if args.flicker_hz is None else float(args.flicker_hz)
    attrs = {**method_attrs, "source_file": str(Path(args.events).resolve()), "min_events": min_events,
             "min_window_events": int(args.min_window_events), **input_attrs}
    if args.smooth_velocity is not None:  # a setting of the run (resume compares it), applied once all are solved
        attrs["smooth_velocity_requested_s"] = float(args.smooth_velocity)
        if args.smooth_refine:
            attrs["smooth_refine_requested"] = True
    smoothed = []

    def smooth(path: Path) -> None:
        """The smoothing pass, on the assembled result at its temporary path (run_windows' ``post``: --out never
        holds the result without it, which a run killed between the two writes had left there) or, where a resume
        finds the result finished, on --out (a file of a run killed there before)."""
        from cmax.velocity_smoothing import smooth_result_velocities

        smoothed.append(path)
        if "linear_velocity" in read_result(path, load_flow=False, extras=("linear_velocity",)).extras:
            refine = (_NeighbourRefiner(solver, source, windows, path, int(args.min_window_events))
                      if args.smooth_refine else None)
            try:
                smooth_result_velocities(path, args.smooth_velocity, refine=refine,
                                         progress=not args.no_progress, jobs=args.jobs)
            except ValueError as exc:
                raise CliError(str(exc).replace(str(path), str(args.out))) from exc
        else:
            print("cmax: note: no window has a linear velocity (none was solved): nothing to smooth",
                  file=sys.stderr)

    with result_lock(args.out):  # one run writes the result: its solve and its smoothing (a second write)
        report = run_windows(solver, source, windows, args.out, jobs=args.jobs, resume=args.resume,
                             overwrite=args.overwrite, progress=not args.no_progress,
                             min_events=min_events, attrs=attrs,
                             min_window_events=int(args.min_window_events), lock=False,
                             post=smooth if args.smooth_velocity is not None else None)
        if args.smooth_velocity is not None and not smoothed:
            smooth(report.path)
    # (the flows not read: --figure reads the few windows it draws, not every window's dense flow at once, 0.72 MB
    # each at 260 x 346: 13 GB for a 10-minute sequence's frame windows)
    result = read_result(report.path, load_flow=False, extras=("patch_flow_px_per_s",))  # (nor the dense extras)
    s = summarize(result)
    flagged = ", ".join(f"{k}: {v}" for k, v in sorted(s["status_counts"].items()))
    print(f"cmax solve: {s['windows']} windows ({report.computed} solved now, {report.reused} reused) "
          f"in {report.wall_seconds:.1f} s -> {report.path}")
    print(f"  ok {s['ok']}" + (f" ({s['unchanged']} with zero flow: no motion explains their events better)"
                               if s["unchanged"] else "")
          + f", flagged {s['flagged']}" + (f" ({flagged})" if flagged else ""))
    for kind, (k, status) in s["first_messages"].items():
        print(f"  first {kind} (window {k}): {status}")
    reduction = s["mean_loss_reduction"]
    seconds = s["mean_seconds"]
    print("  mean loss reduction " + ("n/a" if np.isnan(reduction) else f"{100 * reduction:.1f} %")
          + "; solver seconds per window " + ("n/a" if np.isnan(seconds) else f"{seconds:.4f}"))
    if args.method == "patch":
        _note_flow_at_bound(result, config.canvas_margin_px)
    if args.figure is not None:
        from eval.figures_solve import save_solve_figure

        if len(result) == 0:
            print("cmax: note: no windows, no figure written", file=sys.stderr)
        else:
            flow_of = partial(read_window_flow, report.path)
            figure_source = _SolvedEvents(source, figure_steps) if figure_steps else source
            print(f"  figure -> {save_solve_figure(args.figure, figure_source, result, flow_of=flow_of)}")
            _print_contrast(figure_source, result, flow_of)
    if len(result) and s["status_counts"].get("error", 0) == len(result):
        k, status = s["first_messages"]["error"]
        print(f"cmax: error: the solver failed on every window (the first, window {k}: {status}); "
              f"the failed windows are in {report.path}", file=sys.stderr)
        return 1
    if args.gyro and s["status_counts"].get("no_gyro") and not any(_had_gyro(st) for st in result.status):
        print(f"cmax: error: {_no_gyro_message(solver, result)}; the flagged windows are in {report.path}",
              file=sys.stderr)
        return 1
    return 0


#: Statuses of windows flagged before a solver asks the rotation source (their events), or failed: they say
#: nothing of whether the gyroscope covers them.
_FLAGGED_BEFORE_GYRO = frozenset({"zero_duration", "too_few_events", "too_few_pixels", "invalid_events", "error"})


def _on_rectified_grid(solver, map_path, sensor_size):
    """(``solver`` on the events rectified by a DSEC ``rectify_map.h5``, its outputs on the rectified image:
    :class:`cmax.rectified.OnRectifiedGrid`; the result's attributes saying so)."""
    from cmax.rectified import OnRectifiedGrid
    from eval.calibration import dsec_rectification

    return (OnRectifiedGrid(solver, dsec_rectification(map_path, sensor_size)),
            {"rectify_map_file": str(Path(map_path).resolve()), "flow_grid": "rectified"})


class _SolvedEvents:
    """The event source ``source`` (``events(i0, i1)``) with its events prepared by ``steps`` (events -> events,
    in turn) as the solver takes them: ``--figure``'s events with ``--flicker-filter`` (the flickering pixels'
    events removed, by the filter's detection on the window's own events) and ``--rectify-map`` (on the rectified
    image, where the flow is); the solvers' own steps (the hot pixels' events dropped) are not repeated. The raw
    events were drawn, and their contrast measured: a lamp's events, moved by the flow, hid the gain (a 0.4 s
    simulated flashing scene at half scale, every third frame window: median x1.008 against x1.040 without
    them), and raw events were moved each by the flow of the rectified pixel at its raw coordinates."""

    def __init__(self, source, steps) -> None:
        self.source, self.steps = source, tuple(steps)

    def events(self, i0: int, i1: int):
        events = self.source.events(i0, i1)
        for step in self.steps:
            events = step(events)
        return events


def _had_gyro(status: str) -> bool:
    """Whether a window of a ``--gyro`` run was solved with the gyroscope's rate (any status but ``no_gyro``
    and the flags of :data:`_FLAGGED_BEFORE_GYRO`)."""
    from cmax.gyro import NO_GYRO

    return status != NO_GYRO and status.split(":")[0] not in _FLAGGED_BEFORE_GYRO


def _no_gyro_message(solver, result) -> str:
    """What a ``--gyro`` run none of whose windows the IMU covered says: the two spans, on the camera's clock."""
    from cmax.gyro import NO_GYRO

    gyro = _mono_core(solver).rotation_source
    n = sum(st == NO_GYRO for st in result.status)
    others = ", the others for their events" if n < len(result) else ""
    gap, at = gyro.longest_gap()
    gaps = (f"; their longest gap between two samples is {gap * 1e3:.4g} ms (from {at - gyro.time_shift_s:.6f} s), "
            f"over --gyro-max-gap-ms {gyro.max_gap_s * 1e3:g}" if gap > gyro.max_gap_s else "")
    return (f"--gyro: the IMU's samples cover none of the windows ({n} of {len(result)} flagged no_gyro{others}): "
            + _spans_text(gyro, result.t0_s, result.t1_s) + gaps)


def _spans_text(gyro, t0s, t1s) -> str:
    """The IMU's samples' span and the windows' (``t0s``, ``t1s``), on the camera's clock, for a message saying
    that the one covers none of the other: in microseconds, as ``cmax info`` prints a file's times (six
    significant digits printed MVSEC's ROS times of about 1.5e9 s all as 1.50612e+09, samples and windows
    alike, however far apart)."""
    a, b = float(gyro.ts[0]) - gyro.time_shift_s, float(gyro.ts[-1]) - gyro.time_shift_s
    shift = f" with timeshift_cam_imu {gyro.time_shift_s:g} s" if gyro.time_shift_s else ""
    return (f"the samples span {a:.6f} to {b:.6f} s{shift}, the windows {float(np.min(t0s)):.6f} to "
            f"{float(np.max(t1s)):.6f} s (an IMU on another clock, or times in other units?)")


def _print_contrast(source, result, flow_of) -> None:
    """With ``--figure``: how often the solved flow sharpens each window's own events (Gaussian IWE); ``flow_of(k)``
    reads window ``k``'s flow."""
    from eval.figures_solve import contrast_gains

    idx, ratios = contrast_gains(source, result, flow_of=flow_of)
    if not idx.size:
        return
    n_ok = int(np.count_nonzero(result.ok))
    of = f"{idx.size} ok windows" + (f" (spread over {n_ok})" if idx.size < n_ok else "")
    print(f"  sharper (Gaussian IWE contrast, 1 px, up) on {int(np.count_nonzero(ratios > 1.0))} of {of}: "
          f"median x{np.median(ratios):.3f}, min x{ratios.min():.3f}")


# -- evaluate -------------------------------------------------------------------------------------------

def _add_evaluate(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, metavar="D", help="MVSEC *_data.hdf5 (events, frame times)")
    p.add_argument("--gt", required=True, metavar="G",
                   help="MVSEC *_gt.hdf5, or EV-FlowNet's *_gt_flow_dist.npz")
    p.add_argument("--pred", required=True, metavar="RESULT.h5", help="result file (from cmax solve)")
    p.add_argument("--dt", required=True, type=int, choices=(1, 4),
                   help="frames per window the result was solved with")
    p.add_argument("--protocol", choices=sorted(PROTOCOLS), default="standard",
                   help="flow protocol (default standard: EE > 3 px outliers, full frame minus the hood; "
                        "evflownet: EV-FlowNet's script)")
    p.add_argument("--protocol-set", action="append", default=[], metavar="FIELD=VALUE", dest="protocol_settings",
                   help="change one setting of the --protocol preset, repeatable: a field of "
                        "eval.protocols.FlowProtocol, the value a Python literal or a bare word, e.g. "
                        "--protocol-set event_mask=uint8 (EV-FlowNet's uint8-scaled event mask), "
                        "valid_gt=both_nonzero, outlier=ee_gt_3_and_rel, 'crop=(2, 45, 256, 256)', hood_row=None; "
                        "the protocol is then "
                        "named PRESET+FIELD=VALUE... (in metrics.json and the tables) unless name=... is given")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for metrics.json and figures/")
    p.add_argument("--resume", action="store_true", help="reuse the finished windows of an earlier run")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier evaluation of other inputs in --out (refused without it)")
    p.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    p.add_argument("--method", default=None, metavar="NAME",
                   help="row label in tables (default: the result's method attribute, else its file name's stem)")
    p.add_argument("--sequence", default=None, metavar="NAME",
                   help="sequence name (default from the data file name, X_data.hdf5 -> X)")
    p.add_argument("--figures", type=int, default=3, metavar="N", help="example windows drawn (default 3)")
    p.add_argument("--all-windows", action="store_true",
                   help="score every window, not only the sequence's evaluated section")
    p.add_argument("--no-name-check", action="store_true",
                   help="accept data, GT and result whose file names give different sequences")


def _fmt(value, digits: int) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _print_pose_scores(m: dict) -> None:
    """The egomotion (ARPE, ARRE) or rotation (ARRE) line of a metrics dict (``cmax evaluate``'s metrics.json,
    ``cmax evaluate-poses``' scores)."""
    if "egomotion" in m:
        e = m["egomotion"]
        print(f"  egomotion: ARPE {_fmt(e.get('arpe_deg'), 3)} deg, ARRE {_fmt(e.get('arre_rad'), 5)} rad "
              f"({e.get('arre_norm')} norm) over {e['n_windows']} windows"
              + (f" (ARPE over {e['arpe_n_windows']}: the others have no translation)" if "arpe_n_windows" in e
                 else "")
              + (f"; medians {_fmt(e['arpe_median_deg'], 3)} deg, {_fmt(e['arre_median_rad'], 5)} rad"
                 if "arpe_median_deg" in e else ""))
    elif "rotation" in m:
        e = m["rotation"]
        print(f"  rotation: ARRE {_fmt(e.get('arre_rad'), 5)} rad ({e.get('arre_norm', 'angle')} norm) over "
              f"{e['n_windows']} windows"
              + ("; no ARPE: no window has both a predicted and a GT translation" if "arpe_n_windows" in e
                 else "")
              + (f"; median {_fmt(e['arre_median_rad'], 5)} rad" if "arre_median_rad" in e else ""))


def _protocol_with_settings(name: str, settings):
    """The ``--protocol`` preset with the ``--protocol-set FIELD=VALUE`` items applied (the last item of a field
    wins, as ``--set``'s), named ``PRESET+FIELD=VALUE...`` for the settings it changed unless ``name=`` is one of
    them (so that ``cmax tables`` does not put it beside the preset's own results); CliError naming the item for
    an unknown field or a value the protocol refuses."""
    from eval.protocols import FlowProtocol, ProtocolError, get_protocol

    base = get_protocol(name)
    if not settings:
        return name
    fields = [f.name for f in dataclasses.fields(FlowProtocol)]
    changes = {}
    for item in settings:
        field, text = _setting_item(item, "--protocol-set", "FlowProtocol", fields)
        try:
            value = ast.literal_eval(text.strip())
        except (ValueError, SyntaxError):
            value = text.strip()  # a bare word: event_mask=uint8
        if field == "name" and not isinstance(value, str):
            value = text.strip()
        changes[field] = value
    try:
        protocol = dataclasses.replace(base, **changes)
    except (ProtocolError, ValueError, TypeError) as exc:
        raise CliError(f"--protocol-set: {exc}") from exc
    if "name" not in changes:
        now, was = protocol.to_dict(), base.to_dict()
        changed = [f"{f}={str(now[f]).replace(' ', '')}" for f in fields if f != "name" and now[f] != was[f]]
        protocol = dataclasses.replace(protocol, name="+".join([name, *changed]))
    if not protocol.name.strip():
        raise CliError("--protocol-set name=...: the protocol's name must not be empty")
    return protocol


def _run_evaluate(args) -> int:
    if args.figures < 0:
        raise CliError(f"--figures must be >= 0, got {args.figures}")
    _out_folder(args.out)
    if args.resume and args.overwrite:
        raise CliError("--resume and --overwrite exclude each other")
    protocol = _protocol_with_settings(args.protocol, args.protocol_settings)
    m = evaluate_flow(args.data, args.gt, args.pred, args.dt, protocol, args.out, method=args.method,
                      sequence=args.sequence, resume=args.resume, progress=not args.no_progress,
                      section="all" if args.all_windows else "auto", figures=args.figures,
                      check_names=not args.no_name_check, overwrite=args.overwrite)
    head = f"cmax evaluate: {m['method']} on {m['sequence']}, dt = {m['dt']}, protocol {m['protocol']['name']}"
    s = m.get("sequence_metrics")
    rc = 0
    if s is not None:
        counts = {k: v for k, v in s["status_counts"].items() if k != "ok"}
        flagged = ", ".join(f"{k}: {v}" for k, v in sorted(counts.items()))
        print(f"{head}: AEE {s['aee']:.3f} px, {s['outlier_pct']:.2f} % outliers over {s['n_windows']} of "
              f"{s['n_windows_total']} windows" + (f" (flagged: {flagged})" if flagged else "")
              + (f" (the result holds {s['n_windows_total']} of the data's {s['n_data_frame_windows']} frame windows)"
                 if s.get("n_data_frame_windows", 0) > s["n_windows_total"] else "")
              + (f"; zero flow there: {s['zero_flow_aee']:.3f} px, {s['zero_flow_outlier_pct']:.2f} %"
                 if "zero_flow_aee" in s else f"; {s['zero_flow_note']}" if "zero_flow_note" in s else ""))
    else:
        counts = m["flow_not_evaluated"]["status_counts"]
        print(f"{head}: no window could be scored ("
              + (", ".join(f"{k}: {v}" for k, v in sorted(counts.items())) or "the result has no windows") + ")")
        rc = 1
    _print_pose_scores(m)
    if "depth" in m:
        print("  depth error: " + ", ".join(f"{c} m: {_fmt(v, 3)} m" for c, v in m["depth"].items())
              + (f" ({d['n_negative_pixels_scored_at_0m']} scored pixels of negative depth scored as 0 m)"
                 if (d := m.get("depth_details", {})).get("n_negative_pixels_scored_at_0m") else ""))
    if "depth_scale_aligned" in m:
        print("  depth error, median-scaled (a relative depth): "
              + ", ".join(f"{c} m: {_fmt(v, 3)} m" for c, v in m["depth_scale_aligned"].items())
              + (f" ({d['n_capped_pixels']} scored pixels capped at {d['cap_m']:g} m)"
                 if (d := m.get("depth_details", {})).get("n_capped_pixels") else ""))
    split = m.get("depth_by_rectified_region")
    if split:
        part = {k: ", ".join(f"{c} m: {_fmt(v, 3)}" for c, v in (split[k] or {}).items()) or "-"
                for k in ("inside", "beyond")}
        print(f"  depth error inside the rectified image: {part['inside']}; beyond it "
              f"({100 * split['beyond_fraction_of_raw_pixels']:.0f} % of the raw pixels): {part['beyond']}")
    n_fig = len(m["figures"])
    print(f"  -> {m['path']}" + (f" (+ {n_fig} figure{'s' if n_fig != 1 else ''})" if n_fig else ""))
    return rc


# -- tables ---------------------------------------------------------------------------------------------

def _add_tables(p: argparse.ArgumentParser) -> None:
    p.add_argument("dirs", nargs="+", metavar="DIR", help="folders holding metrics.json files (searched "
                   "recursively), or metrics.json files")
    p.add_argument("--format", choices=("markdown", "latex"), default="markdown",
                   help="the tables' format: markdown (default) or latex")
    p.add_argument("--published", action="store_true", help="add the published reference rows")
    p.add_argument("--out", default=None, metavar="FILE", help="also write the tables to FILE")
    p.add_argument("--allow-mixed-protocols", action="store_true",
                   help="tabulate results evaluated under different protocols")
    p.add_argument("--sequences", nargs="+", action=_Greedy, default=None, metavar="SEQ",
                   help="table columns instead of the paper's (e.g. simulated sequences): the flow table, and "
                        "the egomotion and depth tables where the folders hold such results")


def _run_tables(args) -> int:
    _out_file(args.out, example="tables.md")
    if args.out is not None:  # the table is made again from the folders, an evaluation's metrics.json is not
        target = Path(args.out).resolve()
        for d in map(Path, args.dirs):
            read = [d] if d.is_file() else sorted(d.rglob("metrics.json")) if d.is_dir() else []
            if any(p.resolve() == target for p in read):
                raise CliError(f"--out {args.out} is one of the metrics.json files the tables are made from; "
                               "name another file")
    from eval.tables import dsec_flow_table, find_dsec_flow_scores

    dsec = find_dsec_flow_scores(args.dirs)  # (cmax evaluate-dsec-flow --out files: a table of their own)
    if args.out is not None and any(p.resolve() == Path(args.out).resolve() for p in dsec):
        raise CliError(f"--out {args.out} is one of the DSEC score files the tables are made from; name another file")

    def dsec_only(d: Path) -> bool:  # (a score file, or a folder of them and no metrics.json)
        if d.is_file():
            return d in dsec
        return d.is_dir() and any(p.is_relative_to(d) for p in dsec) and next(d.rglob("metrics.json"), None) is None

    mvsec_dirs = [d for d in args.dirs if not dsec_only(Path(d))]
    if dsec and not mvsec_dirs:
        # (the DSEC table has no published rows, its columns are its score files' sequences, and it mixes no
        # protocols: its score files are all of DSEC's one; --allow-mixed-protocols was dropped without a word)
        for given, option in ((args.published, "--published"), (args.sequences, "--sequences"),
                              (args.allow_mixed_protocols, "--allow-mixed-protocols")):
            if given:
                raise CliError(f"{option} applies to the MVSEC tables (metrics.json files of cmax evaluate); "
                               f"{', '.join(args.dirs)} hold{'s' if len(args.dirs) == 1 else ''} only DSEC score "
                               "files (cmax evaluate-dsec-flow --out), whose table takes every sequence they score")
        text = dsec_flow_table(dsec, args.format)
        print(text, end="")
        if args.out is not None:  # (as the MVSEC tables' --out, a file replaced is said: README)
            replaced = Path(args.out).exists()
            print(f"cmax tables: -> {write_text_atomic(args.out, text)}{' (replaced)' if replaced else ''}",
                  file=sys.stderr)
        return 0
    args.dirs = mvsec_dirs
    if args.published and args.sequences:
        # (the published rows are of the paper's sequences: under other columns they were dropped without a word,
        # the caption still saying "Published rows: as reported in Zhu et al. 2019")
        from eval.tables import PUBLISHED_DEPTH, PUBLISHED_EGOMOTION, PUBLISHED_FLOW

        held = sorted({key[0] if isinstance(key, tuple) else key
                       for row in (*PUBLISHED_FLOW, *PUBLISHED_EGOMOTION, *PUBLISHED_DEPTH) for key in row.results})
        if not set(args.sequences) & set(held):
            raise CliError(f"--published adds the paper's rows, which are of {', '.join(held)}; none of them is a "
                           f"--sequences column ({', '.join(args.sequences)}): add one to --sequences, or drop "
                           "--published")
    res = load_results(args.dirs, allow_mixed_protocols=args.allow_mixed_protocols)
    found = ({seq for row in res.flow for seq, _ in row.results} | {seq for row in res.egomotion for seq in row.results}
             | {seq for row in res.depth for seq in row.results})
    if not found:
        print("cmax tables: note: no scored flow, egomotion or depth result in " + ", ".join(map(str, args.dirs))
              + " (their metrics.json have no scored windows)", file=sys.stderr)
    elif args.sequences and not set(args.sequences) & found:
        print(f"cmax tables: note: no result is for {', '.join(args.sequences)}; the results are for "
              f"{', '.join(sorted(found))}", file=sys.stderr)
    if args.sequences:
        text = results_tables(res, args.format, args.published, sequences=args.sequences)
    else:
        text = tables_from_dirs(args.dirs, args.format, args.published,
                                allow_mixed_protocols=args.allow_mixed_protocols)
    # results the columns leave out, in each table (only the flow table's were said, and only without --sequences:
    # an egomotion result of indoor_flying1 was a row of "-" under the paper's outdoor_day1)
    if not args.sequences or set(args.sequences) & found:
        for table, rows, paper in (("flow", res.flow, FLOW_SEQUENCES),
                                   ("egomotion", res.egomotion, EGOMOTION_SEQUENCES),
                                   ("depth", res.depth, DEPTH_SEQUENCES)):
            held = {key[0] if isinstance(key, tuple) else key for row in rows for key in row.results}
            other = sorted(held - set(args.sequences or paper))
            if other:
                print(f"cmax tables: note: {table} results for {', '.join(other)} are not in "
                      + ("the --sequences columns; add them there" if args.sequences
                         else "the paper's columns; show them with --sequences"), file=sys.stderr)
    if dsec:
        text += "\n" + dsec_flow_table(dsec, args.format)
    print(text, end="" if text.endswith("\n") else "\n")
    if args.out is not None:
        replaced = Path(args.out).exists()
        print(f"cmax tables: -> {write_text_atomic(args.out, text)}{' (replaced)' if replaced else ''}",
              file=sys.stderr)
    return 0


# -- simulate -------------------------------------------------------------------------------------------

def _no_file_above(path, option: str, folder: bool = False) -> None:
    """Refuse an output path below an existing file (``/etc/passwd/x``): no folder can be made there; and one whose
    nearest existing folder (``path`` itself for an output ``folder`` that exists) this user cannot write in (no
    permission, a read-only file system), said before any work and naming the option, not later as a
    "Permission denied" of a temporary file's name."""
    target = Path(path).absolute()
    for above in ([target] if folder else []) + list(target.parents):
        try:
            there = above.exists()
        except PermissionError:  # (a folder above it this user may not enter: a bare "[Errno 13] ... PATH")
            raise CliError(f"{option} {path}: cannot reach {above} (no permission to enter a folder above it); "
                           f"choose another {option}") from None
        if there:
            if not above.is_dir():
                raise CliError(f"{option} {path}: {above} is a file, so no folder can be made there")
            if not _can_write_in(above):
                why = ("its file system is mounted read-only" if read_only(above) else
                       "no permission to create files there")
                raise CliError(f"{option} {path}: cannot write in {above} ({why}); choose another {option}")
            return


def _can_write_in(folder: Path) -> bool:
    """Whether this process may create files in ``folder`` (write and search permission, by its effective ids
    where the OS tells; a read-only mount denies it too)."""
    effective = os.access in os.supports_effective_ids
    return os.access(folder, os.W_OK | os.X_OK, effective_ids=effective)


def _out_file(path, option: str = "--out", example: str = "result.h5") -> None:
    """Refuse an output file argument that names an existing folder, or lies below a file (before anything
    is written)."""
    if path is None:
        return
    if Path(path).is_dir():
        raise CliError(f"{option} {path} is a folder; name the file to write (e.g. {Path(path) / example})")
    suffix = Path(path).suffix.lower()
    if example.endswith(".h5") and suffix in _NOT_HDF5_SUFFIXES:
        raise CliError(f"{option} {path}: a result file is HDF5; name it .h5 or .hdf5 (e.g. {example}), "
                       f"not {suffix}")
    _no_file_above(path, option)


#: Suffixes of other formats, refused for a result file (HDF5) so that no file gets a name that misleads
_NOT_HDF5_SUFFIXES = frozenset({".npz", ".npy", ".json", ".csv", ".txt", ".png", ".pt", ".md", ".tex", ".yaml",
                                ".toml"})


def _out_folder(path, option: str = "--out") -> None:
    """Refuse an output folder argument that names an existing file, or lies below one."""
    if path is None:
        return
    if Path(path).exists() and not Path(path).is_dir():
        raise CliError(f"{option} {path} is a file; name a folder to write into")
    _no_file_above(path, option, folder=True)


def _refuse_in_use(out, command: str) -> None:
    """ResultInUseError (naming ``out`` and its lock's holder) where another run is writing the result ``out``
    now, checked before the refusals of an existing result or parts folder: those would tell a second run to
    ``--resume`` a run that is not unfinished but under way. Only where ``out`` or its parts exist (a run under
    way has made its parts folder); the lock is held for the check alone, the run takes it again itself."""
    if Path(out).exists() or parts_dir_for(out).exists():
        with result_lock(out, command):
            pass


def _refuse_existing(paths, overwrite: bool, command: str) -> None:
    """CliError naming the first of ``paths`` that exists, unless ``overwrite`` (``cmax solve``'s rule:
    an existing output is never replaced without ``--overwrite``)."""
    if overwrite:
        return
    for path in paths:
        if Path(path).exists():
            raise CliError(f"{path} exists; pass --overwrite to replace it (cmax {command})")


def _add_simulate(p: argparse.ArgumentParser) -> None:
    # SCENE and --out are optional for --list only (_run_simulate refuses a run without them)
    p.add_argument("scene", metavar="SCENE", nargs="?", help="scene name (cmax simulate --list); required unless "
                   "--list")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (NAME_data.hdf5, NAME_gt.hdf5, "
                   "NAME_calib/); required unless --list")
    p.add_argument("--name", default=None, metavar="N", help="sequence name (default sim_<scene>_s<seed>)")
    p.add_argument("--duration", type=float, default=4.0, metavar="S", help="seconds (default 4)")
    p.add_argument("--seed", type=int, default=0, metavar="K", help="random seed (default 0)")
    p.add_argument("--camera-scale", type=float, default=1.0, metavar="F",
                   help="scale of the cameras' resolution and intrinsics (default 1: the DAVIS 346's 346 x 260; "
                        "up to 4, and no smaller than a camera of 16 px on a side)")
    p.add_argument("--lens", choices=("pinhole", "mvsec"), default="pinhole",  # eval.simulator.lens.LENSES
                   help="pinhole (default): rectified cameras, no distortion; mvsec: MVSEC's fisheye lenses on both "
                        "cameras, the events, frames, GT flow and depth_image_raw on the raw grid, the lenses' "
                        "calibration and rectification maps in NAME_calib/ (solve with --rectify)")
    p.add_argument("--still-start", type=float, default=0.0, metavar="S",
                   help="the camera stands still for the first S seconds, then starts its motion smoothly (as "
                        "MVSEC's indoor_flying starts on the floor; default 0)")
    p.add_argument("--imu-noise", choices=("ideal", "mpu6150"), default="ideal",  # IMU_NOISE_PRESETS
                   help="the IMU's white noise: ideal (default: none) or mpu6150 (the MPU-6000 family's datasheet "
                        "densities, gyro 0.005 deg/s/sqrt(Hz), accelerometer 400 ug/sqrt(Hz); DAVIS cameras carry an "
                        "MPU-6050/6150 or MPU-9250); written to NAME_calib/imu-NAME.yaml in Kalibr's keys")
    p.add_argument("--imu-gyro-bias", type=float, nargs=3, default=None, metavar=("WX", "WY", "WZ"),
                   help="a constant bias (rad/s, the IMU's frame) added to every gyro sample (default none; at "
                        "most 10 rad/s on each axis)")
    p.add_argument("--imu-gyro-random-walk", type=float, default=0.0, metavar="S",
                   help="the gyro bias's random walk, rad/s^2/sqrt(Hz) (Kalibr's gyroscope_random_walk; default 0; "
                        "at most 1)")
    p.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)
    p.add_argument("--overwrite", action="store_true", help="replace an existing sequence of that name")
    p.add_argument("--list", action="store_true", help="list the scenes and exit")


def _imu_settings(args) -> dict:
    """The SimConfig IMU fields of ``cmax simulate``'s options (checked; empty for an ideal IMU)."""
    from eval.simulator.simulate import IMU_NOISE_PRESETS, imu_error_bound_error

    out = {} if args.imu_noise == "ideal" else dict(IMU_NOISE_PRESETS[args.imu_noise])
    if args.imu_gyro_bias is not None:
        if not all(math.isfinite(b) for b in args.imu_gyro_bias):
            raise CliError(f"--imu-gyro-bias must be three finite rad/s values, got {args.imu_gyro_bias}")
        out["gyro_bias_rad_per_s"] = tuple(float(b) for b in args.imu_gyro_bias)
    if not (math.isfinite(args.imu_gyro_random_walk) and args.imu_gyro_random_walk >= 0):
        raise CliError(f"--imu-gyro-random-walk must be a finite number >= 0, got {args.imu_gyro_random_walk}")
    # (SimConfig's bounds; checked here to name the option, before anything is simulated)
    for option, field_name, value in (("--imu-gyro-bias", "gyro_bias_rad_per_s", args.imu_gyro_bias),
                                      ("--imu-gyro-random-walk", "gyro_random_walk", args.imu_gyro_random_walk)):
        large = None if value is None else imu_error_bound_error(field_name, value)
        if large:
            raise CliError(f"{option} {large}")
    if args.imu_gyro_random_walk > 0:
        out["gyro_random_walk"] = float(args.imu_gyro_random_walk)
    return out


def _run_simulate(args) -> int:
    from eval.simulator import list_scenes, simulate
    from eval.simulator.simulate import camera_scale_error

    scenes = list(list_scenes())
    if args.list:
        print("\n".join(scenes))
        return 0
    if args.scene is None:
        raise CliError(f"SCENE is required; choose one of {scenes}")
    if args.scene not in scenes:
        raise CliError(f"unknown scene {args.scene!r}; choose one of {scenes}")
    if args.out is None:
        raise CliError("--out DIR is required")
    _out_folder(args.out)
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise CliError(f"--duration must be a positive number of seconds, got {args.duration}")
    if args.seed < 0:
        raise CliError(f"--seed must be >= 0, got {args.seed}")
    if args.name is not None and (not args.name or "/" in args.name or args.name.startswith(".")):
        raise CliError(f"--name must be a plain file name prefix, got {args.name!r}")
    if not (math.isfinite(args.camera_scale) and 0 < args.camera_scale <= 4):
        raise CliError(f"--camera-scale must be in (0, 4], got {args.camera_scale}")
    small = camera_scale_error(args.camera_scale)  # (SimConfig's check of the camera's size)
    if small:
        raise CliError(f"--camera-scale {small}")
    extra = {} if args.camera_scale == 1.0 else {"camera_scale": float(args.camera_scale)}
    if args.lens != "pinhole":
        extra["lens"] = args.lens
    extra.update(_imu_settings(args))
    if not (math.isfinite(args.still_start) and 0 <= args.still_start < args.duration):
        raise CliError(f"--still-start must be in [0, --duration), got {args.still_start}")
    if args.still_start > 0:
        extra["still_start_s"] = float(args.still_start)
    name = args.name or f"sim_{args.scene}_s{args.seed}"
    _refuse_existing([Path(args.out) / f"{name}{suffix}" for suffix in ("_data.hdf5", "_gt.hdf5", "_calib")],
                     args.overwrite, "simulate")
    try:
        paths = simulate(args.scene, args.out, name=args.name, duration_s=float(args.duration), seed=int(args.seed),
                         progress=not args.no_progress, **extra)
    except ValueError as exc:  # (a simulation in which no event fired, say)
        raise CliError(str(exc)) from exc
    counts = paths.get("num_events", {})
    imu = [f"still for {args.still_start:g} s"] if args.still_start > 0 else []
    imu += [] if args.imu_noise == "ideal" else [f"{args.imu_noise} IMU noise"]
    if args.imu_gyro_bias is not None:
        imu.append("gyro bias " + " ".join(f"{b:g}" for b in args.imu_gyro_bias) + " rad/s")
    if args.imu_gyro_random_walk > 0:
        imu.append(f"gyro random walk {args.imu_gyro_random_walk:g} rad/s^2/sqrt(Hz)")
    print(f"cmax simulate: {args.scene}, {args.duration:g} s, seed {args.seed}"
          + ("" if args.lens == "pinhole" else f", {args.lens} lenses") + "".join(f", {x}" for x in imu) + ": "
          + ", ".join(f"{side} {n} events" for side, n in counts.items()))
    for key in ("data", "gt", "calib_dir"):
        if key in paths:
            print(f"  {key}: {paths[key]}")
    return 0


# -- train / predict (learned flow; torch is imported only by these commands) ---------------------------------

def _add_train(p: argparse.ArgumentParser) -> None:
    # action="extend": a repeated option adds its files (argparse's default kept the last only, silently)
    p.add_argument("--data", required=True, nargs="+", action="extend", metavar="FILE",
                   help="MVSEC-format *_data.hdf5 file(s); the flow network also takes DSEC events.h5 files")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder (checkpoint.pt, metrics.csv)")
    p.add_argument("--config", default=None, metavar="cfg.toml",
                   help="TrainConfig fields (top level or a [train] table); default: the paper's settings at "
                        "quarter width (width = \"full\" is the paper's network), or with --resume the run's own "
                        "config.json")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR exactly")
    p.add_argument("--steps", type=int, default=None, metavar="N",
                   help="total optimiser steps, the run's from step 0 (overrides the config's steps; default: the "
                        "config's, TrainConfig's 10000 where it gives none; with --resume the run's own)")
    p.add_argument("--model", choices=("flow", "egodepth"), default="flow",
                   help="flow: the flow network (default); egodepth: the egomotion + depth network on both cameras "
                        "(EgoDepthConfig fields in --config; needs the stereo calibration)")
    p.add_argument("--calib", default=None, metavar="DIR_or_YAML",
                   help="--model egodepth: rectified stereo calibration (camchain .yaml or its folder, e.g. the "
                        "simulator's NAME_calib/); overrides the config's calib")
    p.add_argument("--teacher", nargs="+", action="extend", default=None, metavar="RESULT.h5",
                   help="one result file per --data file, no ground truth, for the config's teacher term "
                        "(teacher_weight, teacher_steps); overrides the config's teacher_files. --model flow: "
                        "`cmax solve DATA --window-events N` (the CMax solver's flows); --model egodepth: `cmax "
                        "solve DATA --method stereo-egomotion --window-events N --calib C` (its stereo depth)")
    p.add_argument("--rectify-map", nargs="+", action="extend", default=None, metavar="RECTIFY_MAP.h5",
                   help="--model flow on DSEC events.h5 files: one rectify_map.h5 per --data file (each its "
                        "sequence's, in the same order); the samples are rectified as cmax predict --rectify-map "
                        "rectifies its inputs; overrides the config's rectify_maps")
    p.add_argument("--val", nargs=2, default=None, metavar=("DATA", "GT"),
                   help="validation sequence (*_data.hdf5 and its *_gt.hdf5): AEE after every checkpoint, in "
                        "validation.csv; overrides the config's val_data / val_gt")
    p.add_argument("--export", default=None, metavar="FILE",
                   help="also write a weights-only copy of the final checkpoint to FILE (for predict / the demo)")
    p.add_argument("--init", default=None, metavar="CHECKPOINT",
                   help="--model egodepth: start a fresh run from this egodepth checkpoint's weights (overrides the "
                        "config's init_checkpoint; with reset_pose_head / train_only_pose in the config: a pose stage)")
    p.add_argument("--threads", type=int, default=None, metavar="T",
                   help="torch threads (overrides the config's threads; default: torch's, one per core). Give "
                        "concurrent runs their share: two at the default on 2 cores ran 13-22x slower")
    p.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)


def _override(config, option: str, **changes):
    """``dataclasses.replace(config, **changes)`` for a command-line override; a value the config refuses is
    said as the ``option`` the user gave (e.g. ``"--threads 100000"``), not as the config field it sets (the
    config's own message, ``TrainConfig.threads = 100000: ...``, is for a value of a config file)."""
    try:
        return dataclasses.replace(config, **changes)
    except (ValueError, TypeError) as exc:
        message = str(exc)
        for name, value in changes.items():  # the field's own check: its reason only (the option says the value)
            prefix = f"{type(config).__name__}.{name} = {value!r}: "
            if message.startswith(prefix):
                raise CliError(f"{option}: {message[len(prefix):]}") from exc
        raise CliError(f"{option}: {message}") from exc  # (another field's check, failed by the new value)


def _run_train(args) -> int:
    import json

    from learned.train import (
        CHECKPOINT_NAME,
        PATH_FIELDS,
        CheckpointError,
        TrainConfig,
        TrainingError,
        check_device,
        load_checkpoint,
        resolve_paths,
        train,
    )

    if args.steps is not None and args.steps < 1:
        raise CliError(f"--steps {args.steps}: must be >= 1 (total optimiser steps)")
    if args.threads is not None and args.threads < 1:
        raise CliError(f"--threads {args.threads}: must be >= 1 (torch threads; omit it for torch's default, one "
                       "per core)")
    _out_folder(args.out)
    _out_file(args.export, "--export", "flownet.pt")
    if args.export is not None and Path(args.export).resolve() == (Path(args.out) / CHECKPOINT_NAME).resolve():
        raise CliError(f"--export must not be the run's own checkpoint ({Path(args.out) / CHECKPOINT_NAME}): the "
                       "weights-only copy cannot be resumed")
    if args.model == "flow" and (args.calib is not None or args.init is not None):
        raise CliError(("--calib" if args.calib is not None else "--init") + " applies to --model egodepth")
    if args.model == "egodepth" and args.rectify_map is not None:
        raise CliError("--rectify-map applies to --model flow (DSEC events.h5 files); the egodepth network "
                       "rectifies with its calibration's maps (rectify = true in the --config TOML)")
    for path in args.data:  # (said here, not by the dataset class a CLI user does not know)
        if Path(path).is_dir():
            raise CliError(f"--data {path} is a folder; name its *_data.hdf5 file(s)")
        if not Path(path).is_file():
            raise CliError(f"--data {path}: no such file")
    try:
        if args.model == "egodepth":
            from learned.train_egodepth import EgoDepthConfig, load_egodepth_checkpoint, train_egodepth

            config_cls, run, load = EgoDepthConfig, train_egodepth, load_egodepth_checkpoint
        else:
            config_cls, run, load = TrainConfig, train, load_checkpoint
        own = None
        if args.resume and (Path(args.out) / CHECKPOINT_NAME).is_file():
            own = load(Path(args.out) / CHECKPOINT_NAME)  # the other network's run is named as such (--model ...)
            if args.init is not None:
                raise CliError("--init starts a new run from a checkpoint's weights; a resumed run continues from "
                               "its own checkpoint (drop --init, or start a new run folder)")
        saved = Path(args.out) / "config.json"
        if args.config is not None:
            config = config_cls.from_toml(args.config)
        elif args.resume and saved.is_file():
            try:
                config = config_cls.from_dict(json.loads(saved.read_text(encoding="utf-8")))
            except (ValueError, TypeError) as exc:
                raise CliError(f"{saved}: cannot read the run's config ({exc}); pass it again with --config "
                               "TOML") from exc
        elif own is not None:  # config.json lost: the checkpoint holds the run's config too
            print(f"cmax train: note: {saved} is missing; the run's config is taken from its checkpoint",
                  file=sys.stderr)
            config = config_cls.from_dict(own["config"])
        else:
            config = config_cls()
        source = args.config if args.config is not None else saved if args.resume and saved.is_file() else None
        if source is not None:  # (a device this machine lacks, said with the file that names it; train() says it
            try:                # without)
                check_device(config.device, config_cls.__name__)
            except ValueError as exc:
                raise CliError(f"{source}: {exc}") from exc
        if args.steps is not None:
            config = _override(config, f"--steps {args.steps}", steps=int(args.steps))
        if args.calib is not None:
            config = _override(config, f"--calib {args.calib}", calib=str(args.calib))
        if args.val is not None:
            for path in args.val:
                if not Path(path).is_file():
                    raise CliError(f"--val {path}: no such file")
            config = _override(config, f"--val {args.val[0]} {args.val[1]}", val_data=str(args.val[0]),
                               val_gt=str(args.val[1]))
        if args.threads is not None:
            config = _override(config, f"--threads {args.threads}", threads=int(args.threads))
        if args.init is not None:
            config = _override(config, f"--init {args.init}", init_checkpoint=str(args.init))
        if args.teacher is not None:
            if len(args.teacher) != len(args.data):
                raise CliError(f"--teacher needs one file per --data file ({len(args.data)}), got {len(args.teacher)}")
            config = _override(config, "--teacher " + " ".join(str(t) for t in args.teacher),
                               teacher_files=tuple(str(t) for t in args.teacher))
            weights = [n for n in ("teacher_weight", "pose_teacher_weight") if hasattr(config, n)]
            if not any(getattr(config, n) > 0 for n in weights):
                raise CliError(f"--teacher is given but the config's {' and '.join(weights)} "
                               f"{'is' if len(weights) == 1 else 'are'} 0, so the files would not be used; "
                               "set a weight > 0 in the --config TOML (e.g. teacher_weight = 1.0)")
        if args.rectify_map is not None:
            if len(args.rectify_map) != len(args.data):
                raise CliError(f"--rectify-map needs one rectify_map.h5 per --data file ({len(args.data)}), got "
                               f"{len(args.rectify_map)} (DSEC gives one per sequence: each events.h5's own, in the "
                               "order of --data)")
            for path in args.rectify_map:
                if not Path(path).is_file():
                    raise CliError(f"--rectify-map {path}: no such file")
            config = _override(config, "--rectify-map " + " ".join(str(m) for m in args.rectify_map),
                               rectify_maps=tuple(str(m) for m in args.rectify_map))
        # every file path of the config stored absolute (the CLI's, a --config TOML's relative to the
        # working directory): a run resumes from any folder
        for name in PATH_FIELDS:
            value = getattr(config, name, None)
            if value is not None:
                config = dataclasses.replace(config, **{name: resolve_paths(value) if isinstance(value, str)
                                                        else tuple(resolve_paths(value))})
        if args.export is not None:  # the copy is written over its path after training: never over an input
            inputs = [*args.data]
            for name in PATH_FIELDS:
                value = getattr(config, name, None)
                inputs += [] if value is None else [value] if isinstance(value, str) else list(value)
            export = Path(args.export).resolve()
            for path in inputs:
                if Path(path).resolve() == export:
                    raise CliError(f"--export {args.export} is an input of the run ({path}); name a new file")
            for name in ("metrics.csv", "validation.csv", "config.json"):  # (the run's own logs: the same)
                if (Path(args.out) / name).resolve() == export:
                    raise CliError(f"--export {args.export} is the run's own {name}; name a new file")
        if args.model == "flow":
            from learned.train import init_distributed_from_env

            init_distributed_from_env(config.device)  # under torchrun: join its process group
        # (the copy written while the run still holds its folder's lock: a resume started after the run lets it go
        # would otherwise replace the checkpoint before it is copied)
        s = run(config, args.data, args.out, resume=args.resume, progress=not args.no_progress, export=args.export)
    except (CheckpointError, TrainingError, ValueError, RuntimeError) as exc:
        raise CliError(str(exc)) from exc
    loss = "n/a" if s["final_loss"] is None else f"{s['final_loss']:.5g}"
    if args.resume and s["start_step"] >= config.steps:
        print(f"cmax train: note: the run is at step {s['start_step']} already, not below its {config.steps} "
              "steps: nothing to train (raise --steps to continue)", file=sys.stderr)
    print(f"cmax train: steps {s['start_step']} -> {s['steps']} in {s['seconds']:.1f} s, last loss {loss}")
    print(f"  checkpoint -> {s['checkpoint']}\n  metrics -> {s['metrics']}")
    if s.get("export") is not None:  # (under torchrun, process 0 alone writes the copy)
        print(f"  weights only -> {s['export']}")
    return 0


def _add_predict(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, metavar="C", help="checkpoint.pt of cmax train")
    p.add_argument("--data", required=True, metavar="D",
                   help="MVSEC-format *_data.hdf5; or, for the flow network with --windows, an event file (a DSEC "
                        "events.h5, an .npz, a .txt of 't x y p')")
    p.add_argument("--dt", type=int, choices=(1, 4), default=None,
                   help="MVSEC: window from grayscale frame i to i+dt (required there)")
    p.add_argument("--windows", default=None, metavar="TIMESTAMPS",
                   help="an event file's windows, lines 'from_us, to_us[, file_index]' (DSEC's forward_timestamps.txt "
                        "or a test sequence's .csv), as cmax solve --windows")
    p.add_argument("--rectify-map", default=None, metavar="RECTIFY_MAP.h5",
                   help="with --windows: rectify the events by DSEC's rectify_map.h5 first; the flow is on the "
                        "rectified image, where DSEC's GT is")
    p.add_argument("--sensor-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="an event file's sensor (default: DSEC's 480 x 640, an .npz's or .txt's own, else its "
                        "largest coordinates)")
    p.add_argument("--out", required=True, metavar="RESULT.h5", help="result file to write")
    p.add_argument("--num-events", type=int, default=None, metavar="N",
                   help="events per network input (default: the checkpoint's training N; the paper: 15000 "
                        "indoors, 30000 outdoors)")
    p.add_argument("--full-sensor", action="store_true",
                   help="run on the whole sensor (padded to a multiple of 16) instead of the central crop")
    p.add_argument("--camera", choices=("left", "right"), default="left", help="camera (default left)")
    p.add_argument("--frame-step", type=int, default=1, metavar="S",
                   help="first frames of the windows are 0, S, 2S, ... (default 1: every window; as cmax solve's)")
    p.add_argument("--model", choices=("flow", "egodepth"), default="flow",
                   help="flow: a flow-network checkpoint (default); egodepth: an egomotion + depth checkpoint "
                        "(writes angular_velocity_rad_per_s, linear_velocity [m/s], depth_m and the rigid flow; "
                        "left camera; --full-sensor: the pose from the whole sensor instead of the central crop)")
    p.add_argument("--calib", default=None, metavar="DIR_or_YAML",
                   help="--model egodepth: stereo calibration for depth (default: the checkpoint's training cameras)")
    rect = p.add_mutually_exclusive_group()
    rect.add_argument("--rectify", action="store_true", default=None,
                      help="--model egodepth: rectify the events with the calibration folder's maps first, the "
                           "outputs on the raw grid (default: as the checkpoint was trained, its rectify setting)")
    rect.add_argument("--no-rectify", action="store_false", dest="rectify",
                      help="--model egodepth: do not rectify the events, whatever the checkpoint was trained with")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--overwrite", action="store_true", help="replace an existing result")
    again.add_argument("--resume", action="store_true",
                       help="continue an interrupted run (its parts in RESULT.h5.parts/) with the same checkpoint, "
                            "data and options, or keep its finished result")
    p.add_argument("--threads", type=int, default=None, metavar="T",
                   help="torch threads for the network (default: torch's, one per core). The network's sums run in "
                        "another order on another thread count, so its outputs differ in their last bits between "
                        "machines of other core counts: give the same T to reproduce a result bit for bit")
    p.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)


@contextlib.contextmanager
def _torch_threads(threads: int | None, option: str = "--threads"):
    """torch's intra-op thread count set to ``threads`` for the block (None: left as it is), restored after."""
    if threads is None:
        yield
        return
    from learned.train import MAX_THREADS

    if not 1 <= threads <= MAX_THREADS:
        raise CliError(f"{option} {threads}: must be between 1 and {MAX_THREADS} (torch threads; this machine has "
                       f"{os.cpu_count()} cores; omit it for torch's default, one per core)")
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(int(threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _predict_event_file(args) -> int:
    """``cmax predict`` on an event file's listed windows (:func:`learned.predict.predict_events`)."""
    from learned.predict import predict_events
    from learned.train import CheckpointError

    for flag, value in (("--dt", args.dt), ("--calib", args.calib), ("--rectify", args.rectify)):
        if value is not None:
            raise CliError(f"{flag} applies to an MVSEC file; {args.data} is an event file (--windows)")
    if args.model != "flow":
        raise CliError("--model egodepth reads MVSEC files (both cameras); an event file takes the flow network")
    if args.windows is None:
        raise CliError(f"{args.data} is an event file: give its windows, --windows TIMESTAMPS (lines 'from_us, "
                       "to_us[, file_index]')")
    if args.frame_step != 1 or args.camera != "left":
        raise CliError("--frame-step and --camera apply to an MVSEC file")
    opened = argparse.Namespace(events=args.data, sensor_size=args.sensor_size, time_unit=None, window_events=None,
                                window_ms=None, windows=args.windows, dt=None, camera=None, frame_step=None)
    source, windows, input_attrs, note = _open_input(opened)
    if note:
        print(f"cmax: note: {note}", file=sys.stderr)
    rectify, rectify_attrs = None, None
    if args.rectify_map is not None:
        from eval.calibration import dsec_rectification

        rectify = dsec_rectification(args.rectify_map, source.sensor_size)  # (as cmax train --rectify-map's samples)
        rectify_attrs = {"rectify_map_file": str(Path(args.rectify_map).resolve()), "flow_grid": "rectified"}
    attrs = {"source_file": str(Path(args.data).resolve()), **input_attrs}
    try:
        path = predict_events(args.checkpoint, source, windows, args.out, source_attrs=attrs,
                              num_events=args.num_events, region="full" if args.full_sensor else "crop",
                              rectify=rectify, rectify_attrs=rectify_attrs, resume=args.resume,
                              progress=not args.no_progress)
    except (CheckpointError, ValueError) as exc:
        raise CliError(str(exc)) from exc
    finally:
        if hasattr(source, "close"):  # (a DSEC file's reader)
            source.close()
    s = summarize(read_result(path, load_flow=False))
    print(f"cmax predict: {s['windows']} windows (ok {s['ok']}, flagged {s['flagged']}) -> {path}")
    return 0


def _run_predict(args) -> int:
    with _torch_threads(args.threads):
        return _predict_command(args)


def _predict_command(args) -> int:
    from learned.predict import predict
    from learned.train import CheckpointError

    if args.num_events is not None and args.num_events < 2:
        raise CliError(f"--num-events must be >= 2, got {args.num_events}")
    if args.frame_step < 1:
        raise CliError(f"--frame-step must be >= 1, got {args.frame_step}")
    for option, value in (("--num-events", args.num_events), ("--frame-step", args.frame_step)):
        if value is not None and value >= 2 ** 63:  # (the result file's attributes are 64-bit integers)
            raise CliError(f"{option} {value}: must be below 2**63")
    if args.model == "flow" and args.calib is not None:
        raise CliError("--calib applies to --model egodepth")
    if args.model == "flow" and args.rectify is not None:
        raise CliError(("--rectify" if args.rectify else "--no-rectify") + " applies to --model egodepth")
    if args.model == "egodepth" and args.camera != "left":
        raise CliError("--model egodepth predicts for the left camera (the stereo reference)")
    if Path(args.out).resolve() in (Path(args.data).resolve(), Path(args.checkpoint).resolve()):
        raise CliError("--out must not be the --data file or the checkpoint")
    _out_file(args.out, example="pred.h5")
    if not args.resume:
        _refuse_in_use(args.out, "cmax predict")
        _refuse_existing([args.out, parts_dir_for(args.out)], args.overwrite, "predict; --resume continues or keeps "
                         "a run of the same options")
    data_path = Path(args.data)
    if data_path.suffix.lower() not in _MVSEC_SUFFIXES or is_dsec_file(data_path):
        return _predict_event_file(args)
    for flag, value in (("--windows", args.windows), ("--rectify-map", args.rectify_map),
                        ("--sensor-size", args.sensor_size)):
        if value is not None:
            raise CliError(f"{flag} applies to an event file (a DSEC events.h5, an .npz, a .txt); {args.data} is an "
                           "MVSEC file, split at its frames (--dt)")
    if args.dt is None:
        raise CliError(f"{args.data}: an MVSEC file's windows are its frames: give --dt 1|4")
    with MvsecData(args.data, args.camera) as data, warnings.catch_warnings():  # the predictors warn themselves
        warnings.simplefilter("ignore")
        _frame_windows(data, args.data, args.camera, args.dt)
        if args.num_events is not None and args.num_events > data.num_events:
            print(f"cmax: note: --num-events {args.num_events} is more than the file's {data.num_events} events: "
                  "every window's input is all of them", file=sys.stderr)
    try:
        if args.model == "egodepth":
            from learned.predict_egodepth import predict_egodepth

            path = predict_egodepth(args.checkpoint, args.data, args.dt, args.out, num_events=args.num_events,
                                    region="full" if args.full_sensor else "crop", calib=args.calib,
                                    rectify=args.rectify, resume=args.resume, frame_step=args.frame_step,
                                    progress=not args.no_progress)
        else:
            path = predict(args.checkpoint, args.data, args.dt, args.out, num_events=args.num_events,
                           region="full" if args.full_sensor else "crop", camera=args.camera,
                           resume=args.resume, frame_step=args.frame_step, progress=not args.no_progress)
    except (CheckpointError, ValueError) as exc:
        raise CliError(str(exc)) from exc
    s = summarize(read_result(path, load_flow=False))
    print(f"cmax predict: {s['windows']} windows (ok {s['ok']}, flagged {s['flagged']}) -> {path}")
    return 0


# -- baseline -----------------------------------------------------------------------------------------------

def _add_baseline(p: argparse.ArgumentParser) -> None:
    p.add_argument("--like", required=True, metavar="RESULT.h5",
                   help="result file whose windows the baseline takes (e.g. cmax predict --model egodepth)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--train-gt", nargs="+", action="extend", metavar="GT",
                     help="*_gt.hdf5 of the training sequences: their mean depth and mean camera velocity")
    src.add_argument("--train-stats", metavar="STATS.json",
                     help="those statistics as saved by --save-stats (e.g. learned/checkpoints/"
                          "egodepth_quarter_sim_training_stats.json, beside the kept network)")
    p.add_argument("--save-stats", metavar="STATS.json", default=None,
                   help="with --train-gt: also write the statistics, for --train-stats")
    p.add_argument("--calib", required=True, metavar="DIR_or_YAML",
                   help="rectified calibration of the --like result's camera (for the baseline's flow)")
    p.add_argument("--out", required=True, metavar="BASE.h5", help="result file to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing result (and --save-stats file)")


def _run_baseline(args) -> int:
    from cmax.atomic import commit_temp, discard_temp, make_temp
    from cmax.camera import CameraError, PinholeCamera
    from eval.baselines import (
        load_training_statistics,
        training_statistics,
        training_statistics_json,
        write_egodepth_baseline,
    )
    from eval.calibration import CalibrationError, is_calib_txt, read_calib_txt, read_camera
    from eval.mvsec_gt import MvsecGTError

    if Path(args.out).resolve() == Path(args.like).resolve():
        raise CliError("--out must not be the --like file")
    # an input or the result written over by another output (the result by the statistics, after it was written)
    inputs = {"--like": [args.like], "--train-gt": args.train_gt or [], "--train-stats": [args.train_stats] if
              args.train_stats else [], "--out": [args.out]}
    for option, path in (("--out", args.out), ("--save-stats", args.save_stats)):
        for other, paths in inputs.items():
            if path is not None and other != option and any(Path(path).resolve() == Path(p).resolve() for p in paths):
                raise CliError(f"{option} {path} is also the {other} file; name another file")
    _out_file(args.out, example="baseline.h5")
    _out_file(args.save_stats, "--save-stats", "stats.json")
    if args.save_stats is not None and args.train_gt is None:
        raise CliError("--save-stats needs --train-gt (the statistics are computed from the GT files)")
    _refuse_existing([args.out] + ([args.save_stats] if args.save_stats else []), args.overwrite, "baseline")
    # (its windows and settings: neither its flow nor its dense extras are read, and the baseline is written window
    # by window; the whole of both took 2.5 MB a window at 260 x 346, 5.6 GB peak for 2,169 windows)
    like = read_result(args.like, load_flow=False, lazy_extras=True)
    path = _camchain_path(args.calib)
    try:
        key = "cam1" if like.attrs.get("camera") == "right" else "cam0"
        entry = (read_calib_txt(path, like.sensor_size) if is_calib_txt(path) else read_camera(path, key))
        cam = PinholeCamera.from_calibration(_monocular_rectified(entry, "calib.txt" if is_calib_txt(path) else key))
        if args.train_gt is not None:
            stats = training_statistics(args.train_gt)
        else:
            stats = load_training_statistics(args.train_stats)
        cam.check_sensor_size(like.sensor_size)
    except (CameraError, CalibrationError) as exc:
        raise CliError(_calib_error(path, exc)) from exc
    except MvsecGTError as exc:
        raise CliError(f"{'--train-gt' if args.train_gt is not None else '--train-stats'}: {exc}") from exc
    # the statistics wait in a temporary until the result is written: a failed or killed write leaves
    # neither file (a rerun is not refused for a statistics file alone)
    # (and a Ctrl-C waits for both to be in place)
    stats_tmp = None
    try:
        if args.save_stats is not None:
            stats_tmp = make_temp(args.save_stats)
            stats_tmp.write_text(training_statistics_json(stats, args.train_gt), encoding="utf-8")
        with interrupts.deferred():
            out = write_egodepth_baseline(args.out, like, stats, cam)
            if stats_tmp is not None:
                print(f"cmax baseline: statistics -> {commit_temp(stats_tmp, args.save_stats)}")
    finally:
        discard_temp(stats_tmp)
    v = stats.mean_velocity_m_per_s
    print(f"cmax baseline: {len(like)} windows, depth {stats.mean_depth_m:.3f} m, velocity "
          f"({v[0]:.3f}, {v[1]:.3f}, {v[2]:.3f}) m/s, no rotation -> {out}")
    return 0


# -- demo ---------------------------------------------------------------------------------------------------

def _add_demo(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo_out", metavar="DIR", help="output folder (default demo_out)")
    p.add_argument("--quick", action="store_true", help="shorter simulated sequences (about 2 minutes; a fresh "
                   "checkout's first run also compiles the numba kernels, several minutes)")
    p.add_argument("--mvsec", default=None, metavar="DIR",
                   help="a real MVSEC folder (outdoor_day1, indoor_flying1-3: <seq>_data.hdf5, <seq>_gt.hdf5, "
                        "<scene>_calib/ or <seq>_calib/) instead of the simulated default")
    p.add_argument("--checkpoint", default=None, metavar="C",
                   help="flow-network checkpoint (default: the one kept in learned/checkpoints/)")
    p.add_argument("--jobs", type=int, default=2, metavar="J", help="solver worker processes (default 2)")
    p.add_argument("--all-windows", action="store_true",
                   help="score every window, not only MVSEC's evaluated sections")
    p.add_argument("--no-real", action="store_true", help="skip the bundled real DAVIS 346 recording")
    p.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)


def _run_demo(args) -> int:
    from scripts.demo import DemoError, run_demo

    _out_folder(args.out)
    try:
        run_demo(args.out, quick=args.quick, mvsec=args.mvsec, checkpoint=args.checkpoint, jobs=args.jobs,
                 progress=not args.no_progress, all_windows=args.all_windows, real=not args.no_real)
    except DemoError as exc:
        raise CliError(str(exc)) from exc
    return 0


# -- trajectory -------------------------------------------------------------------------------------------

def _add_trajectory(p: argparse.ArgumentParser) -> None:
    p.add_argument("--gt", required=True, metavar="GT", help="*_gt.hdf5 with the camera poses (davis/left/pose)")
    p.add_argument("--pred", required=True, nargs="+", action="extend", metavar="LABEL=RESULT.h5",
                   help="egomotion result files (cmax solve --method egomotion|stereo-egomotion, cmax predict "
                        "--model egodepth, cmax baseline), each as LABEL=FILE (or FILE: labelled by its name); "
                        "append :gt to rescale a monocular result's translations to the GT lengths "
                        "(LABEL=FILE:gt)")
    p.add_argument("--out", required=True, metavar="FIG.png", help="figure to write (.png)")
    p.add_argument("--title", default=None, help="figure title, before the end-point errors the title line always "
                   "gives (default: none)")
    p.add_argument("--no-name-check", action="store_true",
                   help="do not require the GT file and each result's source file to name one sequence")


def _run_trajectory(args) -> int:
    from eval.figures import FigureError
    from eval.mvsec_gt import MvsecGTError
    from eval.trajectory import result_trajectories, save_trajectories_figure

    if Path(args.out).suffix.lower() != ".png":
        raise CliError(f"--out must name a .png file, got {args.out!r}")
    _out_file(args.out, example="trajectory.png")
    results = {}
    for spec in args.pred:
        scale, path = "metric", spec
        if path.endswith(":gt"):
            path, scale = path[:-3], "gt"
        label, sep, rest = spec.partition("=")
        if not sep or Path(path).is_file():  # (a bare path: one with an '=' in it, runs/lr=1e-3/r.h5, too)
            label, rest = Path(path).stem, path
        elif rest.endswith(":gt"):
            rest = rest[:-3]
        if not label or not rest:
            raise CliError(f"--pred {spec!r}: expected LABEL=RESULT.h5")
        if label in results:
            raise CliError(f"--pred: label {label!r} given twice")
        if not Path(rest).is_file():
            raise CliError(f"--pred {spec!r}: {rest}: no such file")
        results[label] = (rest, scale)
    try:
        trajectories = result_trajectories(args.gt, results, check_names=not args.no_name_check)
        out = save_trajectories_figure(args.out, trajectories, args.title)
        for label, (gt_xyz, est, _) in trajectories.items():
            drift = float(np.linalg.norm(est[-1] - gt_xyz[-1]))
            length = float(np.sum(np.linalg.norm(np.diff(gt_xyz, axis=0), axis=1)))
            print(f"cmax trajectory: {label}: {est.shape[0]} poses, end point {drift:.3f} m from the GT "
                  f"({length:.3f} m of GT path)")
    except (FigureError, MvsecGTError, ResultFileError, ValueError) as exc:
        raise CliError(str(exc)) from exc
    print(f"cmax trajectory: -> {out}")
    return 0


# -- evaluate-poses ---------------------------------------------------------------------------------------

def _add_evaluate_poses(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pred", required=True, metavar="RESULT.h5",
                   help="an egomotion result (cmax solve --method rotation|egomotion|stereo-egomotion)")
    p.add_argument("--poses", required=True, metavar="POSES.txt",
                   help="camera poses, one per line 't tx ty tz qx qy qz qw' (TUM format, T_world_cam, quaternion "
                        "scalar last; the Event Camera Dataset's groundtruth.txt), on the events' clock")
    p.add_argument("--out", default=None, metavar="SCORES.json", help="also write the scores (per window too) as JSON")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")


def _run_evaluate_poses(args) -> int:
    from eval.poses import evaluate_poses

    _out_file(args.out, example="scores.json")
    _refuse_existing([args.out] if args.out else [], args.overwrite, "evaluate-poses")
    m = evaluate_poses(args.pred, args.poses, args.out)
    scored = (m.get("egomotion") or m.get("rotation") or {}).get("n_windows", 0)
    print(f"cmax evaluate-poses: {args.pred} against {args.poses}: {scored} of {m['n_windows_ok']} ok windows "
          f"scored ({m['n_windows']} in all)" + (f" -> {args.out}" if args.out else ""))
    _print_pose_scores(m)
    return 0 if scored else 1


# -- DSEC optical flow -------------------------------------------------------------------------------------

def _add_evaluate_dsec_flow(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pred", required=True, metavar="RESULT.h5",
                   help="a flow result on DSEC's windows and rectified grid (cmax solve EVENTS.h5 --windows "
                        "forward_timestamps.txt --rectify-map rectify_map.h5)")
    p.add_argument("--gt", required=True, metavar="FLOW_DIR",
                   help="a DSEC training sequence's flow folder (forward/NNNNNN.png and forward_timestamps.txt)")
    p.add_argument("--ok-only", action="store_true",
                   help="score only the result's ok windows (default: every GT window the result has, a flagged "
                        "one with the zero flow it holds, as a submission carries it)")
    p.add_argument("--out", default=None, metavar="SCORES.json", help="also write the scores (per window too) as JSON")
    p.add_argument("--figures", default=None, metavar="DIR",
                   help="also draw windows spread over the sequence in DIR (GT, prediction, endpoint error)")
    p.add_argument("--figure-count", type=int, default=None, metavar="N",
                   help="windows drawn with --figures (default 6)")
    p.add_argument("--sequence", default=None, metavar="NAME",
                   help="the sequence's name in the scores and cmax tables (default: the GT's sequence folder, "
                        "train_optical_flow/<NAME>/flow or <NAME>/events/left/flow)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")


def _run_evaluate_dsec_flow(args) -> int:
    from eval.dsec_flow import DsecFlowError, evaluate_dsec_flow

    _out_file(args.out, example="scores.json")
    _out_folder(args.figures, "--figures")
    if args.figure_count is not None and args.figures is None:  # (no figure was drawn, silently)
        raise CliError(f"--figure-count {args.figure_count} needs --figures DIR (the folder the windows are drawn in)")
    figure_count = 6 if args.figure_count is None else args.figure_count
    if figure_count < 0:
        raise CliError(f"--figure-count must be >= 0, got {figure_count}")
    _refuse_existing([args.out] if args.out else [], args.overwrite, "evaluate-dsec-flow")
    try:
        m = evaluate_dsec_flow(args.pred, args.gt, args.out, ok_only=args.ok_only, figures_dir=args.figures,
                               figure_count=figure_count, sequence=args.sequence)
    except DsecFlowError as exc:
        raise CliError(str(exc)) from exc
    print(f"cmax evaluate-dsec-flow: {args.pred} on {args.gt}: {m['n_scored']} of {m['n_gt_windows']} GT windows "
          f"scored" + (f" ({len(m['missing'])} not in the result)" if m["missing"] else "")
          + (f" -> {args.out}" if args.out else ""))
    for name in ("pooled", "window_mean"):
        f = m[name]
        print(f"  {name:<11}  EPE {f['epe_px']:.3f} px  1PE {f['1pe_percent']:.2f} %  2PE {f['2pe_percent']:.2f} %  "
              f"3PE {f['3pe_percent']:.2f} %  AE {f['ae_deg']:.3f} deg")
    if m.get("figures"):
        print(f"  {len(m['figures'])} figures -> {args.figures}")
    return 0


def _add_export_dsec_flow(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pred", required=True, metavar="RESULT.h5",
                   help="a flow result on the test sequence's windows (cmax solve EVENTS.h5 --windows SEQUENCE.csv "
                        "--rectify-map rectify_map.h5)")
    p.add_argument("--windows", required=True, metavar="SEQUENCE.csv",
                   help="the test sequence's timestamps (from_timestamp_us, to_timestamp_us, file_index)")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="the sequence's submission folder (DIR/<file_index>.png, DSEC's 16-bit flow PNGs)")
    p.add_argument("--overwrite", action="store_true", help="replace PNGs there already")


def _run_export_dsec_flow(args) -> int:
    from cmax.dsec import DsecFormatError, read_window_spans
    from eval.dsec_flow import DsecFlowError, write_submission

    _out_folder(args.out)
    try:
        spans = read_window_spans(args.windows)
    except DsecFormatError as exc:
        raise CliError(str(exc)) from exc
    if spans.file_index is not None:
        _refuse_existing([Path(args.out) / f"{int(i):06d}.png" for i in spans.file_index], args.overwrite,
                         "export-dsec-flow")
    try:
        done = write_submission(args.pred, args.windows, args.out)
    except DsecFlowError as exc:
        raise CliError(str(exc)) from exc
    print(f"cmax export-dsec-flow: {len(done['written'])} flow PNGs -> {done['out']}"
          + (f" ({done['flagged']} of flagged windows, with the flow the result holds for them)" if done["flagged"]
             else ""))
    return 0


# -- convert ----------------------------------------------------------------------------------------------

def _add_convert(p: argparse.ArgumentParser) -> None:
    p.add_argument("data", metavar="DATA", help="MVSEC-format *_data.hdf5 (a real one, or cmax simulate's)")
    p.add_argument("--to", required=True, choices=("ecd", "dsec"),
                   help="ecd: an Event Camera Dataset folder (events.txt, calib.txt, imu.txt, groundtruth.txt); "
                        "dsec: a DSEC events.h5")
    p.add_argument("--out", required=True, metavar="OUT",
                   help="ecd: the folder to write; dsec: the events.h5 (or a folder to write it in)")
    p.add_argument("--gt", default=None, metavar="GT",
                   help="ecd: the *_gt.hdf5 whose poses become groundtruth.txt (the left camera's); dsec (with "
                        "--calib, a camera without distortion): its flow_dist becomes DSEC's flow GT, "
                        "flow/forward/NNNNNN.png and flow/forward_timestamps.txt beside the events.h5")
    p.add_argument("--calib", default=None, metavar="DIR_or_YAML",
                   help="ecd: the calibration whose camera becomes calib.txt (radtan or no distortion); dsec: whose "
                        "rectification maps become rectify_map.h5 beside the events.h5")
    p.add_argument("--camera", choices=("left", "right"), default="left", help="the camera written (default left)")
    p.add_argument("--overwrite", action="store_true", help="replace files there already")
    p.add_argument("--no-progress", action="store_true", help=_NO_PROGRESS_HELP)


def _remove_stale_conversion(targets, written) -> list[Path]:
    """The files of the layout (``targets``; a ``flow`` folder: its ``forward/*.png`` and
    ``forward_timestamps.txt``, then the folders if empty) that a ``--overwrite`` conversion did not write
    (``written``), removed; returns what was removed."""
    written = {Path(p) for p in written}
    removed = []
    for path in map(Path, targets):
        if path.name == "flow" and path.is_dir():
            files = sorted((path / "forward").glob("*.png")) + [path / "forward_timestamps.txt"]
            stale = [f for f in files if f.is_file() and f not in written]
            if stale and not any(f in written for f in files):
                for f in stale:
                    f.unlink()
                for folder in (path / "forward", path):
                    with contextlib.suppress(OSError):  # (not empty: something of the user's)
                        folder.rmdir()
                removed.append(path)
        elif path.is_file() and path not in written:
            path.unlink()
            removed.append(path)
    return removed


def _run_convert(args) -> int:
    from eval.export import ExportError, convert

    out = Path(args.out)
    # (a file where a folder is named, or a folder where the events.h5 is, was an OSError after the whole sequence
    # was converted, or one naming neither the option nor what to do)
    if args.to == "dsec" and out.suffix.lower() in (".h5", ".hdf5"):
        _out_file(out, example="events.h5")
    else:
        _out_folder(out)
    # (every file of the layout, those this run will not write too: an earlier conversion's calib.txt or
    # rectify_map.h5 left beside the new events would be read with them)
    if args.to == "ecd":
        targets = [out / n for n in ("events.txt", "calib.txt", "imu.txt", "groundtruth.txt")]
    else:
        targets = [out / "events.h5" if out.suffix.lower() not in (".h5", ".hdf5") else out]
        targets += [targets[0].parent / "rectify_map.h5", targets[0].parent / "flow"]
    _refuse_existing(targets, args.overwrite, "convert")
    try:
        written = convert(args.data, args.to, out, gt_path=args.gt, calib=args.calib, camera=args.camera,
                          progress=not args.no_progress)
    except ExportError as exc:
        raise CliError(str(exc)) from exc
    removed = _remove_stale_conversion(targets, written) if args.overwrite else []
    if removed:
        print(f"cmax convert: removed {', '.join(str(p) for p in removed)}: an earlier conversion's, which this one "
              "does not write (it would have been read with the new events)", file=sys.stderr)
    pngs = [p for p in written if p.suffix == ".png"]  # (DSEC's flow GT: one per GT frame)
    listed = [str(p) for p in written if p.suffix != ".png"]
    if pngs:
        listed.append(f"{len(pngs)} flow PNGs in {pngs[0].parent}")
    print(f"cmax convert: {args.data} ({args.camera}) as {args.to}: " + ", ".join(listed))
    return 0


# -- the command table ------------------------------------------------------------------------------------

# -- info -----------------------------------------------------------------------------------------------

def _add_info(p: argparse.ArgumentParser) -> None:
    p.add_argument("paths", nargs="+", metavar="PATH",
                   help="event file (.npz, .txt, .txt.gz), MVSEC data or ground-truth file, result file, "
                        "checkpoint (.pt), calibration folder, camchain yaml or calib.txt, evaluation folder, training "
                        "run folder, an unfinished run's RESULT.h5.parts or evaluation's folder, a folder of "
                        "sequences, DSEC files (events.h5, rectify_map.h5, a flow folder, flow PNG or timestamp file)")
    p.add_argument("--json", action="store_true", help="print one JSON object per path instead")
    p.add_argument("--time-unit", choices=tuple(TIME_UNITS), default=None,
                   help="the unit of an event file's t (.npz, .txt), as cmax solve --time-unit (default: integers "
                        "microseconds, floating-point values seconds; the other kinds of file keep their own)")


def _run_info(args) -> int:
    import json

    from scripts.info import describe, format_info, jsonable

    failed = 0
    for path in args.paths:  # a path that cannot be described is said so, and the others still are
        try:
            facts = describe(path, args.time_unit)
        except (ValueError, KeyError, OSError) as exc:  # InfoError, and the readers' errors naming the file
            print(f"cmax: error: {' '.join(str(exc).split())}", file=sys.stderr, flush=True)
            failed += 1
            continue
        print(json.dumps(jsonable(facts)) if args.json else "\n".join(format_info(facts)), flush=True)
    return 2 if failed else 0


COMMANDS = [
    ("demo", "the main job: CMax solvers and the network side by side on simulated sequences (or --mvsec DIR)",
     _add_demo, _run_demo),
    ("solve", "per-patch optical flow or egomotion (--method) on every window of an event file", _add_solve,
     _run_solve),
    ("evaluate", "score a result file against MVSEC ground truth (metrics.json, figures)", _add_evaluate,
     _run_evaluate),
    ("evaluate-poses", "score an egomotion result against camera poses in a text file (TUM format: ARRE, ARPE)",
     _add_evaluate_poses, _run_evaluate_poses),
    ("evaluate-dsec-flow", "score a flow result on DSEC's optical-flow GT (EPE, 1PE-3PE, AE)",
     _add_evaluate_dsec_flow, _run_evaluate_dsec_flow),
    ("export-dsec-flow", "a flow result as DSEC's optical-flow submission PNGs", _add_export_dsec_flow,
     _run_export_dsec_flow),
    ("tables", "the paper's result tables from evaluation folders", _add_tables, _run_tables),
    ("convert", "an MVSEC-format sequence in another dataset's layout (the Event Camera Dataset's, DSEC's)",
     _add_convert, _run_convert),
    ("simulate", "simulate a scene with exact ground truth, in MVSEC layout", _add_simulate, _run_simulate),
    ("train", "train the flow network (or --model egodepth) without labels (checkpoints, metrics.csv, --resume)",
     _add_train, _run_train),
    ("predict", "flow (or egomotion and depth) of a trained network on an MVSEC file's frame windows (a result "
     "file)", _add_predict, _run_predict),
    ("baseline", "constant-depth / zero-rotation / mean-translation baseline on a result's windows",
     _add_baseline, _run_baseline),
    ("trajectory", "trajectories from concatenated window poses (GT and egomotion results) in one figure",
     _add_trajectory, _run_trajectory),
    ("info", "what a file or folder of this toolkit holds (events, MVSEC data / GT, results, checkpoints, ...)",
     _add_info, _run_info),
]
"""``(name, one-line help, add_arguments(parser), run(args) -> exit status)`` of each subcommand."""


class _Forms(str):
    """The metavar of an ``nargs="+"`` option that takes one of a few forms (``--gyro-bias``'s ``WX WY WZ |
    auto | still T0 T1``): the help prints it once, as it is (argparse's own ``M [M ...]`` would repeat it)."""


class _HelpFormatter(argparse.HelpFormatter):
    """argparse's help, with a :class:`_Forms` metavar printed once."""

    def _format_args(self, action, default_metavar):
        if isinstance(action.metavar, _Forms):
            return str(action.metavar)
        return super()._format_args(action, default_metavar)


class _Greedy(argparse.Action):
    """``store`` for an ``nargs="+"`` option that remembers on the parser what it took: it takes every value after
    it, a positional argument too, and :class:`_Parser` then says so."""

    def __call__(self, parser, namespace, values, option_string=None):
        parser.greedy_taken = (option_string, list(values))
        setattr(namespace, self.dest, values)


class _Parser(argparse.ArgumentParser):
    """A subcommand's parser: a missing positional argument after a :class:`_Greedy` option took values is named
    with that option (``cmax solve --gyro-bias auto DATA`` was told only that EVENTS is required)."""

    greedy_taken = None

    def error(self, message):
        if self.greedy_taken is not None and message.startswith("the following arguments are required"):
            option, values = self.greedy_taken
            message += (f" ({option} took every value after it, {' '.join(values)}: give the positional "
                        f"arguments before {option}, or another option after its values)")
        super().error(message)


def build_parser() -> argparse.ArgumentParser:
    """The ``cmax`` argument parser with one subparser per entry of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(prog="cmax", description="Motion estimation from event cameras by "
                                     "motion compensation (contrast maximisation).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands", parser_class=_Parser)
    for name, help_text, add_arguments, run in COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=_HelpFormatter)
        add_arguments(p)
        p.set_defaults(run=run)
    return parser


#: what an interrupted command leaves, by command
_INTERRUPTED = {
    "solve": "finished windows are kept, run again with --resume to continue",
    "evaluate": "finished windows are kept, run again with --resume to continue",
    "predict": "finished windows are kept, run again with --resume to continue",
    "train": "the run's checkpoint is kept (of the step under way at the first Ctrl-C or SIGTERM; after a second "
             "one, the last of every checkpoint_every steps), run again with --resume to continue from it",
    "demo": "the simulated sequences finished so far are cached; a rerun redoes the results",
    None: "nothing was written (the output is written whole, at the end)",
}




def _disk_full_kept(args) -> str:
    """What a command stopped by a full disk left and how to go on: as after an interrupt, but a training run
    keeps its last periodic checkpoint (not one of the step under way)."""
    if args.command == "train":
        if not (Path(args.out) / "checkpoint.pt").is_file():
            return "no checkpoint was written yet: run again without --resume once there is room"
        return "the run's last checkpoint is kept, run again with --resume once there is room to continue from it"
    if args.command in ("solve", "evaluate", "predict"):
        return "finished windows are kept, run again with --resume once there is room to continue"
    if args.command == "demo":
        return "the simulated sequences finished so far are cached; rerun once there is room"
    return "nothing was written; run again once there is room"


def _out_of_memory_kept(args, what: str = "") -> str:
    """What a command stopped by a MemoryError left and how to go on. A resume continues only the same windows
    and settings (``--resume`` refuses others), so with it only the memory may change; less work at once (fewer
    events per window, a smaller batch) is a new run. ``what``: the error's own words, printed before this; a
    training step's MemoryError already says that the last good checkpoint is kept (``learned.train``), which
    this then does not say again (the message said "checkpoint is kept" twice)."""
    if args.command == "train":
        if not (Path(args.out) / "checkpoint.pt").is_file():
            return ("no checkpoint was written yet: run again without --resume with more memory free, or with a "
                    "smaller batch_size or num_events (--config)")
        resume = ("run again with --resume with more memory free (num_workers may change on a resume) to continue "
                  "from {}; a smaller batch_size or num_events is a new run, in another run folder")
        if "checkpoint is kept" in what:  # (a training step's MemoryError, which names the checkpoint)
            return resume.format("that checkpoint")
        return "the run's last checkpoint is kept, " + resume.format("it")
    if args.command == "solve":
        return ("finished windows are kept, run again with --resume with more memory free or fewer --jobs to "
                "continue; other windows (fewer events per window, a shorter --window-ms) are a new run "
                "(--overwrite)")
    if args.command in ("evaluate", "predict"):
        return "finished windows are kept, run again with --resume with more memory free to continue"
    if args.command == "demo":
        return ("the simulated sequences finished so far are cached; rerun with more memory free or fewer --jobs "
                "(--quick: shorter sequences)")
    return ("nothing was written; run again with less to hold at once (a shorter sequence, fewer events) or more "
            "memory free")


def _interrupted(args) -> str:
    """What the interrupted command left (:data:`_INTERRUPTED`; a run stopped before its first checkpoint
    has none to resume)."""
    if args.command == "train" and not (Path(args.out) / "checkpoint.pt").is_file():
        return "no checkpoint was written yet: run again without --resume"
    return _INTERRUPTED.get(args.command, _INTERRUPTED[None])


def _stopped(args) -> int:
    """Say that a Ctrl-C (status 130) or a SIGTERM (``kill``, a batch system's time limit: status 143, 128 + 15,
    the shell's status of a process it ended) stopped the command, and what it left (:func:`_interrupted`)."""
    if interrupts.last_signal() == signal.SIGTERM:
        print(f"cmax: terminated (SIGTERM); {_interrupted(args)}", file=sys.stderr)
        return 128 + signal.SIGTERM
    print(f"cmax: interrupted; {_interrupted(args)}", file=sys.stderr)
    return 130


def _format_warning(message, category, filename, lineno, line=None) -> str:
    """A warning as the command line prints it: ``cmax: warning: ...`` on one line, without the source
    file and line of the code that raised it."""
    return f"cmax: warning: {' '.join(str(message).split())}\n"


#: Python's own printing of a warning (``warnings._showwarnmsg_impl``), as the module has it before a recording
#: ``catch_warnings`` (pytest's, ``pytest.warns``) or an application embedding cmax replaces it
_PYTHON_SHOWWARNMSG = getattr(warnings, "_showwarnmsg_impl", None)


def _warnings_printed_by_python() -> bool:
    """Whether warnings are printed by Python's own code now (neither recorded nor handled by a ``showwarning`` of
    someone else's): only then does :func:`main` print them itself, through :func:`_show_warning`."""
    return (_PYTHON_SHOWWARNMSG is not None and getattr(warnings, "_showwarnmsg_impl", None) is _PYTHON_SHOWWARNMSG
            and warnings.showwarning is getattr(warnings, "_showwarning_orig", None))


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Print a warning (as :func:`_format_warning` says) on stderr through tqdm, which takes a progress bar
    drawn there off its line first and draws it again below: printed as it was, a warning raised while a bar
    was drawn (a window's, during ``cmax solve`` or ``cmax evaluate``) went on the bar's own line, after its text."""
    text = warnings.formatwarning(message, category, filename, lineno, line)
    if file is not None and file is not sys.stderr:
        file.write(text)
        return
    from tqdm import tqdm

    tqdm.write(text.rstrip("\n"), file=sys.stderr)


_NO_PROGRESS_HELP = ("no progress bars (default: drawn where stderr is a terminal only; CMAX_PROGRESS=1 draws them "
                     "anywhere, CMAX_PROGRESS=0 nowhere)")


def _progress_wanted() -> bool:
    """Progress bars by default only where stderr is a terminal; ``CMAX_PROGRESS=1`` keeps them elsewhere
    (``0``: never)."""
    forced = os.environ.get("CMAX_PROGRESS", "").strip().lower()
    if forced in ("1", "true", "yes", "on"):
        return True
    if forced in ("0", "false", "no", "off"):
        return False
    if forced:
        print(f"cmax: warning: CMAX_PROGRESS={forced!r} is not 1 or 0 (true/false, yes/no, on/off): ignored",
              file=sys.stderr)
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # a replaced or closed stream
        return False


def main(argv: list[str] | None = None, *, nested: bool = False) -> int:
    """Run ``cmax`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status. ``nested``: run as a
    step of another command (``cmax demo``), which says itself what an interrupt leaves: KeyboardInterrupt
    propagates, without this command's message."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "run", None) is None:
        parser.print_help(sys.stderr)
        return 2
    if getattr(args, "no_progress", True) is False and not _progress_wanted():
        args.no_progress = True  # stderr is a log file or a pipe: the bars' carriage-return frames would fill it
    default_format, default_show = warnings.formatwarning, warnings.showwarning
    warnings.formatwarning = _format_warning
    if _warnings_printed_by_python():
        warnings.showwarning = _show_warning
    try:
        with contextlib.nullcontext() if nested else interrupts.recording():
            return int(args.run(args))
    except BrokenPipeError:
        # the reader of our output went away (``cmax ... | head``): stop quietly, as other tools do; the
        # interpreter's final flush of stdout would fail again, so point stdout at devnull first
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):  # stdout is not a file descriptor (captured in tests)
            pass
        return 141  # 128 + SIGPIPE, the shell's status for a process killed by a broken pipe
    except (CliError, *_INPUT_ERRORS) as exc:
        message = " ".join(str(exc).split()) or type(exc).__name__
        if isinstance(exc, OSError) and exc.errno in DISK_FULL and not nested:  # (a demo step: the demo's words)
            message += f" (not enough disk space); {_disk_full_kept(args)}"
        print(f"cmax: error: {message}", file=sys.stderr)
        return 2
    except MemoryError as exc:
        if nested:
            raise
        what = " ".join(str(exc).split()) or "an allocation failed"
        print(f"cmax: error: out of memory ({what}); {_out_of_memory_kept(args, what)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if nested:
            raise
        return _stopped(args)
    except Exception as exc:
        if not interrupts.carries(exc):  # a bug: the traceback is what a report needs
            raise
        if nested:  # a Ctrl-C inside a compiled kernel, come back as the SystemError it was turned into
            raise KeyboardInterrupt from exc
        return _stopped(args)
    finally:
        warnings.formatwarning, warnings.showwarning = default_format, default_show


if __name__ == "__main__":
    sys.exit(main())
