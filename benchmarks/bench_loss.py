"""Speed of the timestamp loss + exact gradient (paper eqs. 5-8), one thread, beside torch autograd.

Usage: ``python benchmarks/bench_loss.py [--quick]``. Target (issue 2, sec. 4): <= 1 ms one thread for
30,000 events at 346 x 260, both reference times (tau = 0 and 1), with the gradient with respect to
every event's (u, v); the ``TimestampLoss`` object (its workspace) is reused between calls, as the
solver does.

Inputs: the first 30,000 events of the bundled real DAVIS346 recording, with a seeded sub-pixel dither
of +-0.5 px (as the solver uses) and a seeded per-event flow of (4, -3) px per window plus N(0, 1) px
noise; also a synthetic 30,000-event window (``cmax.synthetic``, translation scene) with its true flow.

The reference is the same loss written in torch (float64, CPU, one thread): bilinear ``scatter_add``
splat of the weights and weighted timestamps, ``T = St / (S1 + eps)``, sum of squares (divided by the
number of cells with weight, held constant), ``loss.backward()``. Value and gradient are checked
against the numba kernel before timing (relative difference <= 1e-9).
"""

from __future__ import annotations

import argparse
from functools import partial

import _timing  # noqa: I001  (first: pins the BLAS pools before numpy loads)
import numpy as np
import torch

from cmax.loss_kernels import TimestampLoss, polarity_channel
from cmax.synthetic import make_window
from learned.torch_loss import timestamp_loss_torch

__all__ = ["check_equal", "main", "real_input", "synthetic_input", "torch_timestamp_loss"]

H, W = _timing.SENSOR
N = 30_000
TAU_REFS = (0.0, 1.0)
EPS = 1e-9


def torch_timestamp_loss(x, y, tau, pol, u, v, shape, tau_refs=TAU_REFS, eps: float = EPS,
                         normalize: bool = True):
    """The same loss in plain torch, autograd giving the gradient: the project's torch-native twin
    (:func:`learned.torch_loss.timestamp_loss_torch`, held equal to the kernel by its tests)."""
    return timestamp_loss_torch(x, y, tau, pol, u, v, shape[0], shape[1], tau_refs=tau_refs, eps=eps,
                                normalize=normalize, validate=False)


def real_input(seed: int = 0):
    ev = _timing.real_events().slice_index(0, N)
    rng = np.random.default_rng(seed)
    x = ev.x.astype(np.float64) + (rng.random(N) - 0.5)
    y = ev.y.astype(np.float64) + (rng.random(N) - 0.5)
    tau = (ev.t - ev.t[0]) / (ev.t[-1] - ev.t[0])
    u = 4.0 + rng.standard_normal(N)
    v = -3.0 + rng.standard_normal(N)
    return x, y, tau, polarity_channel(ev.p), u, v


def synthetic_input(seed: int = 0):
    win = make_window("translation", (H, W), max_events=N, seed=seed)
    ev = win.events
    duration = win.t1_s - win.t0_s
    rng = np.random.default_rng(seed)
    n = len(ev)
    x = ev.x.astype(np.float64) + (rng.random(n) - 0.5)
    y = ev.y.astype(np.float64) + (rng.random(n) - 0.5)
    tau = (ev.t - win.t0_s) / duration
    flow = win.event_flow_px_per_s * duration
    return x, y, tau, polarity_channel(ev.p), np.ascontiguousarray(flow[:, 0]), np.ascontiguousarray(flow[:, 1])


def check_equal(loss: TimestampLoss, arrays) -> tuple[float, float]:
    """Relative differences (value, max-abs gradient) between the numba kernel and torch autograd."""
    val, gu, gv = loss(*arrays)
    x, y, tau, pol, u, v = (torch.from_numpy(np.ascontiguousarray(a)) for a in arrays)
    ut = u.clone().requires_grad_(True)
    vt = v.clone().requires_grad_(True)
    ref = torch_timestamp_loss(x, y, tau, pol, ut, vt, (H, W))
    ref.backward()
    dval = abs(val - ref.item()) / abs(ref.item())
    g_ref = np.concatenate([ut.grad.numpy(), vt.grad.numpy()])
    dgrad = float(np.abs(np.concatenate([gu, gv]) - g_ref).max() / np.abs(g_ref).max())
    if not (dval <= 1e-9 and dgrad <= 1e-9):
        raise AssertionError(f"numba and torch disagree: value {dval:.2e}, gradient {dgrad:.2e} (relative)")
    return dval, dgrad


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds (a smoke run)")
    args = ap.parse_args()
    _timing.one_thread()
    rounds = 3 if args.quick else 9
    rows = []
    for name, arrays in (("real DAVIS346, first 30k events", real_input()),
                         ("synthetic translation, 30k events", synthetic_input())):
        loss = TimestampLoss((H, W), TAU_REFS, EPS, normalize=True)
        dval, dgrad = check_equal(loss, arrays)
        t_grad = _timing.cpu_time(partial(loss, *arrays), rounds=rounds, min_round_s=0.1)
        t_val = _timing.cpu_time(partial(loss, *arrays, grad=False), rounds=rounds, min_round_s=0.1)
        tx, ty, ttau, tpol, tu, tv = (torch.from_numpy(np.ascontiguousarray(a)) for a in arrays)
        ut = tu.clone().requires_grad_(True)
        vt = tv.clone().requires_grad_(True)

        def torch_call(tx=tx, ty=ty, ttau=ttau, tpol=tpol, ut=ut, vt=vt):
            ut.grad = None
            vt.grad = None
            torch_timestamp_loss(tx, ty, ttau, tpol, ut, vt, (H, W)).backward()

        t_torch = _timing.cpu_time(torch_call, rounds=max(3, rounds // 2), min_round_s=0.2)
        rows.append([name, f"{t_grad.median_s * 1e3:.3f}", f"{t_grad.min_s * 1e3:.3f}",
                     f"{t_val.median_s * 1e3:.3f}", f"{t_torch.median_s * 1e3:.2f}",
                     f"{t_torch.median_s / t_grad.median_s:.0f}x", f"{dval:.1e}", f"{dgrad:.1e}",
                     f"{loss.last_touched:.0f}"])
    print(f"timestamp loss, {W} x {H}, refs {TAU_REFS}, {N:,} events, one thread; CPU time per call, "
          f"median (and min) of {rounds} rounds")
    print(_timing.machine_line() + f", torch {torch.__version__}")
    _timing.print_table(
        ["input", "numba loss+grad ms", "(min)", "numba loss only ms", "torch autograd ms", "speed-up",
         "rel. diff value", "rel. diff grad", "cells/ref"], rows)
    print("\ntarget: loss + gradient <= 1 ms one thread")


if __name__ == "__main__":
    main()
