"""How well the stereo synchronisation check (:mod:`cmax.stereo_sync`) reads a clock offset: the right
camera's events shifted by known amounts.

Usage::

    python benchmarks/stereo_sync.py DATA.hdf5 [DATA.hdf5 ...] [--shifts-ms 0 20 -20 50 -50 80]
                                     [--tolerance-ms 40]

For every file (both cameras, MVSEC format; e.g. the simulator's sequences) and every shift, the right
stream's times are moved by the shift in memory and the offset estimated
(:func:`cmax.stereo_sync.estimate_stereo_offset`). Each cell reads ``shift: estimate (correlation there /
best within the tolerance)``, with ``!`` where :func:`cmax.stereo_sync.check_stereo_sync` would refuse the
pair and ``?`` where the estimate is inconclusive (its correlation under the required one); ``-`` where
there is no estimate at all (under about 1.1 s of shared time or 2,000 events, after the shift). An accuracy
tool: nothing is timed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cmax.mvsec import MvsecData, MvsecFormatError  # noqa: E402
from cmax.stereo_sync import SYNC_TOLERANCE_S, check_stereo_sync, estimate_stereo_offset  # noqa: E402


class _Shifted:
    """One camera's events in memory, the MvsecData calls the estimator makes."""

    def __init__(self, rows: np.ndarray, path: str) -> None:
        self.rows, self.path, self.num_events = rows, path, len(rows)

    def search_time(self, t_s: float) -> int:
        return int(np.searchsorted(self.rows[:, 2], t_s, side="left"))

    def events_array(self, i0: int, i1: int) -> np.ndarray:
        return self.rows[max(int(i0), 0):max(int(i1), 0)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", nargs="+")
    p.add_argument("--shifts-ms", type=float, nargs="+", default=[0, 20, -20, 50, -50, 80])
    p.add_argument("--tolerance-ms", type=float, default=SYNC_TOLERANCE_S * 1e3)
    args = p.parse_args(argv)
    tol = args.tolerance_ms * 1e-3
    for path in args.data:
        cams = {}
        try:  # the reader's errors name the file and key: one line, not a traceback
            for name in ("left", "right"):
                with MvsecData(path, name) as d:
                    cams[name] = d.events_array(0, d.num_events)
        except (OSError, ValueError) as exc:
            raise SystemExit(f"stereo_sync: {exc}") from exc
        cells = []
        for shift in args.shifts_ms:
            right = cams["right"].copy()
            right[:, 2] += shift * 1e-3
            left, shifted = _Shifted(cams["left"], path), _Shifted(right, path)
            est = estimate_stereo_offset(left, shifted)
            if est is None:
                cells.append(f"{shift:+.0f}: -")
                continue
            try:
                check_stereo_sync(left, shifted, tol)
                mark = "?" if est.correlation < est.required_correlation else ""
            except MvsecFormatError:
                mark = "!"
            cells.append(f"{shift:+.0f}: {est.offset_s * 1e3:+.0f}{mark} ({est.correlation:.2f}/"
                         f"{est.best_within(tol):.2f})")
        print(f"{Path(path).name}: " + ", ".join(cells))
    print("(shift: estimate ms (correlation there / best within the tolerance); ! refused, ? inconclusive, "
          "- no estimate: too little shared time or too few events)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
