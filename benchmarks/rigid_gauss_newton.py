"""Would a Gauss-Newton step make the 6-DoF solve converge in fewer evaluations? (issue 4's speed target)

Usage: ``python benchmarks/rigid_gauss_newton.py [--quick]``.

The rigid levels of :class:`cmax.egomotion.EgomotionSolver` minimise the timestamp loss with a fixed
normalisation, ``L = (1 / z) sum_r sum_q T_q^2`` (plus the depth smoothness): a sum of squares over cells,
so a Gauss-Newton (GN) model ``2 J^T J`` of its Hessian is available from one pass over the events. ``J``
is ``dT_q / dtheta`` for every touched cell ``q`` and reference time (``T_q = St_q / (S1_q + eps)``, so
``dT_q = sum_i (tau_i - T_q) / (S1_q + eps) dw_iq``, the sum over the events ``i`` with a bilinear weight
``w_iq`` in the cell), over ``theta`` = (w, v, per-patch inverse depth). :func:`gauss_newton_terms` computes
it (its gradient is the exact one of :meth:`cmax.motion_models.RigidField.timestamp_loss`; both are
checked in ``tests/eval/test_rigid_gauss_newton.py``, the Hessian against ``2 J^T J`` by finite
differences of the per-cell timestamp images).

This script prints, on ``bench_egomotion.py``'s windows (30,000 events each):

1. **Curvature**: along random directions ``d`` at the flow start's rigid fit, ``d . H_GN d`` against
   the curvature the loss has, ``d . (g(theta + h d) - g(theta - h d)) / (2 h)``, for several steps ``h``.
2. **Convergence**: each rigid level solved by the solver's L-BFGS-B (its defaults: 100 / 60 iterations)
   and by a Levenberg-Marquardt iteration on the GN model (the active set of the box bounds held, the
   damping ``lambda diag(H)`` divided by 3 after an accepted step and multiplied by 4 after a rejected one,
   each accepted step extended by factors of 2.5 while the loss keeps falling, stopping at a relative
   decrease below 1e-9 or at the same iteration cap), from the same start: the objective reached, the loss
   evaluations and GN evaluations (with one GN evaluation's cost in loss evaluations, measured here), and
   the translation direction's error against the simulation's GT (deg; the synthetic window has none).
"""

from __future__ import annotations

import argparse
import time

import _timing  # noqa: I001  (first: pins the BLAS pools before numpy loads)
import numpy as np
from bench_egomotion import windows
from numba import njit

from cmax.egomotion import EgomotionSolver
from cmax.loss_kernels import _cell, _corner, _splat_pass
from cmax.motion_models import RigidField, _rigid_event_flow
from cmax.patch_model import PatchGrid
from cmax.se3 import twist_to_pose
from cmax.smoothness import charbonnier_smoothness

__all__ = ["gauss_newton_terms", "main"]


@njit(cache=True, error_model="numpy")
def _gn_kernel(x, y, tau, pol, bu, bv, au, av, idx, wts, w, vel, rho, scale, tau_refs, height, width, eps,
               s1, st, touched, slot, jg, jidx, jval, jn, hess, grad):
    """``sum_r sum_q T_q^2``, its gradient and ``2 J^T J`` over (w (3), vel (3), rho (P)) (into ``grad``,
    ``hess``); returns (loss, rho entries dropped because a cell's list was full)."""
    n = x.shape[0]
    k = idx.shape[1]
    hw = height * width
    cap = jidx.shape[1]
    u = np.empty(n)
    v = np.empty(n)
    rr = np.empty(n)
    aa = np.empty(n)
    bb = np.empty(n)
    _rigid_event_flow(bu, bv, au, av, idx, wts, w, vel, rho, scale, u, v, rr, aa, bb)
    qs = np.empty(n, np.int64)
    fxs = np.empty(n)
    fys = np.empty(n)
    npar = hess.shape[0]
    for a in range(npar):
        grad[a] = 0.0
        for b in range(npar):
            hess[a, b] = 0.0
    total = 0.0
    dropped = 0
    for r in range(tau_refs.shape[0]):
        tr = tau_refs[r]
        nt = _splat_pass(x, y, tau, pol, u, v, tr, height, width, s1, st, touched, qs, fxs, fys)
        # per touched cell: its denominator and T in place of S1 and St, its slot in the Jacobian lists
        for kk in range(nt):
            q = touched[kk]
            den = s1[q] + eps
            t = st[q] / den
            total += t * t
            s1[q] = den
            st[q] = t
            slot[q] = kk
            for c in range(6):
                jg[kk, c] = 0.0
            jn[kk] = 0
        # every event's share of dT_q / dtheta: (tau_i - T_q) / den_q times its weight's derivative
        for i in range(n):
            ti = tau[i]
            dt = tr - ti
            x0, y0, fx, fy = _cell(x[i] + dt * u[i], y[i] + dt * v[i])
            base = pol[i] * hw
            for c in range(4):
                q, _, dwx, dwy = _corner(x0, y0, fx, fy, c, height, width)
                if q < 0:
                    continue
                q += base
                s = slot[q]
                if s < 0:  # a corner of weight 0 in a cell no event touched (as the loss kernel's gradient)
                    continue
                coef = (ti - st[q]) / s1[q] * dt * scale
                eu = coef * dwx
                ev = coef * dwy
                ri = rr[i]
                for cc in range(3):
                    jg[s, cc] += eu * bu[i, cc] + ev * bv[i, cc]
                    jg[s, 3 + cc] += ri * (eu * au[i, cc] + ev * av[i, cc])
                gr = eu * aa[i] + ev * bb[i]
                for j in range(k):
                    val = wts[i, j] * gr
                    if val == 0.0:
                        continue
                    p = idx[i, j]
                    m = jn[s]
                    found = False
                    for e in range(m):
                        if jidx[s, e] == p:
                            jval[s, e] += val
                            found = True
                            break
                    if not found:
                        if m < cap:
                            jidx[s, m] = p
                            jval[s, m] = val
                            jn[s] = m + 1
                        else:
                            dropped += 1
        # gradient 2 J^T T and GN Hessian 2 J^T J (upper triangle), cell by cell; the workspace cleared
        for kk in range(nt):
            q = touched[kk]
            t2 = 2.0 * st[q]
            m = jn[kk]
            for a in range(6):
                ga = jg[kk, a]
                grad[a] += t2 * ga
                for b in range(a, 6):
                    hess[a, b] += 2.0 * ga * jg[kk, b]
                for e in range(m):
                    hess[a, 6 + jidx[kk, e]] += 2.0 * ga * jval[kk, e]
            for e in range(m):
                pe = 6 + jidx[kk, e]
                ve = jval[kk, e]
                grad[pe] += t2 * ve
                for f in range(m):
                    pf = 6 + jidx[kk, f]
                    if pf >= pe:
                        hess[pe, pf] += 2.0 * ve * jval[kk, f]
            s1[q] = 0.0
            st[q] = 0.0
            slot[q] = -1
    for a in range(npar):
        for b in range(a + 1, npar):
            hess[b, a] = hess[a, b]
    return total, dropped


class GaussNewtonTerms:
    """:func:`_gn_kernel` on one rigid field and its loss (workspaces kept between calls)."""

    def __init__(self, field: RigidField, loss, cap: int = 16) -> None:
        self.field = field
        self.loss = loss
        slots = loss._touched.shape[0]
        self.slot = np.full(loss._s1.shape[0], -1, np.int64)
        self.jg = np.zeros((slots, 6))
        self.jidx = np.zeros((slots, cap), np.int64)
        self.jval = np.zeros((slots, cap))
        self.jn = np.zeros(slots, np.int64)
        npar = 6 + field.num_patches
        self.hess = np.zeros((npar, npar))
        self.grad = np.zeros(npar)
        c = np.ascontiguousarray
        self.basis = (c(field.bu), c(field.bv), c(field.au), c(field.av), c(field.idx), c(field.wts))

    def __call__(self, x, y, tau, pol, w, vel, rho, scale):
        """(loss, gradient (6 + P,), GN Hessian (6 + P, 6 + P), dropped) at (w, vel, rho) (rho (P,) or the grid)."""
        loss = self.loss
        n = self.basis[0].shape[0]
        if loss._check(x, y, tau, pol, x, x) != n:
            raise ValueError(f"the events must be the field's {n} points, got {np.shape(x)[0]}")
        loss._prepare(n)
        rho = np.ascontiguousarray(rho, np.float64).ravel()
        if rho.size != self.field.num_patches:
            raise ValueError(f"rho must have {self.field.num_patches} entries, got {rho.size}")
        total, dropped = _gn_kernel(x, y, tau, pol, *self.basis, np.asarray(w, np.float64),
                                    np.asarray(vel, np.float64), rho, float(scale), loss.tau_refs, loss.height,
                                    loss.width, loss.eps, loss._s1, loss._st, loss._touched, self.slot, self.jg,
                                    self.jidx, self.jval, self.jn, self.hess, self.grad)
        return float(total), self.grad.copy(), self.hess.copy(), int(dropped)


def gauss_newton_terms(field: RigidField, loss, x, y, tau, pol, w, vel, rho, scale: float = 1.0):
    """The timestamp loss (unnormalised: ``loss`` must be made with ``normalize=False``) of ``field``'s events
    warped by ``scale`` times its flow at (w, vel, rho), its gradient and its GN Hessian ``2 J^T J`` over
    (w, vel, rho.ravel()); and the number of Jacobian entries dropped (0 unless a cell holds events of more than
    16 patches)."""
    return GaussNewtonTerms(field, loss)(x, y, tau, pol, w, vel, rho, scale)


def _smoothness_curvature(z: np.ndarray, gshape, eps: float, weight: float) -> np.ndarray:
    """The IRLS curvature of ``charbonnier_smoothness(z, eps, weight)`` (``2 weight sum sqrt(d^2 + eps^2)``
    over neighbouring patches): ``2 weight / sqrt(d^2 + eps^2)`` on each pair's difference."""
    gh, gw = gshape
    out = np.zeros((gh * gw, gh * gw))
    f = z.reshape(gshape)
    for di, dj in ((0, 1), (1, 0)):
        for i in range(gh - di):
            for j in range(gw - dj):
                a, b = i * gw + j, (i + di) * gw + j + dj
                d = f[i + di, j + dj] - f[i, j]
                c = 2.0 * weight / np.sqrt(d * d + eps * eps)
                out[a, a] += c
                out[b, b] += c
                out[a, b] -= c
                out[b, a] -= c
    return out


class _Level:
    """One rigid level of a window, as :meth:`EgomotionSolver._rigid_levels` builds it, in its scaled
    parameters z = (fx w, m, fx rho) (v = m / |m|), with the loss, its gradient and its GN Hessian."""

    def __init__(self, solver: EgomotionSolver, win, size: float, scale: float, cap: int) -> None:
        cam = solver.camera
        self.c = solver.config
        self.f = max(cam.fx, cam.fy)
        self.grid = PatchGrid(solver.shape, float(size), "bilinear")
        self.level, xs, ys = solver._level(win, self.grid, scale, cap)
        self.field = RigidField(cam, xs, ys, self.grid)
        self.npatch = self.field.num_patches
        self.gn = GaussNewtonTerms(self.field, self.level.loss)
        bw = solver._omega_bounds()
        rmax = solver._rho_max()
        self.lo = np.array([self.f * a for a, _ in bw] + [-2.0] * 3 + [0.0] * self.npatch)
        self.hi = np.array([self.f * b for _, b in bw] + [2.0] * 3 + [self.f * rmax] * self.npatch)
        self._evals = [0]
        self._objective = solver._rigid_objective(self.level, self.field, self._evals)
        self.gn_evals = 0

    def pack(self, w, m, rho) -> np.ndarray:
        return np.clip(np.concatenate([self.f * np.asarray(w), m, self.f * np.ravel(rho)]), self.lo, self.hi)

    def unpack(self, z):
        m = z[3:6]
        return z[:3] / self.f, m / np.linalg.norm(m), z[6:] / self.f

    def _smooth(self, z):
        c = self.c
        if not (c.depth_smooth_weight > 0 and self.npatch > 1):
            return 0.0, np.zeros(self.npatch), np.zeros((self.npatch, self.npatch))
        weight = c.depth_smooth_weight / self.npatch
        s, g = charbonnier_smoothness(z[6:].reshape((1,) + self.grid.grid_shape), c.depth_smooth_eps, weight)
        return s, g.ravel(), _smoothness_curvature(z[6:], self.grid.grid_shape, c.depth_smooth_eps, weight)

    @property
    def evals(self) -> int:
        """Loss evaluations so far (:meth:`value_grad` calls)."""
        return self._evals[0]

    def value_grad(self, z):
        """The level's objective and its gradient in z: the solver's own (``EgomotionSolver._rigid_objective``)."""
        return self._objective(z)

    def gauss_newton(self, z):
        """(objective, gradient, GN Hessian) in z."""
        self.gn_evals += 1
        lv = self.level
        w, vel, r = self.unpack(z)
        total, g, h, _ = self.gn(lv.x, lv.y, lv.tau, lv.pol, w, vel, r, lv.scale)
        nrm = float(np.linalg.norm(z[3:6]))
        jac = np.zeros_like(h)  # d(w, vel, rho) / dz
        jac[:3, :3] = np.eye(3) / self.f
        jac[3:6, 3:6] = (np.eye(3) - np.outer(vel, vel)) / nrm
        jac[6:, 6:] = np.eye(self.npatch) / self.f
        g = jac.T @ g / lv.z
        h = jac.T @ h @ jac / lv.z
        s, gs, hs = self._smooth(z)
        g[6:] += gs
        h[6:, 6:] += hs
        return total / lv.z + s, g, h


def levenberg_marquardt(lv: _Level, z, max_iter: int, ftol: float = 1e-9, lam: float = 1e-3):
    """(z, objective, iterations): the LM iteration of the module docstring on one level."""
    f, g, h = lv.gauss_newton(z)
    its = 0
    for _ in range(max_iter):
        free = ~(((z <= lv.lo) & (g > 0)) | ((z >= lv.hi) & (g < 0)))
        hf = h[np.ix_(free, free)]
        diag = np.diag(hf).copy()
        diag = np.maximum(diag, 1e-12 * max(float(diag.max()), 1e-300))
        accepted = False
        for _ in range(10):
            step = np.zeros_like(z)
            step[free] = np.linalg.solve(hf + lam * np.diag(diag), -g[free])
            zn = np.clip(z + step, lv.lo, lv.hi)
            fn = lv.value_grad(zn)[0]
            if fn < f:
                accepted = True
                break
            lam *= 4.0
        if not accepted:
            break
        alpha = 1.0  # the GN model overestimates the curvature (part 1): extend the step while it pays
        while alpha < 200.0:
            zt = np.clip(z + step * alpha * 2.5, lv.lo, lv.hi)
            ft = lv.value_grad(zt)[0]
            if not ft < fn:
                break
            fn, zn, alpha = ft, zt, alpha * 2.5
        its += 1
        decrease = f - fn
        z = zn
        f, g, h = lv.gauss_newton(z)
        lam = max(lam / 3.0, 1e-7)
        if decrease <= ftol * max(abs(f), 1.0):
            break
    return z, f, its


def lbfgsb(lv: _Level, z, max_iter: int, ftol: float):
    """(z, objective, iterations): scipy's L-BFGS-B as :meth:`EgomotionSolver._rigid_levels` runs it."""
    from scipy.optimize import minimize

    res = minimize(lv.value_grad, z, jac=True, method="L-BFGS-B", bounds=list(zip(lv.lo, lv.hi, strict=True)),
                   options={"maxiter": max_iter, "ftol": ftol, "gtol": 1e-12, "maxcor": 10})
    return res.x, float(res.fun), int(res.nit)


def _gt_direction(sim, t0: float, t1: float):
    """The GT translation of the left camera over [t0, t1] in its start frame (None outside the GT)."""
    from eval.metrics import pose_at, relative_pose

    ts = sim.gt_ts
    if not (ts[0] <= t0 and t1 <= ts[-1]):
        return None
    return relative_pose(pose_at(ts, sim.pose, t0), pose_at(ts, sim.pose, t1))[:3, 3]


def _direction_error(lv: _Level, z, duration: float, gt):
    from eval.metrics import direction_errors_deg

    if gt is None:
        return float("nan")
    w, vel, _ = lv.unpack(z)
    return float(direction_errors_deg(twist_to_pose(w / duration, vel, duration)[1], gt))


def curvature_rows(lv: _Level, z, steps=(1e-2, 1e-3, 1e-4), directions: int = 3, seed: int = 0):
    """(h, median over random unit directions d of d . (g(z + h d) - g(z - h d)) / (2 h), of d . H_GN d)."""
    rng = np.random.default_rng(seed)
    _, _, h_gn = lv.gauss_newton(z)
    ds = rng.normal(size=(directions, z.size))
    ds /= np.linalg.norm(ds, axis=1, keepdims=True)
    rows = []
    for hstep in steps:
        fd = [d @ (lv.value_grad(z + hstep * d)[1] - lv.value_grad(z - hstep * d)[1]) / (2 * hstep) for d in ds]
        rows.append((hstep, float(np.median(fd)), float(np.median([d @ h_gn @ d for d in ds]))))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="one simulated window, 10 / 5 iterations")
    args = p.parse_args(argv)
    _timing.one_thread()
    from eval.simulator.simulate import SimConfig, run_simulation

    wins, camera, _ = windows(args.quick)
    sim = run_simulation("indoor_flying", 0.4, 0, SimConfig(progress=False))  # bench_egomotion's sequence
    solver = EgomotionSolver(camera)
    c = solver.config
    caps = (10, 5) if args.quick else c.rigid_max_iter
    print(_timing.machine_line())
    for name, ev, t0, t1, _ in wins[1:] if args.quick else wins:
        win = solver._prepare(ev, t0, t1)
        start = solver._flow_start(win.events, t0, t1, win, [0])
        if start is None:
            print(f"{name}: no flow start")
            continue
        w0, d0, r0, _ = start
        gt = _gt_direction(sim, t0, t1)
        print(f"\n{name} (GT translation direction {'n/a' if gt is None else 'known'})")
        lv0 = _Level(solver, win, c.depth_patch_sizes[0], c.rigid_scales[0], c.rigid_max_events[0])
        z0 = lv0.pack(w0, d0, r0)
        print("curvature at the flow start, 64 px level: h | median d.(finite-difference Hessian) d | median d.H_GN d")
        for hstep, fd, gn in curvature_rows(lv0, z0):
            print(f"  {hstep:g} | {fd:.4g} | {gn:.4g} (GN / actual {gn / fd:.3g})")
        # one GN evaluation's cost in loss evaluations, at the start
        reps = 3
        t = time.process_time()
        for _ in range(reps):
            lv0.value_grad(z0)
        t_eval = (time.process_time() - t) / reps
        t = time.process_time()
        for _ in range(reps):
            lv0.gauss_newton(z0)
        t_gn = (time.process_time() - t) / reps
        print(f"one GN evaluation = {t_gn / t_eval:.1f} loss evaluations ({t_gn * 1e3:.1f} / {t_eval * 1e3:.1f} ms)")
        print("| level | optimizer | objective | loss evals | GN evals | iterations | direction error deg |")
        print("|---|---|---|---|---|---|---|")
        prev = None  # (level, L-BFGS-B's answer on it): both optimizers start each finer level from it
        for li, (size, scale, cap) in enumerate(zip(c.depth_patch_sizes, c.rigid_scales, c.rigid_max_events,
                                                    strict=True)):
            answers = {}
            for opt in ("L-BFGS-B", "LM"):
                lv = _Level(solver, win, size, scale, cap)
                if prev is None:
                    z = lv.pack(w0, d0, r0)
                else:
                    lp, zp = prev
                    w, vel, r = lp.unpack(zp)
                    r = lv.grid.resample_from(lp.grid, np.stack([r.reshape(lp.grid.grid_shape)] * 2))[0]
                    z = lv.pack(w, vel, r)
                if opt == "LM":
                    zs, f, its = levenberg_marquardt(lv, z, caps[li])
                else:
                    zs, f, its = lbfgsb(lv, z, caps[li], c.rigid_ftol)
                answers[opt] = (lv, zs)
                print(f"| {size} px | {opt} | {f:.6f} | {lv.evals} | {lv.gn_evals} | {its} | "
                      f"{_direction_error(lv, zs, win.duration, gt):.2f} |")
            prev = answers["L-BFGS-B"]
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
