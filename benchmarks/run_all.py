"""Run every speed benchmark of issue 2 (volume, loss, solver), each in its own process.

Usage: ``python benchmarks/run_all.py [--quick] [--only volume,loss,solver] [--out FILE]``.
Each benchmark prints its own table with the reference measured in the same run; ``--out`` also
writes everything printed to FILE (atomically: a temporary file in the same folder, then a rename).
A separate process per benchmark keeps one's warm caches and thread pools from touching the next.
``benchmarks/bench_simulator.py`` (issue 3) is not part of this set; run it on its own.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from cmax.atomic import write_text_atomic
from scripts.cli import CliError, _out_file

__all__ = ["BENCHMARKS", "main"]

HERE = Path(__file__).resolve().parent
BENCHMARKS = {"volume": "bench_volume.py", "loss": "bench_loss.py", "solver": "bench_solver.py",
              "torch_loss": "bench_torch_loss.py", "egomotion": "bench_egomotion.py", "network": "bench_network.py"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="pass --quick to every benchmark (a smoke run)")
    ap.add_argument("--only", default=",".join(BENCHMARKS), help="comma-separated subset: " + ", ".join(BENCHMARKS))
    ap.add_argument("--out", default=None, help="also write the combined output to this file")
    args = ap.parse_args(argv)
    names = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = [s for s in names if s not in BENCHMARKS]
    if unknown or not names:
        ap.error(f"unknown benchmark(s) {unknown}; choose from {', '.join(BENCHMARKS)}")
    try:  # (cmax's rule for an output file: said before minutes of benchmarks, not as a traceback after them)
        _out_file(args.out, "--out", example="bench.md")
    except CliError as exc:
        ap.error(str(exc))
    chunks = []
    failed = []
    for name in names:
        cmd = [sys.executable, str(HERE / BENCHMARKS[name])] + (["--quick"] if args.quick else [])
        header = f"## {name}: `python benchmarks/{BENCHMARKS[name]}{' --quick' if args.quick else ''}`"
        print(header, flush=True)
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=HERE.parent)
        took = time.perf_counter() - start
        text = proc.stdout + (f"\n[stderr]\n{proc.stderr}" if proc.returncode else "")
        print(text, flush=True)
        print(f"({took:.0f} s wall, exit status {proc.returncode})\n", flush=True)
        chunks.append(f"{header}\n\n{text}\n({took:.0f} s wall, exit status {proc.returncode})\n")
        if proc.returncode:
            failed.append(name)
    if args.out:
        write_text_atomic(Path(args.out).resolve(), "\n".join(chunks))
    if failed:
        print(f"FAILED: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
