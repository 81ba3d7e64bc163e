"""Speed of the training loss: timestamp loss forward + backward for a batch of 8 x 30,000 events.

Usage: ``python benchmarks/bench_torch_loss.py [--quick]``. Issue 5, sec. 4: the numba op
(``learned.ops.batched_timestamp_loss_op``, the CPU default) beside the torch-native twin
(``learned.torch_loss.timestamp_loss_torch``) on CPU, target numba >= 10x faster; with one and two
torch threads (the numba op splits the batch's samples over as many threads as torch has, its default;
each sample is one serial kernel call); GPU figures of the twin when CUDA is available.

Inputs: 8 windows of 30,000 events from the bundled real DAVIS346 recording (windows start 6,000
events apart, so they overlap; each gets its own seeded +-0.5 px dither) with a seeded per-event flow
of (4, -3) px per window plus N(0, 1) px noise; refs tau = 0 and 1, normalised, eps 1e-9. Two image
sizes: the full 346 x 260 sensor and the network's 256 x 256 central crop (the crop's windows take
30,000 events inside it). Loss values and gradients of both backends on float64 inputs are checked equal
(relative 1e-9) before timing.

One call = build the loss with ``u, v`` requiring grad (float64 and float32 inputs as the network gives
them), ``loss.backward()``. The last column is the relative difference of the two backends' loss value and
gradient on that row's dtype. Figures: wall-clock ms per call, median of rounds (the 2-core machine is
shared: wall time is noisy; the ratio of the same run is the robust figure), and for one thread also
process CPU time.
"""

from __future__ import annotations

import argparse
import statistics
import time

import _timing  # noqa: I001  (first: pins the BLAS pools before numpy loads)
import numpy as np
import torch

from cmax.loss_kernels import polarity_channel
from learned.ops import batched_timestamp_loss_op, offsets_from_sizes
from learned.torch_loss import timestamp_loss_torch

__all__ = ["batch_input", "differences", "main"]

BATCH = 8
N = 30_000
TAU_REFS = (0.0, 1.0)
CROP = (256, 256)


def batch_input(shape: tuple[int, int], seed: int = 0):
    """(x, y, tau, pol, u, v) float64 / int64 tensors of BATCH concatenated windows, and the offsets."""
    ev = _timing.real_events()
    h, w = shape
    oy, ox = (_timing.SENSOR[0] - h) // 2, (_timing.SENSOR[1] - w) // 2
    keep = np.flatnonzero((ev.y >= oy) & (ev.y < oy + h) & (ev.x >= ox) & (ev.x < ox + w))
    if keep.size < N + (BATCH - 1) * 6000:
        raise RuntimeError(f"the recording has too few events in {shape} ({keep.size})")
    rng = np.random.default_rng(seed)
    parts = []
    for b in range(BATCH):
        idx = keep[b * 6000: b * 6000 + N]
        t = ev.t[idx]
        x = ev.x[idx].astype(np.float64) - ox + (rng.random(N) - 0.5)
        y = ev.y[idx].astype(np.float64) - oy + (rng.random(N) - 0.5)
        tau = (t - t[0]) / (t[-1] - t[0])
        parts.append((x, y, tau, polarity_channel(ev.p[idx]), 4.0 + rng.standard_normal(N),
                      -3.0 + rng.standard_normal(N)))
    arrays = [torch.from_numpy(np.concatenate(c)) for c in zip(*parts, strict=True)]
    return arrays, offsets_from_sizes([N] * BATCH)


def _call(fn, arrays, offs, shape, dtype):
    x, y, tau, pol, u, v = arrays
    u = u.detach().to(dtype).clone().requires_grad_(True)
    v = v.detach().to(dtype).clone().requires_grad_(True)
    x, y, tau = (a.to(dtype) for a in (x, y, tau))

    def run():
        u.grad = None
        v.grad = None
        loss = fn(x, y, tau, pol, u, v, offs, shape)
        loss.backward()
        return loss, u.grad, v.grad

    return run


def _numba(x, y, tau, pol, u, v, offs, shape):
    return batched_timestamp_loss_op(x, y, tau, pol, u, v, offs, shape[0], shape[1], TAU_REFS)


def _torch(x, y, tau, pol, u, v, offs, shape):
    return timestamp_loss_torch(x, y, tau, pol, u, v, shape[0], shape[1], offs, TAU_REFS)


def _wall(run, rounds: int, sync=None) -> float:
    run()
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        run()
        if sync is not None:
            sync()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def differences(arrays, offs, shape, dtype=torch.float64) -> tuple[float, float]:
    """Relative differences (loss value, largest gradient entry) of the numba op and the torch twin on the
    inputs in ``dtype``; for float64 they must agree to 1e-9 (AssertionError otherwise), float32's are
    reported as they are (each backend rounds on its own)."""
    (ln, un, vn), (lt, ut, vt) = (_call(f, arrays, offs, shape, dtype)() for f in (_numba, _torch))
    dval = abs(ln.item() - lt.item()) / abs(ln.item())
    g_n = torch.cat([un, vn]).double()
    dgrad = float((torch.cat([ut, vt]).double() - g_n).abs().max() / g_n.abs().max())
    if dtype == torch.float64 and not (dval <= 1e-9 and dgrad <= 1e-9):
        raise AssertionError(f"numba and torch disagree: value {dval:.2e}, gradient {dgrad:.2e}")
    return dval, dgrad


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds (a smoke run)")
    args = ap.parse_args()
    _timing.one_thread()
    rounds = 3 if args.quick else 7
    rows = []
    for shape in (_timing.SENSOR, CROP):
        arrays, offs = batch_input(shape)
        for dtype in (torch.float64, torch.float32):
            dval, dgrad = differences(arrays, offs, shape, dtype)
            run_n = _call(_numba, arrays, offs, shape, dtype)
            run_t = _call(_torch, arrays, offs, shape, dtype)
            cpu_n = _timing.cpu_time(run_n, rounds=rounds, min_round_s=0.1).median_s
            cpu_t = _timing.cpu_time(run_t, rounds=max(3, rounds // 2), min_round_s=0.3).median_s
            for threads in (1, 2):
                torch.set_num_threads(threads)
                wall_n = _wall(run_n, rounds)
                wall_t = _wall(run_t, rounds)
                cpu = (f"{cpu_n * 1e3:.1f} / {cpu_t * 1e3:.1f}" if threads == 1 else "")
                rows.append([f"{shape[1]} x {shape[0]}", str(dtype).replace("torch.", ""), threads,
                             f"{wall_n * 1e3:.1f}", f"{wall_t * 1e3:.1f}", f"{wall_t / wall_n:.1f}x", cpu,
                             f"{dval:.0e} / {dgrad:.0e}"])
            torch.set_num_threads(1)
    print(f"timestamp loss forward + backward, batch {BATCH} x {N:,} events (real DAVIS346 windows), "
          f"refs {TAU_REFS}, normalised; wall ms per call, median of {rounds} rounds")
    print(_timing.machine_line() + f", torch {torch.__version__}")
    _timing.print_table(["image", "dtype", "torch threads", "numba op ms", "torch twin ms", "twin / numba",
                         "1-thread CPU ms numba / twin", "rel. diff value / grad"], rows)
    print("\ntarget: numba op >= 10x faster than the torch twin on CPU. The numba op splits the samples over "
          "torch's thread count (its default num_threads=None): one serial kernel call per sample.")
    if torch.cuda.is_available():
        gpu_rows = []
        for shape in (_timing.SENSOR, CROP):
            arrays, offs = batch_input(shape)
            arrays = [a.cuda() for a in arrays]
            for dtype in (torch.float64, torch.float32):
                run_t = _call(_torch, arrays, offs.cuda(), shape, dtype)
                ms = _wall(run_t, max(rounds, 10), torch.cuda.synchronize) * 1e3
                gpu_rows.append([f"{shape[1]} x {shape[0]}", str(dtype).replace("torch.", ""), f"{ms:.2f}"])
        _timing.print_table(["image", "dtype", "torch twin on GPU ms"], gpu_rows,
                            title=f"GPU: {torch.cuda.get_device_name(0)}")
    else:
        print("\nGPU: CUDA not available here; GPU figures skipped.")


if __name__ == "__main__":
    main()
