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
