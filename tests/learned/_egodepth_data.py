"""Shared small stereo data for the egodepth tests: a seeded simulated driving sequence (both cameras,
exact GT) at a quarter of MVSEC's resolution (65 x 86)."""

from __future__ import annotations

from eval.simulator import simulate

CROP = (48, 64)


def small_stereo_sequence(folder, duration_s: float = 0.3, seed: int = 1) -> dict:
    """``simulate("outdoor_driving", ...)``'s paths: ``data``, ``gt``, ``calib_dir``, ``camchain`` ..."""
    return simulate("outdoor_driving", folder, duration_s=duration_s, seed=seed, progress=False, camera_scale=0.25)



def quarter_scale_simulate(scene, out_dir, **kwargs) -> dict:
    """``simulate`` at ``camera_scale=0.25`` (65 x 86): what the accuracy scripts' tests patch over
    ``benchmarks/_cases.simulate``, so that the scripts simulate their cases small (the settings
    ``_cases.sequence`` records beside a sequence are the ones it asked for, at full scale)."""
    return simulate(scene, out_dir, **kwargs, camera_scale=0.25)

def depth_teacher_file(paths: dict, folder, num_events: int, seed: int = 0, flagged=(1,)):
    """``(teacher file, the monocular file it was made from, inverse depth (K, H, W))``: ``cmax solve DATA
    --method stereo-egomotion --stereo-depth scale --window-events num_events`` of the small sequence (which
    barely moves: every window is flagged and the file holds the monocular depth), rewritten with a known metric
    ``inverse_depth`` (uniform 0.02-0.5 1/m, NaN at one pixel of window 0), a known seeded motion
    (``angular_velocity_rad_per_s`` normal, 0.3 rad/s; ``linear_velocity`` normal, 3 m/s) and windows
    ``flagged`` set to ``no_motion``, the others ``ok``."""
    import dataclasses
    from pathlib import Path

    import numpy as np

    from cmax.result_file import read_result, write_result
    from scripts.cli import main

    folder = Path(folder)
    solved = folder / "solved.h5"
    # --stereo-depth scale: its no_motion windows keep the monocular relative depth (matching would give
    # them metric depth, status no_motion_depth)
    assert main(["solve", str(paths["data"]), "--method", "stereo-egomotion", "--window-events", str(num_events),
                 "--calib", str(paths["calib_dir"]), "--out", str(solved), "--no-progress",
                 "--stereo-depth", "scale"]) == 0
    r = read_result(solved)
    k = len(r)
    rho = np.random.default_rng(seed).uniform(0.02, 0.5, (k, *r.sensor_size)).astype(np.float32)
    rho[0, 10, 20] = np.nan
    rng = np.random.default_rng(seed + 1)
    motion = {"angular_velocity_rad_per_s": rng.normal(scale=0.3, size=(k, 3)),
              "linear_velocity": rng.normal(scale=3.0, size=(k, 3))}
    status = tuple("no_motion" if i in flagged else "ok" for i in range(k))
    extras = ({key: v for key, v in r.extras.items() if key != "relative_inverse_depth"}
              | {"inverse_depth": rho} | motion)
    teacher = write_result(folder / "teacher.h5", dataclasses.replace(r, status=status, extras=extras))
    return teacher, solved, rho
