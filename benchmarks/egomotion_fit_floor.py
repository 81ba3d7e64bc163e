"""How well the translation direction can be told from a window's flow: ARPE of the rigid fit to flow.

Usage::

    python benchmarks/egomotion_fit_floor.py DATA.hdf5 GT.hdf5 CALIB [--pred RESULT.h5] [--dt 4] [--step 2]

For every ``step``-th window of ``dt`` frames (left camera) it fits a rigid motion with one inverse depth
per point (:func:`cmax.rigid_fit.fit_rigid_to_flow`) to the flow at (at most 4,000) pixels that hold
events, and prints the mean and median angle between the fitted translation and the GT one (as ``cmax
evaluate``'s ARPE: the relative pose of the window, the fitted motion's SE(3) exponential,
:mod:`cmax.se3`; before 2026-12-15 the fitted velocity's direction itself). Flows fitted:

- ``GT flow``: the exact GT displacement of the window (``eval.flow_gt.propagate_flow_gt``). Its ARPE
  is a floor for any method that goes through the flow: what remains is the window's finite motion
  against the instantaneous rigid field, and windows whose translation is too small to show;
- ``result flow`` (with ``--pred``): the dense flow of a result file (``cmax solve``), e.g. the patch
  flow, whose errors the fit sees as motion;
- ``result velocity`` (with ``--pred`` holding ``linear_velocity``): that result's own direction.

An accuracy tool, not a speed benchmark: nothing is timed.
"""

from __future__ import annotations

import argparse

import numpy as np

from cmax.camera import PinholeCamera
from cmax.mvsec import MvsecData
from cmax.result_file import read_result
from cmax.rigid_fit import fit_rigid_to_flow
from cmax.se3 import twist_to_pose
from eval.calibration import find_camchain, read_camchain
from eval.flow_gt import propagate_flow_gt
from eval.metrics import arpe_deg, pose_at, relative_pose
from eval.mvsec_gt import MvsecGT

__all__ = ["main"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("gt")
    ap.add_argument("calib", help="camchain .yaml or the folder holding it")
    ap.add_argument("--pred", help="a result file: its flow is fitted too, and its linear_velocity scored")
    ap.add_argument("--dt", type=int, default=4, choices=(1, 4))
    ap.add_argument("--step", type=int, default=2, help="every step-th window (default 2)")
    ap.add_argument("--max-points", type=int, default=4000)
    args = ap.parse_args(argv)

    try:  # the readers' errors name the file and key: one line, not a traceback
        camchain = find_camchain(args.calib)
        cam = PinholeCamera.from_calibration(read_camchain(camchain).left)
        data = MvsecData(args.data, "left").open()
        gt = MvsecGT(args.gt)
        pts, poses = gt.pose_ts, gt.poses()
        pred = read_result(args.pred) if args.pred else None
    except (OSError, ValueError) as exc:
        raise SystemExit(f"egomotion_fit_floor: {exc}") from exc
    if pred is not None:
        windows = [(float(pred.t0_s[k]), float(pred.t1_s[k]), int(pred.event_i0[k]), int(pred.event_i1[k]), k)
                   for k in range(len(pred.t0_s)) if pred.status[k] == "ok"]
    else:
        windows = [(w[0], w[1], w[2], w[3], None) for w in data.frame_windows(args.dt, step=1)]
    h, w = cam.sensor_size
    angles: dict[str, list[float]] = {"GT flow": [], "result flow": [], "result velocity": []}
    for t0, t1, e0, e1, k in windows[:: max(1, args.step)]:
        if not (pts[0] <= t0 and t1 <= pts[-1]) or e1 - e0 < 100:
            continue
        t_gt = relative_pose(pose_at(pts, poses, t0), pose_at(pts, poses, t1))[:3, 3]
        if not np.linalg.norm(t_gt) > 0:
            continue
        ev = data.events(e0, e1)
        has = np.zeros((h, w), bool)
        has[ev.y.astype(np.int64), ev.x.astype(np.int64)] = True
        disp, valid = propagate_flow_gt(gt.flow_dist_ts, gt.flow_dist, t0, t1)
        flows = {"GT flow": (disp, has & valid)}
        if pred is not None:
            flows["result flow"] = (pred.flow_px_per_s[k] * (t1 - t0), has)
            # (not named w: that is the sensor's width, read by every later window)
            lin, ang = pred.extras.get("linear_velocity"), pred.extras.get("angular_velocity_rad_per_s")
            if lin is not None and ang is not None and np.all(np.isfinite(lin[k])) and np.linalg.norm(lin[k]) > 0:
                # the window's translation, as cmax evaluate reads the velocities (cmax.se3)
                step = twist_to_pose(np.asarray(ang[k], np.float64), np.asarray(lin[k], np.float64), t1 - t0)[1]
                angles["result velocity"].append(arpe_deg(step, t_gt))
        for name, (flow, mask) in flows.items():
            yy, xx = np.nonzero(mask)
            if yy.size < 6:
                continue
            pick = np.arange(0, yy.size, max(1, yy.size // args.max_points))
            yy, xx = yy[pick], xx[pick]
            fit = fit_rigid_to_flow(cam, xx.astype(np.float64), yy.astype(np.float64), flow[0, yy, xx],
                                    flow[1, yy, xx])
            angles[name].append(arpe_deg(twist_to_pose(fit.omega, fit.direction, 1.0)[1], t_gt))  # per window
    print(f"{args.data}, dt = {args.dt}, windows with step {args.step}")
    print("| flow fitted | windows | ARPE mean (deg) | median | share under 3 deg |")
    print("|---|---|---|---|---|")
    for name, a in angles.items():
        if a:
            arr = np.array(a)
            print(f"| {name} | {arr.size} | {arr.mean():.2f} | {np.median(arr):.2f} | {np.mean(arr < 3):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
