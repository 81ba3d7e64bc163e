"""How near the timestamp loss itself puts the translation direction: ARPE of its minimum with the GT depth.

Usage::

    python benchmarks/pose_loss_floor.py DATA.hdf5 GT.hdf5 CALIB [--dt 1] [--step 4] [--min-events 1000]

For every ``step``-th window of ``dt`` frames (left camera), the stereo solver's motion refinement
(:meth:`cmax.stereo.StereoEgomotionSolver.refine_with_depth`: L-BFGS-B over ``w`` and ``v`` on the timestamp
loss, the depth held fixed) runs with the GT depth (the frame nearest the window's start; ``1 / depth``,
0 where there is none), started

- from the GT motion (the window's relative pose as constant velocities): the loss's own minimum
  nearest the truth; a window where the refinement cannot lower the loss from there counts 0 deg;
- from zero rotation and the sequence's mean GT direction at the window's GT speed (an oracle version of
  issue 7's mean-translation baseline).

It prints the mean and median ARPE (deg) of both, and that of the mean direction itself (what the
constant baseline scores). A method whose direction comes from this loss (the classical solvers, the
egodepth network trained on it) cannot be expected to do better than the first figure, whatever its
depth or start. An accuracy tool, not a speed benchmark: nothing is timed.
"""

from __future__ import annotations

import argparse

import numpy as np

from cmax.mvsec import MvsecData
from cmax.stereo import StereoEgomotionSolver
from eval.metrics import arpe_deg, pose_at, relative_pose
from eval.mvsec_gt import MvsecGT
from learned.egodepth_geometry import rotation_matrix_to_rotvec
from learned.train_egodepth import load_stereo_cameras

__all__ = ["main", "pose_loss_floor"]


def pose_loss_floor(data_path, gt_path, calib, dt: int = 1, step: int = 4, min_events: int = 1000,
                    right_weight: float = 0.0) -> dict:
    """Per-window ARPE (deg) of the loss minimum from the GT motion (``from_gt``), from the mean direction
    (``from_mean``), and of the mean direction itself (``mean_direction``), over the windows with at least
    ``min_events`` events and GT translation (module docstring); ``at_start``: windows whose GT start
    the refinement could not improve. ``right_weight`` > 0: the right window's loss is added with that
    weight (``StereoEgomotionSolver(refine_right_weight=...)``), at the right camera's view of the GT depth."""
    left, right, _ = load_stereo_cameras(calib)
    data = MvsecData(data_path, "left").open()
    right_data = MvsecData(data_path, "right", tuple(data.sensor_size))
    gt = MvsecGT(gt_path)
    try:
        solver = StereoEgomotionSolver(left, right, right_data, refine_right_weight=right_weight)
        pts, poses = gt.pose_ts, gt.poses()
        cases = []
        for t0, t1, e0, e1 in data.frame_windows(dt, step):
            if e1 - e0 < min_events or not (pts[0] <= t0 and t1 <= pts[-1]):
                continue
            rel = relative_pose(pose_at(pts, poses, t0), pose_at(pts, poses, t1))
            if np.linalg.norm(rel[:3, 3]) == 0:
                continue
            depth = gt.depth(int(np.argmin(np.abs(gt.depth_ts - t0))))
            with np.errstate(divide="ignore", invalid="ignore"):
                rho = np.where(np.isfinite(depth) & (depth > 0), 1.0 / depth, 0.0)
            rev = right_data.events_between_times(t0, t1) if right_weight > 0 else None
            cases.append((data.events(e0, e1), t0, t1, rel, rho, rev))
        if not cases:
            raise ValueError(f"{data_path}: no window with {min_events} events and GT motion")
        mean_dir = np.mean([c[3][:3, 3] / np.linalg.norm(c[3][:3, 3]) for c in cases], axis=0)
        mean_dir /= np.linalg.norm(mean_dir)
        from_gt, from_mean, baseline, at_start = [], [], [], 0
        for ev, t0, t1, rel, rho, rev in cases:
            dur = t1 - t0
            t_gt = rel[:3, 3]
            w = rotation_matrix_to_rotvec(rel[:3, :3][None])[0] / dur
            out = solver.refine_with_depth(ev, t0, t1, rho, w, t_gt / dur, right_events=rev)
            at_start += out is None
            from_gt.append(0.0 if out is None else arpe_deg(out[1], t_gt))
            out = solver.refine_with_depth(ev, t0, t1, rho, np.zeros(3), mean_dir * np.linalg.norm(t_gt) / dur,
                                           right_events=rev)
            from_mean.append(arpe_deg(mean_dir, t_gt) if out is None else arpe_deg(out[1], t_gt))
            baseline.append(arpe_deg(mean_dir, t_gt))
        return {"from_gt": np.array(from_gt), "from_mean": np.array(from_mean), "mean_direction": np.array(baseline),
                "at_start": at_start, "windows": len(cases)}
    finally:
        data.close()
        right_data.close()
        gt.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("gt")
    ap.add_argument("calib", help="camchain .yaml or the folder holding it")
    ap.add_argument("--dt", type=int, default=1, choices=(1, 4))
    ap.add_argument("--step", type=int, default=4, help="every step-th window (default 4)")
    ap.add_argument("--min-events", type=int, default=1000, help="windows with fewer events are skipped")
    ap.add_argument("--right-weight", type=float, default=0.0,
                    help="add the right window's loss with this weight (default 0: the left window only)")
    args = ap.parse_args(argv)
    try:
        r = pose_loss_floor(args.data, args.gt, args.calib, args.dt, args.step, args.min_events,
                            args.right_weight)
    except ValueError as exc:
        raise SystemExit(f"pose_loss_floor: {exc}") from exc
    print(f"{r['windows']} windows (dt = {args.dt}, every {args.step}th); ARPE deg, mean / median:")
    for key, what in (("from_gt", "the loss's minimum from the GT motion (GT depth)"),
                      ("from_mean", "the loss's minimum from the mean direction, zero rotation"),
                      ("mean_direction", "the mean direction itself (the constant baseline, an oracle)")):
        print(f"  {what}: {r[key].mean():.2f} / {np.median(r[key]):.2f}")
    print(f"  ({r['at_start']} windows where the GT motion was already the loss's lowest point found)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
