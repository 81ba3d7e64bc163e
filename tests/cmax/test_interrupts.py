"""cmax.interrupts.deferred: a Ctrl-C held back until a block of renames has finished."""

from __future__ import annotations

import os
import signal

import pytest

from cmax import interrupts


def _ctrl_c():
    os.kill(os.getpid(), signal.SIGINT)  # as a terminal's Ctrl-C
    for _ in range(100):  # the handler runs at the next bytecodes
        sum(range(1000))


@pytest.fixture
def default_sigint():
    # (Ctrl-C as a terminal delivers it, also where the tests run with SIGINT ignored: nohup, a background job)
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, outer)


def test_the_block_finishes_then_the_ctrl_c_is_raised(default_sigint):
    done = []
    with pytest.raises(KeyboardInterrupt):
        with interrupts.deferred():
            _ctrl_c()
            done.append("after the signal")
    assert done == ["after the signal"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    with interrupts.deferred():  # no Ctrl-C: nothing raised
        done.append("quiet")
    assert done[-1] == "quiet" and not interrupts.requested()


def test_inside_recording_the_held_ctrl_c_is_recorded(default_sigint):
    with interrupts.recording():
        with pytest.raises(KeyboardInterrupt):
            with interrupts.deferred():
                _ctrl_c()
                assert not interrupts.requested()  # held, not handled yet
        assert interrupts.requested()  # recording's handler had it: a loop's check() stops too
        with pytest.raises(KeyboardInterrupt):
            interrupts.check()
    assert not interrupts.requested()


def test_an_error_in_the_block_goes_through_and_the_handler_is_restored(default_sigint):
    with pytest.raises(OSError, match="disk"):
        with interrupts.deferred():
            raise OSError("disk")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_ctrl_c_held_while_the_block_fails_is_not_lost(default_sigint):
    with interrupts.recording():
        with pytest.raises(KeyboardInterrupt) as caught:
            with interrupts.deferred():
                _ctrl_c()
                raise OSError("disk")
        assert isinstance(caught.value.__context__, OSError)  # the error kept as its context
        assert interrupts.requested()


def test_a_handler_of_its_own_gets_both_presses(default_sigint):
    presses = []
    outer = signal.signal(signal.SIGINT, lambda signum, frame: presses.append(signum))
    try:
        with interrupts.deferred():
            _ctrl_c()
            _ctrl_c()
            _ctrl_c()
            assert presses == []
        assert presses == [signal.SIGINT, signal.SIGINT]  # (a third press adds nothing to "again")
    finally:
        signal.signal(signal.SIGINT, outer)


def test_where_ctrl_c_is_ignored_the_block_runs_as_it_is():
    outer = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with interrupts.deferred():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            _ctrl_c()  # ignored
    finally:
        signal.signal(signal.SIGINT, outer)


def _sigterm():
    os.kill(os.getpid(), signal.SIGTERM)  # as `kill PID`, a batch system's time limit
    for _ in range(100):
        sum(range(1000))


class _Unhandled(Exception):
    pass


@pytest.fixture
def sigterm_trap():
    # a SIGTERM that reaches the handler outside the code under test fails the test (instead of ending pytest)
    def unhandled(signum, frame):
        raise _Unhandled("SIGTERM reached the outer handler")

    outer = signal.signal(signal.SIGTERM, unhandled)
    yield unhandled
    signal.signal(signal.SIGTERM, outer)


def test_a_sigterm_is_recorded_as_a_request_to_stop_and_named(sigterm_trap):
    with interrupts.recording():
        assert interrupts.last_signal() is None
        with pytest.raises(KeyboardInterrupt):
            _sigterm()
        assert interrupts.requested() and interrupts.last_signal() == signal.SIGTERM
    assert not interrupts.requested() and interrupts.last_signal() == signal.SIGTERM  # kept for the message
    assert signal.getsignal(signal.SIGTERM) is sigterm_trap


def test_a_sigterm_in_the_block_is_held_back_until_it_is_done(default_sigint, sigterm_trap):
    done = []
    with interrupts.recording():
        with pytest.raises(KeyboardInterrupt):
            with interrupts.deferred():
                _sigterm()
                _ctrl_c()
                done.append("after the signals")
                assert not interrupts.requested()
        assert done == ["after the signals"] and interrupts.last_signal() == signal.SIGTERM


_HELD_SIGTERM_DEFAULT = """
import os, signal, sys
from cmax import interrupts
with interrupts.deferred():
    os.kill(os.getpid(), signal.SIGTERM)
    for _ in range(100):
        sum(range(1000))
    print("block done", flush=True)
print("not reached", flush=True)
"""


def test_where_sigterm_has_its_default_it_ends_the_process_after_the_block():
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _HELD_SIGTERM_DEFAULT], capture_output=True, text=True, timeout=60,
                          cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
    assert done.returncode == -signal.SIGTERM and done.stdout == "block done\n", done.stderr
