"""``cmax`` as a process: how it stops on a signal (SIGTERM as a batch system or ``kill`` sends it), exit statuses,
and what it leaves on disk then."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cmax.result_file import read_result

ROOT = Path(__file__).resolve().parents[2]

# `cmax solve` whose solver gets a SIGTERM (`kill PID`, a batch system's time limit) while it solves window 2: the
# real command line, its solver wrapped (in the worker processes too, with --jobs: they are forked)
_TERM_IN_WINDOW_2 = """
import os, signal, sys
from scripts import cli
solve, calls = cli.solve_patch_flow, []
def solver(events, t0_s, t1_s, sensor_size, **kwargs):
    calls.append(t0_s)
    if abs(t0_s - float(sys.argv[2])) < 1e-9:
        os.kill(os.getppid() if sys.argv[3] == "parent" else os.getpid(), signal.SIGTERM)
        for _ in range(100):  # the handler runs at the next bytecodes
            sum(range(1000))
    return solve(events, t0_s, t1_s, sensor_size, **kwargs)
cli.solve_patch_flow = solver
sys.exit(cli.main(sys.argv[4:]))
"""


def _events_npz(path: Path) -> Path:
    rng = np.random.default_rng(0)
    n = 4000
    t = np.sort(rng.uniform(0.0, 0.12, n))
    x = np.rint(rng.integers(5, 30, n) + 150.0 * t)
    y = np.rint(rng.integers(5, 25, n) + 80.0 * t)
    np.savez(path, t=(t * 1e6).astype(np.int64), x=x.astype(np.uint16), y=y.astype(np.uint16),
             p=rng.integers(0, 2, n).astype(bool), sensor_size=np.array([48, 64]))
    return path


def _solve_terminated(tmp_path, *extra, who="self"):
    npz = _events_npz(tmp_path / "ev in ü.npz")
    out = tmp_path / "r.h5"
    t0 = np.load(npz)["t"][0] * 1e-6 + 2 * 0.02  # window 2 of the 20 ms windows
    argv = ["solve", str(npz), "--out", str(out), "--window-ms", "20", "--no-progress", *extra]
    done = subprocess.run([sys.executable, "-c", _TERM_IN_WINDOW_2, "x", repr(float(t0)), who, *argv], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    return done, out, argv


def test_sigterm_stops_solve_like_a_ctrl_c(tmp_path):
    done, out, argv = _solve_terminated(tmp_path)
    # one line, the shell's status of a terminated process, nothing on stdout; no traceback
    assert done.returncode == 128 + signal.SIGTERM, done.stderr
    assert done.stderr == ("cmax: terminated (SIGTERM); finished windows are kept, run again with --resume to "
                           "continue\n") and done.stdout == ""
    parts = out.with_name("r.h5.parts")
    assert not out.exists() and sorted(p.name for p in parts.glob("*.npz")) == [
        "0000000.npz", "0000001.npz"]  # the windows before the one under way
    assert not [p for p in parts.iterdir() if p.name.endswith(".tmp")]
    resumed = subprocess.run([sys.executable, "-m", "scripts.cli", *argv, "--resume"], cwd=ROOT, capture_output=True,
                             text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert "6 windows (4 solved now, 2 reused)" in resumed.stdout and read_result(out).status == ("ok",) * 6


def test_sigterm_to_a_solve_with_workers(tmp_path):
    # the worker solving window 2 sends its parent the SIGTERM; the parent stops the run, the workers end with it
    done, out, argv = _solve_terminated(tmp_path, "--jobs", "2", who="parent")
    assert done.returncode == 128 + signal.SIGTERM, done.stderr
    assert done.stderr == ("cmax: terminated (SIGTERM); finished windows are kept, run again with --resume to "
                           "continue\n") and done.stdout == ""
    assert not out.exists()  # (the windows already handed to the workers may all have finished)
    resumed = subprocess.run([sys.executable, "-m", "scripts.cli", *argv, "--resume"], cwd=ROOT, capture_output=True,
                             text=True, timeout=300)
    assert resumed.returncode == 0 and read_result(out).status == ("ok",) * 6, resumed.stderr


def test_a_solve_worker_ends_by_sigterm(tmp_path):
    # a forked worker does not keep the command line's SIGTERM handler (which raises KeyboardInterrupt, caught by
    # the pool as the window's outcome): the pool's terminate() and a batch system's SIGTERM end it
    import pickle

    from cmax import interrupts
    from cmax.driver import _init_worker
    from cmax.velocity_smoothing import _init_refine_worker  # (--smooth-velocity's refinement with --jobs)

    outer = signal.getsignal(signal.SIGTERM)
    try:
        for start in (lambda: _init_worker(None), lambda: _init_refine_worker(pickle.dumps(None))):
            with interrupts.recording():
                assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
                start()
                assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    finally:
        signal.signal(signal.SIGTERM, outer)


# commands run as a user who may not write in the folder (root: switched to nobody once the modules are loaded, as
# root may write anywhere); argv[1]: the command lines, as JSON; prints each one's status and stderr, as JSON
_AS_OTHER_USER = """
import contextlib, io, json, os, sys
from scripts import cli
import eval.simulator, eval.simulator.simulate, learned.train  # (the modules it needs, read while they can be)
import encodings.cp437, encodings.idna, multiprocessing.synchronize
if os.geteuid() == 0:
    os.setgid(65534)
    os.setuid(65534)
answers = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = cli.main(argv)
    answers.append([rc, err.getvalue()])
print(json.dumps(answers))
"""


def _others_may_read(path: Path) -> bool:
    """Whether a user of no group of the owner's may read ``path`` (every folder above it traversable)."""
    import stat

    path = path.resolve()
    return bool(path.stat().st_mode & stat.S_IROTH) and all(p.stat().st_mode & stat.S_IXOTH for p in path.parents)


def test_an_output_where_the_user_cannot_write_is_named_before_any_work():
    import json
    import os

    if os.geteuid() == 0 and not all(_others_may_read(p) for p in (ROOT, Path(sys.prefix), Path(np.__file__).parent)):
        # (root may write anywhere, so the commands run as nobody, who must then read the checkout and the
        # environment: a checkout under /root, say, is private to root)
        pytest.skip("running as root, with the checkout or the environment unreadable by user nobody")
    import os
    import shutil
    import tempfile

    # (a folder of its own under the system's temporary folder: pytest's are private to the user running it)
    tmp_path = Path(tempfile.mkdtemp(prefix="cmax-test-"))
    tmp_path.chmod(0o755)
    npz = _events_npz(tmp_path / "ev.npz")
    npz.chmod(0o644)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        cases = [(["solve", str(npz), "--out", str(locked / "r.h5")], "--out", locked / "r.h5"),
                 (["solve", str(npz), "--out", str(locked / "deeper" / "r.h5")], "--out", locked / "deeper" / "r.h5"),
                 (["solve", str(npz), "--out", str(tmp_path / "r.h5"), "--figure", str(locked / "f.png")], "--figure",
                  locked / "f.png"),
                 (["simulate", "indoor_flying", "--duration", "0.1", "--out", str(locked)], "--out", locked),
                 (["tables", str(tmp_path), "--out", str(locked / "t.md")], "--out", locked / "t.md")]
        done = subprocess.run([sys.executable, "-c", _AS_OTHER_USER, json.dumps([c[0] for c in cases])], cwd=ROOT,
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
        for (argv, option, shown), (rc, err) in zip(cases, json.loads(done.stdout), strict=True):
            assert rc == 2 and err == (f"cmax: error: {option} {shown}: cannot write in {locked} (no permission "
                                       f"to create files there); choose another {option}\n"), (argv, err)
        assert os.listdir(locked) == []
    finally:
        locked.chmod(0o755)
        shutil.rmtree(tmp_path)


def test_an_input_whose_name_is_not_utf8_is_refused_before_any_window(tmp_path, capsys):
    # a Latin-1 file name (b"\xff"): Python hands it on as a lone surrogate, which the result file's HDF5 attributes
    # (source_file) cannot hold; the run solved every window, then failed with a traceback assembling the result
    import os

    from scripts.cli import main

    npz = _events_npz(tmp_path / os.fsdecode(b"ev\xff.npz"))
    out = tmp_path / "r.h5"
    rc = main(["solve", str(npz), "--out", str(out), "--window-ms", "20", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err == (f"cmax: error: source_file {tmp_path}/ev\\xff.npz: not UTF-8 text (a file name in "
                               "another encoding?), which the result file cannot record; rename it (or link it) to a "
                               "UTF-8 name\n"), err
    assert not out.exists() and not out.with_name("r.h5.parts").exists()
    os.link(npz, tmp_path / "ev.npz")  # as the message says
    rc = main(["solve", str(tmp_path / "ev.npz"), "--out", str(out), "--window-ms", "20", "--no-progress"])
    assert rc == 0 and read_result(out).status == ("ok",) * 6


# a stand-in command that draws a bar on stderr (as `cmax solve` on a terminal) and warns while it is drawn
_WARN_DURING_A_BAR = """
import sys, warnings
from tqdm import tqdm
from scripts import cli
def run(args):
    with tqdm(total=3, desc="cmax solve", unit="window", file=sys.stderr, mininterval=0) as bar:
        bar.update(1)
        warnings.warn("window 1: computing it again", UserWarning, stacklevel=1)
        bar.update(2)
    return 0
cli.COMMANDS = [(n, h, a, run if n == "tables" else r) for n, h, a, r in cli.COMMANDS]
status = cli.main(["tables", "unused"])
assert warnings.showwarning is warnings._showwarning_orig  # given back
sys.exit(status)
"""


def test_a_warning_during_a_progress_bar_goes_on_a_line_of_its_own():
    # the bar is taken off its line first (the warning was printed after the bar's text, "...window/s]cmax: warning:
    # ...") and drawn again after it. (A process of its own: pytest records the warnings of a test)
    done = subprocess.run([sys.executable, "-c", _WARN_DURING_A_BAR], cwd=ROOT, capture_output=True, timeout=120)
    err = done.stderr.decode()  # (bytes: text=True would turn the bar's carriage returns into newlines)
    assert done.returncode == 0, err
    at = err.index("cmax: warning: window 1: computing it again\n")
    assert err[at - 1] == "\r" and err[:at].rstrip("\r ").endswith("window/s]"), repr(err)  # the bar's line cleared
    assert "3/3" in err[at:]  # the bar drawn again below it
