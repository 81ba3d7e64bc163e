"""Speed of the flow network on CPU at the paper's resolution: one training step and inference.

Usage: ``python benchmarks/bench_network.py [--quick] [--threads T]``. Issue 5, sec. 4: the training
step time and the inference windows per second of :class:`learned.network.FlowNet` (quarter, half and
full width) on CPU.

* Training step: a batch of 8 samples of 30,000 events (the bundled real DAVIS 346 recording, the
  256 x 256 central crop, B = 9 bins; :class:`learned.dataset`-style inputs built once), forward, the
  paper's multi-scale loss (:func:`learned.losses.flow_loss`: the numba timestamp-loss op at every
  decoder scale plus smoothness), backward and an Adam step. Data loading is not included (the
  dataset builds volumes in DataLoader workers).
* Inference: one 9 x 256 x 256 volume (the crop) and one 9 x 272 x 352 volume (the full 346 x 260
  sensor padded to multiples of 16), ``torch.no_grad``, windows per second.

Reference in the same run: the same step with torch autograd through the torch-native loss twin
(``backend="torch"``) instead of the numba op, so the loss's share of a step shows. Wall-clock medians
(the network uses ``T`` torch threads, default 2); the 2-core machine is shared, so absolute times are
noisy and the ratio is the robust figure.
"""

from __future__ import annotations

import argparse
import statistics
import time

import _timing  # noqa: I001  (first: pins the BLAS pools before numpy loads)
import numpy as np
import torch

from cmax.loss_kernels import polarity_channel
from learned.losses import flow_loss
from learned.network import FlowNet, count_parameters
from learned.ops import offsets_from_sizes
from learned.volume import event_volume

__all__ = ["main"]

BATCH = 8
N = 30_000
CROP = (256, 256)
BINS = 9


def _batch() -> dict:
    """BATCH samples of the crop's events of N consecutive recording events each (windows 6,000 apart)."""
    ev = _timing.real_events()
    oy, ox = (_timing.SENSOR[0] - CROP[0]) // 2, (_timing.SENSOR[1] - CROP[1]) // 2
    xs, ys, taus, pols, vols = [], [], [], [], []
    for b in range(BATCH):
        sl = slice(b * 6000, b * 6000 + N)
        x, y, t, p = ev.x[sl] - ox, ev.y[sl] - oy, ev.t[sl], ev.p[sl]
        keep = (x >= 0) & (x <= CROP[1] - 1) & (y >= 0) & (y <= CROP[0] - 1)
        x, y, t, p = x[keep], y[keep], t[keep], p[keep]
        vols.append(event_volume(torch.from_numpy(x.astype(np.float32)), torch.from_numpy(y.astype(np.float32)),
                                 torch.from_numpy(t), torch.from_numpy(p), BINS, *CROP, t0_s=float(ev.t[sl][0]),
                                 t1_s=float(ev.t[sl][-1])))
        xs.append(x.astype(np.float32))
        ys.append(y.astype(np.float32))
        taus.append(((t - ev.t[sl][0]) / (ev.t[sl][-1] - ev.t[sl][0])).astype(np.float32))
        pols.append(polarity_channel(p))
    return {"volume": torch.stack(vols), "x": torch.from_numpy(np.concatenate(xs)),
            "y": torch.from_numpy(np.concatenate(ys)), "tau": torch.from_numpy(np.concatenate(taus)),
            "pol": torch.from_numpy(np.concatenate(pols)), "offsets": offsets_from_sizes([len(a) for a in xs])}


def _median_s(fn, rounds: int) -> float:
    fn()  # warm-up (numba compile, allocator)
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _measure(width: str, batch: dict, quick: bool) -> tuple:
    """(width, parameters, train step s with the numba op, with the torch twin, inference s crop, full)."""
    model = FlowNet(BINS, width=width, seed=0).to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    vol = batch["volume"].contiguous(memory_format=torch.channels_last)

    def step(backend):
        def run():
            opt.zero_grad(set_to_none=True)
            out = flow_loss(model(vol), batch, BINS, backend=backend)
            out["loss"].backward()
            opt.step()
        return run

    rounds = 2 if quick or width == "full" else 4
    numba_s = _median_s(step("numba"), rounds)
    torch_s = _median_s(step("torch"), max(1, rounds // 2))
    model.eval()
    crop = torch.zeros(1, BINS, *CROP).contiguous(memory_format=torch.channels_last)
    crop[0] = batch["volume"][0]
    full = torch.zeros(1, BINS, 272, 352).contiguous(memory_format=torch.channels_last)
    full[:, :, :CROP[0], :CROP[1]] = crop
    with torch.no_grad():
        crop_s = _median_s(lambda: model(crop), 3 if quick else 10)
        full_s = _median_s(lambda: model(full), 3 if quick else 10)
    return width, count_parameters(model), numba_s, torch_s, crop_s, full_s


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="quarter width only, fewer rounds (a smoke run)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    args = ap.parse_args()
    torch.set_num_threads(int(args.threads))
    batch = _batch()
    widths = ("quarter",) if args.quick else ("quarter", "half", "full")
    rows = [_measure(width, batch, args.quick) for width in widths]
    print(f"# flow network on CPU ({args.threads} torch threads; {BATCH} x {N} events, crop {CROP[0]} x {CROP[1]}, "
          f"B = {BINS}); {_timing.machine_line()}")
    print("| width | parameters | train step, numba loss op | same, torch-twin loss | ratio | inference 256 x 256 "
          "| inference 346 x 260 (padded) |")
    print("|---|---|---|---|---|---|---|")
    for width, params, numba_s, torch_s, crop_s, full_s in rows:
        print(f"| {width} | {params / 1e6:.2f} M | {numba_s:.2f} s | {torch_s:.2f} s | {torch_s / numba_s:.2f}x | "
              f"{1 / crop_s:.1f} windows/s | {1 / full_s:.1f} windows/s |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
