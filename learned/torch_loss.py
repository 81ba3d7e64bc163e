"""The timestamp loss (Zhu et al. 2019, eqs. 4-8) in plain torch, and the backend selector.

:func:`timestamp_loss_torch` is the torch-native twin of :mod:`learned.ops` (and of
``cmax.loss_kernels``): the same definition, written with ``index_add`` splats so that it runs on any
device (GPU included) and torch autograd differentiates it. The tests hold it equal to the numba
kernel, value and gradient, to ~1e-9 relative in float64.

Definition (per sample, all refs ``tau_ref`` of ``tau_refs``):

* warp (eq. 4): ``x' = x + (tau_ref - tau) u``, ``y' = y + (tau_ref - tau) v`` (u, v in px per window);
* bilinear splat with ``k_b(a) = max(0, 1 - |a|)`` onto the four pixels around ``(x', y')``
  (``x0 = floor(x')``, ``fx = x' - x0``; weight outside the image dropped, never wrapped) of the
  per-polarity images ``S1`` (summed weights) and ``St`` (summed weighted timestamps ``tau_i``);
* ``T = St / (S1 + eps)`` (eq. 5) on cells with weight (0 elsewhere);
* ``L = sum_refs sum_q (T_+(q)^2 + T_-(q)^2) / Z_ref`` (eqs. 7-8), ``Z_ref`` = the number of
  (pixel, polarity) cells with weight if ``normalize`` is True / ``"touched"`` (a constant for the
  gradient), the soft cell count ``sum_q S1 / (S1 + eps)`` for ``"soft"`` (differentiated), else 1.

The gradient torch computes is the kernel's: ``d fx / d x' = 1`` (``floor`` has zero derivative), which
is the one-sided derivative at pixel boundaries that the kernel takes.

Memory: two float images of ``R * B * 2 * H * W`` cells (R refs, B samples), e.g. 2 x 2.9 M float64
for 8 samples at 346 x 260 with two refs; time O(N R + R B H W).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from cmax.loss_kernels import TAU_SLACK, normalize_mode

from ._checks import nonfinite_names
from .ops import (
    _REDUCTIONS,
    NonFiniteInputError,
    _as_offsets,
    _check_inputs,
    _check_settings,
    batched_timestamp_loss_op,
    reduce_losses,
)

__all__ = ["TimestampLossModule", "pick_backend", "timestamp_loss", "timestamp_loss_torch"]

_BACKENDS = ("auto", "numba", "torch")


def _check_tau_range(lo: float, hi: float) -> None:
    """ValueError unless ``[lo, hi]``, the range of a batch's (or a sample's) ``tau``, lies within
    ``cmax.loss_kernels.TAU_SLACK`` of [0, 1] (as ``cmax.loss_kernels.timestamp_loss``'s): absolute seconds given as
    tau warped every event off the image, a loss of 0 and a zero gradient, unsaid."""
    if lo < -TAU_SLACK or hi > 1.0 + TAU_SLACK:
        raise ValueError(f"timestamp loss: tau holds values in [{lo:.6g}, {hi:.6g}]: it is the window's normalised "
                         "time (t - t0) / (t1 - t0), in [0, 1], not times in seconds or microseconds (values more "
                         f"than {TAU_SLACK:g} window length outside [0, 1] are refused)")


def _validate_values(pol: Tensor, offsets: Tensor, n: int, values=()) -> None:
    """Data checks (they synchronise a GPU; skipped while compiling): ``values`` are (name, tensor) pairs that
    must be finite (NaN would otherwise turn the loss NaN with no word of where it came from)."""
    bad = nonfinite_names(values)
    if bad:
        raise NonFiniteInputError(f"timestamp loss: {bad[0]} holds NaN/inf")
    tau = dict(values).get("tau")
    if n and tau is not None:
        _check_tau_range(float(tau.min()), float(tau.max()))
    if n and (int(pol.min()) < 0 or int(pol.max()) > 1):
        raise ValueError(f"timestamp loss: pol must be a channel index 0/1, got values in "
                         f"[{int(pol.min())}, {int(pol.max())}]")
    offs = offsets.detach().cpu()
    if int(offs[0]) != 0 or int(offs[-1]) != n or bool((torch.diff(offs) < 0).any()):
        raise ValueError(f"timestamp loss: offsets must rise from 0 to N={n}, got {offs.tolist()}")


def _per_sample_losses(x: Tensor, y: Tensor, tau: Tensor, pol: Tensor, u: Tensor, v: Tensor, offsets: Tensor,
                       height: int, width: int, tau_refs: Sequence[float], eps: float,
                       normalize: str) -> Tensor:
    dtype, device = u.dtype, u.device
    n = x.shape[0]
    num = offsets.shape[0] - 1
    nref = len(tau_refs)
    hw = height * width
    x, y, tau, v = (a.to(dtype) for a in (x, y, tau, v))
    batch = torch.repeat_interleave(torch.arange(num, device=device), torch.diff(offsets.to(device)),
                                    output_size=n)
    tr = torch.tensor([float(t) for t in tau_refs], dtype=dtype, device=device).view(nref, 1)
    dt = tr - tau  # (R, N)
    xw = x + dt * u  # eq. 4
    yw = y + dt * v
    x0 = torch.floor(xw).detach()
    y0 = torch.floor(yw).detach()
    fx = xw - x0  # d fx / d xw = 1: the one-sided derivative of floor
    fy = yw - y0
    # flat cell of (ref r, sample b, polarity p): ((r * B + b) * 2 + p) * H * W
    ref = torch.arange(nref, device=device).view(nref, 1)
    base = ((ref * num + batch) * 2 + pol.to(torch.int64)) * hw  # (R, N)
    idx, wgt = [], []
    for dy in (0, 1):
        yy = y0 + dy
        wy = fy if dy else 1.0 - fy
        in_y = (yy >= 0) & (yy <= height - 1)
        for dx in (0, 1):
            xx = x0 + dx
            wx = fx if dx else 1.0 - fx
            inside = in_y & (xx >= 0) & (xx <= width - 1)
            q = base + torch.where(inside, yy, 0.0).to(torch.int64) * width + torch.where(inside, xx, 0.0).to(
                torch.int64)
            idx.append(q)
            wgt.append(wx * wy * inside)  # dropped outside the image (weight and its derivative)
    idx_all = torch.stack(idx).reshape(-1)
    w_all = torch.stack(wgt)  # (4, R, N)
    cells = nref * num * 2 * hw
    s1 = torch.zeros(cells, dtype=dtype, device=device).index_add(0, idx_all, w_all.reshape(-1))
    st = torch.zeros(cells, dtype=dtype, device=device).index_add(0, idx_all, (w_all * tau).reshape(-1))
    touched = s1 > 0
    den = torch.where(touched, s1 + eps, torch.ones_like(s1))  # no 0/0 (nor its NaN gradient) off the events
    t_img = st / den  # eq. 5; 0 where nothing landed
    sq = (t_img * t_img).view(nref * num, 2 * hw).sum(1)  # (R * B,)
    if normalize == "touched":
        z = touched.view(nref * num, 2 * hw).sum(1).clamp(min=1).to(dtype)
        sq = sq / z
    elif normalize == "soft":  # the soft cell count sum_q S1 / (S1 + eps), differentiated
        # over the cells with weight only, as the kernel: a cell without (an event's corner of weight 0, at a
        # pixel boundary) has den = 1 here, and s1 / 1 gave it a derivative of 1 the kernel's count has not
        z = torch.where(touched, s1 / den, torch.zeros_like(s1)).view(nref * num, 2 * hw).sum(1)
        sq = sq / torch.where(z > 0, z, torch.ones_like(z))
    return sq.view(nref, num).sum(0)


def timestamp_loss_torch(x: Tensor, y: Tensor, tau: Tensor, pol: Tensor, u: Tensor, v: Tensor, height: int,
                         width: int, offsets: Tensor | Sequence[int] | None = None,
                         tau_refs: Sequence[float] = (0.0, 1.0), eps: float = 1e-9, normalize: bool | str = True,
                         reduction: str = "mean", validate: bool = True) -> Tensor:
    """The timestamp loss of a batch of windows in plain torch (any device; autograd gives the gradient).

    Args:
        x, y: (N,) pixel coordinates; tau: (N,) normalised time in [0, 1]; pol: (N,) integer channel
            0 (positive) / 1 (negative); u, v: (N,) flow in px per window. The samples' events are
            concatenated; computation is in ``u``'s dtype on ``u``'s device.
        height, width: image size in pixels.
        offsets: (B + 1,) sample boundaries (``learned.ops.offsets_from_sizes``); None: one sample.
        tau_refs: reference times (eq. 8: 0 and 1). eps: denominator offset of T.
        normalize: ``True`` / ``"touched"``: divide each ref's sum by its number of cells with weight;
            ``False`` / ``"none"``: the plain sum; ``"soft"``: divide by the soft cell count
            ``sum_q S1 / (S1 + eps)`` (see :mod:`cmax.loss_kernels`).
        reduction: ``"mean"`` / ``"sum"`` over samples, or ``"none"`` for the (B,) losses.
        validate: check pol and offsets values, and that x, y, tau, u and v are finite
            (:class:`learned.ops.NonFiniteInputError`, as the numba backend raises; a GPU sync; skipped
            automatically under torch.compile).

    Returns:
        a scalar (or (B,)) tensor.
    """
    offs = _as_offsets(offsets, x.shape[0] if isinstance(x, Tensor) else 0,
                       u.device if isinstance(u, Tensor) else "cpu")
    _check_inputs(x, y, tau, pol, u, v, offs, height, width, tau_refs, eps)
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    if validate and not torch.compiler.is_compiling():
        _validate_values(pol, offs, x.shape[0], (("x", x), ("y", y), ("tau", tau), ("u", u), ("v", v)))
    losses = _per_sample_losses(x, y, tau, pol, u, v, offs, int(height), int(width), tau_refs, float(eps),
                                normalize_mode(normalize))
    return reduce_losses(losses, reduction)


def pick_backend(backend: str, device: torch.device | str) -> str:
    """``"numba"`` or ``"torch"``: ``"auto"`` picks numba for CPU tensors, torch otherwise."""
    if backend not in _BACKENDS:
        raise ValueError(f"backend must be one of {_BACKENDS}, got {backend!r}")
    if backend == "auto":
        return "numba" if torch.device(device).type == "cpu" else "torch"
    return backend


def timestamp_loss(x: Tensor, y: Tensor, tau: Tensor, pol: Tensor, u: Tensor, v: Tensor, height: int,
                   width: int, offsets: Tensor | Sequence[int] | None = None,
                   tau_refs: Sequence[float] = (0.0, 1.0), eps: float = 1e-9, normalize: bool | str = True,
                   reduction: str = "mean", backend: str = "auto") -> Tensor:
    """The timestamp loss of a batch (arguments as :func:`timestamp_loss_torch`) on the chosen backend:
    ``"numba"`` (:func:`learned.ops.batched_timestamp_loss_op`, CPU kernel), ``"torch"``
    (:func:`timestamp_loss_torch`), or ``"auto"``: numba for CPU tensors, torch on GPU.

    Gradients: both backends give ``u`` and ``v`` the same one; only the torch backend also differentiates
    ``x``, ``y`` and ``tau`` (the numba op treats them as data and gives them none), so with ``"auto"`` event
    coordinates that require grad get a gradient on a GPU and none on the CPU. The training losses never
    make them require grad."""
    if not isinstance(u, Tensor):
        raise TypeError(f"u must be a torch.Tensor, got {type(u).__name__}")
    if pick_backend(backend, u.device) == "numba":
        return batched_timestamp_loss_op(x, y, tau, pol, u, v, offsets, height, width, tau_refs, eps, normalize,
                                         reduction)
    return timestamp_loss_torch(x, y, tau, pol, u, v, height, width, offsets, tau_refs, eps, normalize, reduction)


class TimestampLossModule(torch.nn.Module):
    """``nn.Module`` form of :func:`timestamp_loss` with the settings fixed; the backend is picked per call
    from the device of ``u`` when ``backend="auto"``.

    ``forward(x, y, tau, pol, u, v, offsets=None)`` returns the reduced loss.
    """

    def __init__(self, height: int, width: int, tau_refs: Sequence[float] = (0.0, 1.0), eps: float = 1e-9,
                 normalize: bool | str = True, reduction: str = "mean", backend: str = "auto") -> None:
        super().__init__()
        if reduction not in _REDUCTIONS:
            raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
        pick_backend(backend, "cpu")  # validates the name
        _check_settings(height, width, tau_refs, eps)  # here, not at the first forward
        self.height, self.width = int(height), int(width)
        self.tau_refs = tuple(float(t) for t in tau_refs)
        self.eps, self.normalize = float(eps), normalize_mode(normalize)
        self.reduction, self.backend = reduction, backend

    def forward(self, x, y, tau, pol, u, v, offsets=None):
        return timestamp_loss(x, y, tau, pol, u, v, self.height, self.width, offsets, self.tau_refs, self.eps,
                              self.normalize, self.reduction, self.backend)

    def extra_repr(self) -> str:
        return (f"{self.height}x{self.width}, tau_refs={self.tau_refs}, eps={self.eps}, "
                f"normalize={self.normalize}, reduction={self.reduction!r}, backend={self.backend!r}")
