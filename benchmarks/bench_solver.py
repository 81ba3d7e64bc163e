"""Speed of the per-patch flow solver on 30,000-event windows (346 x 260, 16 px patches), one thread.

Usage: ``python benchmarks/bench_solver.py [--quick]``; ``--accuracy [--seeds ...]`` prints the relative
AEE per synthetic scene and seed instead (the figures behind the accuracy table of the README).
Targets (issue 2, sec. 4): median <= 30 ms per window one thread (must: <= 100 ms). For scale: a
published model-based implementation takes about 37 s per such window on this machine (the figure
quoted in the issue; not re-measured here).

Windows (all deterministic): synthetic scenes from ``cmax.synthetic.make_window`` (translation,
piecewise, rotation, object over background: seeds 0 and 1; static: seed 0), 30,000 events each; the
bundled real DAVIS346 recording cut into 30,000-event windows by count; and, in a separate row, its
first 30 ms windows (the recording has only about 1,100 events per 30 ms, far below the 30,000 cap).

Per window: process CPU time of ``PatchFlowSolver.solve`` (the solver reused, as ``cmax solve`` does;
one warm-up solve compiles the kernels first); the solver's count of evaluations (``FlowResult``:
loss evaluations plus per-patch scorings); the cost of one full-resolution loss + gradient on that
window (the solver's canvas, reference times, eps and dither, at the solved flow); and, from one more,
instrumented solve (``TimestampLoss.__call__`` and ``TimestampLoss.linear_field`` wrapped with a
CPU-time counter; not part of the timed solves), the number of loss calls and the share of the solve
spent inside them. The summary also gives the solve time in units of that window's full-resolution
loss + gradient (measured in the same run: the figure least sensitive to a busy machine).
"""

from __future__ import annotations

import argparse
import statistics
import time
from functools import partial

import _timing  # noqa: I001  (first: pins the BLAS pools before numpy loads)
import numpy as np

from cmax.events import Events
from cmax.loss_kernels import TimestampLoss
from cmax.patch_flow import PatchFlowConfig, PatchFlowSolver
from cmax.synthetic import make_window

__all__ = ["accuracy", "loss_eval_cost", "main", "relative_aee", "windows"]

H, W = _timing.SENSOR
N = 30_000
PUBLISHED_S = 37.0  # model-based implementation, seconds per 30k-event window (issue 2)


def windows(real: Events, quick: bool) -> list[tuple[str, str, Events, float, float]]:
    """(group, name, events, t0_s, t1_s) of every benchmark window."""
    out = []
    seeds = (0,) if quick else (0, 1)
    for scene in ("translation", "piecewise", "rotation", "object"):
        for seed in seeds:
            win = make_window(scene, (H, W), max_events=N, seed=seed)
            out.append(("30k events", f"synthetic {scene} s{seed}", win.events, win.t0_s, win.t1_s))
    win = make_window("static", (H, W), max_events=N, seed=0)
    out.append(("30k events", "synthetic static s0", win.events, win.t0_s, win.t1_s))
    for k in range(len(real) // N):
        ev = real.slice_index(k * N, (k + 1) * N)
        t1 = float(real.t[(k + 1) * N]) if (k + 1) * N < len(real) else float(ev.t[-1]) + 1e-6
        out.append(("30k events", f"real events {k * N}-{(k + 1) * N}", ev, float(ev.t[0]), t1))
    t_start = float(real.t[0])
    for k in range(3 if quick else 10):
        t0, t1 = t_start + 0.03 * k, t_start + 0.03 * (k + 1)
        ev = real.slice_time(t0, t1)
        out.append(("real 30 ms", f"real 30 ms window {k}", ev.slice_index(0, min(len(ev), N)), t0, t1))
    return out


def loss_eval_cost(config: PatchFlowConfig, events: Events, t0_s: float, t1_s: float,
                   flow_px_per_s: np.ndarray, rounds: int) -> float:
    """CPU seconds of one full-resolution loss + gradient on the solver's canvas at the solved flow."""
    m = int(getattr(config, "canvas_margin_px", 0))
    n = len(events)
    rng = np.random.default_rng(int(getattr(config, "dither_seed", 0)))
    dither = float(np.atleast_1d(getattr(config, "dither", 0.0))[-1])  # the full-resolution level's
    x = events.x.astype(np.float64) + (rng.random(n) - 0.5) * dither + m
    y = events.y.astype(np.float64) + (rng.random(n) - 0.5) * dither + m
    duration = t1_s - t0_s
    tau = (events.t - t0_s) / duration
    pol = (events.p <= 0).astype(np.int64)
    ix = np.clip(np.round(events.x).astype(np.int64), 0, W - 1)
    iy = np.clip(np.round(events.y).astype(np.int64), 0, H - 1)
    u = flow_px_per_s[0, iy, ix].astype(np.float64) * duration
    v = flow_px_per_s[1, iy, ix].astype(np.float64) * duration
    loss = TimestampLoss((H + 2 * m, W + 2 * m), config.tau_refs, config.eps, normalize=False)
    return _timing.cpu_time(partial(loss, x, y, tau, pol, u, v), rounds=rounds, min_round_s=0.05).median_s


class _LossMeter:
    """Context manager counting ``TimestampLoss`` calls (``__call__`` and the fused ``linear_field``) and their
    CPU seconds (all instances)."""

    def __enter__(self) -> _LossMeter:
        self.calls = 0
        self.seconds = 0.0
        self._orig = {name: getattr(TimestampLoss, name) for name in ("__call__", "linear_field")}
        meter = self

        def timed(orig):
            def call(loss_self, *args, **kwargs):
                c0 = time.process_time()
                try:
                    return orig(loss_self, *args, **kwargs)
                finally:
                    meter.seconds += time.process_time() - c0
                    meter.calls += 1

            return call

        for name, orig in self._orig.items():
            setattr(TimestampLoss, name, timed(orig))
        return self

    def __exit__(self, *exc) -> None:
        for name, orig in self._orig.items():
            setattr(TimestampLoss, name, orig)


def relative_aee(flow_px_per_s: np.ndarray, gt_px_per_s: np.ndarray) -> float:
    """Mean endpoint error at pixels with events over the mean GT flow magnitude (tests/cmax's measure);
    for a static scene (zero GT) the largest flow magnitude instead."""
    m = np.isfinite(gt_px_per_s[0])
    mean = float(np.linalg.norm(gt_px_per_s, axis=0)[m].mean())
    if not mean > 0:
        return float(np.abs(flow_px_per_s).max())
    return float(np.linalg.norm(flow_px_per_s - gt_px_per_s, axis=0)[m].mean() / mean)


def accuracy(seeds: list[int]) -> None:
    """Print the relative AEE (%) of the default solver per synthetic scene and seed, and the means."""
    solver = PatchFlowSolver((H, W), PatchFlowConfig())
    scenes = ("translation", "piecewise", "rotation", "object", "static")
    rows = []
    for scene in scenes:
        errs = []
        for seed in seeds:
            win = make_window(scene, (H, W), max_events=N, seed=seed)
            res = solver.solve(win.events, win.t0_s, win.t1_s)
            e = relative_aee(res.flow_px_per_s, win.flow_px_per_s)
            errs.append(e if scene == "static" else 100.0 * e)
        rows.append([scene] + [f"{e:.1f}" for e in errs] + [f"{np.mean(errs):.2f}"])
    print("PatchFlowSolver accuracy: relative AEE (%) of make_window(scene, (260, 346), max_events=30000, seed) "
          "(static: the largest |flow| in px/s)")
    _timing.print_table(["scene"] + [f"seed {s}" for s in seeds] + ["mean"], rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer windows and rounds (a smoke run)")
    ap.add_argument("--repeats", type=int, default=3, help="solves per window (median taken)")
    ap.add_argument("--accuracy", action="store_true",
                    help="instead of timing: the relative AEE per synthetic scene and seed (--seeds)")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(8)), help="seeds of --accuracy")
    args = ap.parse_args()
    _timing.one_thread()
    if args.accuracy:
        accuracy(args.seeds)
        return
    config = PatchFlowConfig()
    solver = PatchFlowSolver((H, W), config)
    real = _timing.real_events()
    wins = windows(real, args.quick)
    repeats = 1 if args.quick else max(1, args.repeats)
    _, _, ev0, t00, t10 = wins[0]
    solver.solve(ev0, t00, t10)  # warm-up: numba compilation / cache load
    rows = []
    per_group: dict[str, list[float]] = {}
    units: dict[str, list[float]] = {}  # solve time / one full-resolution loss + gradient (same run)
    for group, name, ev, t0, t1 in wins:
        times = []
        for _ in range(repeats):
            c0 = time.process_time()
            res = solver.solve(ev, t0, t1)
            times.append(time.process_time() - c0)
        solve_s = statistics.median(times)
        evals = int(res.evaluations)
        with _LossMeter() as meter:
            c0 = time.process_time()
            solver.solve(ev, t0, t1)
            metered_s = time.process_time() - c0
        calls, share = str(meter.calls), f"{meter.seconds / metered_s:.0%}"
        eval_ms = (f"{loss_eval_cost(config, ev, t0, t1, res.flow_px_per_s, 3) * 1e3:.3f}"
                   if res.status == "ok" else "-")
        per_group.setdefault(group, []).append(solve_s)
        if res.status == "ok":
            units.setdefault(group, []).append(solve_s / (float(eval_ms) * 1e-3))
        rows.append([name, f"{len(ev):,}", f"{solve_s * 1e3:.1f}", str(evals), str(res.iterations), eval_ms,
                     calls, share, f"{res.loss_before:.4g} -> {res.loss_after:.4g}", res.status])
    print(f"PatchFlowSolver.solve, {W} x {H}, {config.patch_size} px patches ({config.model}), one thread; "
          f"CPU time per solve, median of {repeats}")
    print(_timing.machine_line())
    _timing.print_table(["window", "events", "solve ms", "evals", "L-BFGS iters", "loss+grad ms (full res)",
                         "loss calls", "time in loss", "loss before -> after", "status"], rows)
    summary = []
    for group, ts in per_group.items():
        med, worst = statistics.median(ts), max(ts)
        u = units.get(group, [])
        summary.append([group, str(len(ts)), f"{med * 1e3:.1f}", f"{worst * 1e3:.1f}",
                        f"{statistics.median(u):.0f}" if u else "-",
                        f"{PUBLISHED_S / med:,.0f}x", "yes" if med <= 0.030 else "no",
                        "yes" if med <= 0.100 else "no"])
    _timing.print_table(["windows", "count", "median ms", "max ms", "median solve / loss+grad",
                         f"vs published {PUBLISHED_S:.0f} s", "median <= 30 ms", "median <= 100 ms"], summary,
                        title="Summary")
    print("\n'solve / loss+grad': the solve's CPU time in units of one full-resolution loss + gradient of the same "
          "window, measured in the same run (robust to the machine's load)")
    print(f"\ntargets: median <= 30 ms (must <= 100 ms) one thread; published model-based implementation: "
          f"about {PUBLISHED_S:.0f} s per 30k-event window")


if __name__ == "__main__":
    main()
