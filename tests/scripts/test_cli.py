"""``cmax`` command line: help, ``cmax solve`` end to end on .npz and MVSEC input, resume, bad input."""

from __future__ import annotations

import contextlib
import io
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest

from cmax.events import EventsError, default_time_unit, npz_time_dtype
from cmax.mvsec import MvsecData, write_mvsec_data
from cmax.result_file import REQUIRED_KEYS, read_result
from scripts.cli import main

H, W = 48, 64
ROOT = Path(__file__).resolve().parents[2]


def _moving_events(n: int = 3000, duration: float = 0.09, seed: int = 0):
    """Integer-pixel events of a random texture translating at (150, 80) px/s."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, duration, n))
    x0 = rng.integers(5, 30, n)
    y0 = rng.integers(5, 25, n)
    x = np.rint(x0 + 150.0 * t).astype(np.int64)
    y = np.rint(y0 + 80.0 * t).astype(np.int64)
    return x, y, t, rng.integers(0, 2, n)


def _npz(tmp_path, sensor_size=True, name="ev.npz"):
    x, y, t, p = _moving_events()
    extra = {"sensor_size": np.array([H, W])} if sensor_size else {}
    path = tmp_path / name
    np.savez(
        path,
        t=(t * 1e6).astype(np.int64),
        x=x.astype(np.uint16),
        y=y.astype(np.uint16),
        p=p.astype(bool),
        **extra,
    )
    return path


def _mvsec(tmp_path, frames: int = 5, name="seq_data.hdf5"):
    x, y, t, p = _moving_events()
    t = t + 1.5e9
    ev = np.stack([x, y, t, np.where(p > 0, 1.0, -1.0)], axis=1)
    ts = np.linspace(t[0], t[-1], frames)
    img = np.zeros((frames, H, W), np.uint8)
    return write_mvsec_data(
        tmp_path / name, {"left": {"events": ev, "image_raw": img, "image_raw_ts": ts}}
    ), ts


def _davis_slice(tmp_path, n: int = 3000):
    """The first ``n`` events of the bundled DAVIS 346 recording (3000: about 90 ms) as an .npz input."""
    with np.load(ROOT / "tests" / "data" / "davis346_sample.npz") as d:
        sliced = {k: d[k][:n] for k in "txyp"}
    npz = tmp_path / "davis_slice.npz"
    np.savez(npz, sensor_size=np.array([260, 346]), **sliced)
    return npz


def _run(capsys, *argv):
    rc = main(["solve", *map(str, argv), "--no-progress"])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def _check_result_file(path, k):
    with h5py.File(path, "r") as f:
        for key in REQUIRED_KEYS:
            assert key in f, key
        assert f["flow_px_per_s"].shape == (k, 2, H, W) and f["flow_px_per_s"].dtype == np.float32
        for key in (
            "t0_s",
            "t1_s",
            "loss_before",
            "loss_after",
            "seconds",
            "status",
            "iterations",
            "num_events",
        ):
            assert f[key].shape == (k,), key
    return read_result(path)


def test_help_lists_solve(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "solve" in out and "COMMAND" in out
    assert main([]) == 2  # no command: help on stderr, status 2
    with pytest.raises(SystemExit):
        main(["solve", "--help"])
    out = capsys.readouterr().out
    for flag in (
        "--out",
        "--dt",
        "--camera",
        "--window-ms",
        "--window-events",
        "--jobs",
        "--resume",
        "--overwrite",
        "--patch-size",
        "--sensor-size",
        "--no-progress",
        "--figure",
    ):
        assert flag in out


def _help(capsys, monkeypatch, *command) -> str:
    monkeypatch.setenv("COLUMNS", "200")  # argparse wraps to the terminal's width
    with pytest.raises(SystemExit) as exc:
        main([*command, "--help"])
    assert exc.value.code == 0
    return capsys.readouterr().out


def test_gyro_bias_help_names_its_forms_once(capsys, monkeypatch):
    """``--gyro-bias`` (nargs="+") reads ``WX WY WZ | auto | still T0 T1`` in the usage line and its help entry,
    not argparse's ``M [M ...]`` with the forms twice; the parser takes the same values as before."""
    from scripts.cli import build_parser

    out = _help(capsys, monkeypatch, "solve")
    assert re.search(r"\[--gyro-bias WX WY WZ \| auto \| still T0 T1\]\s", out.split("\n\n")[0])  # (wrapped anywhere)
    assert "  --gyro-bias WX WY WZ | auto | still T0 T1\n" in out
    assert out.count("WX WY WZ | auto | still T0 T1") == 2
    for values in (["0.1", "0", "-0.2"], ["auto"], ["still", "0", "0.25"], ["0.1"]):  # (checked when run)
        args = build_parser().parse_args(["solve", "e.npz", "--out", "r.h5", "--gyro-bias", *values])
        assert args.gyro_bias == values
    with pytest.raises(SystemExit):
        build_parser().parse_args(["solve", "e.npz", "--out", "r.h5", "--gyro-bias"])
    assert "--gyro-bias: expected at least one argument" in capsys.readouterr().err


def test_a_positional_taken_by_a_greedy_option_is_named_with_it(capsys):
    """``--gyro-bias auto DATA`` (and ``tables --sequences A B DIR``): the option takes every value after it, and
    argparse said only that EVENTS (DIR) is required. The error now names the option and what it took; without
    such an option the message is argparse's own."""
    from scripts.cli import build_parser

    for argv, missing, option, took in (
            (["solve", "--gyro", "--gyro-bias", "auto", "x_data.hdf5", "--out", "r.h5"], "EVENTS", "--gyro-bias",
             "auto x_data.hdf5"),
            (["tables", "--sequences", "a", "b", "evals"], "DIR", "--sequences", "a b evals")):
        with pytest.raises(SystemExit) as exc:
            build_parser().parse_args(argv)
        err = capsys.readouterr().err
        assert exc.value.code == 2
        assert (f"error: the following arguments are required: {missing} ({option} took every value after it, "
                f"{took}: give the positional arguments before {option}, or another option after its values)") in err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["solve", "--out", "r.h5"])
    assert capsys.readouterr().err.rstrip().endswith("error: the following arguments are required: EVENTS")
    args = build_parser().parse_args(["solve", "x_data.hdf5", "--gyro-bias", "auto", "--out", "r.h5"])
    assert args.events == "x_data.hdf5" and args.gyro_bias == ["auto"]


def test_simulate_help_says_scene_and_out_are_required_unless_list(capsys, monkeypatch):
    """argparse prints ``[SCENE]`` and ``[--out DIR]`` (optional for --list): their help says a run needs them."""
    out = _help(capsys, monkeypatch, "simulate")
    assert re.search(r"\n  SCENE +scene name \(cmax simulate --list\); required unless --list\n", out), out
    assert re.search(r"\n  --out DIR +output folder \(.*\); required unless --list\n", out), out
    assert main(["simulate", "rotation"]) == 2 and "--out DIR is required" in capsys.readouterr().err
    assert main(["simulate", "--out", "x"]) == 2 and "SCENE is required" in capsys.readouterr().err


def test_help_says_the_defaults_the_readme_states(capsys, monkeypatch):
    """``solve --sensor-size``: an .npz's size defaults to the file's entry, else its largest coordinates (the
    README's rule); ``tables --format``: the help says what the option is, not only its default."""
    out = _help(capsys, monkeypatch, "solve")
    flat = " ".join(out.split())
    assert ("--sensor-size H W sensor height and width: an event file's (default: an .npz's sensor_size or height "
            "and width entries, a .txt's 'width height' first line, else its largest coordinates, with a note; one "
            "that differs from the file's is used, with a warning); checked against an MVSEC file's own --time-unit"
            ) in flat, out
    out = _help(capsys, monkeypatch, "tables")
    assert re.search(r"\n  --format \{markdown,latex\}\s+the tables' format: markdown \(default\) or latex\n", out), out



def test_help_gives_the_default_of_steps_title_and_progress(capsys, monkeypatch):
    """``train --steps`` says its default (the config's, TrainConfig's own where the config gives none), ``trajectory
    --title`` what it is by default, and ``--no-progress`` both settings of CMAX_PROGRESS."""
    from learned.train import TrainConfig

    flat = " ".join(_help(capsys, monkeypatch, "train").split())
    assert f"default: the config's, TrainConfig's {TrainConfig.steps} where it gives none" in flat, flat
    assert "CMAX_PROGRESS=1 draws them anywhere, CMAX_PROGRESS=0 nowhere" in flat
    flat = " ".join(_help(capsys, monkeypatch, "trajectory").split())
    assert "--title TITLE figure title, before the end-point errors the title line always gives (default: none)" in flat

def test_warnings_print_as_one_line(tmp_path, capsys, monkeypatch):
    """A warning raised under a command prints as ``cmax: warning: ...``, without Python's source line; the
    default format is restored afterwards."""
    import warnings

    import scripts.cli as cli_module
    from eval.tables import TableError

    def warn_then_fail(*args, **kwargs):
        warnings.warn("three windows\n  differ", UserWarning, stacklevel=2)
        raise TableError("stop here")

    monkeypatch.setattr(cli_module, "load_results", warn_then_fail)
    default = warnings.formatwarning
    def show(message, category, filename, lineno, file=None, line=None):  # as Python's own, not pytest's capture
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        rc = main(["tables", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and "cmax: warning: three windows differ\n" in err and "cmax: error: stop here" in err
    assert "UserWarning" not in err and "test_cli.py" not in err
    assert warnings.formatwarning is default


def test_module_entry_point():
    done = subprocess.run(
        [sys.executable, "-m", "scripts.cli", "--help"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0 and "solve" in done.stdout


_CTRL_C_AT_START = """
import sys
class Interrupt:  # a Ctrl-C that arrives while scripts.cli and its libraries are imported
    def find_spec(self, name, path=None, target=None):
        if name == "scripts.cli":
            raise KeyboardInterrupt
sys.meta_path.insert(0, Interrupt())
from scripts.entry import main
sys.exit(main())
"""


def test_console_command_and_a_ctrl_c_while_it_starts():
    import tomllib

    with open(ROOT / "pyproject.toml", "rb") as fh:
        assert tomllib.load(fh)["project"]["scripts"]["cmax"] == "scripts.entry:main"
    done = subprocess.run([sys.executable, "-m", "scripts.entry", "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0 and "solve" in done.stdout
    done = subprocess.run([sys.executable, "-c", _CTRL_C_AT_START], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 130 and done.stderr == "cmax: interrupted while starting; nothing was written\n"


def test_closed_pipe_stops_quietly(tmp_path):
    # `cmax ... | head`: the reader leaves while cmax still writes. A stand-in `tables` command writes
    # 10 MB into a pipe whose reader takes one byte and exits.
    script = tmp_path / "pipe.py"
    script.write_text(
        "import sys\n"
        "from scripts import cli\n"
        "def run(args):\n"
        "    for _ in range(100000):\n"
        "        print('x' * 100)\n"
        "    return 0\n"
        "cli.COMMANDS = [(n, h, a, run if n == 'tables' else r) for n, h, a, r in cli.COMMANDS]\n"
        "sys.exit(cli.main(['tables', 'unused']))\n")
    done = subprocess.run(f"{sys.executable} {script} | head -c 1 > /dev/null; echo ${{PIPESTATUS[0]}}",
                          shell=True, executable="/bin/bash", cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.stdout.strip() == "141", done.stderr
    assert done.stderr == ""


def test_solve_figure_reads_only_the_windows_it_draws(tmp_path, capsys, monkeypatch):
    """``--figure`` read the whole result's dense flow into memory (``read_result(load_flow=True)``: 0.72 MB a window
    at 260 x 346, 13 GB for the frame windows of a 10-minute MVSEC sequence) to draw three windows and the contrast
    of at most 500; it reads each window it uses, one at a time, and prints what the in-memory flow gave."""
    import scripts.cli as cli
    from cmax.driver import InMemorySource
    from cmax.events import load_event_file
    from eval.figures_solve import contrast_gains

    npz = _npz(tmp_path)
    out, fig = tmp_path / "r.h5", tmp_path / "fig.png"
    flags, reads = [], []

    def read_result(path, load_flow=True, extras=None):
        flags.append(load_flow)
        return cli_read_result(path, load_flow=load_flow, extras=extras)

    def read_window_flow(path, k):
        reads.append(int(k))
        return cli_read_window_flow(path, k)

    from cmax.result_file import read_window_flow as cli_read_window_flow

    cli_read_result = cli.read_result
    monkeypatch.setattr(cli, "read_result", read_result)
    monkeypatch.setattr(cli, "read_window_flow", read_window_flow, raising=False)
    rc, stdout, err = _run(capsys, npz, "--out", out, "--window-ms", 10, "--figure", fig)
    assert rc == 0, err
    assert flags and not any(flags), flags  # no whole-result flow read
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    full = read_result(out)  # (the in-memory flow, for the expected numbers)
    ok = np.flatnonzero(full.ok)
    assert len(full) == 9 and ok.size >= 3
    # each window read once per use: the three drawn, then every ok window's contrast (here fewer than 500)
    assert len(reads) == 3 + ok.size and sorted(set(reads[3:])) == ok.tolist(), reads
    idx, ratios = contrast_gains(InMemorySource(load_event_file(npz, (H, W))), full)
    line = (f"sharper (Gaussian IWE contrast, 1 px, up) on {int(np.count_nonzero(ratios > 1.0))} of {idx.size} ok "
            f"windows: median x{np.median(ratios):.3f}, min x{ratios.min():.3f}")
    assert line in stdout, stdout


def test_solve_npz_by_time_with_figure(tmp_path, capsys):
    npz = _npz(tmp_path)
    out, fig = tmp_path / "r.h5", tmp_path / "fig.png"
    rc, stdout, err = _run(capsys, npz, "--out", out, "--window-ms", 30, "--figure", fig)
    assert rc == 0, err
    r = _check_result_file(out, 3)
    t0 = np.load(npz)["t"][0] * 1e-6
    np.testing.assert_allclose(r.t0_s, t0 + np.array([0.0, 0.03, 0.06]), rtol=0, atol=1e-9)
    assert r.num_events.sum() == 3000 and r.status == ("ok",) * 3
    assert r.attrs["method"] == "patch_flow" and r.attrs["windowing"] == "time" and r.attrs["window_ms"] == 30
    assert r.attrs["solver"]["patch_size"] == 16 and r.attrs["source_file"] == str(npz.resolve())
    assert "3 windows" in stdout and "ok 3, flagged 0" in stdout and "mean loss reduction" in stdout
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert re.search(r"sharper \(Gaussian IWE contrast, 1 px, up\) on [0-3] of 3 ok windows: median x\d", stdout)
    # again: refused, then resumed without solving anything
    rc, _, err = _run(capsys, npz, "--out", out, "--window-ms", 30)
    assert rc == 2 and "exists; use resume" in err
    # refused before anything else is read: a calibration folder that does not exist is not reached
    rc, _, err = _run(capsys, npz, "--out", out, "--window-ms", 30, "--method", "rotation", "--calib",
                      tmp_path / "no_calib")
    assert rc == 2 and "exists; use resume" in err and "no_calib" not in err
    parts = tmp_path / "fresh.h5.parts"
    parts.mkdir()
    rc, _, err = _run(capsys, npz, "--out", tmp_path / "fresh.h5", "--window-ms", 30)
    assert rc == 2 and "fresh.h5.parts holds parts of an unfinished run; use resume" in err
    parts.rmdir()
    # a result is HDF5: another format's suffix is refused, nothing written
    rc, _, err = _run(capsys, npz, "--out", tmp_path / "r.npz", "--window-ms", 30)
    assert rc == 2 and "r.npz: a result file is HDF5; name it .h5 or .hdf5" in err
    assert not (tmp_path / "r.npz").exists()
    rc, stdout, _ = _run(capsys, npz, "--out", out, "--window-ms", 30, "--resume")
    assert rc == 0 and "(0 solved now, 3 reused)" in stdout


def test_a_second_run_on_a_result_under_way_is_told_so_not_to_resume_it(tmp_path, capsys):
    """While a run writes a result (it holds RESULT.h5.lock and has made RESULT.h5.parts), a second cmax solve or
    cmax predict on the same --out says that another run is writing it, naming the lock, instead of calling its
    parts an unfinished run to --resume (which the lock would then refuse too); without the lock held, the parts
    folder is an unfinished run as before."""
    from cmax.driver import result_lock

    npz = _npz(tmp_path)
    out = tmp_path / "busy.h5"
    parts = tmp_path / "busy.h5.parts"
    parts.mkdir()
    checkpoint = Path(__file__).resolve().parents[2] / "learned" / "checkpoints" / "flownet_quarter_sim.pt"
    with result_lock(out):  # (another open of the lock file: refused as another process's would be)
        rc, _, err = _run(capsys, npz, "--out", out, "--window-ms", 30)
        assert rc == 2 and f"{out}: another run is writing this result file" in err and "busy.h5.lock" in err, err
        assert "unfinished" not in err and "`cmax solve --out`" in err
        rc = main(["predict", "--checkpoint", str(checkpoint), "--data", str(npz), "--windows", str(npz),
                   "--out", str(out), "--no-progress"])
        err = capsys.readouterr().err
        assert rc == 2 and f"{out}: another run is writing this result file" in err and "`cmax predict --out`" in err
    rc, _, err = _run(capsys, npz, "--out", out, "--window-ms", 30)
    assert rc == 2 and "busy.h5.parts holds parts of an unfinished run; use resume" in err
    assert not (tmp_path / "busy.h5.lock").exists() and not out.exists()


def test_solve_notes_patches_whose_flow_reached_the_bound(tmp_path, capsys):
    """The patch flow is bounded by canvas_margin_px px per window; a window whose motion is faster came back
    clipped without a word (DSEC's 100 ms windows near a car's sides pass the default 48 px). The events move
    4.5 px per 30 ms window: a 3 px bound clips them, and the run says so and how to widen it; the default
    bound gives no note."""
    npz = _npz(tmp_path)
    rc, _, err = _run(capsys, npz, "--out", tmp_path / "narrow.h5", "--window-ms", 30, "--set",
                      "canvas_margin_px=3", "--set", "search_range_px=2")
    assert rc == 0, err
    r = read_result(tmp_path / "narrow.h5")
    px = np.abs(r.extras["patch_flow_px_per_s"] * (r.t1_s - r.t0_s)[:, None, None, None]).max(axis=1)
    at = (px >= 3 - 1e-3).sum(axis=(1, 2))  # (the naive count)
    assert at.sum() > 0 and px.max() <= 3 + 1e-3
    first = int(np.flatnonzero(at)[0])
    assert (f"cmax: note: {np.count_nonzero(at)} of 3 ok windows have patches whose flow reached the solver's "
            f"bound of 3 px per window (the first, window {first}: {at[first]} of {px[0].size} patches)") in err
    assert "--set canvas_margin_px=M" in err
    rc, _, err = _run(capsys, npz, "--out", tmp_path / "wide.h5", "--window-ms", 30)
    assert rc == 0 and "reached the solver's bound" not in err


def test_solve_npz_by_count_infers_sensor_size(tmp_path, capsys):
    npz = _npz(tmp_path, sensor_size=False)
    out = tmp_path / "r.h5"
    rc, stdout, err = _run(capsys, npz, "--out", out, "--window-events", 1000, "--patch-size", 8, "--jobs", 2)
    assert rc == 0, err
    assert "inferred from the largest coordinates" in err
    x, y, _, _ = _moving_events()
    r = read_result(out)
    assert r.sensor_size == (y.max() + 1, x.max() + 1)
    assert r.num_events.tolist() == [1000, 1000, 1000] and r.attrs["window_events"] == 1000
    assert r.attrs["solver"]["patch_size"] == 8


def test_solve_mvsec_frames(tmp_path, capsys):
    path, ts = _mvsec(tmp_path)
    out = tmp_path / "r.h5"
    rc, _, err = _run(capsys, path, "--out", out)
    assert rc == 0, err
    r = _check_result_file(out, 4)
    np.testing.assert_array_equal(r.t0_s, ts[:4])
    np.testing.assert_array_equal(r.t1_s, ts[1:])
    assert r.attrs["input_format"] == "mvsec" and r.attrs["dt_frames"] == 1 and r.attrs["camera"] == "left"
    # the last event sits exactly on the last frame time: outside the half-open windows
    assert r.num_events.sum() == 3000 - 1
    # two worker processes reading the file themselves give the same result
    rc, _, err = _run(capsys, path, "--out", tmp_path / "r2.h5", "--jobs", 2)
    assert rc == 0, err
    r2 = read_result(tmp_path / "r2.h5")
    np.testing.assert_array_equal(r2.flow_px_per_s, r.flow_px_per_s)
    np.testing.assert_array_equal(r2.loss_after, r.loss_after)
    assert r2.status == r.status
    rc, _, err = _run(capsys, path, "--out", tmp_path / "r4.h5", "--dt", 4)
    assert rc == 0, err
    r4 = _check_result_file(tmp_path / "r4.h5", 1)
    assert (r4.t0_s[0], r4.t1_s[0]) == (ts[0], ts[4]) and r4.attrs["dt_frames"] == 4


def test_solve_mvsec_frame_step_picks_every_s_th_frame_window(tmp_path, capsys):
    """``--frame-step S``: the windows start at frames 0, S, 2S, ... (dt frames long) and the result records S
    and dt. Only the egomotion tests gave the option, and none of them looked at which windows it made."""
    path, ts = _mvsec(tmp_path, frames=7)
    rc, _, err = _run(capsys, path, "--out", tmp_path / "s2.h5", "--frame-step", 2)
    assert rc == 0, err
    r = _check_result_file(tmp_path / "s2.h5", 3)  # first frames 0, 2, 4 of the 6 windows of dt = 1
    np.testing.assert_array_equal(r.t0_s, ts[[0, 2, 4]])
    np.testing.assert_array_equal(r.t1_s, ts[[1, 3, 5]])
    assert r.attrs["windowing"] == "frames" and r.attrs["frame_step"] == 2 and r.attrs["dt_frames"] == 1
    rc, _, err = _run(capsys, path, "--out", tmp_path / "s2dt4.h5", "--frame-step", 2, "--dt", 4)
    assert rc == 0, err
    r = _check_result_file(tmp_path / "s2dt4.h5", 2)  # first frames 0 and 2 of the 3 windows of dt = 4
    np.testing.assert_array_equal(r.t0_s, ts[[0, 2]])
    np.testing.assert_array_equal(r.t1_s, ts[[4, 6]])
    assert r.attrs["frame_step"] == 2 and r.attrs["dt_frames"] == 4
    rc, _, err = _run(capsys, path, "--out", tmp_path / "s1.h5")
    assert rc == 0, err
    r = _check_result_file(tmp_path / "s1.h5", 6)
    assert r.attrs["frame_step"] == 1 and r.attrs["min_window_events"] == 0


def test_frame_windows_past_the_last_event_are_flagged_not_refused(tmp_path, capsys):
    """Frames that go on after the events stop: their windows hold no event and are flagged, the others solved.
    Only a file none of whose frame windows holds an event is refused (another clock, another unit)."""
    x, y, t, p = _moving_events()
    t = t + 1.5e9
    ev = np.stack([x, y, t, np.where(p > 0, 1.0, -1.0)], axis=1)
    ts = np.linspace(t[0], t[-1] + 0.09, 9)  # frames 0-4 over the events, 5-8 after them
    img = np.zeros((9, H, W), np.uint8)
    path = write_mvsec_data(tmp_path / "long_data.hdf5", {"left": {"events": ev, "image_raw": img, "image_raw_ts": ts}})
    rc, _, err = _run(capsys, path, "--out", tmp_path / "r.h5")
    assert rc == 0, err
    r = _check_result_file(tmp_path / "r.h5", 8)
    assert list(r.status[:4]) == ["ok"] * 4 and r.num_events[4:].tolist() == [0] * 4
    assert all(s.startswith("too_few_events") for s in r.status[4:]), r.status


def test_solve_mvsec_by_event_count(tmp_path, capsys):
    path, _ = _mvsec(tmp_path)
    out = tmp_path / "count.h5"
    rc, _, err = _run(capsys, path, "--out", out, "--window-events", 700)
    assert rc == 0, err
    r = _check_result_file(out, 3000 // 700)
    assert r.attrs["windowing"] == "events" and r.attrs["window_events"] == 700
    np.testing.assert_array_equal(r.event_i0, np.arange(4) * 700)
    np.testing.assert_array_equal(r.event_i1, np.arange(1, 5) * 700)
    ev = MvsecData(path).events(0, 3000)
    np.testing.assert_array_equal(r.t0_s, ev.t[r.event_i0])  # first and last event of each window
    np.testing.assert_array_equal(r.t1_s, ev.t[r.event_i1 - 1])
    rc, _, err = _run(capsys, path, "--out", tmp_path / "x.h5", "--window-events", 700, "--dt", 4)
    assert rc == 2 and "--dt applies to frame windows" in err


def test_a_nan_time_at_the_edge_of_an_event_count_window_flags_it(tmp_path, capsys):
    """--window-events on an MVSEC file with a NaN time as a window's first event: that window is flagged
    invalid_events and the others solved (the run stopped with 'window 1: times must be finite'); --resume
    reuses the finished result."""
    path, _ = _mvsec(tmp_path)
    with h5py.File(path, "a") as f:
        ev = f["davis/left/events"][()]
        ev[700, 2] = np.nan
        del f["davis/left/events"]
        f["davis/left/events"] = ev
    out = tmp_path / "count.h5"
    rc, stdout, err = _run(capsys, path, "--out", out, "--window-events", 700)
    assert rc == 0, err
    r = read_result(out, load_flow=False)
    assert r.status[1].startswith("invalid_events: ") and "rows [700, 1400): field 't' holds 1 NaN/inf" in r.status[1]
    assert all(not s.startswith("invalid_events") for k, s in enumerate(r.status) if k != 1)
    rc, stdout, err = _run(capsys, path, "--out", out, "--window-events", 700, "--resume")
    assert rc == 0 and "(0 solved now, 4 reused)" in stdout, err


def _truncated(tmp_path):
    path, _ = _mvsec(tmp_path, name="full_data.hdf5")
    cut = tmp_path / "cut_data.hdf5"
    blob = path.read_bytes()
    cut.write_bytes(blob[: len(blob) // 2])
    return cut


def _no_frames(tmp_path):
    path, _ = _mvsec(tmp_path, name="noframes_data.hdf5")
    with h5py.File(path, "a") as f:
        del f["davis/left/image_raw"]  # frame times stay; the sensor size must come from --sensor-size
    return path


def _missing_key(tmp_path):
    path, _ = _mvsec(tmp_path, name="nokey_data.hdf5")
    with h5py.File(path, "a") as f:
        del f["davis/left/image_raw_event_inds"]
    return path


def _float32_times(tmp_path):
    path, _ = _mvsec(tmp_path, name="f32_data.hdf5")
    with h5py.File(path, "a") as f:
        ev = f["davis/left/events"][:]
        del f["davis/left/events"]
        f["davis/left/events"] = ev.astype(np.float32)  # times near 1.5e9 s: 128 s apart
    return path


def _ns_npz(tmp_path, name="ns.npz"):
    """The events of :func:`_npz` with epoch nanoseconds as t (int64)."""
    x, y, t, p = _moving_events()
    path = tmp_path / name
    np.savez(path, t=1_600_000_000_000_000_000 + (t * 1e9).astype(np.int64), x=x, y=y, p=p,
             sensor_size=np.array([H, W]))
    return path


def _frames_later(tmp_path):
    """Frame times 1000 s after the events (another clock): no frame window holds an event."""
    path, ts = _mvsec(tmp_path, name="late_data.hdf5")
    with h5py.File(path, "a") as f:
        f["davis/left/image_raw_ts"][:] = ts + 1000.0
    return path


def _microsecond_events(tmp_path):
    """An MVSEC file whose event times are microseconds (the format's are seconds)."""
    path, _ = _mvsec(tmp_path, name="us_data.hdf5")
    with h5py.File(path, "a") as f:
        ev = f["davis/left/events"][:]
        ev[:, 2] *= 1e6
        f["davis/left/events"][:] = ev
    return path


def _float32_npz(tmp_path):
    x, y, t, p = _moving_events()
    path = tmp_path / "f32.npz"
    np.savez(path, t=(t + 1.5e9).astype(np.float32), x=x, y=y, p=p, sensor_size=np.array([H, W]))
    return path


@pytest.mark.parametrize(
    ("make", "extra", "message"),
    [
        (lambda p: _mvsec(p, frames=3)[0], ["--dt", "4"], "its 3 grayscale frames (davis/left/image_raw_ts) make "
                                                          "no window of dt = 4 frames"),
        (_float32_times, [], "times stored as float32 are 128 s apart at t = 1.5e+09 s; store the events as "
                             "float64 (the windows' event timing is lost)"),
        (_float32_npz, [], "f32.npz: t: times stored as float32 are 128 s apart at t = 1.5e+09; store them as "
                           "float64 seconds or integer microseconds (the windows' event timing is lost)"),
        (lambda p: _npz(p), ["--patch-size", "1000"], "--patch-size 1000 is larger than the 48 x 64 sensor"),
        # (past PatchFlowConfig's bounds: its ValueError was a traceback, of the solver's construction for the
        # rotation solve's canvas)
        (lambda p: _npz(p), ["--patch-size", "70000"], "--patch-size 70000: PatchFlowConfig.patch_size must be at most "
                                                       "65536"),
        (lambda p: _npz(p), ["--method", "rotation", "--set", "canvas_margin_px=3000"],
         "--set: EgomotionConfig.canvas_margin_px must be at most 2048"),
        (_ns_npz, [], "ns.npz: t: times up to 1.6e+18, read as us (the unit assumed for integers), reach 1.6e+12 s, "
                      "50,701 years after 1970: they are in another unit; as ns they reach 1.6e+09 s (the year "
                      "2021): give the unit (time_unit='ns'; cmax solve --time-unit ns)"),
        (lambda p: _mvsec(p)[0], ["--time-unit", "us"], "--time-unit applies to event files (.npz, .txt"),
        (_microsecond_events, ["--window-events", "1000"], "us_data.hdf5: davis/left/events: times reach 1.5e+15 s, "
                                                           "47,532,132 years after 1970; as us they reach 1.5e+09 s "
                                                           "(the year 2018): MVSEC files hold seconds"),
        (_frames_later, [], "late_data.hdf5: none of its 4 frame windows (davis/left/image_raw_ts, 1500001000.000 to "
                            "1500001000.090 s) holds an event (davis/left/events: 3000 from 1500000000.000 to "
                            "1500000000.090 s): the frame times and the event times are on different clocks"),
        # a --set of a field that has an option of its own gets that option's checks
        (lambda p: _npz(p), ["--set", "patch_size=1000"], "--set 'patch_size=1000' is larger than the 48 x 64 sensor"),
        (lambda p: _npz(p), ["--patch-size", "8", "--set", "patch_size=1000"], "--set 'patch_size=1000' is larger"),
        (lambda p: _npz(p), ["--method", "egomotion", "--patch-size", "8"], "--patch-size applies to --method patch "
                                                                          "(the egomotion methods' depth grids are"),
        (lambda p: _npz(p), ["--method", "rotation", "--set", "warm_chain=4"],
         "--set 'warm_chain=4' applies to --method egomotion|stereo-egomotion"),
        # (it was taken and ignored there, while --rigid-init is refused)
        (lambda p: _npz(p), ["--method", "rotation", "--set", "rigid_init=sweep"],
         "--set 'rigid_init=sweep' applies to --method egomotion|stereo-egomotion, as --rigid-init (a field of "
         "their rigid solve: --method rotation does not read it)"),
        # every field of the rigid solves alone (cmax.egomotion.RIGID_FIELDS) is, not only those with an option
        (lambda p: _npz(p), ["--method", "rotation", "--set", "eps=0.1", "--set", "rigid_ftol=1e-6"],
         "--set 'rigid_ftol=1e-6' applies to --method egomotion|stereo-egomotion (a field of their rigid solve: "
         "--method rotation does not read it)"),
        (lambda p: _npz(p), ["--method", "egomotion", "--set", "warm_chain=1"],
         "--set 'warm_chain=1': warm-start chains of L >= 2 windows"),
        (lambda p: _npz(p), ["--method", "egomotion", "--warm-start", "-1"],
         "--warm-start: warm-start chains of L >= 2"),
        # the default method too (7d0e829 moved the check where --method patch never reached it: ignored)
        (lambda p: _npz(p), ["--warm-start", "4"], "--warm-start applies to --method egomotion|stereo-egomotion"),
        (lambda p: p / "events.csv", [], "EVENTS must be an MVSEC"),
        (lambda p: p / "events.txt", [], "events.txt: no such file"),
        (lambda p: _npz(p), ["--window-ms", "0"], "--window-ms must be a positive number"),
        (lambda p: _npz(p), ["--window-ms", "-5"], "--window-ms must be a positive number"),
        (lambda p: _npz(p), ["--window-ms", "nan"], "--window-ms must be a positive number"),
        (lambda p: _npz(p), ["--window-events", "0"], "--window-events must be >= 1"),
        # (past int64 taken: the whole run, then h5py's TypeError writing the result file's attribute)
        (lambda p: _npz(p), ["--window-events", str(2 ** 63)], "--window-events must be at most 9223372036854775807 "
                                                               "(the largest integer a result file's attribute holds)"),
        (lambda p: _npz(p), ["--min-window-events", str(10 ** 21)], "--min-window-events must be at most "
                                                                    "9223372036854775807"),
        (lambda p: _mvsec(p)[0], ["--frame-step", str(2 ** 64)], "--frame-step must be at most 9223372036854775807"),
        (lambda p: _mvsec(p)[0], ["--window-events", "1"], "--window-events on an MVSEC file must be >= 2"),
        (lambda p: _mvsec(p)[0], ["--frame-step", "0"], "--frame-step must be >= 1, got 0"),
        (lambda p: _npz(p), ["--min-window-events", "-1"], "--min-window-events must be >= 0, got -1"),
        (lambda p: _npz(p), ["--jobs", "0"], "--jobs must be >= 1"),
        (lambda p: _npz(p), ["--dt", "4"], "--dt applies to MVSEC"),
        (lambda p: _npz(p, sensor_size=False), ["--sensor-size", "20", "20"], "outside the sensor 20x20"),
        (lambda p: _npz(p), ["--resume", "--overwrite"], "exclude each other"),
        (lambda p: p / "missing_data.hdf5", [], "missing_data.hdf5: no such file"),
        (lambda p: p / "missing.npz", [], "missing.npz: no such file"),
        (_truncated, [], "cut_data.hdf5: cannot open as HDF5"),
        (_missing_key, [], "davis/left/image_raw_event_inds: missing key"),
        (lambda p: _mvsec(p)[0], ["--sensor-size", "260", "346"], "does not match the file's frames, 48x64"),
        (lambda p: _mvsec(p)[0], ["--camera", "right"], "camera 'right' absent"),
        (_no_frames, ["--sensor-size", "20", "20"], "davis/left/events: rows [0, "),
        (lambda p: _mvsec(p)[0], ["--window-ms", "10"], "--window-ms applies to event files (.npz, .txt, DSEC"),
    ],
)
def test_bad_input_one_line_status_2(tmp_path, capsys, make, extra, message):
    src = make(tmp_path)
    # _frames_later moves the frame times, not their stored event indices: the reader warns of those first
    warns = (pytest.warns(UserWarning, match="image_raw_event_inds: frame 0: index -1 is not the last event before")
             if make is _frames_later else contextlib.nullcontext())
    with warns:
        rc, stdout, err = _run(capsys, src, "--out", tmp_path / "out.h5", *extra)
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cmax: error: "), err
    assert message in lines[0]
    assert "Traceback" not in err and not (tmp_path / "out.h5").exists()


def test_set_values_are_taken_as_their_fields_types():
    """``--set FIELD=VALUE``: an integer for a float field is that float, a list for a tuple field that tuple, a
    bare word for a text field that text, and the last item of a field wins (``_set_item`` names it); True for a
    float field (a bool, no number of the field's kind), a float for an integer field and a bare word for a number
    are refused, naming the item."""
    from cmax.patch_flow import PatchFlowConfig
    from scripts.cli import CliError, _set_item, _with_settings

    base = PatchFlowConfig()
    items = ["eps=1", "max_iter=[5, 4, 3, 2]", "model=bilinear", "smooth_weight=0.01", "eps=2"]
    config = _with_settings(base, items)
    assert type(config.eps) is float and config.eps == 2.0
    assert config.max_iter == (5, 4, 3, 2) and type(config.max_iter) is tuple
    assert config.model == "bilinear" and config.smooth_weight == 0.01
    assert _set_item(items, "eps") == "eps=2" and _set_item(items, "ftol") is None
    for item, message in (("eps=True", "--set 'eps=True': eps takes a float (now 0.05), got bool"),
                          ("min_events=1.5", "--set 'min_events=1.5': min_events takes a int (now 100), got float"),
                          ("eps=abc", "--set 'eps=abc': 'abc' is not a Python literal"),
                          ("epsilon=1", "--set 'epsilon=1': PatchFlowConfig has no field 'epsilon'")):
        with pytest.raises(CliError) as err:
            _with_settings(base, [item])
        assert str(err.value).startswith(message), err.value


def test_time_unit_reads_an_npz_of_nanoseconds(tmp_path, capsys):
    """--time-unit ns solves the epoch-nanosecond file the default reading refuses (as microseconds it made 3000
    windows of about one event, each flagged too_few_events, and exited 0), recorded in the result."""
    src = _ns_npz(tmp_path)
    out = tmp_path / "r.h5"
    rc, _, err = _run(capsys, src, "--out", out, "--time-unit", "ns")
    assert rc == 0, err
    r = read_result(out, load_flow=False)
    assert len(r) == 3 and r.num_events.sum() == 3000 and r.attrs["time_unit"] == "ns"
    assert r.t0_s[0] == pytest.approx(1.6e9)
    rc = main(["info", str(src)])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(f"cmax: error: {src}: t: times up to 1.6e+18, read as us"), err


def test_a_time_unit_the_file_is_read_in_anyway_is_no_other_setting(tmp_path, capsys):
    """--time-unit us on an npz of integer times (microseconds by default) is recorded as no setting: a run
    without it resumes with it and the other way round (both were refused as other settings); another unit
    is recorded, and a resume without it is refused."""
    npz = _npz(tmp_path)
    out = tmp_path / "r.h5"
    rc, _, err = _run(capsys, npz, "--out", out)
    assert rc == 0, err
    assert "time_unit" not in read_result(out, load_flow=False).attrs
    rc, stdout, err = _run(capsys, npz, "--out", out, "--time-unit", "us", "--resume")
    assert rc == 0 and "(0 solved now, 3 reused)" in stdout, err
    given = tmp_path / "given.h5"
    rc, _, err = _run(capsys, npz, "--out", given, "--time-unit", "us")
    assert rc == 0, err
    rc, stdout, err = _run(capsys, npz, "--out", given, "--resume")
    assert rc == 0 and "(0 solved now, 3 reused)" in stdout, err
    # float seconds: "s" is their reading; "ms" is another, recorded, and a resume without it is refused
    x, y, t, p = _moving_events()
    seconds = tmp_path / "s.npz"
    np.savez(seconds, t=t, x=x, y=y, p=p, sensor_size=np.array([H, W]))
    rc, _, err = _run(capsys, seconds, "--out", tmp_path / "s.h5", "--time-unit", "s")
    assert rc == 0 and "time_unit" not in read_result(tmp_path / "s.h5", load_flow=False).attrs, err
    ms = tmp_path / "ms.npz"
    np.savez(ms, t=t * 1e3, x=x, y=y, p=p, sensor_size=np.array([H, W]))
    rc, _, err = _run(capsys, ms, "--out", tmp_path / "ms.h5", "--time-unit", "ms")
    assert rc == 0 and read_result(tmp_path / "ms.h5", load_flow=False).attrs["time_unit"] == "ms", err
    rc, _, err = _run(capsys, ms, "--out", tmp_path / "ms.h5", "--resume")
    assert rc == 2 and "made with other windows or settings" in err and "time_unit" in err, err


def test_times_in_another_unit_than_read_are_noted_by_the_event_rate(tmp_path, capsys):
    """Times read in a unit they are not in are seen by the events' mean rate, and noted with the units they would
    fit: float microseconds read as seconds (3000 events over 25 hours: every window's flow a million times too
    slow, solved as ok, unsaid), float seconds given --time-unit us (3000 events in 90 ns). The file read in its
    own unit gets no such note."""
    x, y, t, p = _moving_events()
    size = np.array([H, W])
    float_us = tmp_path / "float_us.npz"
    np.savez(float_us, t=t * 1e6, x=x, y=y, p=p, sensor_size=size)
    rc, _, err = _run(capsys, float_us, "--out", tmp_path / "a.h5", "--window-events", "1000")
    assert rc == 0, err
    assert ("cmax: note: the events' times: 3,000 events span 8.99e+04 s read as s, 0.0333 events/s: far fewer than "
            "any event camera records over 25 hours; as ms they span 89.9 s, as us they span 0.0899 s, as ns they "
            "span 8.99e-05 s; check their unit: t was read as s (the default for floating-point times): give its unit "
            "with --time-unit") in err, err
    rc, _, err = _run(capsys, float_us, "--out", tmp_path / "b.h5", "--window-events", "1000", "--time-unit", "us")
    assert rc == 0 and "the events' times" not in err, err
    seconds = tmp_path / "seconds.npz"
    np.savez(seconds, t=t, x=x, y=y, p=p, sensor_size=size)
    rc, _, err = _run(capsys, seconds, "--out", tmp_path / "c.h5", "--window-events", "1000", "--time-unit", "us")
    assert rc == 0, err
    assert "more than any event camera records (over 1e+10); as s they span 0.0899 s" in err, err
    assert "t was read as us, as --time-unit said: give the unit it is in" in err, err
    rc, _, err = _run(capsys, seconds, "--out", tmp_path / "d.h5", "--window-events", "1000")
    assert rc == 0 and "the events' times" not in err, err


def test_npz_time_dtype_reads_the_header(tmp_path):
    for dtype in (np.int64, np.uint32, np.float64, np.float32):
        path = tmp_path / f"{np.dtype(dtype).name}.npz"
        np.savez(path, t=np.arange(3, dtype=dtype), x=np.zeros(3), y=np.zeros(3), p=np.ones(3))
        assert npz_time_dtype(path) == np.dtype(dtype)
        np.savez_compressed(path, t=np.arange(3, dtype=dtype), x=np.zeros(3))
        assert npz_time_dtype(path) == np.dtype(dtype)
    assert default_time_unit(np.int16) == "us" and default_time_unit(np.float32) == "s"
    assert default_time_unit("m8[ms]") is None and default_time_unit(np.bool_) is None
    np.savez(tmp_path / "no_t.npz", x=np.zeros(3))
    with pytest.raises(EventsError, match=r"no_t.npz: missing array\(s\) \['t'\]"):
        npz_time_dtype(tmp_path / "no_t.npz")
    (tmp_path / "bad.npz").write_bytes(b"PK not a zip")
    with pytest.raises(EventsError, match="bad.npz: cannot read as .npz"):
        npz_time_dtype(tmp_path / "bad.npz")


def test_npz_time_dtype_of_an_archive_whose_members_have_no_npy_suffix(tmp_path, capsys):
    """np.load (so load_npz) reads a zip whose members are named t, x, y, p: npz_time_dtype said "missing array(s)
    ['t']" of it, and cmax solve --time-unit refused a file it had just read."""
    src = _npz(tmp_path)
    bare = tmp_path / "bare.npz"
    with np.load(src) as data, zipfile.ZipFile(bare, "w") as archive:
        for key in data.files:
            buffer = io.BytesIO()
            np.save(buffer, data[key])
            archive.writestr(key, buffer.getvalue())
    assert npz_time_dtype(bare) == np.dtype(np.int64)
    rc, _, err = _run(capsys, bare, "--out", tmp_path / "r.h5", "--time-unit", "us")
    assert rc == 0, err
    assert "time_unit" not in read_result(tmp_path / "r.h5", load_flow=False).attrs


def test_a_calibration_that_is_not_text_is_a_one_line_error(tmp_path, capsys):
    """A binary file given as --calib (cmax solve) or to cmax info names the file (it was a UnicodeDecodeError
    traceback in cmax solve, and a message without the file in cmax info)."""
    src, _ = _mvsec(tmp_path)
    calib = tmp_path / "camchain-bin.yaml"
    calib.write_bytes(b"\xff\xfe\x00 not yaml")
    rc, _, err = _run(capsys, src, "--out", tmp_path / "r.h5", "--method", "rotation", "--calib", calib)
    assert rc == 2 and err.startswith("cmax: error: --calib: ") and f"{calib}: not a text (YAML) file" in err, err
    assert "Traceback" not in err and not (tmp_path / "r.h5").exists()
    rc = main(["info", str(calib)])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(f"cmax: error: {calib}: not a text (YAML) file"), err


def test_resume_onto_a_damaged_result_is_a_one_line_error(tmp_path, capsys):
    """--resume onto a result whose settings (attrs_json) or status are damaged names the file and the key and
    asks for --overwrite (it was a JSONDecodeError / TypeError traceback); cmax info says the same."""
    src = _npz(tmp_path)
    out = tmp_path / "r.h5"
    rc, _, err = _run(capsys, src, "--out", out)
    assert rc == 0, err
    with h5py.File(out, "a") as f:
        f.attrs["attrs_json"] = "{bad"
    before = out.read_bytes()
    rc, _, err = _run(capsys, src, "--out", out, "--resume")
    assert rc == 2 and err.startswith(f"cmax: error: {out} exists but cannot be read ({out}: attribute attrs_json "
                                      "is not JSON") and "use overwrite" in err, err
    assert len(err.strip().splitlines()) == 1 and out.read_bytes() == before
    rc = main(["info", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith(f"cmax: error: {out}: attribute attrs_json is not JSON"), err


def test_output_that_is_a_folder_is_refused_before_anything_is_written(tmp_path, capsys):
    src = _npz(tmp_path)
    folder = tmp_path / "out"
    folder.mkdir()
    for extra in ((), ("--overwrite",), ("--resume",)):
        rc, _, err = _run(capsys, src, "--out", folder, *extra)
        assert rc == 2 and f"--out {folder} is a folder; name the file to write" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ev.npz", "out"] and not any(folder.iterdir())
    # below a file no folder can be made: said so, not "File exists" of the file above
    rc, _, err = _run(capsys, src, "--out", src / "sub" / "r.h5")
    assert rc == 2 and f"--out {src / 'sub' / 'r.h5'}: {src} is a file, so no folder can be made there" in err
    rc = main(["simulate", "rotation", "--out", str(src / "sims"), "--duration", "0.1"])
    assert rc == 2 and f"{src} is a file, so no folder can be made there" in capsys.readouterr().err
    rc, _, err = _run(capsys, src, "--out", tmp_path / "r2.h5", "--figure", src / "f.png")
    assert rc == 2 and f"--figure {src / 'f.png'}: {src} is a file" in err and not (tmp_path / "r2.h5").exists()
    rc = main(["demo", "--quick", "--out", str(src / "demo")])
    assert rc == 2 and f"--out {src / 'demo'}: {src} is a file" in capsys.readouterr().err
    # a very high --min-window-events is said to take every event
    rc, _, err = _run(capsys, src, "--out", tmp_path / "r.h5", "--min-window-events", 10**8)
    assert rc == 0 and "is more than the input's 3000 events: every window is solved on all of them" in err
    # as many as the input holds is no more than it: no note
    rc, _, err = _run(capsys, src, "--out", tmp_path / "r3.h5", "--min-window-events", 3000)
    assert rc == 0 and "is more than the input's" not in err, err


def test_smoke_real_davis346_sample(tmp_path, capsys):
    """Real DAVIS 346 events (first 3000, about 90 ms) through the whole command."""
    npz = _davis_slice(tmp_path)
    out = tmp_path / "r.h5"
    rc, stdout, err = _run(capsys, npz, "--out", out, "--window-ms", 30)
    assert rc == 0, err
    r = read_result(out)
    assert r.sensor_size == (260, 346) and r.num_events.sum() == 3000
    assert all(s in ("ok", "too_few_events") for s in r.status) and "ok" in r.status
    assert np.all(np.isfinite(r.flow_px_per_s))


def test_a_full_disk_says_what_was_kept(tmp_path, capsys, monkeypatch):
    import errno

    import cmax.driver

    npz = _davis_slice(tmp_path)
    written = []

    def write_part(parts, k, record, real=cmax.driver._write_part):
        if written:
            raise OSError(errno.ENOSPC, "No space left on device")
        written.append(k)
        real(parts, k, record)

    monkeypatch.setattr(cmax.driver, "_write_part", write_part)
    rc, _, err = _run(capsys, npz, "--out", tmp_path / "r.h5", "--window-ms", 30)
    assert rc == 2
    assert ("cmax: error: [Errno 28] No space left on device (not enough disk space); finished windows are kept, run "
            "again with --resume once there is room to continue") in err
    assert [p.name for p in (tmp_path / "r.h5.parts").glob("*.npz")] == ["0000000.npz"]


def test_running_out_of_memory_says_what_was_kept(tmp_path, capsys, monkeypatch):
    """A MemoryError (``cmax simulate --duration 1e9`` asked numpy for 1.46 TiB) is an error message saying
    what was kept, not a traceback: finished windows of a solve, nothing of a simulation."""
    import cmax.driver
    import eval.simulator

    npz = _davis_slice(tmp_path)
    written = []

    def write_part(parts, k, record, real=cmax.driver._write_part):
        if written:
            raise MemoryError("Unable to allocate 1.46 TiB for an array")
        written.append(k)
        real(parts, k, record)

    monkeypatch.setattr(cmax.driver, "_write_part", write_part)
    rc, _, err = _run(capsys, npz, "--out", tmp_path / "r.h5", "--window-ms", 30)
    assert rc == 2 and "Traceback" not in err
    assert err.strip() == ("cmax: error: out of memory (Unable to allocate 1.46 TiB for an array); finished windows "
                           "are kept, run again with --resume with more memory free or fewer --jobs to continue; other "
                           "windows (fewer events per window, a shorter --window-ms) are a new run (--overwrite)")
    # the advice holds: --resume with the same windows continues (it refuses other windows or settings)
    monkeypatch.undo()
    rc, stdout, err = _run(capsys, npz, "--out", tmp_path / "r.h5", "--window-ms", 30, "--resume", "--jobs", 1)
    assert rc == 0 and "3 windows (2 solved now, 1 reused)" in stdout, err

    def simulate(*args, **kwargs):
        raise MemoryError()

    monkeypatch.setattr(eval.simulator, "simulate", simulate)
    out = tmp_path / "sim"
    rc = main(["simulate", "rotation", "--out", str(out), "--name", "x", "--duration", "1e9"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("cmax: error: out of memory (an allocation failed); nothing was written; run "
                                      "again with less to hold"), err
    assert not out.exists() or not any(out.iterdir())


def test_running_out_of_memory_in_training_advises_what_a_resume_allows(tmp_path):
    """A resumed training run refuses another batch_size or num_events (they change what is trained): the advice
    after a MemoryError was "run again with --resume with ... a smaller batch", which a resume then refused."""
    import argparse

    from learned.train import _RESUMABLE_CHANGES
    from scripts.cli import _out_of_memory_kept

    args = argparse.Namespace(command="train", out=str(tmp_path))
    fresh = _out_of_memory_kept(args)
    assert "--resume" not in fresh.replace("without --resume", "") and "smaller batch_size" in fresh
    (tmp_path / "checkpoint.pt").write_bytes(b"")
    kept = _out_of_memory_kept(args)
    assert kept.startswith("the run's last checkpoint is kept, run again with --resume with more memory free")
    assert "batch_size or num_events is a new run" in kept
    # a training step's MemoryError already says the checkpoint is kept: the advice does not say it again (the
    # printed message said "checkpoint is kept" twice)
    what = "step 7: cpu ran out of memory with batch_size 2 (...); stopped, the last good checkpoint is kept (x)"
    after = _out_of_memory_kept(args, what)
    assert after == ("run again with --resume with more memory free (num_workers may change on a resume) to continue "
                     "from that checkpoint; a smaller batch_size or num_events is a new run, in another run folder")
    assert f"{what}; {after}".count("checkpoint is kept") == 1
    assert _out_of_memory_kept(args, "Unable to allocate 1.46 TiB for an array") == kept  # (it says nothing kept)
    assert "num_workers" in _RESUMABLE_CHANGES and not {"batch_size", "num_events"} & set(_RESUMABLE_CHANGES)


def test_an_output_file_system_that_cannot_be_written_is_said_so(tmp_path, capsys, monkeypatch):
    """A read-only mount is refused as such, before any window (it was "the disk has 0 GB free"); on a virtual
    file system (no size: /proc) the free space is not checked, and the folder that cannot be written in is named
    with the option, before anything is read."""
    import errno
    from types import SimpleNamespace

    import cmax.atomic

    src = _npz(tmp_path)
    out = tmp_path / "ro" / "r.h5"
    monkeypatch.setattr(cmax.atomic, "_statvfs", lambda path: SimpleNamespace(f_flag=os.ST_RDONLY))
    rc, _, err = _run(capsys, src, "--out", out)
    assert rc == 2 and err == (f"cmax: error: [Errno {errno.EROFS}] {out}.parts: the run's part files and result "
                               f"cannot be written there: the file system of {tmp_path} is mounted read-only\n"), err
    assert not (tmp_path / "ro").exists()
    monkeypatch.undo()
    if Path("/proc/self").is_dir():
        rc, _, err = _run(capsys, src, "--out", "/proc/self/r.h5")
        assert rc == 2 and "GB free" not in err and err == (
            "cmax: error: --out /proc/self/r.h5: cannot write in /proc/self (no permission to create files there); "
            "choose another --out\n"), err


def test_an_out_below_a_folder_this_user_cannot_enter_names_the_option(tmp_path, capsys, monkeypatch):
    """A folder above --out that this user may not enter (Path.exists raises PermissionError there) was a bare
    "[Errno 13] Permission denied: PATH" naming no option. (Root enters every folder: the denial is stood in for.)"""
    src = _npz(tmp_path)
    locked = tmp_path / "locked"
    exists = Path.exists

    def denied(self, *args, **kwargs):
        if self == locked / "deeper":
            raise PermissionError(13, "Permission denied", str(self))
        return exists(self, *args, **kwargs)

    monkeypatch.setattr(Path, "exists", denied)
    out = locked / "deeper" / "r.h5"
    rc, _, err = _run(capsys, src, "--out", out)
    assert rc == 2 and err == (f"cmax: error: --out {out}: cannot reach {locked / 'deeper'} (no permission to enter "
                               "a folder above it); choose another --out\n"), err


def test_real_recording_every_window_with_min_window_events(tmp_path, capsys):
    """The bundled recording, every 30 ms window solved on the 2,000 events centred on it (the demo's
    settings): on each window's own events the flow lowers the loss and sharpens the image of warped
    events (the contrast of its Gaussian IWE, sigma 1 px); the Gaussian-smoothed bilinear image, which
    favours zero flow's integer coordinates, keeps or gains contrast."""
    from scipy.ndimage import gaussian_filter

    from cmax.events import load_npz
    from cmax.loss_kernels import TimestampLoss, splat
    from cmax.objectives import iwe_contrast

    data = ROOT / "tests" / "data" / "davis346_sample.npz"
    out = tmp_path / "real.h5"
    rc, _, err = _run(capsys, data, "--out", out, "--window-ms", 30, "--sensor-size", 260, 346,
                      "--min-window-events", 2000)
    assert rc == 0, err
    r = read_result(out)
    assert len(r) == 79 and all(s == "ok" for s in r.status)
    events = load_npz(data, sensor_size=(260, 346))
    h, w, m = 260, 346, 48
    loss = TimestampLoss((h + 2 * m, w + 2 * m), (0.0, 1.0), 0.05, normalize=False)
    gains, ratios, sharper = [], [], []
    for k in range(len(r)):
        t0, t1 = float(r.t0_s[k]), float(r.t1_s[k])
        e = events.slice_time(t0, t1)
        x, y = e.x.astype(np.float64), e.y.astype(np.float64)
        tau = (e.t - t0) / (t1 - t0)
        pol = (e.p <= 0).astype(np.int64)
        iy, ix = np.round(y).astype(int), np.round(x).astype(int)
        u = r.flow_px_per_s[k, 0, iy, ix].astype(np.float64) * (t1 - t0)
        v = r.flow_px_per_s[k, 1, iy, ix].astype(np.float64) * (t1 - t0)
        rng = np.random.default_rng(0)  # the solver's 0.7 px dither of integer coordinates
        xd, yd = x + (rng.random(x.size) - 0.5) * 0.7 + m, y + (rng.random(x.size) - 0.5) * 0.7 + m
        zero = np.zeros_like(u)
        gains.append(1.0 - loss(xd, yd, tau, pol, u, v, grad=False) / loss(xd, yd, tau, pol, zero, zero, grad=False))
        one = np.zeros(x.size, np.int64)
        before = gaussian_filter(splat(x, y, (h, w), one)[0], 1.0).var()
        after = gaussian_filter(splat(x + (0.5 - tau) * u, y + (0.5 - tau) * v, (h, w), one)[0], 1.0).var()
        ratios.append(after / before)
        sharper.append(iwe_contrast(x, y, tau, u, v, (h, w)) / iwe_contrast(x, y, tau, zero, zero, (h, w)))
    # measured (2026-12-13): loss lower on all 79 windows, by 7.9 % or more (mean 13.7 %); Gaussian IWE
    # contrast higher on all 79, by 2.5 % or more (mean 5.8 %); smoothed bilinear contrast higher on 77, the
    # other two at 0.996 of zero flow's. Without --min-window-events: loss lower on 76 (three windows of
    # about 940 events reported as no motion), smoothed bilinear contrast higher on 70, down to 0.984.
    assert min(gains) > 0.05
    assert min(sharper) > 1.01
    assert min(ratios) > 0.99 and np.mean(np.array(ratios) > 1.0) > 0.95


def test_progress_bars_only_on_a_terminal(tmp_path, capsys, monkeypatch):
    """stderr captured (not a terminal): no bar unless CMAX_PROGRESS=1; CMAX_PROGRESS=0 wins over a terminal."""
    npz = _npz(tmp_path)
    monkeypatch.delenv("CMAX_PROGRESS", raising=False)
    assert main(["solve", str(npz), "--out", str(tmp_path / "a.h5"), "--window-ms", "30"]) == 0
    assert "%|" not in capsys.readouterr().err
    monkeypatch.setenv("CMAX_PROGRESS", "1")
    assert main(["solve", str(npz), "--out", str(tmp_path / "b.h5"), "--window-ms", "30"]) == 0
    assert "cmax solve: 100%|" in capsys.readouterr().err
    monkeypatch.setenv("CMAX_PROGRESS", "0")
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    assert main(["solve", str(npz), "--out", str(tmp_path / "c.h5"), "--window-ms", "30"]) == 0
    assert "%|" not in capsys.readouterr().err
    # a terminal draws them; "yes" is a 1; a value of neither kind is named and ignored
    monkeypatch.delenv("CMAX_PROGRESS")
    assert main(["solve", str(npz), "--out", str(tmp_path / "d.h5"), "--window-ms", "30"]) == 0
    assert "cmax solve: 100%|" in capsys.readouterr().err
    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    monkeypatch.setenv("CMAX_PROGRESS", "yes")
    assert main(["solve", str(npz), "--out", str(tmp_path / "e.h5"), "--window-ms", "30"]) == 0
    assert "cmax solve: 100%|" in capsys.readouterr().err
    monkeypatch.setenv("CMAX_PROGRESS", "maybe")
    assert main(["solve", str(npz), "--out", str(tmp_path / "f.h5"), "--window-ms", "30"]) == 0
    err = capsys.readouterr().err
    assert "CMAX_PROGRESS='maybe' is not 1 or 0" in err and "%|" not in err


def test_convert_to_ecd_of_the_right_camera_refuses_the_gt_poses(tmp_path, capsys):
    """``cmax convert --to ecd --camera right --gt GT`` wrote the right camera's folder without groundtruth.txt and
    said nothing of it (the GT file's poses are the left camera's); now refused before anything is written, as
    ``--to dsec`` refuses the right camera's flow GT. The left camera's folder gets its poses."""
    from eval.simulator import simulate

    sim = simulate("rotation", tmp_path / "sim", duration_s=0.1, seed=0, progress=False, camera_scale=0.25)
    out = tmp_path / "ecd"
    rc = main(["convert", str(sim["data"]), "--to", "ecd", "--out", str(out), "--gt", str(sim["gt"]), "--camera",
               "right"])
    err = capsys.readouterr().err
    assert rc == 2 and "--gt: the GT file's poses are the left camera's (davis/left/pose)" in err, err
    assert not out.exists()
    assert main(["convert", str(sim["data"]), "--to", "ecd", "--out", str(out), "--camera", "right"]) == 0
    assert not (out / "groundtruth.txt").exists()
    assert main(["convert", str(sim["data"]), "--to", "ecd", "--out", str(tmp_path / "left"), "--gt",
                 str(sim["gt"])]) == 0
    assert (tmp_path / "left" / "groundtruth.txt").is_file()


@pytest.mark.parametrize("method", ["patch", "rotation", "egomotion"])
def test_stereo_depth_matching_without_the_stereo_method_is_refused(tmp_path, capsys, method):
    """``--stereo-depth matching``, the default's name, was taken silently by every method (only ``scale`` was
    refused), so ``--method egomotion --stereo-depth matching`` solved the monocular method as if no option had been
    given. Both values are refused without ``--method stereo-egomotion`` now (before the input is read), and taken
    with it."""
    from scripts.cli import _check_solve_args, build_parser

    calib = [] if method == "patch" else ["--calib", tmp_path / "calib"]
    for depth in ("matching", "scale"):
        rc, _, err = _run(capsys, tmp_path / "e.npz", "--out", tmp_path / "r.h5", "--method", method, *calib,
                          "--stereo-depth", depth)
        assert rc == 2 and "cmax: error: --stereo-depth applies to --method stereo-egomotion" in err, err
    for depth in (["--stereo-depth", "matching"], [], ["--stereo-depth", "scale"]):
        args = build_parser().parse_args(["solve", "x_data.hdf5", "--out", str(tmp_path / "r.h5"), "--method",
                                          "stereo-egomotion", "--calib", "c", *depth])
        _check_solve_args(args)  # (no error)
    # the options of the matching depth take --stereo-depth matching as they take the default
    args = build_parser().parse_args(["solve", "x_data.hdf5", "--out", str(tmp_path / "r.h5"), "--method",
                                      "stereo-egomotion", "--calib", "c", "--stereo-depth", "matching",
                                      "--no-static-depth", "--smooth-velocity", "0.2", "--smooth-refine"])
    _check_solve_args(args)


def test_figure_with_flicker_filter_draws_the_events_the_solver_was_given(tmp_path, capsys, monkeypatch):
    """``--figure`` with ``--flicker-filter``: the figure and its contrast line took every raw event, a lamp's too,
    moved by the flow (the gain they report was the lamp's smear: median x1.008 against x1.040 without it on a
    simulated flashing scene); now the events drawn are those the solver was given, the flickering pixels' removed
    (by the filter's detection on the window's own events)."""
    from cmax.flicker import remove_flicker
    from tests.cmax.test_flicker import SHAPE, _with_lamp
    from tests.eval._figures import solve_figure_sources

    ev, lamp, _ = _with_lamp()
    npz = tmp_path / "lamp.npz"
    np.savez(npz, t=ev.t, x=ev.x.astype(np.int64), y=ev.y.astype(np.int64), p=np.where(ev.p > 0, 1, 0),
             sensor_size=np.array(SHAPE))
    seen = solve_figure_sources(monkeypatch)
    rc, stdout, err = _run(capsys, npz, "--flicker-filter", "--window-ms", 50, "--figure", tmp_path / "f.png",
                           "--out", tmp_path / "r.h5")
    assert rc == 0, err
    assert "figure ->" in stdout and (tmp_path / "f.png").is_file()
    r = read_result(tmp_path / "r.h5", load_flow=False)
    assert len(r) == 2 and all(n > 0 for n in r.extras["flicker_pixels"])
    for source in (seen["figure"], seen["contrast"]):
        for k in range(len(r)):
            i0, i1 = int(r.event_i0[k]), int(r.event_i1[k])
            raw = ev.slice_time(float(r.t0_s[k]), float(r.t1_s[k]))
            assert len(raw) == i1 - i0 and lamp[raw.y.astype(int), raw.x.astype(int)].any()
            got = source.events(i0, i1)
            want = remove_flicker(raw, None, 4, 0.6)[0]
            np.testing.assert_array_equal(got.x, want.x)
            np.testing.assert_array_equal(got.t, want.t)
            assert len(got) < len(raw) and not lamp[got.y.astype(int), got.x.astype(int)].any()
