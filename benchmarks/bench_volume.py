"""Speed of the discretized event volume (paper eqs. 1-3): events per second, one thread.

Usage: ``python benchmarks/bench_volume.py [--quick]``. Target (issue 2, sec. 4): >= 200 M events/s
one thread (B = 9, 346 x 260). Printed beside a plain numpy implementation of the same volume with
``np.add.at`` (written here; checked equal to ``cmax.volume.event_volume`` before timing).

Inputs: uniform random events (raw-sensor integer pixel coordinates, and non-integer ones as after
rectification, which splat into 4x as many cells), seeded; the bundled real DAVIS346 recording (its
first 30,000 events, and for 1M events the whole recording tiled in time).
"""

from __future__ import annotations

import argparse
from functools import partial

import _timing  # noqa: I001  (first: pins the BLAS pools before numpy loads)
import numpy as np

from cmax.events import Events, from_arrays
from cmax.volume import event_volume

__all__ = ["main", "numpy_volume", "tiled", "uniform_events"]

NUM_BINS = 9
H, W = _timing.SENSOR


def numpy_volume(x, y, t, p, num_bins: int, height: int, width: int) -> np.ndarray:
    """The signed event volume (B, H, W) float32 with ``np.add.at`` (float64 accumulation)."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    t = np.asarray(t, np.float64)
    w = np.asarray(p, np.float64)
    t0, t1 = t[0], t[-1]
    tstar = ((t - t0) / (t1 - t0)) * (num_bins - 1)
    b0, x0, y0 = np.floor(tstar), np.floor(x), np.floor(y)
    ft, fx, fy = tstar - b0, x - x0, y - y0
    b0, x0, y0 = b0.astype(np.int64), x0.astype(np.int64), y0.astype(np.int64)
    out = np.zeros(num_bins * height * width)
    for db in (0, 1):
        wt = ft if db else 1.0 - ft
        b = b0 + db
        for dy in (0, 1):
            wy = fy if dy else 1.0 - fy
            yy = y0 + dy
            for dx in (0, 1):
                wx = fx if dx else 1.0 - fx
                xx = x0 + dx
                wgt = w * wt * wy * wx
                ok = (wgt != 0) & (b >= 0) & (b < num_bins) & (yy >= 0) & (yy < height) & (xx >= 0) & (xx < width)
                np.add.at(out, (b[ok] * height + yy[ok]) * width + xx[ok], wgt[ok])
    return out.astype(np.float32).reshape(num_bins, height, width)


def uniform_events(n: int, integer: bool, seed: int) -> Events:
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, W - 1, n)
    y = rng.uniform(0, H - 1, n)
    if integer:
        x, y = np.round(x), np.round(y)
    t = np.sort(rng.uniform(0.0, 0.05, n))
    p = rng.choice(np.array([-1, 1], np.int8), n)
    return from_arrays(x.astype(np.float32), y.astype(np.float32), t, p, (H, W))


def tiled(ev: Events, n: int) -> Events:
    """``ev`` repeated back to back in time until it has ``n`` events."""
    reps = -(-n // len(ev))
    span = float(ev.t[-1] - ev.t[0]) + 1e-3
    t = np.concatenate([ev.t + k * span for k in range(reps)])[:n]
    x = np.tile(ev.x, reps)[:n]
    y = np.tile(ev.y, reps)[:n]
    p = np.tile(ev.p, reps)[:n]
    return from_arrays(x, y, t, p, (H, W))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds (a smoke run)")
    args = ap.parse_args()
    _timing.one_thread()
    rounds = 3 if args.quick else 7
    real = _timing.real_events()
    inputs = [
        ("uniform, integer px", 1_000_000, uniform_events(1_000_000, True, 0)),
        ("uniform, non-integer px", 1_000_000, uniform_events(1_000_000, False, 1)),
        ("real (tiled in time)", 1_000_000, tiled(real, 1_000_000)),
        ("uniform, integer px", 30_000, uniform_events(30_000, True, 2)),
        ("uniform, non-integer px", 30_000, uniform_events(30_000, False, 3)),
        ("real (first events)", 30_000, real.slice_index(0, 30_000)),
    ]
    rows = []
    for name, n, ev in inputs:
        vol = event_volume(ev, NUM_BINS, num_threads=1)
        ref = numpy_volume(ev.x, ev.y, ev.t, ev.p, NUM_BINS, H, W)
        err = float(np.abs(vol - ref).max())
        if err > 1e-5 * max(1.0, float(np.abs(ref).max())):
            raise AssertionError(f"{name}: event_volume differs from the np.add.at volume by {err}")
        tk = _timing.cpu_time(partial(event_volume, ev, NUM_BINS, num_threads=1), rounds=rounds)
        tn = _timing.cpu_time(partial(numpy_volume, ev.x, ev.y, ev.t, ev.p, NUM_BINS, H, W),
                              rounds=max(1, rounds // 2), min_round_s=0.2, warmup=0)
        rows.append([name, f"{n:,}", f"{tk.median_s * 1e3:.3f}", f"{n / tk.median_s / 1e6:.1f}",
                     f"{tn.median_s * 1e3:.1f}", f"{n / tn.median_s / 1e6:.2f}",
                     f"{tn.median_s / tk.median_s:.0f}x", f"{err:.1e}"])
    print(f"event_volume, B = {NUM_BINS}, {W} x {H}, one thread; CPU time per call, median of {rounds} rounds")
    print(_timing.machine_line())
    _timing.print_table(
        ["input", "events", "event_volume ms", "M ev/s", "np.add.at ms", "np.add.at M ev/s", "speed-up",
         "max |diff|"], rows)
    print("\ntarget: >= 200 M events/s one thread")


if __name__ == "__main__":
    main()
