"""The sequence driver: correct windows reach the solver, parallel == serial, bad windows flagged,
resume never redoes or loses a finished window, bad input is refused clearly."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import sys
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from cmax.driver import (
    DriverError,
    InMemorySource,
    ResultInUseError,
    Window,
    parts_dir_for,
    result_lock,
    run_windows,
    solve_window,
    windows_at,
    windows_by_count,
    windows_by_time,
)
from cmax.events import from_arrays
from cmax.patch_flow import PatchFlowConfig, solve_patch_flow
from cmax.result_file import read_result, summarize

SIZE = (48, 64)  # (H, W)


def _events(n: int = 3000, duration: float = 0.2, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, duration, n)) + 100.0
    x = rng.integers(0, SIZE[1], n)
    y = rng.integers(0, SIZE[0], n)
    return from_arrays(x, y, t, rng.integers(0, 2, n), SIZE)


@dataclass
class FakeResult:
    """Result-like: flow encodes what the solver saw; an extra (3,) array and an int field."""

    flow_px_per_s: np.ndarray
    loss_before: float
    loss_after: float
    iterations: int
    seconds: float
    status: str
    num_events: int
    angular_velocity_rad_per_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    evaluations: int = 0


def fake_solver(
    events, t0_s, t1_s, sensor_size, *, scale=1.0, log=None, fail_at=(), interrupt_at=None, die_at=None
):
    """Deterministic function of the window's events (so results can be checked by hand)."""
    if log is not None:
        with open(log, "a") as fh:
            fh.write(f"{t0_s!r}\n")
    if interrupt_at is not None and abs(t0_s - interrupt_at) < 1e-12:
        raise KeyboardInterrupt
    if die_at is not None and abs(t0_s - die_at) < 1e-12:
        os._exit(3)  # a worker process killed mid-window (as by the OOM killer)
    for t_fail in fail_at:
        if abs(t0_s - t_fail) < 1e-12:
            raise RuntimeError("boom\nsecond line")
    h, w = sensor_size
    flow = np.empty((2, h, w), np.float32)
    flow[0] = len(events) * scale
    flow[1] = float(events.x.mean())
    return FakeResult(
        flow,
        float(events.t.sum() - len(events) * t0_s),
        float(events.y.sum()),
        len(events) % 7,
        0.25,
        "ok",
        len(events),
        np.array([events.t.min(), events.t.max(), t1_s - t0_s]),
        int(events.p.sum()),
    )


def _dead_pid() -> int:
    import subprocess

    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid  # reaped: no process has it now


def _calls(log) -> list[float]:
    return [float(s) for s in log.read_text().split()] if log.exists() else []


def _naive_window(ev, t0, t1):
    m = (ev.t >= t0) & (ev.t < t1)
    return ev.x[m], ev.y[m], ev.t[m], ev.p[m]


def _assert_same_files(a, b):
    ra, rb = read_result(a), read_result(b)
    for name in (
        "t0_s",
        "t1_s",
        "flow_px_per_s",
        "loss_before",
        "loss_after",
        "seconds",
        "iterations",
        "num_events",
        "event_i0",
        "event_i1",
    ):
        np.testing.assert_array_equal(getattr(ra, name), getattr(rb, name), err_msg=name)
    assert ra.status == rb.status and ra.attrs == rb.attrs
    assert sorted(ra.extras) == sorted(rb.extras)
    for name in ra.extras:
        np.testing.assert_array_equal(ra.extras[name], rb.extras[name])


def test_windows_by_time_and_count_match_naive():
    ev = _events(1000, 0.1)
    ws = windows_by_time(ev, 0.02)
    assert ws[0].t0_s == ev.t[0] and ws[-1].t1_s > ev.t[-1]
    assert sum(w.e1 - w.e0 for w in ws) == len(ev)
    for w in ws:
        np.testing.assert_array_equal(ev.t[w.e0 : w.e1], _naive_window(ev, w.t0_s, w.t1_s)[2])
    wc = windows_by_count(ev, 300)
    assert [(w.e0, w.e1) for w in wc] == [(0, 300), (300, 600), (600, 900), (900, 1000)]
    assert wc[1].t0_s == ev.t[300] and wc[1].t1_s == ev.t[599]


def test_run_serial_stores_what_the_solver_saw(tmp_path):
    ev = _events()
    windows = windows_by_time(ev, 0.02)
    out = tmp_path / "r.h5"
    report = run_windows(
        partial(fake_solver, scale=2.0),
        InMemorySource(ev),
        windows,
        out,
        progress=False,
        attrs={"method": "fake", "solver": {"scale": 2.0}},
    )
    assert report.windows == len(windows) == 10 and report.computed == 10 and report.reused == 0
    assert not parts_dir_for(out).exists()  # parts are removed once the result is written
    r = read_result(out)
    assert r.sensor_size == SIZE and r.attrs == {"method": "fake", "solver": {"scale": 2.0}}
    assert r.status == ("ok",) * 10
    assert sorted(r.extras) == ["angular_velocity_rad_per_s", "evaluations"]
    for k, w in enumerate(windows):
        x, y, t, p = _naive_window(ev, w.t0_s, w.t1_s)
        assert r.t0_s[k] == w.t0_s and r.t1_s[k] == w.t1_s
        assert r.num_events[k] == len(t) and (r.event_i0[k], r.event_i1[k]) == (w.e0, w.e1)
        np.testing.assert_array_equal(r.flow_px_per_s[k, 0], np.float32(len(t) * 2.0))
        np.testing.assert_allclose(r.flow_px_per_s[k, 1], x.mean(), rtol=1e-6)
        assert r.loss_after[k] == pytest.approx(y.sum()) and r.iterations[k] == len(t) % 7
        np.testing.assert_array_equal(
            r.extras["angular_velocity_rad_per_s"][k], [t.min(), t.max(), w.t1_s - w.t0_s]
        )
        assert r.extras["evaluations"][k] == p.sum()
        assert r.seconds[k] == 0.25


def test_writing_the_result_shows_its_progress(tmp_path, capsys):
    """After the last window the parts are assembled into the result (about 10 ms a window at 260 x 346: minutes
    for a long sequence's frame windows) with the run's bar already at its end and nothing else said: a bar of
    its own counts the windows written (none without ``progress``)."""
    from cmax.driver import run_records

    ev = _events()
    windows = windows_by_time(ev, 0.02)
    run_windows(fake_solver, InMemorySource(ev), windows, tmp_path / "r.h5", progress=True, attrs={"method": "fake"})
    err = capsys.readouterr().err
    assert re.search(rf"cmax solve: writing the result: 100%.*{len(windows)}/{len(windows)}", err), err
    first = run_windows(fake_solver, InMemorySource(ev), windows, tmp_path / "q.h5", progress=False)
    assert "writing the result" not in capsys.readouterr().err
    rec = read_result(first.path)

    def record_of(k, w):
        from cmax.result_file import WindowRecord

        return WindowRecord(w.t0_s, w.t1_s, rec.flow_px_per_s[k], 1.0, 1.0, 0.0, 0, w.e1 - w.e0, "ok", w.e0, w.e1)

    run_records(record_of, windows, tmp_path / "p.h5", SIZE, desc="cmax predict", progress=True)
    assert re.search(r"cmax predict: writing the result: 100%", capsys.readouterr().err)


def test_parallel_equals_serial(tmp_path):
    ev = _events()
    windows = windows_by_time(ev, 0.025)
    run_windows(fake_solver, InMemorySource(ev), windows, tmp_path / "a.h5", jobs=1, progress=False)
    run_windows(fake_solver, InMemorySource(ev), windows, tmp_path / "b.h5", jobs=2, progress=False)
    _assert_same_files(tmp_path / "a.h5", tmp_path / "b.h5")


@pytest.mark.parametrize("jobs", [1, 2])
def test_bad_windows_are_flagged_and_the_run_goes_on(tmp_path, jobs):
    ev = _events(2000, 0.1)
    t = ev.t
    same_t = from_arrays(np.arange(50) % SIZE[1], np.zeros(50), np.full(50, 200.0), np.ones(50), SIZE)
    windows = [
        Window(t[0], t[500], 0, 500),  # ok
        Window(t[500], t[500], 500, 500),  # t1 == t0
        Window(t[600], t[500], 600, 600),  # t1 < t0
        Window(t[700], t[705], 700, 705),  # 5 events < min_events
        Window(t[800], t[1200], 800, 1200),  # solver raises
        Window(t[1200], t[1999], 1200, 1999),  # ok
    ]
    out = tmp_path / "bad.h5"
    run_windows(
        partial(fake_solver, fail_at=(t[800],)),
        InMemorySource(ev),
        windows,
        out,
        min_events=10,
        progress=False,
        jobs=jobs,
    )
    r = read_result(out)
    assert r.status[:4] == ("ok", "zero_duration", "zero_duration", "too_few_events")
    assert r.status[4] == "error: RuntimeError: boom second line"  # one line
    assert r.status[5] == "ok"
    for k in (1, 2, 3, 4):
        assert np.all(r.flow_px_per_s[k] == 0) and np.isnan(r.loss_before[k]) and np.isnan(r.loss_after[k])
        assert np.all(np.isnan(r.extras["angular_velocity_rad_per_s"][k]))
    assert r.num_events.tolist() == [500, 0, 0, 5, 400, 799]
    # all events at one timestamp: zero duration even though t1 > t0
    rec = solve_window(fake_solver, InMemorySource(same_t), Window(199.0, 201.0, 0, 50), SIZE, min_events=10)
    assert rec.status == "zero_duration" and rec.num_events == 50


def test_resume_after_interrupt_redoes_nothing_and_equals_uninterrupted(tmp_path):
    ev = _events()
    windows = windows_by_time(ev, 0.02)
    source = InMemorySource(ev)
    out = tmp_path / "r.h5"
    log = tmp_path / "calls.txt"
    with pytest.raises(KeyboardInterrupt):
        run_windows(
            partial(fake_solver, log=log, interrupt_at=windows[3].t0_s), source, windows, out, progress=False
        )
    assert not out.exists()
    parts = sorted(p.name for p in parts_dir_for(out).glob("*.npz"))
    assert parts == ["0000000.npz", "0000001.npz", "0000002.npz"]
    log.unlink()
    with pytest.raises(DriverError, match="unfinished run"):
        run_windows(fake_solver, source, windows, out, progress=False)
    report = run_windows(partial(fake_solver, log=log), source, windows, out, resume=True, progress=False)
    assert report.computed == 7 and report.reused == 3
    assert _calls(log) == [w.t0_s for w in windows[3:]]  # finished windows were not redone
    run_windows(fake_solver, source, windows, tmp_path / "ref.h5", progress=False)
    _assert_same_files(out, tmp_path / "ref.h5")
    # resuming a finished result does nothing at all
    log.unlink()
    report = run_windows(partial(fake_solver, log=log), source, windows, out, resume=True, progress=False)
    assert report.computed == 0 and report.reused == 10 and _calls(log) == []


def test_an_empty_parts_folder_without_its_manifest_is_started_afresh(tmp_path):
    """A run killed between making RESULT.h5.parts/ and writing its manifest.json (milliseconds) left an empty
    folder that --resume refused as unreadable ("cannot read ...; use overwrite") and a plain rerun as an
    unfinished run. Holding nothing, it is removed and the run starts afresh, either way; a folder that holds
    anything is still refused."""
    ev = _events()
    windows = windows_by_time(ev, 0.02)
    source = InMemorySource(ev)
    run_windows(fake_solver, source, windows, tmp_path / "ref.h5", progress=False)
    for i, resume in enumerate((True, False)):
        out = tmp_path / f"r{i}.h5"
        parts_dir_for(out).mkdir()
        report = run_windows(fake_solver, source, windows, out, resume=resume, progress=False)
        assert report.computed == len(windows) and report.reused == 0
        _assert_same_files(out, tmp_path / "ref.h5")
        assert not parts_dir_for(out).exists()
    out = tmp_path / "r2.h5"
    parts_dir_for(out).mkdir()
    (parts_dir_for(out) / "0000000.npz").write_bytes(b"a part of some run")
    with pytest.raises(DriverError, match=r"manifest\.json: cannot read"):
        run_windows(fake_solver, source, windows, out, resume=True, progress=False)


def test_a_run_the_disk_cannot_hold_is_refused_before_the_first_window(tmp_path, monkeypatch):
    import shutil

    import cmax.atomic as atomic

    ev = _events()
    windows = windows_by_time(ev, 0.02)  # 10 windows of a 48 x 64 flow: 24,576 bytes of part file each
    source = InMemorySource(ev)
    out = tmp_path / "sub" / "r.h5"
    real = shutil.disk_usage
    free = {"bytes": 19 * 2 * 48 * 64 * 4}  # 10 parts and the result need 20 windows' flows

    def usage(path):
        return real(path)._replace(free=free["bytes"])

    monkeypatch.setattr(atomic.shutil, "disk_usage", usage)
    # a killed run's temporary result beside it: removed before the free space is looked at
    out.parent.mkdir()
    stale = out.parent / f".r.h5.{_dead_pid()}-{atomic.host_tag()}.abcdefgh.tmp"
    stale.write_bytes(b"a killed assembly's")
    os.utime(stale, (0, 0))
    atomic._SWEPT.clear()
    with pytest.raises(DriverError, match=r"10 windows to solve and a result of 10 need at least 0.000492 GB for "
                                          r"the part files in .*r.h5.parts and the result \(a 48 x 64 dense flow "
                                          r"each\), but the disk has 0.000467 GB free"):
        run_windows(fake_solver, source, windows, out, progress=False)
    assert not parts_dir_for(out).exists() and not out.exists()  # nothing started, nothing to clear
    assert not stale.exists()
    # a resume needs room for the windows not done yet (and the result)
    with pytest.raises(KeyboardInterrupt):
        free["bytes"] = real(tmp_path).free
        run_windows(partial(fake_solver, interrupt_at=windows[3].t0_s), source, windows, out, progress=False)
    free["bytes"] = 17 * 2 * 48 * 64 * 4 + 4096
    report = run_windows(fake_solver, source, windows, out, resume=True, progress=False)
    assert report.computed == 7 and report.reused == 3


def test_resume_continues_an_interrupted_overwrite_with_other_settings(tmp_path):
    ev = _events()
    windows = windows_by_time(ev, 0.02)
    source = InMemorySource(ev)
    out = tmp_path / "r.h5"
    run_windows(fake_solver, source, windows, out, attrs={"scale": 1.0}, progress=False)
    with pytest.raises(KeyboardInterrupt):
        run_windows(partial(fake_solver, scale=2.0, interrupt_at=windows[4].t0_s), source, windows, out,
                    attrs={"scale": 2.0}, overwrite=True, progress=False)
    assert read_result(out).attrs == {"scale": 1.0}  # the earlier result is kept meanwhile
    with pytest.raises(DriverError, match="made with other windows or settings"):  # parts of neither
        run_windows(partial(fake_solver, scale=3.0), source, windows, out, attrs={"scale": 3.0}, resume=True,
                    progress=False)
    log = tmp_path / "calls.txt"
    report = run_windows(partial(fake_solver, scale=2.0, log=log), source, windows, out, attrs={"scale": 2.0},
                         resume=True, progress=False)
    assert report.reused == 4 and report.computed == 6 and len(_calls(log)) == 6
    run_windows(partial(fake_solver, scale=2.0), source, windows, tmp_path / "ref.h5", attrs={"scale": 2.0},
                progress=False)
    _assert_same_files(out, tmp_path / "ref.h5")


def test_a_ctrl_c_inside_a_compiled_kernel_stops_the_run(tmp_path):
    # numba hands a KeyboardInterrupt raised inside a kernel back as a SystemError; it was recorded as that
    # window's error and the run went on (and ended with status 0)
    ev = _events()
    windows = windows_by_time(ev, 0.02)

    def solver(events, t0, t1, size):
        if abs(t0 - windows[2].t0_s) < 1e-12:
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt:
                raise SystemError("CPUDispatcher(<function _gather>) returned a result with an exception set")  # noqa: B904 - as numba raises it (the interrupt as its context only)
        return fake_solver(events, t0, t1, size)

    with pytest.raises(KeyboardInterrupt):
        run_windows(solver, InMemorySource(ev), windows, tmp_path / "r.h5", progress=False)
    assert sorted(p.name for p in parts_dir_for(tmp_path / "r.h5").glob("*.npz")) == ["0000000.npz", "0000001.npz"]
    # an error of the solver's own is still the window's, and the run goes on
    report = run_windows(partial(fake_solver, fail_at=(windows[2].t0_s,)), InMemorySource(ev), windows,
                         tmp_path / "r.h5", resume=True, progress=False)
    assert report.computed == 8 and read_result(tmp_path / "r.h5").status[2].startswith("error: RuntimeError")


def test_a_ctrl_c_lost_inside_a_window_stops_the_run_after_it(tmp_path):
    # Python drops a KeyboardInterrupt raised in a finaliser ("Exception ignored in ..."): the record of the
    # command line's handler (cmax.interrupts) stops the run at the next window all the same
    import signal

    from cmax import interrupts

    ev = _events()
    windows = windows_by_time(ev, 0.02)

    def solver(events, t0, t1, size):
        if abs(t0 - windows[2].t0_s) < 1e-12:
            try:
                os.kill(os.getpid(), signal.SIGINT)
                for _ in range(100):  # the handler runs at the next bytecodes
                    sum(range(1000))
            except KeyboardInterrupt:
                pass  # lost, as in a __del__
        return fake_solver(events, t0, t1, size)

    # (Ctrl-C as a terminal delivers it, also where the tests run with SIGINT ignored: nohup, a background job)
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with interrupts.recording():
            with pytest.raises(KeyboardInterrupt):
                run_windows(solver, InMemorySource(ev), windows, tmp_path / "r.h5", progress=False)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler and not interrupts.requested()
    finally:
        signal.signal(signal.SIGINT, outer)
    assert sorted(p.name for p in parts_dir_for(tmp_path / "r.h5").glob("*.npz")) == [
        "0000000.npz", "0000001.npz", "0000002.npz"]  # the window itself finished, the next did not start


def test_resume_with_existing_parts_in_parallel(tmp_path):
    ev = _events()
    windows = windows_by_time(ev, 0.02)
    source = InMemorySource(ev)
    out = tmp_path / "r.h5"
    run_windows(fake_solver, source, windows, out, progress=False, keep_parts=True)
    ref = tmp_path / "ref.h5"
    out.rename(ref)
    parts = parts_dir_for(out)
    for k in (1, 4, 5, 9):
        (parts / f"{k:07d}.npz").unlink()
    (parts / "0000002.npz").write_bytes(b"garbage")  # unreadable part: solved again (with a warning)
    log = tmp_path / "calls.txt"
    with pytest.warns(UserWarning, match="computing window 2 again") as caught:
        report = run_windows(
            partial(fake_solver, log=log), source, windows, out, resume=True, jobs=2, progress=False
        )
    assert [w.filename for w in caught if "again" in str(w.message)] == [__file__]  # names the caller
    assert report.computed == 5 and report.reused == 5
    assert sorted(_calls(log)) == sorted(windows[k].t0_s for k in (1, 2, 4, 5, 9))
    _assert_same_files(out, ref)


def test_a_dead_worker_stops_the_run_cleanly_and_resume_completes_it(tmp_path):
    ev = _events()
    windows = windows_by_time(ev, 0.02)
    source = InMemorySource(ev)
    out = tmp_path / "r.h5"
    with pytest.raises(DriverError, match="a worker process died"):
        run_windows(
            partial(fake_solver, die_at=windows[3].t0_s), source, windows, out, jobs=2, progress=False
        )
    assert not out.exists()
    kept = {int(p.stem) for p in parts_dir_for(out).glob("*.npz")}
    assert 3 not in kept
    log = tmp_path / "calls.txt"
    report = run_windows(
        partial(fake_solver, log=log), source, windows, out, jobs=2, resume=True, progress=False
    )
    assert report.reused == len(kept) and report.computed == 10 - len(kept)
    assert sorted(_calls(log)) == sorted(windows[k].t0_s for k in range(10) if k not in kept)
    run_windows(fake_solver, source, windows, tmp_path / "ref.h5", progress=False)
    _assert_same_files(out, tmp_path / "ref.h5")


#: a --jobs 2 run whose two workers write their pids to argv[1] and then sleep (the result: argv[2])
_SLEEPING_RUN = """
import os, sys, time
from functools import partial
from cmax.driver import InMemorySource, run_windows, windows_by_time
from tests.cmax.test_driver import _events, fake_solver

def sleep(events, t0, t1, size, pids):
    with open(pids, "a") as fh:
        fh.write(f"{os.getpid()}\\n")
    time.sleep(60)

ev = _events()
run_windows(partial(sleep, pids=sys.argv[1]), InMemorySource(ev), windows_by_time(ev, 0.02), sys.argv[2], jobs=2,
            progress=False)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_die_with_a_parent_killed_outright(tmp_path):
    import signal
    import subprocess
    import time

    pids = tmp_path / "pids.txt"
    root = Path(__file__).resolve().parents[2]
    parent = subprocess.Popen([sys.executable, "-c", _SLEEPING_RUN, str(pids), str(tmp_path / "r.h5")], cwd=root,
                              env={**os.environ, "PYTHONPATH": str(root)})
    deadline = time.time() + 120
    while time.time() < deadline and (not pids.exists() or len(pids.read_text().split()) < 2):
        time.sleep(0.2)
    workers = [int(p) for p in pids.read_text().split()]
    assert len(workers) == 2 and parent.pid not in workers
    parent.send_signal(signal.SIGKILL)
    parent.wait()

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        with open(f"/proc/{pid}/stat") as fh:  # a zombie waiting for its reaper is dead too
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"

    deadline = time.time() + 20
    while time.time() < deadline and any(alive(pid) for pid in workers):
        time.sleep(0.2)
    left = [pid for pid in workers if alive(pid)]
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert left == []  # before, both waited on the dead parent's queue for ever


def test_a_second_run_on_the_same_result_is_refused_and_a_killed_runs_lock_holds_nothing(tmp_path):
    """Two runs on one --out were not kept apart: a resume started beside a run solved the same windows, and
    whichever finished first removed the parts folder the other still wrote to."""
    import signal
    import socket
    import subprocess
    import time

    ev = _events()
    windows = windows_by_time(ev, 0.02)
    run_windows(fake_solver, InMemorySource(ev), windows, tmp_path / "ref.h5", progress=False)
    out = tmp_path / "r.h5"
    pids = tmp_path / "pids.txt"
    root = Path(__file__).resolve().parents[2]
    holder = subprocess.Popen([sys.executable, "-c", _SLEEPING_RUN, str(pids), str(out)], cwd=root,
                              env={**os.environ, "PYTHONPATH": str(root)})
    try:
        deadline = time.time() + 120
        while time.time() < deadline and (not pids.exists() or len(pids.read_text().split()) < 2):
            time.sleep(0.2)
        assert len(pids.read_text().split()) == 2  # both workers solve (they did not trip on their parent's lock)
        lock = out.with_name("r.h5.lock")
        assert lock.read_text().split() == [str(holder.pid), socket.gethostname()]
        for resume in (True, False):  # a resume of the run, or a fresh run: refused at once, before any check
            with pytest.raises(ResultInUseError, match=(
                    rf"^{re.escape(str(out))}: another run is writing this result file \(process {holder.pid} on "
                    rf"{re.escape(socket.gethostname())} holds {re.escape(str(lock))}\); wait for it to finish")):
                run_windows(fake_solver, InMemorySource(ev), windows, out, resume=resume, progress=False)
        assert parts_dir_for(out).is_dir() and not out.exists()  # the holder's parts untouched
        with pytest.raises(ResultInUseError), result_lock(out):  # the lock on its own, too
            pass
    finally:
        holder.send_signal(signal.SIGKILL)  # nothing of it runs: its lock file stays
        holder.wait()
    assert lock.exists()
    # the killed run's lock is no lock, though its workers may outlive it for a moment; a resume (in parallel:
    # its workers do not trip on its own lock) completes the run
    report = run_windows(fake_solver, InMemorySource(ev), windows, out, resume=True, jobs=2, progress=False)
    assert report.computed == len(windows)
    _assert_same_files(out, tmp_path / "ref.h5")
    assert not lock.exists() and not parts_dir_for(out).exists()
    with result_lock(out) as path:  # free again, and given up at the end of the run
        assert path == lock


@dataclass
class _FlagResult(FakeResult):
    hit: np.ndarray = field(default_factory=lambda: np.array(True))


def _flag_solver(events, t0_s, t1_s, sensor_size, dtype=np.bool_):
    r = fake_solver(events, t0_s, t1_s, sensor_size)
    return _FlagResult(**{f.name: getattr(r, f.name) for f in dataclasses.fields(r)}, hit=np.ones(2, dtype))


@pytest.mark.parametrize("dtype", [np.bool_, np.uint8])
def test_a_bool_or_unsigned_extra_is_the_windows_error(tmp_path, dtype):
    """A solver's bool or unsigned extra was stored, and a flagged window's then read as real data (the result
    file's fill, -1, is True as a bool and 255 as a uint8): such an extra is now the window's error, naming it."""
    ev = _events()
    windows = windows_by_time(ev, 0.05)
    windows[1] = Window(windows[1].t0_s, windows[1].t1_s, windows[1].e0, windows[1].e0)  # (flagged: no events)
    out = tmp_path / "r.h5"
    run_windows(partial(_flag_solver, dtype=dtype), InMemorySource(ev), windows, out, progress=False)
    r = read_result(out, load_flow=False)
    assert "hit" not in r.extras and r.status[1] == "too_few_events"
    want = (f"error: TypeError: extra array 'hit' has dtype {np.dtype(dtype)}, which the result file cannot mark a "
            "flagged window in (cmax.result_file); return it as int64 or as a float")
    assert [s for k, s in enumerate(r.status) if k != 1] == [want] * (len(windows) - 1)


def test_existing_output_and_settings_mismatch(tmp_path):
    ev = _events(500, 0.05)
    windows = windows_by_time(ev, 0.01)
    source = InMemorySource(ev)
    out = tmp_path / "r.h5"
    run_windows(fake_solver, source, windows, out, progress=False, attrs={"solver": {"scale": 1}})
    with pytest.raises(DriverError, match="exists; use resume"):
        run_windows(fake_solver, source, windows, out, progress=False, attrs={"solver": {"scale": 1}})
    with pytest.raises(DriverError, match=r"other windows or settings \(differences: attrs.solver.scale\)"):
        run_windows(
            fake_solver, source, windows, out, resume=True, progress=False, attrs={"solver": {"scale": 2}}
        )
    with pytest.raises(DriverError, match="either resume or overwrite"):
        run_windows(fake_solver, source, windows, out, resume=True, overwrite=True, progress=False)
    run_windows(
        partial(fake_solver, scale=3.0),
        source,
        windows,
        out,
        overwrite=True,
        progress=False,
        attrs={"solver": {"scale": 3}},
    )
    r = read_result(out)
    assert r.attrs["solver"]["scale"] == 3
    np.testing.assert_array_equal(r.flow_px_per_s[:, 0, 0, 0], r.num_events * 3.0)
    # parts of an unfinished run with other settings are not mixed in
    parts = parts_dir_for(tmp_path / "p.h5")
    parts.mkdir()
    (parts / "manifest.json").write_text(json.dumps({"attrs": {"other": 1}}))
    with pytest.raises(
        DriverError,
        match=r"parts made with other windows or settings \(differences: attrs.other, sensor_size, windows\)",
    ):
        run_windows(fake_solver, source, windows, tmp_path / "p.h5", resume=True, progress=False)


def test_resume_refuses_parts_and_results_of_other_min_events_or_min_window_events(tmp_path):
    """run_windows' own settings are part of what a resume compares: parts solved with other ``min_events`` or
    ``min_window_events`` were mixed into the result (and a finished result of others was taken as done)."""
    ev = _events(2000, 0.1)
    windows = windows_by_time(ev, 0.01)
    source = InMemorySource(ev)
    out = tmp_path / "r.h5"
    with pytest.raises(KeyboardInterrupt):
        run_windows(partial(fake_solver, interrupt_at=windows[4].t0_s), source, windows, out, progress=False)
    for option in ({"min_window_events": 1500}, {"min_events": 300}):
        with pytest.raises(DriverError, match=f"parts made with other windows or settings .*{next(iter(option))}"):
            run_windows(fake_solver, source, windows, out, resume=True, progress=False, **option)
    run_windows(fake_solver, source, windows, out, resume=True, progress=False)
    assert read_result(out).attrs == {}  # (the defaults are not written)
    with pytest.raises(DriverError, match="other windows or settings .*min_window_events"):
        run_windows(fake_solver, source, windows, out, resume=True, progress=False, min_window_events=1500)
    run_windows(fake_solver, source, windows, out, overwrite=True, progress=False, min_window_events=1500,
                min_events=3)
    assert read_result(out).attrs == {"min_window_events": 1500, "min_events": 3}
    # the command line's attrs name them already; a caller's attrs that say otherwise are refused
    run_windows(fake_solver, source, windows, out, resume=True, progress=False, min_window_events=1500, min_events=3,
                attrs={"min_window_events": 1500, "min_events": 3})
    with pytest.raises(DriverError, match="attrs min_events 5 .* min_events=3"):
        run_windows(fake_solver, source, windows, tmp_path / "b.h5", progress=False, min_events=3,
                    attrs={"min_events": 5})


def test_resume_of_a_finished_result_compares_the_windows_event_ranges(tmp_path):
    """A finished result was taken as done where only its windows' times matched: solved again with the same
    windows' times on other events (an input file replaced: a sequence simulated again with another seed keeps
    its frame times), a resume reused it, while an unfinished run's parts are refused for the same change."""
    ev, other = _events(2000, 0.1, seed=0), _events(3000, 0.1, seed=1)
    spans = [(100.0 + 0.01 * k, 100.0 + 0.01 * (k + 1)) for k in range(10)]
    out = tmp_path / "r.h5"
    run_windows(fake_solver, InMemorySource(ev), windows_at(ev, spans), out, progress=False)
    again = windows_at(other, spans)
    assert [(w.t0_s, w.t1_s) for w in again] == spans
    with pytest.raises(DriverError, match=r"other windows or settings \(differences: windows\)"):
        run_windows(fake_solver, InMemorySource(other), again, out, resume=True, progress=False)
    report = run_windows(fake_solver, InMemorySource(ev), windows_at(ev, spans), out, resume=True, progress=False)
    assert report.computed == 0 and report.reused == 10


def test_bad_input_is_refused(tmp_path):
    ev = _events(500, 0.05)
    source = InMemorySource(ev)
    ok = [Window(ev.t[0], ev.t[-1], 0, 500)]
    with pytest.raises(DriverError, match="sensor size 10x10 .* does not match the input's 48x64"):
        run_windows(fake_solver, source, ok, tmp_path / "a.h5", sensor_size=(10, 10), progress=False)
    with pytest.raises(DriverError, match=r"event range \[0, 501\) is not inside the input's 500 events"):
        run_windows(fake_solver, source, [Window(0.0, 1.0, 0, 501)], tmp_path / "a.h5", progress=False)
    with pytest.raises(DriverError, match="must be finite"):
        run_windows(fake_solver, source, [(0.0, float("nan"), 0, 5)], tmp_path / "a.h5", progress=False)
    with pytest.raises(DriverError, match="jobs must be >= 1"):
        run_windows(fake_solver, source, ok, tmp_path / "a.h5", jobs=0, progress=False)
    with pytest.raises(DriverError, match="no sensor size"):
        InMemorySource(from_arrays([1], [1], [0.0], [1]))


class _WrongSizeSource:
    """Declares 48x64 but its events extend to x = 99: must be a clear error, not a flagged window."""

    sensor_size = SIZE
    num_events = 200

    def events(self, i0, i1):
        ev = _events(200, 0.01)
        return from_arrays(np.full(200, 99.0)[i0:i1], ev.y[i0:i1], ev.t[i0:i1], ev.p[i0:i1], SIZE)


def test_events_outside_the_sensor_stop_the_run_and_keep_parts(tmp_path):
    out = tmp_path / "r.h5"
    with pytest.raises(DriverError, match="outside the sensor 48x64"):
        run_windows(fake_solver, _WrongSizeSource(), [Window(0.0, 1.0, 0, 200)], out, progress=False)
    assert not out.exists() and parts_dir_for(out).exists()


def test_with_the_patch_flow_solver(tmp_path):
    ev = _events(1200, 0.06, seed=3)
    windows = windows_by_time(ev, 0.03)
    config = PatchFlowConfig(patch_size=16)
    out = tmp_path / "pf.h5"
    run_windows(
        partial(solve_patch_flow, config=config),
        InMemorySource(ev),
        windows,
        out,
        min_events=config.min_events,
        progress=False,
        attrs={"solver": config.to_attrs()},
    )
    r = read_result(out)
    assert r.flow_px_per_s.shape == (len(windows), 2, *SIZE) and r.status == ("ok",) * len(windows)
    assert np.all(np.isfinite(r.loss_before)) and np.all(r.num_events == [w.e1 - w.e0 for w in windows])


def test_min_window_events_solves_sparse_windows_on_centred_events():
    events = _events(3000)
    source = InMemorySource(events)
    seen = []

    def solver(ev, t0_s, t1_s, sensor_size):
        seen.append((len(ev), t0_s, t1_s, float(ev.t[0]), float(ev.t[-1])))
        return fake_solver(ev, t0_s, t1_s, sensor_size)

    small = Window(float(events.t[1000]), float(events.t[1100]), 1000, 1100)
    record = solve_window(solver, source, small, SIZE, min_events=1, min_window_events=800)
    n, t0, t1, first, last = seen[-1]
    assert n == 800 and record.num_events == 800
    assert first == events.t[650] and last == events.t[1449]  # centred on the window's events
    assert t0 <= first and t1 > last  # the solver's window spans the events it was given
    assert record.t0_s == small.t0_s and record.t1_s == small.t1_s  # reported for the window itself
    # a window already holding enough events is solved as it is
    big = Window(float(events.t[0]), float(events.t[2000]), 0, 2000)
    solve_window(solver, source, big, SIZE, min_events=1, min_window_events=800)
    assert seen[-1][:3] == (2000, big.t0_s, big.t1_s)
    # near the end of the file the range is shifted to stay inside it
    end = Window(float(events.t[2990]), float(events.t[2999]) + 1e-6, 2990, 3000)
    solve_window(solver, source, end, SIZE, min_events=1, min_window_events=800)
    assert seen[-1][0] == 800 and seen[-1][4] == events.t[2999]


def test_min_window_events_gives_the_window_start_to_solvers_that_take_it():
    events = _events(3000)
    source = InMemorySource(events)
    seen = []

    class Timed:
        takes_reference_time = True

        def __call__(self, ev, t0_s, t1_s, sensor_size, reference_t0_s=None):
            seen.append((t0_s, reference_t0_s))
            return fake_solver(ev, t0_s, t1_s, sensor_size)

    small = Window(float(events.t[1000]), float(events.t[1100]), 1000, 1100)
    solve_window(Timed(), source, small, SIZE, min_events=1, min_window_events=800)
    t0, ref = seen[-1]
    assert ref == small.t0_s and t0 < ref  # the longer span starts earlier; the reference is the window's
    # a window solved on its own events gets no reference (its start is the solve's)
    big = Window(float(events.t[0]), float(events.t[2000]), 0, 2000)
    solve_window(Timed(), source, big, SIZE, min_events=1, min_window_events=800)
    assert seen[-1] == (big.t0_s, None)


@pytest.mark.parametrize("jobs", [1, 2])
def test_windows_of_no_or_one_event_are_too_few_events_whatever_min_events(tmp_path, jobs):
    # min_events 0 (cmax solve --set min_events=0): an empty window stopped the run with an IndexError
    # (events.t[-1]), and a window of one event was flagged zero_duration although it lasts 30 ms
    ev = _events(400, 0.1)
    t = ev.t
    windows = [Window(t[0], t[200], 0, 200), Window(t[200], t[200] + 1e-6, 200, 200),
               Window(t[200], t[201], 200, 201), Window(t[201], t[399], 201, 399)]
    out = tmp_path / "r.h5"
    run_windows(fake_solver, InMemorySource(ev), windows, out, min_events=0, progress=False, jobs=jobs)
    r = read_result(out)
    assert r.status == ("ok", "too_few_events", "too_few_events", "ok")
    assert list(r.num_events) == [200, 0, 1, 198]
    assert not r.flow_px_per_s[1:3].any() and np.all(np.isnan(r.loss_after[1:3]))


class _BadValuesSource:
    """600 events in three windows; the middle window holds a NaN x (``kind="nan"``) or two swapped
    timestamps (``"unsorted"``), as a corrupt row of a file would."""

    sensor_size = SIZE
    num_events = 600

    def __init__(self, kind):
        ev = _events(600, 0.03)
        self.x, self.y, self.t, self.p = (np.array(a, np.float64) for a in (ev.x, ev.y, ev.t, ev.p))
        if kind == "nan":
            self.x[300] = np.nan
        else:
            self.t[300], self.t[301] = self.t[301], self.t[300] - 1e-3

    def events(self, i0, i1):
        return from_arrays(self.x[i0:i1], self.y[i0:i1], self.t[i0:i1], self.p[i0:i1], SIZE)


@pytest.mark.parametrize("kind, message", [("nan", "field 'x' holds 1 NaN/inf"),
                                           ("unsorted", r"timestamps are not sorted: t\[100\]=100\.0")])
def test_invalid_event_values_flag_their_window_and_the_run_goes_on(tmp_path, kind, message):
    src = _BadValuesSource(kind)
    windows = [Window(float(src.t[k]), float(src.t[k + 199]) + 1e-6, k, k + 200) for k in (0, 200, 400)]
    out = tmp_path / "r.h5"
    run_windows(fake_solver, src, windows, out, progress=False)
    r = read_result(out)
    assert r.status[0] == r.status[2] == "ok"
    assert r.status[1].startswith("invalid_events: ")
    assert re.search(message, r.status[1])
    assert not r.flow_px_per_s[1].any() and np.isnan(r.loss_after[1])
    s = summarize(r)
    assert s["status_counts"] == {"invalid_events": 1} and s["first_messages"] == {"invalid_events": (1, r.status[1])}


@dataclass
class _SecondCameraSolver:
    """Reads a second camera's window itself (as the stereo solver reads the right camera's), then solves as
    ``fake_solver``."""

    path: str

    def __call__(self, events, t0_s, t1_s, sensor_size):
        from cmax.mvsec import MvsecData

        MvsecData(self.path, "right", sensor_size=SIZE).events_between_times(t0_s, t1_s)
        return fake_solver(events, t0_s, t1_s, sensor_size)


def test_invalid_values_in_a_window_the_solver_reads_are_invalid_events(tmp_path):
    # the stereo solver reads the right camera's window itself: a NaN or a polarity 5 there was recorded
    # "error: MvsecFormatError: ...", where the same row of the left camera's window is "invalid_events: ..."
    import h5py

    ev = _events(600, 0.03)
    rows = np.stack([ev.x, ev.y, ev.t, ev.p], axis=1).astype(np.float64)
    right = rows.copy()
    right[300, 0] = np.nan
    right[500, 3] = 5.0
    path = tmp_path / "s_data.hdf5"
    with h5py.File(path, "w") as f:
        f["davis/left/events"] = rows
        f["davis/right/events"] = right
    windows = [Window(float(ev.t[k]), float(ev.t[k + 199]) + 1e-6, k, k + 200) for k in (0, 200, 400)]
    out = tmp_path / "r.h5"
    run_windows(_SecondCameraSolver(str(path)), InMemorySource(ev), windows, out, progress=False)
    r = read_result(out)
    assert r.status[0] == "ok"
    assert re.fullmatch(r"invalid_events: .*davis/right/events: rows \[\d+, \d+\): field 'x' holds 1 NaN/inf.*",
                        r.status[1])
    assert re.fullmatch(r"invalid_events: .*davis/right/events: .*polarity values .*5\.0.*", r.status[2])
    assert not r.flow_px_per_s[1:].any() and np.all(np.isnan(r.loss_after[1:]))


def test_run_records_writes_resumes_and_checks_its_records(tmp_path):
    from cmax.driver import run_records
    from cmax.result_file import WindowRecord

    windows = [(0.1 * k, 0.1 * k + 0.1, 10 * k, 10 * k + 10) for k in range(5)]
    done = []

    def record_of(k, w, stop_at=None):
        if k == stop_at:
            raise KeyboardInterrupt
        done.append(k)
        flow = np.full((2, 3, 4), float(k), np.float32)
        return WindowRecord(w.t0_s, w.t1_s, flow, np.nan, np.nan, 0.0, 0, w.e1 - w.e0, "ok", w.e0, w.e1,
                            {"score": float(k) / 2})

    out = tmp_path / "r.h5"
    specs = {"score": ((), np.float32), "unused": ((2,), np.int64)}
    with pytest.raises(KeyboardInterrupt):
        run_records(partial(record_of, stop_at=3), windows, out, (3, 4), attrs={"a": 1}, progress=False,
                    extra_specs=specs)
    assert not out.exists() and sorted(p.name for p in parts_dir_for(out).glob("*.npz")) == [
        "0000000.npz", "0000001.npz", "0000002.npz"]
    with pytest.raises(DriverError, match=r"holds parts of an unfinished run.*`cmax x --resume`"):
        run_records(record_of, windows, out, (3, 4), attrs={"a": 1}, progress=False, command="cmax x")
    with pytest.raises(DriverError, match="either resume or overwrite"):
        run_records(record_of, windows, out, (3, 4), resume=True, overwrite=True, progress=False)
    with pytest.raises(DriverError, match=r"other windows or settings \(differences: attrs.a\)"):
        run_records(record_of, windows, out, (3, 4), attrs={"a": 2}, resume=True, progress=False)
    done.clear()
    report = run_records(record_of, windows, out, (3, 4), attrs={"a": 1}, resume=True, progress=False,
                         extra_specs=specs)
    assert done == [3, 4] and (report.computed, report.reused) == (2, 3) and not parts_dir_for(out).exists()
    r = read_result(out)
    np.testing.assert_array_equal(r.flow_px_per_s[:, 0, 0, 0], np.arange(5))
    assert r.extras["score"].dtype == np.float32 and r.extras["score"].tolist() == [0, 0.5, 1, 1.5, 2]
    assert r.extras["unused"].tolist() == [[-1, -1]] * 5  # declared, never written: the fill value
    # declared extras are there with no window at all
    empty = run_records(record_of, [], tmp_path / "e.h5", (3, 4), progress=False, extra_specs=specs).path
    assert read_result(empty).extras["score"].shape == (0,)
    # a record for another window is refused, naming both
    with pytest.raises(DriverError, match=r"window 1: the record is for \[0.0, 0.1\)"):
        run_records(lambda k, w: record_of(0, Window(*windows[0])), windows, tmp_path / "w.h5", (3, 4),
                    progress=False)



@dataclass
class _ChainResult(FakeResult):
    chain_sum: float = 0.0  # (number fields of a dataclass result are stored as extra arrays)
    prev_t0: float = float("nan")


class _Chained:
    """A warm-start solver (``warm_chain``): ``chain_sum`` adds its window's events to the previous window's, and
    ``prev_t0`` is the previous record's window start (NaN without one): the history the driver passed on."""

    def __init__(self, warm_chain: int, interrupt_at=None):
        self.warm_chain = warm_chain
        self.interrupt_at = interrupt_at

    def __call__(self, events, t0_s, t1_s, sensor_size, previous=None):
        if self.interrupt_at is not None and abs(t0_s - self.interrupt_at) < 1e-12:
            raise KeyboardInterrupt
        r = fake_solver(events, t0_s, t1_s, sensor_size)
        before = 0.0 if previous is None else float(previous.extras["chain_sum"])
        return _ChainResult(**{f.name: getattr(r, f.name) for f in dataclasses.fields(FakeResult)},
                            chain_sum=before + len(events),
                            prev_t0=float("nan") if previous is None else previous.t0_s)


@pytest.mark.parametrize("jobs", [1, 2])
def test_warm_start_chains_pass_the_previous_window_and_do_not_depend_on_jobs_or_resume(tmp_path, jobs):
    """A solver with ``warm_chain`` L gets window k - 1's record as ``previous``, except at the chains' starts
    (k % L == 0); serial, parallel and interrupted-then-resumed runs write the same file."""
    ev = _events()
    windows = windows_by_time(ev, 0.02)  # 10 windows: chains [0, 3), [3, 6), [6, 9), [9]
    source = InMemorySource(ev)
    run_windows(_Chained(3), source, windows, tmp_path / "a.h5", jobs=jobs, progress=False)
    res = read_result(tmp_path / "a.h5")
    counts = np.array([np.sum((ev.t >= w.t0_s) & (ev.t < w.t1_s)) for w in windows], np.float64)
    expected = np.array([counts[(k // 3) * 3:k + 1].sum() for k in range(len(windows))])
    np.testing.assert_array_equal(res.extras["chain_sum"], expected)
    for k in range(len(windows)):
        prev = res.extras["prev_t0"][k]
        assert np.isnan(prev) if k % 3 == 0 else prev == windows[k - 1].t0_s
    # interrupted inside the second chain, then resumed (its window 3 read back from its part): the same file
    out = tmp_path / "b.h5"
    with pytest.raises(KeyboardInterrupt):
        run_windows(_Chained(3, interrupt_at=windows[4].t0_s), source, windows, out, progress=False)
    assert sorted(p.name for p in parts_dir_for(out).glob("*.npz"))[-1] == "0000003.npz"
    run_windows(_Chained(3), source, windows, out, jobs=jobs, resume=True, progress=False)
    _assert_same_files(tmp_path / "a.h5", out)
    run_windows(_Chained(3), source, windows, tmp_path / "c.h5", jobs=3 - jobs, progress=False)
    _assert_same_files(tmp_path / "a.h5", tmp_path / "c.h5")


def test_windows_of_an_array_are_held_to_the_time_rule_and_whole_indices():
    """Windows given as the rows of an (M, 4) array: float64 rows (whole-number indices) and int32 / uint64
    indices are taken as they are; float32 rows at an absolute clock (128 s apart at 1.5e9 s) were taken as
    rounded without a word, and a fractional index truncated: both are now a DriverError naming the window."""
    from cmax.driver import as_windows

    rows = np.array([(1.5e9, 1.5e9 + 0.03, 0, 10), (1.5e9 + 0.03, 1.5e9 + 0.06, 10, 25)])
    assert as_windows(rows) == [Window(1.5e9, 1.5e9 + 0.03, 0, 10), Window(1.5e9 + 0.03, 1.5e9 + 0.06, 10, 25)]
    assert as_windows([(0.0, 0.03, np.int32(3), np.uint64(7))]) == [Window(0.0, 0.03, 3, 7)]
    assert all(type(w.e0) is int and type(w.t0_s) is float for w in as_windows(rows))
    with pytest.raises(DriverError, match=r"window 0: t0_s = 1500000000.0 is float32, whose values are 128 s apart"):
        as_windows(rows.astype(np.float32))
    with pytest.warns(UserWarning, match=r"t1_s = .* is float32, whose values are 6.1e-05 s apart"):
        assert as_windows(np.array([(4.0, 1000.5, 0, 10)], np.float32))[0].t1_s == 1000.5  # (t0: 4.8e-07 s apart)
    for bad, message in (((0.0, 0.03, 0, 2.5), "e1 must be a whole number of events, got 2.5"),
                         ((0.0, 0.03, True, 4), "e0 must be a whole number of events, got True"),
                         (("0", 0.03, 0, 4), "t0_s must be a real number, got '0' (str)"),
                         ((0.0, 0.03, 0.0, np.float32(2 ** 25)), "e1 = 33554432 is float32, which holds no index")):
        with pytest.raises(DriverError, match=re.escape(f"window 1: {message}")):
            as_windows([(0.0, 0.03, 0, 1), bad])
    with pytest.raises(DriverError, match=r"window 0: t1_s = .* is float32"):  # (Window objects alike)
        as_windows([Window(0.0, np.float32(1.5e9), 0, 4)])


def test_solve_range_by_hand():
    """The ``min_window_events`` events centred on a short window, by hand: centre ``(e0 + e1) // 2``, start
    ``centre - m // 2`` kept in ``[0, N - m]``; a window of exactly ``m`` events, and a source of fewer, as they are;
    a source of exactly ``m`` events gives all of them."""
    from cmax.driver import solve_range

    assert solve_range(101, 104, 1000, 10) == (97, 107)  # centre 102 (not 103): 102 - 5
    assert solve_range(100, 104, 1000, 10) == (97, 107)
    assert solve_range(0, 3, 1000, 10) == (0, 10)  # centre 1: start -4 kept at 0
    assert solve_range(2, 4, 1000, 10) == (0, 10)
    assert solve_range(995, 999, 1000, 10) == (990, 1000)  # kept inside the source
    assert solve_range(200, 210, 1000, 10) == (200, 210)  # exactly m: its own
    assert solve_range(3, 5, 10, 10) == (0, 10)  # the source holds exactly m: all of it
    assert solve_range(3, 5, 9, 10) == (3, 5)  # fewer than m in the source: its own
    assert solve_range(3, 5, 1000, 0) == (3, 5)  # off


def test_a_window_of_exactly_min_events_is_solved():
    events = _events(3000)
    source = InMemorySource(events)
    window = Window(float(events.t[100]), float(events.t[150]), 100, 150)
    assert solve_window(fake_solver, source, window, SIZE, min_events=50).status == "ok"
    assert solve_window(fake_solver, source, window, SIZE, min_events=51).status == "too_few_events"


def test_a_part_of_another_window_is_damaged(tmp_path):
    """A resume reuses a part only where it holds the same window: its t0, t1, first and last event index, and
    flow shape; each one differing makes it damaged (solved again)."""
    from cmax.driver import check_parts

    ev = _events()
    windows = windows_by_time(ev, 0.05)
    out = tmp_path / "r.h5"
    run_windows(fake_solver, InMemorySource(ev), windows, out, progress=False, keep_parts=True)
    parts = parts_dir_for(out)
    assert check_parts(parts, windows, SIZE) == (set(range(len(windows))), [])
    w = windows[1]
    for changed in (dataclasses.replace(w, t0_s=w.t0_s + 1e-9), dataclasses.replace(w, t1_s=w.t1_s + 1e-9),
                    dataclasses.replace(w, e0=w.e0 + 1), dataclasses.replace(w, e1=w.e1 + 1)):
        other = [*windows[:1], changed, *windows[2:]]
        assert check_parts(parts, other, SIZE) == (set(range(len(windows))) - {1}, [1]), changed
    assert check_parts(parts, windows, (SIZE[0], SIZE[1] + 1)) == (set(), list(range(len(windows))))


def test_an_error_status_is_cut_only_past_its_limit():
    """A window's error status holds up to 300 characters whole; a longer one is cut to 297 and "..."."""
    events = _events(3000)
    window = Window(float(events.t[0]), float(events.t[100]), 0, 100)
    prefix = "error: RuntimeError: "
    for length, expected in ((300, None), (301, 300)):
        message = "x" * (length - len(prefix))

        def failing(*args, message=message):
            raise RuntimeError(message)

        status = solve_window(failing, InMemorySource(events), window, SIZE).status
        if expected is None:
            assert status == prefix + message
        else:
            assert len(status) == expected and status == (prefix + message)[:297] + "..."
