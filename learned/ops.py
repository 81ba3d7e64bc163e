"""The timestamp loss (Zhu et al. 2019, eqs. 5-8) as a torch op over the numba kernel of ``cmax``.

The forward pass runs :class:`cmax.loss_kernels.TimestampLoss` (float64, on CPU, through numpy views
of the tensors) once per sample of a batch (the samples split over ``num_threads`` threads, torch's
intra-op count by default: the kernel releases the GIL, and each thread has its own workspaces; each
sample is one serial kernel call, so the result is the same for any count) and keeps the kernel's
exact per-event gradient; the backward pass scales that gradient by the incoming gradient of each
sample's loss. The op is registered with ``torch.library.custom_op`` (plus ``register_fake`` and
``register_autograd``), so ``torch.compile`` traces around it (it is one opaque node in the graph) and
``torch.library.opcheck`` passes.

Definitions (see the ``cmax.loss_kernels`` docstring for the full statement):

* ``x``, ``y``: (N,) event pixel coordinates (x = column); ``tau``: (N,) normalised time in [0, 1];
  ``pol``: (N,) polarity channel, 0 positive / 1 negative (``cmax.loss_kernels.polarity_channel``);
* ``u``, ``v``: (N,) per-event flow in **pixels per window**; the warp is
  ``x' = x + (tau_ref - tau) u`` (eq. 4);
* per sample, ``L = sum_refs sum_q (T_+(q)^2 + T_-(q)^2) / Z_ref`` with ``T = St / (S1 + eps)`` (eq. 5)
  and ``Z_ref`` per ``normalize``: 1 (``False`` / ``"none"``), the number of (pixel, polarity) cells with
  weight (``True`` / ``"touched"``, held constant in the gradient), or the soft cell count
  ``sum_q S1 / (S1 + eps)`` (``"soft"``, differentiated).

A batch is the concatenation of its samples' events with ``offsets`` (B + 1,) int64: sample ``b`` owns
events ``offsets[b]:offsets[b + 1]`` (``offsets[0] = 0``, ``offsets[B] = N``; empty samples allowed,
their loss is 0).

Only (u, v) get a gradient (x, y, tau are data; their gradient is ``None``). The gradient is the
kernel's: at a pixel boundary it is the one-sided derivative of ``floor`` (that of the cell the warped
event lies in). Second derivatives are not supported.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from torch import Tensor

from cmax.loss_kernels import TAU_SLACK, TimestampLoss, normalize_mode

from ._checks import is_count, is_number

__all__ = [
    "NonFiniteInputError",
    "NumbaTimestampLoss",
    "batched_timestamp_loss_op",
    "concat_samples",
    "offsets_from_sizes",
    "reduce_losses",
    "timestamp_loss_op",
]

_OP_NAME = "cmax_learned::timestamp_loss"
_REDUCTIONS = ("mean", "sum", "none")

_local = threading.local()  # one workspace (TimestampLoss) per thread and setting: not thread-safe


def _kernel(height: int, width: int, tau_refs: Sequence[float], eps: float, normalize: str) -> TimestampLoss:
    cache = getattr(_local, "kernels", None)
    if cache is None:
        cache = _local.kernels = {}
    key = (height, width, tuple(float(t) for t in tau_refs), float(eps), normalize_mode(normalize))
    k = cache.get(key)
    if k is None:
        if len(cache) >= 16:  # bounded: drop the oldest setting
            cache.pop(next(iter(cache)))
        k = cache[key] = TimestampLoss((height, width), key[2], eps, key[4])
    return k


def _scratch(name: str, n: int) -> np.ndarray:
    """A per-thread float64 buffer of ``n`` entries, reused between calls (fresh large arrays cost page
    faults: about 1 ms per batch of 8 x 30k events)."""
    bufs = getattr(_local, "scratch", None)
    if bufs is None:
        bufs = _local.scratch = {}
    buf = bufs.get(name)
    if buf is None or buf.shape[0] < n:
        buf = bufs[name] = np.empty(max(n, 1))
    return buf[:n]


_pool_lock = threading.Lock()
_pool_state: dict = {"pool": None, "size": 0, "pid": None}


def _workers(n: int) -> ThreadPoolExecutor:
    """A process-wide pool of at least ``n`` threads, made on first use (again after a fork: a forked
    child, a DataLoader worker, has the pool object but none of its threads).

    A smaller pool is replaced, not shut down: another thread that has just been handed it may still be
    submitting to it (a shut-down pool refuses with RuntimeError); its threads end once no one holds it."""
    with _pool_lock:
        st = _pool_state
        if st["pool"] is None or st["size"] < n or st["pid"] != os.getpid():
            st.update(pool=ThreadPoolExecutor(max_workers=n, thread_name_prefix="cmax-loss"), size=n,
                      pid=os.getpid())
        return st["pool"]


def _sample_groups(offs: np.ndarray, num_threads: int) -> list[range]:
    """The samples split into at most ``num_threads`` runs of consecutive samples with about equal events
    each (the kernel's cost is about linear in them)."""
    num = offs.shape[0] - 1
    k = max(1, min(int(num_threads), num))
    if k == 1:
        return [range(num)]
    total = float(offs[-1])
    # sample b goes to the run its first event's share of the batch falls in
    cut = np.searchsorted(offs[:-1], [total * j / k for j in range(1, k)], side="left")
    bounds = [0, *sorted(set(int(c) for c in cut) - {0, num}), num]
    return [range(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def _run_samples(groups: list[range], work) -> None:
    """``work(b)`` for every sample, each run of ``groups`` on its own thread (the first on this one);
    the kernel releases the GIL, and each thread has its own workspaces (``_kernel``)."""
    def run(group):
        for b in group:
            work(b)

    if len(groups) == 1:
        run(groups[0])
        return
    futures = [_workers(len(groups) - 1).submit(run, g) for g in groups[1:]]
    run(groups[0])
    for f in futures:
        f.result()  # re-raises a worker's error here


def _host(t: Tensor) -> np.ndarray:
    """A contiguous numpy view of ``t`` on the CPU (a copy only where it is on another device, not
    contiguous, or bfloat16, which numpy lacks)."""
    t = t.detach().cpu()
    if t.dtype == torch.bfloat16:
        t = t.float()
    return np.ascontiguousarray(t.numpy())


def _f64(a: np.ndarray, name: str) -> np.ndarray:
    """``a`` as float64: itself, or a copy into this thread's scratch buffer ``name`` (valid until its
    next use)."""
    if a.dtype == np.float64:
        return a
    out = _scratch(name, a.shape[0])
    out[:] = a
    return out


_OUT_DTYPES = {torch.float64: np.float64, torch.float32: np.float32}


@torch.library.custom_op(_OP_NAME, mutates_args=())
def _timestamp_loss_raw(x: Tensor, y: Tensor, tau: Tensor, pol: Tensor, u: Tensor, v: Tensor, offsets: Tensor,
                        height: int, width: int, tau_refs: list[float], eps: float,
                        normalize: str, want_grad: bool = True,
                        num_threads: int = 1) -> tuple[Tensor, Tensor, Tensor]:
    """Per-sample losses (B,) and the per-event gradient (dL_b/du_i, dL_b/dv_i) (N,) each, where b is
    the sample of event i; all in ``u``'s dtype and device (computed in float64 on CPU). With
    ``want_grad=False`` the kernel skips the gradient pass and the gradients returned are zeros. The
    samples are split over ``num_threads`` threads (0: ``torch.get_num_threads()`` when the op runs; each
    sample is computed by one thread, as it would be serially: the results do not depend on the count)."""
    cols = [(name, _host(t)) for name, t in (("x", x), ("y", y), ("tau", tau), ("u", u), ("v", v))]
    ps = _host(pol)
    offs = offsets.detach().cpu().to(torch.int64).numpy()
    n = cols[0][1].shape[0]
    if offs[0] != 0 or offs[-1] != n or (np.diff(offs) < 0).any():
        raise ValueError(f"timestamp loss: offsets must rise from 0 to N={n}, got {offs.tolist()}")
    if num_threads < 0:
        raise ValueError(f"timestamp loss: num_threads must be >= 1 (0: torch's thread count), got {num_threads}")
    num = offs.shape[0] - 1
    losses = np.zeros(num)
    # the gradient in u's dtype where numpy has it (float64: the kernel writes straight into it)
    out_dtype = _OUT_DTYPES.get(u.dtype, np.float64)
    gu = np.empty(n, out_dtype) if want_grad else None
    gv = np.empty(n, out_dtype) if want_grad else None

    def sample(b):
        """Sample ``b`` on this thread: its events converted and checked, the kernel (this thread's
        workspaces), its gradient written to its slice."""
        i0, i1 = int(offs[b]), int(offs[b + 1])
        if i1 == i0:
            return
        sl = slice(i0, i1)
        args = []
        for name, arr in cols:
            a = _f64(arr[sl], name)
            # a sum is finite when every entry is (and is cheaper than isfinite(...).all()): NaN events
            # would otherwise be dropped silently by the kernel's bounds checks
            if not np.isfinite(a.sum()) and not np.isfinite(a).all():
                raise NonFiniteInputError(f"timestamp loss: {name} holds NaN/inf")
            if name == "tau" and (a.min() < -TAU_SLACK or a.max() > 1.0 + TAU_SLACK):
                # (absolute seconds given as tau: every event warped off the image, a loss of 0, unsaid)
                raise ValueError(f"timestamp loss: tau holds values in [{a.min():.6g}, {a.max():.6g}]: it is the "
                                 "window's normalised time (t - t0) / (t1 - t0), in [0, 1], not times in seconds or "
                                 f"microseconds (values more than {TAU_SLACK:g} window length outside [0, 1] are "
                                 "refused)")
            args.append(a)
        p = ps[sl].astype(np.int64, copy=False)
        lo, hi = p.min(), p.max()
        if lo < 0 or hi > 1:
            raise ValueError(f"timestamp loss: pol must be a channel index 0/1, got values in [{lo}, {hi}]")
        kernel = _kernel(height, width, tau_refs, eps, normalize)
        xs, ys, ts, us, vs = args
        if not want_grad:
            losses[b] = kernel(xs, ys, ts, p, us, vs, grad=False)
        elif out_dtype == np.float64:
            losses[b] = kernel(xs, ys, ts, p, us, vs, grad=True, out=(gu[sl], gv[sl]))[0]
        else:
            m = i1 - i0
            losses[b], gu[sl], gv[sl] = kernel(xs, ys, ts, p, us, vs, grad=True,
                                               out=(_scratch("gu", m), _scratch("gv", m)))

    _run_samples(_sample_groups(offs, num_threads or torch.get_num_threads()), sample)

    def tensor(a: np.ndarray) -> Tensor:
        return torch.from_numpy(a).to(device=u.device, dtype=u.dtype)

    if not want_grad:
        zeros = torch.zeros(n, dtype=u.dtype, device=u.device)
        return tensor(losses), zeros, zeros.clone()
    return tensor(losses), tensor(gu), tensor(gv)


@_timestamp_loss_raw.register_fake
def _(x, y, tau, pol, u, v, offsets, height, width, tau_refs, eps, normalize, want_grad=True, num_threads=1):
    return u.new_empty(offsets.shape[0] - 1), torch.empty_like(u), torch.empty_like(u)


@torch.library.custom_op("cmax_learned::scale_segments", mutates_args=())
def _scale_segments(g: Tensor, offsets: Tensor, gu: Tensor, gv: Tensor) -> tuple[Tensor, Tensor]:
    """``(g[b] * gu[i], g[b] * gv[i])`` for the events i of each sample b (the backward of the loss op):
    one numpy multiply per sample, instead of a repeat_interleave and two full-size products."""
    gs, offs, a, b = _host(g), _host(offsets), _host(gu), _host(gv)  # (bfloat16 as float32: numpy lacks it)
    du = np.empty_like(a)
    dv = np.empty_like(b)
    for k in range(offs.shape[0] - 1):
        sl = slice(int(offs[k]), int(offs[k + 1]))
        np.multiply(a[sl], gs[k], out=du[sl])
        np.multiply(b[sl], gs[k], out=dv[sl])
    return (torch.from_numpy(du).to(device=gu.device, dtype=gu.dtype),
            torch.from_numpy(dv).to(device=gv.device, dtype=gv.dtype))


@_scale_segments.register_fake
def _(g, offsets, gu, gv):
    return torch.empty_like(gu), torch.empty_like(gv)


def _setup_context(ctx, inputs, output):
    offsets = inputs[6]
    _, gu, gv = output
    ctx.save_for_backward(offsets, gu, gv)
    ctx.set_materialize_grads(False)  # the gradient outputs get no gradient: no zero-filled buffers


def _backward(ctx, g_losses, g_gu, g_gv):
    offsets, gu, gv = ctx.saved_tensors
    if g_losses is None:
        return (None,) * 14
    du, dv = _scale_segments(g_losses.to(gu.dtype), offsets, gu, gv)
    return None, None, None, None, du, dv, None, None, None, None, None, None, None, None


torch.library.register_autograd(_OP_NAME, _backward, setup_context=_setup_context)


def offsets_from_sizes(sizes: Sequence[int] | Tensor, device=None) -> Tensor:
    """Batch offsets (B + 1,) int64 from per-sample event counts (B,): ``[0, n0, n0 + n1, ...]``."""
    s = torch.as_tensor(sizes, dtype=torch.int64, device=device).reshape(-1)
    if (s < 0).any():
        raise ValueError(f"sample sizes must be >= 0, got {s.tolist()}")
    return torch.cat([s.new_zeros(1), torch.cumsum(s, 0)])


def concat_samples(samples: Sequence[Sequence[Tensor]]) -> tuple[list[Tensor], Tensor]:
    """Concatenate per-sample event tensors into one batch.

    Args:
        samples: B sequences of equal-length (N_b,) tensors, each in the same order, e.g.
            ``(x, y, tau, pol, u, v)`` per sample.

    Returns:
        the concatenated (N,) tensors (in that order) and the (B + 1,) int64 offsets.
    """
    if len(samples) == 0:
        raise ValueError("concat_samples needs at least one sample")
    k = len(samples[0])
    if k == 0:
        raise ValueError("concat_samples: sample 0 has no tensors")
    for b, s in enumerate(samples):
        if len(s) != k:
            raise ValueError(f"sample {b} has {len(s)} tensors, sample 0 has {k}")
        for t in s:
            if not isinstance(t, Tensor):
                raise TypeError(f"sample {b}: every entry must be a torch.Tensor, got {type(t).__name__}")
        if any(t.dim() != 1 or t.shape[0] != s[0].shape[0] for t in s):
            raise ValueError(f"sample {b}: tensors must be 1-D of one length, got {[tuple(t.shape) for t in s]}")
    cols = [torch.cat([s[j] for s in samples]) for j in range(k)]
    return cols, offsets_from_sizes([s[0].shape[0] for s in samples], device=cols[0].device)


def reduce_losses(losses: Tensor, reduction: str) -> Tensor:
    """``"mean"`` / ``"sum"`` over samples, or ``"none"`` (the (B,) per-sample losses)."""
    if reduction == "mean":
        return losses.mean()
    if reduction == "sum":
        return losses.sum()
    if reduction == "none":
        return losses
    raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")


class NonFiniteInputError(ValueError):
    """An event coordinate, time or flow given to the timestamp loss holds NaN or inf (a diverged network's
    flow, say); both backends raise it (the trainer stops on it as on a non-finite loss)."""


def _check_inputs(x, y, tau, pol, u, v, offsets, height, width, tau_refs, eps):
    for name, t in (("x", x), ("y", y), ("tau", tau), ("pol", pol), ("u", u), ("v", v)):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if t.dim() != 1:
            raise ValueError(f"{name} must be 1-D (N,), got shape {tuple(t.shape)}")
    n = x.shape[0]
    for name, t in (("y", y), ("tau", tau), ("pol", pol), ("u", u), ("v", v)):
        if t.shape[0] != n:
            raise ValueError(f"{name} has {t.shape[0]} entries, x has {n}")
    for name, t in (("x", x), ("y", y), ("tau", tau), ("u", u), ("v", v)):
        if not t.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {t.dtype}")
    if pol.is_floating_point() or pol.is_complex():
        raise TypeError(f"pol must be an integer channel tensor (0/1), got {pol.dtype}")
    if offsets.dim() != 1 or offsets.shape[0] < 2:
        raise ValueError(f"offsets must be 1-D (B + 1,) with B >= 1, got shape {tuple(offsets.shape)}")
    _check_settings(height, width, tau_refs, eps)


def _check_settings(height, width, tau_refs, eps) -> None:
    """The loss's settings, as both backends and their modules need them: whole sizes (int() took 9.5 as 9
    and the text "9" as 9), finite reference times and eps (the torch backend gave NaN or 0 for them)."""
    if not (is_count(height, 1) and is_count(width, 1)):
        raise ValueError(f"image size must be positive whole numbers, got {height!r} x {width!r}")
    try:
        refs = [float(t) for t in tau_refs]
    except (TypeError, ValueError):
        raise TypeError(f"tau_refs must be a sequence of numbers, got {tau_refs!r}") from None
    if len(refs) == 0:
        raise ValueError("at least one reference time is needed")
    if not all(math.isfinite(t) for t in refs):
        raise ValueError(f"tau_refs must be finite, got {refs}")
    if not (is_number(eps) and eps >= 0):
        raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")


def _as_offsets(offsets, n: int, device) -> Tensor:
    if offsets is None:
        return torch.tensor([0, n], dtype=torch.int64, device=device)
    # (a list of floats through numpy: float64, where torch would round values over 2**24 to float32 first)
    given = (offsets if isinstance(offsets, Tensor) else torch.as_tensor(np.asarray(offsets))).to(device)
    if given.dim() > 1:  # (reshaped, a (2, 2) [[0, n0], [n0, N]] would read as three samples)
        raise ValueError(f"offsets must be 1-D (B + 1,), got shape {tuple(given.shape)}")
    given = given.reshape(-1)
    if given.is_floating_point() or given.is_complex():
        whole = torch.isfinite(given) & (given == torch.round(given)) if given.is_floating_point() else None
        if whole is None or not bool(whole.all()):
            raise ValueError(f"offsets must be whole numbers of events, got {given.tolist()}")
    return given.to(torch.int64)


def _check_num_threads(num_threads) -> None:
    """ValueError unless ``num_threads`` is None or an integer >= 1 (not a bool, nor 2.5)."""
    if num_threads is not None and not is_count(num_threads, 1):
        raise ValueError(f"num_threads must be None or a positive integer, got {num_threads!r}")


def batched_timestamp_loss_op(x: Tensor, y: Tensor, tau: Tensor, pol: Tensor, u: Tensor, v: Tensor,
                              offsets: Tensor | Sequence[int] | None, height: int, width: int,
                              tau_refs: Sequence[float] = (0.0, 1.0), eps: float = 1e-9,
                              normalize: bool | str = True, reduction: str = "mean",
                              num_threads: int | None = None) -> Tensor:
    """The timestamp loss of a batch of windows through the numba kernel (differentiable in u, v).

    Args:
        x, y, tau, pol, u, v: (N,) the samples' events concatenated (see the module docstring); float
            tensors except ``pol`` (integer 0/1); any device (the kernel runs on CPU: CUDA tensors are
            copied, so prefer :func:`learned.torch_loss.timestamp_loss_torch` there).
        offsets: (B + 1,) int64 sample boundaries (:func:`offsets_from_sizes`), or None for one sample.
        height, width: image size in pixels. tau_refs: reference times in [0, 1] (eq. 8: 0 and 1).
        eps: denominator offset of T. normalize: ``True`` / ``"touched"`` (divide by the number of cells
            with weight), ``False`` / ``"none"``, or ``"soft"`` (the soft cell count; module docstring).
        reduction: ``"mean"`` (default) or ``"sum"`` of the per-sample losses, or ``"none"`` (B,).
        num_threads: threads the samples are split over (each sample on one thread; the result does not
            depend on it); None (default): torch's intra-op thread count, ``torch.get_num_threads()``.

    Returns:
        a scalar (or (B,)) tensor in ``u``'s dtype.
    """
    offs = _as_offsets(offsets, x.shape[0] if isinstance(x, Tensor) and x.dim() == 1 else 0,
                       u.device if isinstance(u, Tensor) else "cpu")  # (a 0-d x is refused by the checks next)
    _check_inputs(x, y, tau, pol, u, v, offs, height, width, tau_refs, eps)
    _check_num_threads(num_threads)
    threads = 0 if num_threads is None else num_threads  # 0: the op reads torch's count when it runs
    want_grad = torch.is_grad_enabled() and (u.requires_grad or v.requires_grad)
    losses, _, _ = _timestamp_loss_raw(x, y, tau, pol, u, v, offs, int(height), int(width),
                                       [float(t) for t in tau_refs], float(eps), normalize_mode(normalize),
                                       want_grad, int(threads))
    return reduce_losses(losses, reduction)


def timestamp_loss_op(x: Tensor, y: Tensor, tau: Tensor, pol: Tensor, u: Tensor, v: Tensor, height: int,
                      width: int, tau_refs: Sequence[float] = (0.0, 1.0), eps: float = 1e-9,
                      normalize: bool | str = True) -> Tensor:
    """The timestamp loss of one window (a scalar tensor) through the numba kernel; see
    :func:`batched_timestamp_loss_op` for the arguments."""
    return batched_timestamp_loss_op(x, y, tau, pol, u, v, None, height, width, tau_refs, eps, normalize,
                                     reduction="sum")


class NumbaTimestampLoss(torch.nn.Module):
    """``nn.Module`` form of :func:`batched_timestamp_loss_op` with the settings fixed.

    ``forward(x, y, tau, pol, u, v, offsets=None)`` returns the reduced loss. ``num_threads``: as
    :func:`batched_timestamp_loss_op` (None: torch's thread count at each call).
    """

    def __init__(self, height: int, width: int, tau_refs: Sequence[float] = (0.0, 1.0), eps: float = 1e-9,
                 normalize: bool | str = True, reduction: str = "mean", num_threads: int | None = None) -> None:
        super().__init__()
        if reduction not in _REDUCTIONS:
            raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
        _check_settings(height, width, tau_refs, eps)  # here, not at the first forward
        _check_num_threads(num_threads)  # (as the settings: -3 was refused only at the first forward)
        self.height, self.width = int(height), int(width)
        self.tau_refs = tuple(float(t) for t in tau_refs)
        self.eps, self.normalize, self.reduction = float(eps), normalize_mode(normalize), reduction
        self.num_threads = num_threads

    def forward(self, x, y, tau, pol, u, v, offsets=None):
        return batched_timestamp_loss_op(x, y, tau, pol, u, v, offsets, self.height, self.width, self.tau_refs,
                                         self.eps, self.normalize, self.reduction, self.num_threads)

    def extra_repr(self) -> str:
        return (f"{self.height}x{self.width}, tau_refs={self.tau_refs}, eps={self.eps}, "
                f"normalize={self.normalize}, reduction={self.reduction!r}")
