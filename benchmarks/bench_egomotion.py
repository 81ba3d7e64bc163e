"""Speed of the egomotion solvers on 30,000-event windows (346 x 260), one thread, beside the patch-flow solve.

Usage: ``python benchmarks/bench_egomotion.py [--quick]``. Targets (issue 4): rotation <= 10 ms,
6-DoF (``EgomotionSolver``) <= 50 ms per 30k-event window, one thread; printed beside
``PatchFlowSolver.solve`` of the same windows (ratios measured in the same run). The 6-DoF solve is
timed with its default start (``rigid_init="flow"``: the patch-flow solve, then a rigid fit) and with
the plane sweep's start (``rigid_init="sweep"``), and on the simulated windows with the rotation held at
the simulation's ideal gyro (``cmax solve --gyro``): by default, and as the fast recipe :data:`GYRO_FAST`
(38-82 ms on 2026-12-15, against 287-455 ms for the gyro's default; its accuracy cost is in
``benchmarks/README.md``), and with the warm start (``cmax solve --warm-start``: ``EgomotionConfig.warm_chain``,
each window solved from its own start and from the previous window's answer, given here as the cold
solve of the 30,000 events before it).

Windows (deterministic): ``cmax.synthetic.make_window`` rotation (seed 0), capped at 30,000 events,
and 30,000-event windows of a simulated ``indoor_flying`` sequence (``eval.simulator``, 0.4 s,
seed 0; left camera, MVSEC geometry). Per window and solver: the median process CPU time of 3 solves
(9 for the rotation solve; 1 / 3 with ``--quick``) with the solver reused (one warm-up solve first
compiles the kernels).
"""

from __future__ import annotations

import argparse
import statistics
import time

import _timing  # noqa: I001  (first: pins the BLAS pools before numpy loads)
from bench_solver import loss_eval_cost

from cmax.camera import PinholeCamera
from cmax.egomotion import EgomotionConfig, EgomotionSolver, RotationSolver
from cmax.events import from_mvsec
from cmax.gyro import GyroRotation
from cmax.patch_flow import PatchFlowConfig, PatchFlowSolver
from cmax.synthetic import make_window

__all__ = ["GYRO_FAST", "main", "windows"]

H, W = _timing.SENSOR
N = 30_000
#: The fast gyro-aided recipe (``cmax solve --gyro --set rigid_init=sweep --set 'rigid_max_events=(3000, 8000)'
#: --set 'rigid_max_iter=(40, 15)'``): ARPE 18.3 / 22.1 deg on the accuracy script's seeds 1-2 / 3-4 against the
#: gyro's default's 16.3 / 16.5 (benchmarks/README.md, "A noisy, biased IMU; a faster gyro-aided 6-DoF solve").
GYRO_FAST = EgomotionConfig(rigid_init="sweep", rigid_max_events=(3000, 8000), rigid_max_iter=(40, 15))


def windows(quick: bool):
    """(name, events, t0_s, t1_s, the window before it as (events, t0_s, t1_s) or None) of the benchmark
    windows, the camera, and the simulation's (ideal) gyro (:class:`cmax.gyro.GyroRotation`, for the simulated
    windows)."""
    from eval.simulator.simulate import SimConfig, run_simulation

    cam = SimConfig().camera
    camera = PinholeCamera(cam.f, cam.f, cam.cx, cam.cy, (cam.height, cam.width))
    win = make_window("rotation", (H, W), max_events=N, seed=0)
    out = [("synthetic rotation", win.events, win.t0_s, win.t1_s, None)]
    sim = run_simulation("indoor_flying", 0.4, 0, SimConfig(progress=False))
    ev = from_mvsec(sim.events["left"], (H, W))

    def span(i0):
        e = ev.slice_index(i0, i0 + N)
        return e, float(e.t[0]), float(e.t[-1]) + 1e-6

    for k in range(1 if quick else 3):
        i0 = len(ev) // 4 + k * N
        out.append((f"sim indoor_flying 30k #{k}", *span(i0), span(i0 - N)))  # and the window before it
    return out, camera, GyroRotation(sim.imu, sim.imu_ts)


def _cpu(fn, repeats: int) -> tuple[float, object]:
    """(median CPU seconds of ``repeats`` calls after a warm-up call, the last call's result)."""
    out = fn()  # warm-up (compilation)
    times = []
    for _ in range(repeats):
        t = time.process_time()
        out = fn()
        times.append(time.process_time() - t)
    return statistics.median(times), out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one simulated window, one repeat")
    args = p.parse_args(argv)
    _timing.one_thread()
    wins, camera, gyro = windows(args.quick)
    repeats = 1 if args.quick else 3
    solvers = {"rotation": RotationSolver(camera), "6-DoF": EgomotionSolver(camera),
               "6-DoF sweep": EgomotionSolver(camera, EgomotionConfig(rigid_init="sweep")),
               "patch flow": PatchFlowSolver((H, W)),
               # with the rotation from the simulation's gyro (cmax solve --gyro), by default and as the fast recipe
               "gyro": EgomotionSolver(camera, rotation_source=gyro),
               "gyro fast": EgomotionSolver(camera, GYRO_FAST, rotation_source=gyro),
               # cmax solve --warm-start: also from the previous window's answer (its chain length plays no part here)
               "warm": EgomotionSolver(camera, EgomotionConfig(warm_chain=16))}
    print(_timing.machine_line())
    print()
    print("| window | events | rotation ms | 6-DoF ms | 6-DoF sweep-start ms | patch flow ms | rotation / patch | "
          "6-DoF / patch | loss+grad ms | rotation / loss+grad | 6-DoF / loss+grad | 6-DoF gyro ms | "
          "6-DoF gyro fast ms | gyro fast / patch | 6-DoF warm ms | warm / 6-DoF |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, ev, t0, t1, before in wins:
        ms, res = {}, {}
        previous = None if before is None else solvers["warm"].solve(*before)  # its cold solve (no previous)
        for k, s in solvers.items():
            if (k.startswith("gyro") and not gyro.covers(t0, t1)) or (k == "warm" and previous is None):
                ms[k] = float("nan")  # the synthetic window has no gyro and no window before it
                continue
            # the ~10 ms rotation solve is the most exposed to a busy machine's stalls: more repeats
            n = 3 * repeats if k == "rotation" else repeats
            kw = {"previous": previous} if k == "warm" else {}
            sec, res[k] = _cpu(lambda s=s, ev=ev, t0=t0, t1=t1, kw=kw: s.solve(ev, t0, t1, **kw), n)
            ms[k] = 1e3 * sec
        # same-run reference: one full-resolution loss + gradient of the window at the patch-flow solution
        ref = 1e3 * loss_eval_cost(PatchFlowConfig(), ev, t0, t1, res["patch flow"].flow_px_per_s, 3)
        print(f"| {name} | {len(ev)} | {ms['rotation']:.1f} | {ms['6-DoF']:.1f} | {ms['6-DoF sweep']:.1f} | "
              f"{ms['patch flow']:.1f} | "
              f"{ms['rotation'] / ms['patch flow']:.2f} | {ms['6-DoF'] / ms['patch flow']:.2f} | {ref:.2f} | "
              f"{ms['rotation'] / ref:.1f} | {ms['6-DoF'] / ref:.0f} | {ms['gyro']:.1f} | {ms['gyro fast']:.1f} | "
              f"{ms['gyro fast'] / ms['patch flow']:.2f} | {ms['warm']:.1f} | {ms['warm'] / ms['6-DoF']:.2f} |")
    print()
    print("6-DoF: the default start (the patch-flow solve and a rigid fit to it); sweep-start: "
          "EgomotionConfig(rigid_init='sweep'), the rotation solve and the plane sweep. 6-DoF gyro: the rotation "
          "held at the simulation's ideal gyro (cmax solve --gyro); gyro fast: the same with GYRO_FAST (the sweep "
          "start, cheaper rigid levels: a recipe, less accurate indoors, benchmarks/README.md); 6-DoF warm: "
          "EgomotionConfig(warm_chain=16) (cmax solve --warm-start), the previous window's cold answer as a second "
          "start; nan: no gyro / no window before.")
    print("Targets: rotation <= 10 ms, 6-DoF <= 50 ms (one thread, 30k events). 'loss+grad': one full-resolution "
          "timestamp loss + gradient of the window (the patch-flow solver's canvas, at its solution), measured in "
          "the same run: the ratios to it are the figures least sensitive to a busy machine.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
