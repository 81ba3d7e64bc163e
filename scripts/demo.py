"""``cmax demo``: the main job end to end, the CMax solvers and the network side by side.

On the embedded default (no download), for each demo sequence (a small simulated ``indoor_flying`` and
``outdoor_driving`` sequence, MVSEC layout with exact ground truth, simulated once and then reused from
``OUT/cache/``):

1. ``cmax solve`` per-patch flow on the frame windows, dt = 1 (on the 15,000 events centred on each
   window, ``--min-window-events``) and dt = 4;
2. ``cmax solve --method egomotion`` (angular and linear velocity, per-patch depth), dt = 4, and, where
   the data file holds the right camera's events, ``--method stereo-egomotion`` (metric depth and
   velocity), dt = 4;
3. ``cmax predict`` the flow network (the checkpoint kept in the repository, trained by ``cmax train``:
   see ``learned/checkpoints/README.md``), dt = 1 and dt = 4, on the 30,000 events centred on each
   window (15,000 for indoor dt = 1, as the paper evaluates);
4. ``cmax evaluate`` every result file against the ground truth (standard protocol), and a zero-flow
   result of the same windows as the reference row, then the tables
   (flow dt = 1 and dt = 4: AEE and % outlier; egomotion: ARPE / ARRE; depth error at 10 / 20 / 30 m)
   printed and written as ``OUT/tables.md`` and ``OUT/tables.tex``, and a side-by-side flow figure per
   sequence and dt (``OUT/figures/<seq>_dt<dt>_comparison.png``);
5. the egomotion + depth network (``learned/checkpoints/egodepth_quarter_sim.pt``) on a held-out
   half-scale drive (:data:`EGODEPTH_SEQUENCES`, the scale it was trained at), dt = 1, beside the
   classical stereo solver (``cmax solve --method stereo-egomotion --min-window-events 15000``) and
   ``cmax baseline``'s
   mean-depth / mean-velocity baseline (from the training statistics kept beside the checkpoint); its
   column in the three tables;
6. ``cmax solve`` on the bundled real DAVIS 346 recording (no ground truth; 30 ms windows, each solved
   on the 2,000 events centred on it): the loss reduction and a figure of the images of warped events
   before / after.

Every step is one ``cmax`` subcommand run in-process (:func:`scripts.cli.main`), so the tables are what
``cmax evaluate`` computes (the baseline is ``cmax baseline --train-stats`` on the statistics kept
beside the checkpoint, as the demo does not simulate the training drives). ``--quick`` runs shorter
sequences (1 s, 0.8 s and 1 s instead of 4 s, 3 s and 3 s).
``--mvsec DIR`` runs steps 1-4 on a real MVSEC folder instead (``outdoor_day1``,
``indoor_flying1``-``3``: ``<seq>_data.hdf5``, ``<seq>_gt.hdf5`` and the calibration folder
``<scene>_calib/`` or ``<seq>_calib/`` holding ``camchain-*.yaml`` for the egomotion solver), with a
message naming whatever is missing; the tables' note names each sequence's evaluated section (and the part of
it that files ending inside it hold), or says ``--all-windows`` scored every window.

Results go under ``OUT/runs/<seq>/`` (result files) and ``OUT/eval/<seq>/<k>_<method>_dt<dt>/`` (``metrics.json``
and figures). A rerun recomputes them from the cached sequences; the solvers, the network and the
evaluation are deterministic, so the numbers are identical.
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import sys
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

__all__ = ["DEMO_SEQUENCES", "EGODEPTH_SEQUENCES", "MVSEC_SEQUENCES", "DemoError", "DemoSequence", "default_checkpoint",
           "default_egodepth_checkpoint", "run_demo"]

REPO_ROOT = Path(__file__).resolve().parents[1]


def _bundled_recording(name: str = "davis346_sample.npz") -> Path:
    """The real recording the demo solves: the installed package's copy (``scripts/demo_data/``, which
    pyproject.toml fills from the repository's ``tests/data/``), else the repository's own (a source checkout, an
    editable install); the installed path where neither is there (the demo then notes it and skips the step)."""
    installed = Path(__file__).resolve().parent / "demo_data" / name
    in_repo = REPO_ROOT / "tests" / "data" / name
    return in_repo if not installed.is_file() and in_repo.is_file() else installed


REAL_RECORDING = _bundled_recording()
CACHE_FORMAT = 1

METHOD_PATCH = "CMax patch flow"
METHOD_EGO = "CMax egomotion"
METHOD_STEREO = "CMax stereo egomotion"
METHOD_NET = "network (EV-FlowNet quarter)"
METHOD_ZERO = "zero flow (reference)"
METHOD_EGODEPTH = "network (egomotion + depth, quarter)"
METHOD_BASELINE = "baseline (mean training depth and velocity)"

#: The tables' row order: evaluation folders are ``<slug>_dt<k>``, sorted.
_SLUGS = {METHOD_ZERO: "0_zero", METHOD_BASELINE: "0_baseline", METHOD_PATCH: "1_patch", METHOD_EGO: "2_egomotion",
          METHOD_STEREO: "2_stereo", METHOD_NET: "3_network", METHOD_EGODEPTH: "4_egodepth"}


class DemoError(ValueError):
    """The demo cannot run (missing input, a failed step); the message names the problem."""


@dataclass(frozen=True)
class DemoSequence:
    """A simulated demo sequence: ``cmax simulate SCENE --seed SEED --duration DURATION_S --name NAME``
    (``--camera-scale`` when not 1)."""

    scene: str
    seed: int
    duration_s: float
    name: str
    camera_scale: float = 1.0


DEMO_SEQUENCES = {
    "full": (DemoSequence("indoor_flying", 1, 4.0, "sim_indoor_flying"),
             DemoSequence("outdoor_driving", 1, 3.0, "sim_outdoor_driving")),
    "quick": (DemoSequence("indoor_flying", 1, 1.0, "sim_indoor_flying"),
              DemoSequence("outdoor_driving", 1, 0.8, "sim_outdoor_driving")),
}
"""The embedded default: the sequences of the full demo and of ``--quick``."""

EGODEPTH_SEQUENCES = {
    "full": DemoSequence("outdoor_driving", 23, 3.0, "sim_outdoor_driving_half", 0.5),
    "quick": DemoSequence("outdoor_driving", 23, 1.0, "sim_outdoor_driving_half", 0.5),
}
"""The egomotion + depth network's sequence: a half-scale drive, as the kept checkpoint's training drives
(seeds 20-22; learned/checkpoints/README.md), held out from them."""

MVSEC_SEQUENCES = ("outdoor_day1", "indoor_flying1", "indoor_flying2", "indoor_flying3")
"""The sequences ``--mvsec`` evaluates (those of the paper's flow table)."""


def default_checkpoint() -> Path:
    """The flow-network checkpoint kept in the repository (``learned/checkpoints/``)."""
    import learned

    return Path(learned.__file__).resolve().parent / "checkpoints" / "flownet_quarter_sim.pt"


def default_egodepth_checkpoint() -> Path:
    """The egomotion + depth network kept in the repository, beside its training statistics
    (``egodepth_quarter_sim_training_stats.json``: the baseline's mean depth and velocity)."""
    return default_checkpoint().with_name("egodepth_quarter_sim.pt")


def _say(message: str) -> None:
    print(message, flush=True)


def _cmax(args: list[str], what: str, allowed: tuple[int, ...] = (0,)) -> int:
    """Run one ``cmax`` subcommand in-process; returns its exit status, one of ``allowed``; another raises
    :class:`DemoError`; an interrupt propagates without the subcommand's message (the demo's own says what
    is kept)."""
    from scripts.cli import main

    _say("$ cmax " + shlex.join(args))
    rc = main(args, nested=True)
    if rc not in allowed:
        raise DemoError(f"{what} failed (cmax {args[0]} exited with status {rc}; its message is above)")
    return rc


def _cached_sequence(seq: DemoSequence, cache: Path, progress: bool) -> dict:
    """Paths of ``seq``'s simulated files under ``cache``, simulating it first unless a matching copy
    exists (its ``manifest.json`` records the simulation's parameters). Written to a temporary folder
    and renamed, so an interrupted simulation leaves no half-written cache."""
    folder = cache / seq.name
    want = {"format": CACHE_FORMAT, **asdict(seq)}
    paths = {"data": folder / f"{seq.name}_data.hdf5", "gt": folder / f"{seq.name}_gt.hdf5",
             "calib": folder / f"{seq.name}_calib"}
    manifest = folder / "manifest.json"
    if manifest.is_file() and all(p.exists() for p in paths.values()):
        try:
            if json.loads(manifest.read_text(encoding="utf-8")) == want:
                _say(f"  {seq.name}: reusing the cached simulation in {folder}")
                return paths
        except (OSError, json.JSONDecodeError):
            pass  # unreadable manifest: simulate again
    tmp = cache / f".tmp-{seq.name}"
    shutil.rmtree(tmp, ignore_errors=True)
    args = ["simulate", seq.scene, "--out", str(tmp), "--name", seq.name, "--seed", str(seq.seed),
            "--duration", f"{seq.duration_s:g}"] + ([] if progress else ["--no-progress"])
    if seq.camera_scale != 1.0:
        args += ["--camera-scale", f"{seq.camera_scale:g}"]
    _cmax(args, f"simulating {seq.name}")
    (tmp / "manifest.json").write_text(json.dumps(want, indent=2) + "\n", encoding="utf-8")
    shutil.rmtree(folder, ignore_errors=True)
    tmp.rename(folder)
    return paths


def _sequence_problem(name: str, paths: dict, all_windows: bool) -> str | None:
    """Why a sequence's files cannot give a table row (unreadable data or GT, no frame windows, or an evaluated
    section outside its events), checked before anything is solved; None when they can. Records the evaluated
    section as ``paths["section"]`` (``(t_start, t_end)`` s; None with ``all_windows``) and what the tables
    say of it as ``paths["section_said"]``; a note where the files end inside it (only that part is scored)."""
    import numpy as np

    from cmax.mvsec import MvsecData
    from eval.mvsec_gt import MvsecGT
    from eval.protocols import EVALUATED_SECTIONS, ProtocolError, section_time_range

    try:
        with MvsecData(paths["data"]) as d:
            n = d.num_events
            if n == 0:
                return f"{paths['data']}: davis/left/events holds no events"
            first, last = float(d.events_array(0, 1)[0, 2]), float(d.events_array(n - 1, n)[0, 2])
            with warnings.catch_warnings():  # the frame windows the solvers take (their own reading warns, once)
                warnings.simplefilter("ignore")
                try:
                    windows = d.frame_windows(4)
                except ValueError as exc:
                    return f"{exc} (the solvers' frame windows)"
            if not windows:
                return (f"{paths['data']}: davis/left/image_raw_ts holds {d.image_ts.shape[0]} grayscale frames, "
                        "fewer than the 5 of a dt = 4 window")
        with MvsecGT(paths["gt"]) as gt:
            gt_ts = np.asarray(gt.flow_dist_ts, dtype=np.float64)
            absent = [] if gt.has("pose") else [("davis/left/pose", "egomotion")]
            if not any(gt.has(k) for k in ("depth_image_raw", "depth_image_rect")):
                absent.append(("davis/left/depth_image_raw or depth_image_rect", "depth"))
    except (OSError, ValueError) as exc:  # the readers' format errors are ValueErrors naming file and key
        return str(exc)
    paths["section"] = None
    if not (all_windows or name not in EVALUATED_SECTIONS):
        hint = "cmax demo --all-windows scores every window instead"
        try:
            t0, t1 = section_time_range(name, first_event_t_s=first, gt_ts=gt_ts)
        except ProtocolError as exc:
            return f"{paths['gt']}: {exc}; {hint}"
        if not (t0 < last and t1 > first):
            return (f"its evaluated section, [{t0:.3f}, {t1:.3f}] s, lies outside its events, [{first:.3f}, "
                    f"{last:.3f}] s; {hint}")
        paths["section"] = (t0, t1)
        paths["section_said"], cut = _section_said(EVALUATED_SECTIONS[name], (t0, t1), first, last, gt_ts)
        if cut:
            _say(f"cmax demo: note: {name}: {cut}")
    for key, table in absent:  # a sequence that is scored, without some of the tables
        _say(f"cmax demo: note: {paths['gt']}: no {key}, so {name} has no row in the {table} table")
    return None


def _section_said(section, times: tuple[float, float], first: float, last: float, gt_ts) -> tuple[str, str]:
    """``(what the tables say of a sequence's evaluated section, why only part of it is scored or "")``:
    ``section`` (an :class:`eval.protocols.EvaluatedSection`) at ``times`` (absolute s), on files whose
    events span ``first``-``last`` s and whose GT flow ends at ``gt_ts[-1]``."""
    def after(t: float) -> str:  # seconds after the first event (round(-1e-6, 2) + 0.0: "0.00", not "-0.00")
        return f"{round(t - first, 2) + 0.0:.2f}"

    t0, t1 = times
    span = f"{after(t0)}-{after(t1)} s after its first event"
    if section.kind == "gt_frames":
        # a stop past the GT's last frame is clipped to it by section_time_range: t1 is then the files' end
        past = section.stop is not None and section.stop > len(gt_ts) - 1
        stop = "" if section.stop is None else f"{section.stop:g}"
        said = f"GT frames {section.start:g}:{stop} ({f'from {after(t0)} s after its first event' if past else span})"
    else:
        said, past = span, False
    held0, held1 = max(t0, first), min(t1, last, float(gt_ts[-1]))
    if not (past or held1 < t1 - 1e-3 or held0 > t0 + 1e-3):  # (within a millisecond: the GT's stamps and
        return f"{section.sequence} {said}", ""                # the events' are not the same clock ticks)
    held = f"{after(held0)}-{after(held1)} s after its first event"
    cut = (f"its evaluated section is {said}, but its files end inside it (events at {after(last)} s, GT flow "
           f"at {after(float(gt_ts[-1]))} s after its first event): only {held} is scored")
    return f"{section.sequence} {said}, of which its files hold only {held}", cut


def _mvsec_inputs(root: Path, all_windows: bool = False) -> list[tuple[str, dict]]:
    """The MVSEC sequences present under ``root`` with their files; DemoError naming what is missing
    when none is complete, a note for each incomplete one. Each sequence's data, GT, evaluated section
    and calibration are checked here, before anything is solved."""
    from eval.calibration import (
        CalibrationError,
        calibration_maps,
        computed_rectification_maps,
        find_camchain,
        has_calibration_maps,
        read_camchain,
    )

    if not root.is_dir():
        raise DemoError(f"--mvsec {root}: " + ("not a folder" if root.exists() else "no such folder"))
    found, missing = [], []
    for name in MVSEC_SEQUENCES:
        scene = re.sub(r"\d+$", "", name)
        paths = {"data": root / f"{name}_data.hdf5", "gt": root / f"{name}_gt.hdf5"}
        calib = [root / f"{scene}_calib", root / f"{name}_calib"]
        paths["calib"] = next((c for c in calib if c.is_dir()), None)
        lacking = [str(p.name) for k, p in paths.items() if k != "calib" and not p.is_file()]
        if lacking:
            missing.append(f"{name} (missing {', '.join(lacking)})")
            continue
        problem = _sequence_problem(name, paths, all_windows)
        if problem is not None:
            missing.append(f"{name} ({problem})")
            continue
        if paths["calib"] is None:
            _say(f"cmax demo: note: {name}: no calibration folder ({calib[0].name}/ or {calib[1].name}/ with "
                 "camchain-*.yaml); the egomotion solver is skipped for it")
        else:
            try:
                camchain = find_camchain(paths["calib"])
                with warnings.catch_warnings():  # the solver's own reading warns, once
                    warnings.simplefilter("ignore")
                    stereo = read_camchain(camchain)  # a file that does not parse is found here, before any solve
            except (CalibrationError, ValueError, OSError) as exc:
                where = "" if str(paths["calib"]) in str(exc) else f"{paths['calib']}: "
                _say(f"cmax demo: note: {name}: {where}{exc}; the egomotion solver is skipped for it")
                paths["calib"] = None
            else:
                # a real camera's lens: the egomotion solvers run on rectified events (cmax solve --rectify), with
                # the folder's maps or, where it holds no map file, maps computed from the calibration (raw
                # fisheye pixels modelled with the rectified camera gave a far worse motion)
                try:
                    if has_calibration_maps(camchain):
                        calibration_maps(camchain, need_right=True)
                    else:
                        for key, cam in (("cam0", stereo.left), ("cam1", stereo.right)):
                            computed_rectification_maps(cam, key)
                        _say(f"cmax demo: note: {name}: {paths['calib']} holds no rectification maps; the egomotion "
                             "solvers rectify its events with maps computed from the calibration")
                    paths["rectify"] = True
                except CalibrationError as exc:
                    _say(f"cmax demo: note: {name}: {exc}; the egomotion solvers model its raw pixels with the "
                         "rectified camera (no --rectify)")
        found.append((name, paths))
    if missing and found:
        _say("cmax demo: note: skipping " + "; ".join(missing))
    if not found:
        raise DemoError(f"--mvsec {root}: none of {', '.join(MVSEC_SEQUENCES)} is complete: " + "; ".join(missing)
                        + " (each needs <seq>_data.hdf5 and <seq>_gt.hdf5; README.md, `cmax demo --mvsec`)")
    return found


def _zero_result(like: Path, out: Path) -> Path:
    """A result file of zero flow on the windows of the result file ``like`` (the reference row: what
    a method that does nothing scores)."""
    import numpy as np

    from cmax.result_file import ResultWriter, WindowRecord, read_result

    src = read_result(like, load_flow=False)
    zero = np.zeros((2, *src.sensor_size), dtype=np.float32)
    attrs = {k: v for k, v in src.attrs.items() if k in ("source_file", "camera", "input_format", "windowing",
                                                          "dt_frames", "frame_step")}
    attrs["method"] = "zero_flow"
    with ResultWriter(out, len(src), src.sensor_size, attrs) as writer:
        for k in range(len(src)):
            i0 = -1 if src.event_i0 is None else int(src.event_i0[k])
            i1 = -1 if src.event_i1 is None else int(src.event_i1[k])
            writer.write(k, WindowRecord(t0_s=float(src.t0_s[k]), t1_s=float(src.t1_s[k]), flow_px_per_s=zero,
                                         loss_before=float("nan"), loss_after=float("nan"), seconds=0.0,
                                         iterations=0, num_events=int(src.num_events[k]), status="ok",
                                         event_i0=i0, event_i1=i1))
    return out


def _evaluate(name: str, paths: dict, pred: Path, dt: int, method: str, folder: Path, progress: bool,
              all_windows: bool, figures: int) -> None:
    args = ["evaluate", "--data", str(paths["data"]), "--gt", str(paths["gt"]), "--pred", str(pred), "--dt", str(dt),
            "--out", str(folder), "--method", method, "--sequence", name, "--figures", str(figures)]
    args += ([] if progress else ["--no-progress"]) + (["--all-windows"] if all_windows else [])
    shutil.rmtree(folder, ignore_errors=True)
    # status 1: no window could be scored (none in the evaluated section, or every one there flagged by the
    # method); its metrics.json says which, and the method's cells stay empty rather than the demo failing
    if _cmax(args, f"evaluating {method} on {name}, dt = {dt}", allowed=(0, 1)) == 1:
        _say(f"cmax demo: note: {method} on {name}, dt = {dt}: no window could be scored (the statuses are above "
             f"and in {folder / 'metrics.json'}); its cells in the tables are empty")


def _runs_folder(out: Path, name: str, paths: dict, progress: bool) -> tuple[Path, list[str], str]:
    """``(OUT/runs/<name>/ (created), the progress flag for subcommands, the data file)`` of a sequence."""
    runs = out / "runs" / name
    runs.mkdir(parents=True, exist_ok=True)
    return runs, ([] if progress else ["--no-progress"]), str(paths["data"])


def _evaluate_all(name: str, paths: dict, results: dict, out: Path, progress: bool, all_windows: bool,
                  figures: int) -> None:
    """``cmax evaluate`` every result of ``results`` ({(method, dt): file}) into ``OUT/eval/<name>/<slug>_dt<k>``."""
    for (method, dt), pred in results.items():
        _evaluate(name, paths, pred, dt, method, out / "eval" / name / f"{_SLUGS[method]}_dt{dt}", progress,
                  all_windows, figures)


def _run_sequence(name: str, paths: dict, out: Path, checkpoint: Path, jobs: int, progress: bool,
                  all_windows: bool, figures: int) -> dict:
    """Solve, predict and evaluate one sequence; returns the result files by (method, dt)."""
    runs, quiet, data = _runs_folder(out, name, paths, progress)
    results = {}
    for dt in (1, 4):
        pred = runs / f"patch_dt{dt}.h5"
        extra = ["--min-window-events", "15000"] if dt == 1 else []
        _cmax(["solve", data, "--dt", str(dt), "--jobs", str(jobs), "--out", str(pred), "--overwrite", *extra, *quiet],
              f"the patch-flow solver on {name}, dt = {dt}")
        results[(METHOD_PATCH, dt)] = pred
        results[(METHOD_ZERO, dt)] = _zero_result(pred, runs / f"zero_dt{dt}.h5")
    if paths.get("calib") is not None:
        pred = runs / "egomotion_dt4.h5"
        rect = ["--rectify"] if paths.get("rectify") else []
        _cmax(["solve", data, "--dt", "4", "--method", "egomotion", "--calib", str(paths["calib"]), "--jobs",
               str(jobs), "--out", str(pred), "--overwrite", *rect, *quiet], f"the egomotion solver on {name}")
        results[(METHOD_EGO, 4)] = pred
        if _has_right_events(paths["data"]):
            pred = runs / "stereo_dt4.h5"
            _cmax(["solve", data, "--dt", "4", "--method", "stereo-egomotion", "--calib", str(paths["calib"]),
                   "--jobs", str(jobs), "--out", str(pred), "--overwrite", *rect, *quiet],
                  f"the stereo egomotion solver on {name}")
            results[(METHOD_STEREO, 4)] = pred
        else:
            _say(f"cmax demo: note: {name}: no right-camera events in {Path(data).name}; the stereo egomotion "
                 "solver is skipped for it")
    for dt in (1, 4):
        pred = runs / f"network_dt{dt}.h5"
        pred.unlink(missing_ok=True)
        outdoor = name.startswith("outdoor") or "driving" in name
        count = "15000" if dt == 1 and not outdoor else "30000"  # the paper: 15,000 indoors, 30,000 outdoors
        _cmax(["predict", "--checkpoint", str(checkpoint), "--data", data, "--dt", str(dt), "--out", str(pred),
               "--num-events", count, "--full-sensor", "--overwrite", *quiet], f"the network on {name}, dt = {dt}")
        results[(METHOD_NET, dt)] = pred
    _evaluate_all(name, paths, results, out, progress, all_windows, figures)
    return results


def _run_egodepth(name: str, paths: dict, out: Path, checkpoint: Path, jobs: int, progress: bool,
                  all_windows: bool, figures: int) -> dict:
    """The egomotion + depth network beside the classical stereo solver and the baseline, dt = 1."""
    runs, quiet, data = _runs_folder(out, name, paths, progress)
    results = {(METHOD_STEREO, 1): runs / "stereo_dt1.h5", (METHOD_EGODEPTH, 1): runs / "egodepth_dt1.h5"}
    # each window on at least the 15,000 events centred on it, as the patch solver's dt = 1 (its depth is
    # matched at the window's own start; the drive's windows hold 2,900-4,900 events)
    _cmax(["solve", data, "--dt", "1", "--method", "stereo-egomotion", "--calib", str(paths["calib"]), "--jobs",
           str(jobs), "--out", str(results[(METHOD_STEREO, 1)]), "--overwrite", "--min-window-events", "15000",
           *quiet], f"the stereo egomotion solver on {name}")
    results[(METHOD_EGODEPTH, 1)].unlink(missing_ok=True)
    _cmax(["predict", "--model", "egodepth", "--checkpoint", str(checkpoint), "--data", data, "--dt", "1",
           "--out", str(results[(METHOD_EGODEPTH, 1)]), "--full-sensor", "--calib", str(paths["calib"]), "--overwrite",
           *quiet],
          f"the egomotion + depth network on {name}")
    stats = checkpoint.with_name(checkpoint.stem + "_training_stats.json")
    results[(METHOD_BASELINE, 1)] = runs / "baseline_dt1.h5"
    _cmax(["baseline", "--like", str(results[(METHOD_EGODEPTH, 1)]), "--train-stats", str(stats), "--calib",
           str(paths["calib"]), "--out", str(results[(METHOD_BASELINE, 1)]), "--overwrite"], f"the baseline on {name}")
    _evaluate_all(name, paths, results, out, progress, all_windows, figures)
    return results


def _has_right_events(data) -> bool:
    """Whether the MVSEC file holds right-camera events (the stereo solver's input)."""
    from cmax.mvsec import MvsecData, MvsecFormatError

    try:
        with MvsecData(data, "right") as right:
            return right.num_events > 0
    except (MvsecFormatError, OSError, KeyError):
        return False


def _tables(out: Path, names: list[str], note: str | None = None) -> str:
    from eval.tables import load_results, results_tables, write_text_atomic

    res = load_results([out / "eval"])
    # rows in the order of the evaluation folders' names (_SLUGS), whichever sequence holds a method first
    for rows in (res.flow, res.egomotion, res.depth):
        rows.sort(key=lambda r: _SLUGS.get(r.method, "9_" + r.method))
    text = {fmt: results_tables(res, fmt, sequences=names) for fmt in ("markdown", "latex")}
    if note:
        text = {"markdown": text["markdown"] + f"\n{note}\n", "latex": text["latex"] + f"% {note}\n"}
    write_text_atomic(out / "tables.md", text["markdown"])
    write_text_atomic(out / "tables.tex", text["latex"])
    return text["markdown"]


def _comparison_figures(out: Path, name: str, paths: dict, results: dict) -> list[Path]:
    """One figure per dt: events, GT and each method's flow on the sequence's middle evaluated window (of its
    evaluated section, ``paths["section"]``, where it has one). A figure that cannot be drawn (no window that
    every method solved, as where one method flagged them all) is a note; the tables do not depend on it."""
    from eval.figures import FigureError
    from eval.figures_compare import save_comparison_figure

    written = []
    for dt in (1, 4):
        preds = {m: p for (m, d), p in results.items() if d == dt and m != METHOD_ZERO}
        if not preds:
            continue
        path = out / "figures" / f"{name}_dt{dt}_comparison.png"
        try:
            written.append(save_comparison_figure(path, paths["data"], paths["gt"], preds,
                                                  title=f"{name}, dt = {dt} frame{'s' if dt > 1 else ''}",
                                                  section=paths.get("section")))
        except FigureError as exc:
            _say(f"cmax demo: note: {name}, dt = {dt}: no comparison figure ({exc}); the tables are unaffected")
    return written


def _real_recording(out: Path, jobs: int, progress: bool) -> None:
    if not REAL_RECORDING.is_file():
        _say(f"cmax demo: note: the bundled recording {REAL_RECORDING} is not in this installation; skipped")
        return
    # each 30 ms window (about 1,000 events) solved on the 2,000 events centred on it: the loss then falls
    # on all 79 windows' own events (76 without; tests/scripts/test_cli.py)
    _cmax(["solve", str(REAL_RECORDING), "--sensor-size", "260", "346", "--window-ms", "30",
           "--min-window-events", "2000", "--jobs", str(jobs),
           "--out", str(out / "davis346_flow.h5"), "--overwrite", "--figure", str(out / "davis346_before_after.png")]
          + ([] if progress else ["--no-progress"]), "the patch-flow solver on the real DAVIS 346 recording")


def run_demo(out: str | Path = "demo_out", *, quick: bool = False, mvsec: str | Path | None = None,
             checkpoint: str | Path | None = None, jobs: int = 2, progress: bool = True,
             all_windows: bool = False, real: bool = True, figures: int = 1,
             sequences: tuple[DemoSequence, ...] | None = None,
             egodepth_sequence: DemoSequence | None = None) -> dict:
    """Run the demo (see the module docstring); returns ``{"tables": markdown text, "sequences": [...],
    "out": folder, "seconds": wall time}``.

    Args:
        out: output folder (cache, runs, evaluations, tables, figures).
        quick: the short sequences of :data:`DEMO_SEQUENCES` ``["quick"]``.
        mvsec: a folder with real MVSEC files instead of the simulated default.
        checkpoint: the flow network (default :func:`default_checkpoint`).
        jobs: worker processes of the solvers. progress: progress bars.
        all_windows: score every window, not only MVSEC's evaluated sections (for MVSEC-named files
            shorter than the real ones). real: also run the bundled real recording.
        figures: example figures per ``cmax evaluate`` run.
        sequences: simulated sequences instead of :data:`DEMO_SEQUENCES` (cached under
            ``OUT/cache/custom``).
        egodepth_sequence: the egomotion + depth network's sequence (default
            :data:`EGODEPTH_SEQUENCES` for the simulated default; none with ``sequences`` or ``mvsec``).
    """
    start = time.perf_counter()
    out = Path(out)
    checkpoint = Path(checkpoint) if checkpoint is not None else default_checkpoint()
    if not checkpoint.is_file():
        raise DemoError(f"the network checkpoint {checkpoint} does not exist (pass --checkpoint, or train one "
                        "with cmax train: learned/checkpoints/README.md)")
    if jobs < 1:
        raise DemoError(f"jobs must be >= 1, got {jobs}")
    if mvsec is not None:
        inputs = _mvsec_inputs(Path(mvsec), all_windows)  # checked before OUT is made or anything solved
        if quick:
            _say("cmax demo: note: --quick applies to the simulated default, not to --mvsec")
    out.mkdir(parents=True, exist_ok=True)
    if mvsec is None:
        plan = "custom" if sequences is not None else "quick" if quick else "full"
        seqs = tuple(sequences) if sequences is not None else DEMO_SEQUENCES[plan]
        if not seqs or len({s.name for s in seqs}) != len(seqs):
            raise DemoError(f"sequences must be non-empty with distinct names, got {[s.name for s in seqs]}")
        cache = out / "cache" / plan
        cache.mkdir(parents=True, exist_ok=True)
        _say(f"cmax demo ({plan}): simulated sequences in {cache}")
        inputs = [(seq.name, _cached_sequence(seq, cache, progress)) for seq in seqs]
    ego = None
    if mvsec is None:
        ego = egodepth_sequence if egodepth_sequence is not None else (
            EGODEPTH_SEQUENCES[plan] if sequences is None else None)
        if ego is not None and ego.name in {name for name, _ in inputs}:
            raise DemoError(f"egodepth_sequence {ego.name!r} has the name of a flow sequence")
    # the tables hold exactly this run's evaluations: an earlier run's evaluations, tables and comparison
    # figures go first (a run that then fails leaves none of them describing results it replaced)
    stale = [p for p in (out / "eval", out / "tables.md", out / "tables.tex") if p.exists()]
    stale += sorted((out / "figures").glob("*_comparison.png"))
    if stale:
        _say(f"cmax demo: replacing the evaluations, tables and comparison figures of an earlier run in {out}")
    shutil.rmtree(out / "eval", ignore_errors=True)
    for p in stale:
        if p.is_file():
            p.unlink()
    figures_written = []
    for name, paths in inputs:
        _say(f"cmax demo: {name}")
        results = _run_sequence(name, paths, out, checkpoint, jobs, progress, all_windows, figures)
        figures_written += _comparison_figures(out, name, paths, results)
    if mvsec is None and ego is not None:
        _say(f"cmax demo: {ego.name} (the egomotion + depth network)")
        ego_paths = _cached_sequence(ego, cache, progress)
        _run_egodepth(ego.name, ego_paths, out, default_egodepth_checkpoint(), jobs, progress, all_windows,
                      figures)
        inputs.append((ego.name, ego_paths))
    if real and mvsec is None:
        _real_recording(out, jobs, progress)
    note = None
    if mvsec is not None:  # which part of each sequence the tables score
        note = ("Scored on every window (--all-windows), not only MVSEC's evaluated sections." if all_windows else
                "Scored on MVSEC's evaluated sections: "
                + "; ".join(p.get("section_said") or f"{n} every window" for n, p in inputs) + ".")
    table = _tables(out, [name for name, _ in inputs], note)
    seconds = time.perf_counter() - start
    _say("\n" + table)
    _say(f"cmax demo: tables -> {out / 'tables.md'}, {out / 'tables.tex'}")
    for f in figures_written:
        _say(f"  figure -> {f}")
    _say(f"cmax demo: done in {seconds:.0f} s")
    return {"tables": table, "sequences": [name for name, _ in inputs], "out": out, "seconds": seconds}


if __name__ == "__main__":  # pragma: no cover - use `cmax demo`
    from scripts.cli import main as _main

    sys.exit(_main(["demo", *sys.argv[1:]]))
