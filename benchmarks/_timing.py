"""Shared helpers of the speed benchmarks: one-thread setup, CPU-time measurement, tables, machine info.

Import this module *before* numpy in a benchmark: it pins the BLAS / OpenMP pools to one thread
(environment variables are read when those libraries load). :func:`one_thread` then pins numba and
torch.

Timing: the development machine has 2 cores shared by several people, so wall-clock time is noisy.
:func:`cpu_time` measures process CPU time (``time.process_time``: all threads of this process, which
is one thread's time once everything is pinned to one thread) over several rounds, each round long
enough (``min_round_s``) for the clock's resolution not to matter, and reports the median (and the
minimum) per call. CPU time does not count time spent waiting for a core, but a loaded machine still
slows a run through shared caches and memory bandwidth; ratios measured in the same run are the
robust figures.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import datetime  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

__all__ = ["REPO", "REAL_DATA", "SENSOR", "Timing", "cpu_time", "one_thread", "machine_line", "print_table",
           "real_events"]

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = REPO / "tests" / "data" / "davis346_sample.npz"
SENSOR = (260, 346)  # DAVIS346 (height, width)


def one_thread() -> None:
    """Pin numba (and torch, if installed) to one thread."""
    import numba

    numba.set_num_threads(1)
    try:
        import torch
    except ImportError:  # torch is only needed by bench_loss's reference
        return
    torch.set_num_threads(1)


@dataclass(frozen=True)
class Timing:
    """CPU seconds per call: median and minimum over ``rounds`` rounds of ``calls_per_round`` calls."""

    median_s: float
    min_s: float
    rounds: int
    calls_per_round: int


def cpu_time(fn: Callable[[], object], rounds: int = 7, min_round_s: float = 0.05,
             max_calls: int = 100_000, warmup: int = 1) -> Timing:
    """Process CPU time per call of ``fn()``.

    Args:
        fn: the call to time (no arguments; close over the inputs).
        rounds: rounds to take the median over (>= 1).
        min_round_s: the calls per round are chosen so one round takes at least this long.
        max_calls: at most this many calls per round.
        warmup: calls before timing (numba compilation, caches).
    """
    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    for _ in range(max(0, warmup)):
        fn()
    calls = 1
    while True:  # grow the round until it is long enough
        c0 = time.process_time()
        for _ in range(calls):
            fn()
        spent = time.process_time() - c0
        if spent >= min_round_s or calls >= max_calls:
            break
        calls = min(max_calls, max(calls * 2, int(calls * min_round_s / max(spent, 1e-9) * 1.2)))
    per_call = [spent / calls]
    for _ in range(rounds - 1):
        c0 = time.process_time()
        for _ in range(calls):
            fn()
        per_call.append((time.process_time() - c0) / calls)
    return Timing(statistics.median(per_call), min(per_call), rounds, calls)


def machine_line() -> str:
    """One line naming the date, CPU, core count and library versions."""
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import numba
    import numpy

    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return (f"{stamp}; {cpu}, {os.cpu_count()} cores; python {platform.python_version()}, "
            f"numpy {numpy.__version__}, numba {numba.__version__}")


def print_table(header: Sequence[str], rows: Sequence[Sequence[object]], title: str | None = None) -> None:
    """Print a Markdown table (strings as given, floats with 4 significant digits)."""

    def fmt(v: object) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    cells = [[fmt(v) for v in r] for r in rows]
    widths = [max(len(h), *(len(r[k]) for r in cells)) if cells else len(h) for k, h in enumerate(header)]
    if title:
        print(f"\n{title}\n")
    print("| " + " | ".join(h.ljust(w) for h, w in zip(header, widths, strict=True)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for r in cells:
        print("| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |")


def real_events():
    """The bundled real DAVIS346 recording (``cmax.events.Events``)."""
    from cmax.events import load_npz

    if not REAL_DATA.exists():
        raise FileNotFoundError(f"real recording not found: {REAL_DATA}")
    return load_npz(REAL_DATA, sensor_size=SENSOR)
