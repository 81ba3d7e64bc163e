"""How near the timestamp loss itself puts the translation direction: ARPE of its minimum with the GT depth.

Usage::

    python benchmarks/pose_loss_floor.py DATA.hdf5 GT.hdf5 CALIB [--dt 1] [--step 4] [--min-events 1000]
                                         [--right-weight 0] [--objective timestamp|variance|gradient]
                                         [--eps 0.05] [--depth-sampling reference|pixel]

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
depth or start. ``--objective variance|gradient`` minimises another contrast objective instead, the
negative variance or mean squared gradient of the image of warped events at the window's middle
(:mod:`cmax.objectives`; L-BFGS-B over the same six parameters, 30,000 events, left window only), to
tell a floor of the timestamp loss from one of the data. ``--eps E``: the timestamp loss's ``eps``
(``T = St / (S1 + eps)``; default the solvers' 0.05, :class:`cmax.egomotion.EgomotionConfig`). An accuracy
tool, not a speed benchmark: nothing is timed. ``--depth-sampling``: where each event reads the GT depth
(``StereoEgomotionSolver(refine_depth_sampling=...)``): ``reference`` (this tool's default; the solver's is
``pixel``) at its
position at the depth frame's time, moved there by the GT motion's rigid flow (the oracle counterpart of
the solver's matching flow); ``pixel`` at its own pixel (how every figure before 2026-12-14 11:00 UTC was
measured). The contrast objectives read it at the pixel.

What ``--eps`` showed (2026-12-14, ``benchmarks/README.md``; measured with ``--depth-sampling pixel``, the
only reading then): the first figure falls with ``eps`` (indoor
dt = 4, seed 2: 3.81 deg at 0.05, 2.21 at 0.01, 0.84 at 1e-4), but the second rises (4.39, 6.91, 63.9
deg): with a small ``eps`` the loss is rough, and the refinement stops near wherever it starts. The
first figure is then a measure of that roughness, not of the loss's bias; read the two together.
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.optimize import minimize

from cmax.egomotion import EgomotionConfig
from cmax.loss_kernels import sample
from cmax.motion_models import DenseRigidBasis
from cmax.mvsec import MvsecData
from cmax.objectives import iwe_gradient_magnitude_loss, iwe_variance_loss
from cmax.se3 import pose_to_twist, twist_to_pose
from cmax.stereo import DEPTH_SAMPLINGS, StereoEgomotionSolver, rigid_linear_bases
from eval.metrics import arpe_deg, pose_at, relative_pose
from eval.mvsec_gt import MvsecGT
from learned.train_egodepth import load_stereo_cameras

__all__ = ["OBJECTIVES", "main", "pose_loss_floor"]

#: The objectives the floor can be measured for (module docstring).
OBJECTIVES = ("timestamp", "variance", "gradient")


def _contrast_refine(objective: str, camera, ev, t0: float, t1: float, rho: np.ndarray, w, v,
                     max_events: int = 30000):
    """``(w, v)`` (per second) minimising the IWE contrast ``objective`` of the window at the middle time,
    with the inverse depth ``rho`` fixed, from ``(w, v)`` (L-BFGS-B, 100 iterations)."""
    loss = {"variance": iwe_variance_loss, "gradient": iwe_gradient_magnitude_loss}[objective]
    dur = t1 - t0
    stride = max(1, int(np.ceil(len(ev) / max_events)))
    x, y = ev.x[::stride].astype(np.float64), ev.y[::stride].astype(np.float64)
    tau = (ev.t[::stride] - t0) / dur
    wu, wv = rigid_linear_bases(camera, x, y, sample(rho, x, y))

    def fun(theta):
        value, gu, gv = loss(x, y, tau, wu @ theta, wv @ theta, camera.sensor_size, tau_ref=0.5)
        return value, wu.T @ gu + wv.T @ gv

    res = minimize(fun, np.concatenate([w, v]) * dur, jac=True, method="L-BFGS-B", options={"maxiter": 100})
    return res.x[:3] / dur, res.x[3:] / dur


def pose_loss_floor(data_path, gt_path, calib, dt: int = 1, step: int = 4, min_events: int = 1000,
                    right_weight: float = 0.0, objective: str = "timestamp", eps: float | None = None,
                    depth_sampling: str = "reference") -> dict:
    """Per-window ARPE (deg) of the loss minimum from the GT motion (``from_gt``), from the mean direction
    (``from_mean``), and of the mean direction itself (``mean_direction``), over the windows with at least
    ``min_events`` events and GT translation (module docstring); ``at_start``: windows whose GT start
    the refinement could not improve. ``right_weight`` > 0: the right window's loss is added with that
    weight (``StereoEgomotionSolver(refine_right_weight=...)``), at the right camera's view of the GT depth.
    ``objective``: one of :data:`OBJECTIVES` (module docstring; the contrast objectives ignore
    ``right_weight`` and ``eps``). ``eps``: the timestamp loss's (None: ``EgomotionConfig``'s default).
    ``depth_sampling``: ``"reference"`` or ``"pixel"`` (module docstring)."""
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; use one of {OBJECTIVES}")
    if eps is not None and not eps > 0:
        raise ValueError(f"eps must be > 0, got {eps}")
    config = EgomotionConfig() if eps is None else EgomotionConfig(eps=float(eps))
    left, right, _ = load_stereo_cameras(calib)
    data = MvsecData(data_path, "left").open()
    right_data = MvsecData(data_path, "right", tuple(data.sensor_size))
    gt = MvsecGT(gt_path)
    try:
        solver = StereoEgomotionSolver(left, right, right_data, config=config, refine_right_weight=right_weight,
                                       refine_depth_sampling=depth_sampling)
        dense = DenseRigidBasis(left)
        pts, poses = gt.pose_ts, gt.poses()
        cases = []
        for t0, t1, e0, e1 in data.frame_windows(dt, step):
            if e1 - e0 < min_events or not (pts[0] <= t0 and t1 <= pts[-1]):
                continue
            rel = relative_pose(pose_at(pts, poses, t0), pose_at(pts, poses, t1))
            if np.linalg.norm(rel[:3, 3]) == 0:
                continue
            k = int(np.argmin(np.abs(gt.depth_ts - t0)))
            depth = gt.depth(k)
            with np.errstate(divide="ignore", invalid="ignore"):
                rho = np.where(np.isfinite(depth) & (depth > 0), 1.0 / depth, 0.0)
            rev = right_data.events_between_times(t0, t1) if right_weight > 0 else None
            cases.append((data.events(e0, e1), t0, t1, rel, rho, rev, (gt.depth_ts[k] - t0) / (t1 - t0)))
        if not cases:
            raise ValueError(f"{data_path}: no window with {min_events} events and GT motion")
        mean_dir = np.mean([c[3][:3, 3] / np.linalg.norm(c[3][:3, 3]) for c in cases], axis=0)
        mean_dir /= np.linalg.norm(mean_dir)
        from_gt, from_mean, baseline, at_start = [], [], [], 0
        for ev, t0, t1, rel, rho, rev, tau_depth in cases:
            dur = t1 - t0
            t_gt = rel[:3, 3]
            # the GT motion as the constant body velocities the solvers model (cmax.se3)
            w, v = pose_to_twist(rel[:3, :3], t_gt, dur)
            # where the GT motion puts each event at the depth frame's time (the GT flow, px/s)
            at = {"depth_flow": dense.flow(w, v, rho), "tau_ref": tau_depth}
            v_mean = mean_dir * np.linalg.norm(t_gt) / dur

            def arpe(motion, dur=dur, t_gt=t_gt):  # a refined (w, v), scored as cmax evaluate scores it
                return arpe_deg(twist_to_pose(motion[0], motion[1], dur)[1], t_gt)

            if objective != "timestamp":
                from_gt.append(arpe(_contrast_refine(objective, left, ev, t0, t1, rho, w, v)))
                from_mean.append(arpe(_contrast_refine(objective, left, ev, t0, t1, rho, np.zeros(3), v_mean)))
                baseline.append(arpe_deg(mean_dir, t_gt))
                continue
            out = solver.refine_with_depth(ev, t0, t1, rho, w, v, right_events=rev, **at)
            at_start += out is None
            from_gt.append(0.0 if out is None else arpe(out))
            out = solver.refine_with_depth(ev, t0, t1, rho, np.zeros(3), v_mean, right_events=rev, **at)
            from_mean.append(arpe_deg(mean_dir, t_gt) if out is None else arpe(out))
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
    ap.add_argument("--objective", choices=OBJECTIVES, default="timestamp",
                    help="the objective whose minimum is measured (default: the timestamp loss)")
    ap.add_argument("--eps", type=float, default=None,
                    help="the timestamp loss's eps (default: the solvers', 0.05); see the module docstring")
    ap.add_argument("--depth-sampling", choices=DEPTH_SAMPLINGS, default="reference",
                    help="where each event reads the GT depth (default reference; see the module docstring)")
    args = ap.parse_args(argv)
    try:
        r = pose_loss_floor(args.data, args.gt, args.calib, args.dt, args.step, args.min_events,
                            args.right_weight, args.objective, args.eps, args.depth_sampling)
    except ValueError as exc:
        raise SystemExit(f"pose_loss_floor: {exc}") from exc
    print(f"{r['windows']} windows (dt = {args.dt}, one window in {args.step}); ARPE deg, mean / median:")
    for key, what in (("from_gt", "the loss's minimum from the GT motion (GT depth)"),
                      ("from_mean", "the loss's minimum from the mean direction, zero rotation"),
                      ("mean_direction", "the mean direction itself (the constant baseline, an oracle)")):
        print(f"  {what}: {r[key].mean():.2f} / {np.median(r[key]):.2f}")
    print(f"  ({r['at_start']} windows where the GT motion was already the loss's lowest point found)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
