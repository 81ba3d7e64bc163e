"""Running a snippet of Python in a process of its own, for the tests of reads that could wait for ever (a named
pipe): a hang is then a test failure after ``timeout`` seconds, not a stuck test run."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_python(code: str, what: str, timeout: float = 30) -> subprocess.CompletedProcess:
    """``python -c code`` in the repository root; the test fails, naming ``what``, where it runs past ``timeout``."""
    try:
        return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{what} waited past {timeout} s (on a named pipe?)")


def reader_error_on(path, module: str, reader: str) -> str:
    """What ``module.reader(path)`` raises (a ValueError's message, with a newline), run by :func:`run_python`; the
    test fails where it ran past the timeout or raised something else."""
    code = (f"from {module} import {reader}\ntry:\n    {reader}({str(path)!r})\n"
            "except ValueError as exc:\n    print(exc)")
    done = run_python(code, f"{reader} on {path}")
    assert done.returncode == 0, done.stderr
    return done.stdout
