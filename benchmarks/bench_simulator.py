"""Speed of the event-camera simulator: seconds to simulate (and optionally write) N s of a scene.

Usage: ``python benchmarks/bench_simulator.py [--scene indoor_flying] [--duration 10] [--write DIR]
[--all]``. Target (issue 3): 10 s of a scene in under 60 s on the 2-core development machine.
A short warm-up run compiles the numba kernels first (cached afterwards), so the figure is the
simulation itself.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from eval.simulator import SimConfig, list_scenes, run_simulation, simulate
from scripts.cli import CliError, _out_folder


def bench(scene: str, duration_s: float, write_dir: str | None, seed: int = 0) -> dict:
    cfg = SimConfig(progress=False)
    run_simulation(scene, 0.02, seed, SimConfig(progress=False, camera_scale=0.2))  # compile / warm up
    t0 = time.perf_counter()
    if write_dir is None:
        res = run_simulation(scene, duration_s, seed, cfg)
        n_ev = {s: len(e) for s, e in res.events.items()}
        steps = res.render_steps
    else:
        paths = simulate(scene, write_dir, duration_s=duration_s, seed=seed, config=cfg)
        n_ev, steps = paths["num_events"], paths["render_steps"]
    dt = time.perf_counter() - t0
    return {"scene": scene, "duration_s": duration_s, "seconds": dt, "events": n_ev, "render_steps": steps}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="indoor_flying", choices=list_scenes())
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--write", default=None,
                    help="also write the MVSEC files to this folder ('tmp' = temporary)")
    ap.add_argument("--all", action="store_true", help="every scene")
    args = ap.parse_args(argv)
    if args.write not in (None, "tmp"):
        try:  # (cmax's rule for an output folder: said before the warm-up, not as a traceback of mkdir)
            _out_folder(args.write, "--write")
        except CliError as exc:
            ap.error(str(exc))
    scenes = list_scenes() if args.all else [args.scene]
    for scene in scenes:
        if args.write == "tmp":
            with tempfile.TemporaryDirectory() as d:
                r = bench(scene, args.duration, d)
        else:
            r = bench(scene, args.duration, args.write)
        ev = ", ".join(f"{k} {v / 1e6:.2f} M" for k, v in r["events"].items())
        print(f"{scene:16s} {r['duration_s']:.1f} s simulated in {r['seconds']:6.1f} s "
              f"(x{r['seconds'] / r['duration_s']:.2f} real time; target < 60 s for 10 s); "
              f"render steps {r['render_steps']}; events {ev}")


if __name__ == "__main__":
    main()
