"""learned.torch_loss: the torch-native twin, held equal to the numba kernel (value and gradient, float64)
on random and adversarial inputs; the backend selector and the module."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import learned.torch_loss as tl
from cmax.loss_kernels import timestamp_loss as cmax_loss
from learned.ops import NonFiniteInputError, NumbaTimestampLoss, batched_timestamp_loss_op
from learned.torch_loss import TimestampLossModule, pick_backend, timestamp_loss, timestamp_loss_torch
from tests import naive

H, W = 6, 7
RTOL = 1e-9


def _tensors(x, y, tau, pol, u, v):
    return (torch.tensor(np.asarray(x, np.float64)), torch.tensor(np.asarray(y, np.float64)),
            torch.tensor(np.asarray(tau, np.float64)), torch.tensor(np.asarray(pol, np.int64)),
            torch.tensor(np.asarray(u, np.float64)), torch.tensor(np.asarray(v, np.float64)))


def _random(seed: int, n: int, margin: float = 1.5, flow: float = 2.0):
    rng = np.random.default_rng(seed)
    return _tensors(rng.uniform(-margin, W - 1 + margin, n), rng.uniform(-margin, H - 1 + margin, n), rng.random(n),
                    rng.integers(0, 2, n), rng.normal(0, flow, n), rng.normal(0, flow, n))


def _both(arrays, offsets=None, weights=None, **kw):
    """(loss, du, dv) per backend: numba op and torch twin, with d(sum_b w_b L_b)."""
    out = []
    for fn in (batched_timestamp_loss_op,
               lambda x, y, tau, pol, u, v, offs, h, w, **k: timestamp_loss_torch(x, y, tau, pol, u, v, h, w,
                                                                                  offs, **k)):
        x, y, tau, pol, u, v = arrays
        u = u.clone().requires_grad_(True)
        v = v.clone().requires_grad_(True)
        losses = fn(x, y, tau, pol, u, v, offsets, H, W, reduction="none", **kw)
        wts = torch.ones_like(losses) if weights is None else torch.tensor(weights, dtype=losses.dtype)
        (losses * wts).sum().backward()
        out.append((losses.detach().numpy(), u.grad.numpy(), v.grad.numpy()))
    return out


def _assert_twins(arrays, offsets=None, weights=None, **kw):
    (ln, un, vn), (lt, ut, vt) = _both(arrays, offsets, weights, **kw)
    assert np.isfinite(lt).all() and np.isfinite(ut).all() and np.isfinite(vt).all()
    np.testing.assert_allclose(lt, ln, rtol=RTOL, atol=0)
    scale = max(np.abs(un).max(initial=0), np.abs(vn).max(initial=0))
    np.testing.assert_allclose(ut, un, rtol=RTOL, atol=RTOL * scale)
    np.testing.assert_allclose(vt, vn, rtol=RTOL, atol=RTOL * scale)
    return ln, un, vn


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("normalize", [True, False, "soft"])
@pytest.mark.parametrize("refs", [(0.0,), (0.0, 1.0), (0.0, 0.4, 1.0)])
def test_random_inputs_equal_numba(seed, normalize, refs):
    arrays = _random(seed, 300)
    loss, gu, _ = _assert_twins(arrays, tau_refs=refs, normalize=normalize)
    assert loss[0] > 0 and np.abs(gu).max() > 1e-4
    ref = naive.timestamp_loss(*(a.numpy() for a in arrays), H, W, refs, 1e-9, normalize)
    assert loss[0] == pytest.approx(ref, rel=1e-10)


def test_batched_random_equal_numba():
    sizes = [50, 0, 1, 120, 30]
    parts = [_random(40 + k, n) for k, n in enumerate(sizes)]
    arrays = tuple(torch.cat(c) for c in zip(*parts, strict=True))
    offs = torch.tensor(np.concatenate([[0], np.cumsum(sizes)]))
    loss, _, _ = _assert_twins(arrays, offs, weights=[1.0, 2.0, -1.0, 0.5, 3.0], tau_refs=(0.0, 0.5, 1.0))
    assert loss[1] == 0.0 and (np.delete(loss, 1) > 0).all()


@pytest.mark.parametrize("normalize", [True, False, "soft"])
def test_events_on_pixel_centres_and_boundaries(normalize):
    # integer coordinates (pixel centres of k_b, and the boundaries where floor jumps), zero flow and
    # flows that warp onto integers (tau in {0, 0.5, 1}, u, v in {-2, 0, 2}), the image's last
    # row / column (their right / lower corner is outside: weight and derivative dropped). The soft count's
    # corner of zero weight (fx = 0) is no cell with weight: it adds nothing to the count's derivative in
    # either backend (the torch twin's count took it as weight / 1 there, a gradient the kernel has not)
    rng = np.random.default_rng(3)
    n = 120
    x = rng.integers(0, W, n).astype(float)
    y = rng.integers(0, H, n).astype(float)
    x[:10], y[:10] = W - 1, H - 1
    x[10:20], y[10:20] = 0.0, 0.0
    tau = rng.choice([0.0, 0.5, 1.0], n)
    u = rng.choice([-2.0, 0.0, 2.0], n)
    v = rng.choice([-2.0, 0.0, 2.0], n)
    u[:30], v[:30] = 0.0, 0.0
    arrays = _tensors(x, y, tau, rng.integers(0, 2, n), u, v)
    _, gu, gv = _assert_twins(arrays, normalize=normalize, tau_refs=(0.0, 1.0))
    assert np.abs(gu).max() > 1e-4 and np.abs(gv).max() > 1e-4  # the one-sided derivative is not zero


def test_warped_outside_the_image_is_dropped_not_wrapped():
    # half the events leave the image at tau_ref = 1 (flow of +-20 px per window); one event sits half
    # a pixel right of the last column at tau_ref = 0 and keeps only its in-image half
    rng = np.random.default_rng(5)
    n = 60
    x = rng.uniform(0, W - 1, n)
    y = rng.uniform(0, H - 1, n)
    tau = np.zeros(n)
    u = np.where(np.arange(n) % 2 == 0, 20.0, -20.0)
    v = rng.normal(0, 0.3, n)
    x[0], y[0], u[0], v[0] = W - 0.5, 2.0, 0.0, 0.0
    arrays = _tensors(x, y, tau, rng.integers(0, 2, n), u, v)
    for normalize in (True, False):
        loss, _, _ = _assert_twins(arrays, tau_refs=(0.0, 1.0), normalize=normalize)
        per_ref = naive.timestamp_loss_per_ref(*(a.numpy() for a in arrays), H, W, (0.0, 1.0), 1e-9, normalize)
        assert loss[0] == pytest.approx(sum(per_ref), rel=1e-12)
    # all of them out at tau_ref = 1 (they are at tau = 0, so they all move 20 px): that ref adds nothing
    assert naive.timestamp_loss_per_ref(*(a.numpy() for a in arrays), H, W, (1.0,), 1e-9, True)[0] == 0.0
    only_one = _both(arrays, tau_refs=(1.0,))
    assert only_one[0][0][0] == 0.0 and only_one[1][0][0] == 0.0
    # the half-outside event: S1 at (row 2, last column) is 0.5, nothing lands in column 0 of row 2
    s1, _ = naive.timestamp_images(*(a[:1].numpy() for a in arrays), 0.0, H, W)
    assert s1[0, 2, W - 1] + s1[1, 2, W - 1] == pytest.approx(0.5) and s1[:, 2, 0].sum() == 0.0


def test_empty_polarity_single_event_one_pixel_eps_zero():
    rng = np.random.default_rng(6)
    n = 40
    base = [rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n), rng.random(n)]
    flows = [rng.normal(0, 1, n), rng.normal(0, 1, n)]
    # only negative events
    _assert_twins(_tensors(*base, np.ones(n, int), *flows))
    # a single event
    _assert_twins(_tensors([2.3], [3.6], [0.7], [0], [0.4], [-1.1]), tau_refs=(0.0, 0.5, 1.0))
    # all events at one pixel (same position, zero flow): T is the weighted mean tau there
    one = _tensors(np.full(n, 3.25), np.full(n, 2.5), base[2], rng.integers(0, 2, n), np.zeros(n), np.zeros(n))
    _assert_twins(one)
    _assert_twins(one, normalize=False)
    # eps = 0: T = St / S1 exactly, no 0/0 on the empty cells
    loss, _, _ = _assert_twins(_random(7, 80), eps=0.0)
    assert np.isfinite(loss).all()


def test_float32_twin_close_to_float64():
    x, y, tau, pol, u, v = _random(8, 400)
    u32 = u.float().requires_grad_(True)
    loss32 = timestamp_loss_torch(x.float(), y.float(), tau.float(), pol, u32, v.float(), H, W)
    loss32.backward()
    want, gu, _ = cmax_loss(*(a.float().double().numpy() for a in (x, y, tau)), pol.numpy(),
                            u.float().double().numpy(), v.float().double().numpy(), (H, W))
    assert loss32.dtype == torch.float32
    assert loss32.item() == pytest.approx(want, rel=1e-5)
    np.testing.assert_allclose(u32.grad.numpy(), gu, rtol=1e-3, atol=1e-4 * np.abs(gu).max())


def test_backend_selector(monkeypatch):
    assert pick_backend("auto", "cpu") == "numba"
    assert pick_backend("auto", torch.device("cuda", 0)) == "torch"
    assert pick_backend("torch", "cpu") == "torch"
    with pytest.raises(ValueError, match="backend"):
        pick_backend("jax", "cpu")
    calls = []
    real = tl.batched_timestamp_loss_op

    def spy(*args, **kw):
        calls.append("numba")
        return real(*args, **kw)

    monkeypatch.setattr(tl, "batched_timestamp_loss_op", spy)
    arrays = _random(9, 50)
    a = timestamp_loss(*arrays, H, W, backend="auto")
    assert calls == ["numba"]
    b = timestamp_loss(*arrays, H, W, backend="torch")
    assert calls == ["numba"]
    c = TimestampLossModule(H, W, backend="numba")(*arrays)
    assert calls == ["numba", "numba"]
    assert a.item() == pytest.approx(b.item(), rel=RTOL) and a.item() == c.item()


def test_module_and_bad_input():
    arrays = _random(10, 30)
    mod = TimestampLossModule(H, W, tau_refs=(0.0, 1.0), reduction="sum", backend="torch")
    assert "backend='torch'" in repr(mod)
    got = mod(*arrays, [0, 10, 30])
    want = sum(cmax_loss(*(t[s].numpy() for t in arrays), (H, W), grad=False) for s in (slice(0, 10), slice(10, 30)))
    assert got.item() == pytest.approx(want, rel=RTOL)
    x, y, tau, pol, u, v = arrays
    with pytest.raises(ValueError, match="pol must be a channel"):
        timestamp_loss_torch(x, y, tau, pol - 1, u, v, H, W)
    with pytest.raises(ValueError, match="offsets must rise"):
        timestamp_loss_torch(x, y, tau, pol, u, v, H, W, offsets=[0, 31])
    with pytest.raises(ValueError, match="reduction"):
        timestamp_loss_torch(x, y, tau, pol, u, v, H, W, reduction="max")
    with pytest.raises(ValueError, match="backend"):
        TimestampLossModule(H, W, backend="gpu")
    with pytest.raises(ValueError, match="1-D"):
        timestamp_loss_torch(x[None], y, tau, pol, u, v, H, W)
    # settings: the torch backend gave a NaN loss for a NaN reference time and 0 for eps = inf, and both
    # backends took a height of 6.5 as 6; the modules refuse them when made, not at their first call
    for backend in ("torch", "numba"):
        with pytest.raises(ValueError, match="tau_refs must be finite"):
            timestamp_loss(x, y, tau, pol, u, v, H, W, tau_refs=(0.0, float("nan")), backend=backend)
        with pytest.raises(ValueError, match="eps must be a finite number >= 0"):
            timestamp_loss(x, y, tau, pol, u, v, H, W, eps=float("inf"), backend=backend)
        with pytest.raises(ValueError, match="image size must be positive whole numbers"):
            timestamp_loss(x, y, tau, pol, u, v, H + 0.5, W, backend=backend)
        with pytest.raises(TypeError, match="tau_refs must be a sequence of numbers"):
            timestamp_loss(x, y, tau, pol, u, v, H, W, tau_refs=0.5, backend=backend)
    with pytest.raises(ValueError, match="image size must be positive whole numbers"):
        TimestampLossModule(0, W)
    with pytest.raises(ValueError, match="eps must be a finite number >= 0"):
        NumbaTimestampLoss(H, W, eps=-1.0)
    torch.testing.assert_close(timestamp_loss_torch(x, y, tau, pol, u, v, H, W, tau_refs=torch.tensor([0.0, 1.0])),
                               timestamp_loss_torch(x, y, tau, pol, u, v, H, W), rtol=0, atol=0)
    # NaN / inf in any coordinate, time or flow: the numba op's error, not a silent NaN loss
    for i, name in ((0, "x"), (1, "y"), (2, "tau"), (4, "u"), (5, "v")):
        for bad in (float("nan"), float("inf")):
            args = list(arrays)
            args[i] = args[i].clone()
            args[i][7] = bad
            for fn in (timestamp_loss_torch, batched_timestamp_loss_op):
                with pytest.raises(NonFiniteInputError, match=f"{name} holds NaN/inf"):
                    fn(*args, H, W) if fn is timestamp_loss_torch else fn(*args, None, H, W)
    # (unchecked with validate=False, as under torch.compile: the NaN goes through to the loss)
    assert torch.isnan(timestamp_loss_torch(x, y, tau, pol, u * float("nan"), v, H, W, validate=False))


def test_twin_inside_torch_compile():
    x, y, tau, pol, u, v = _random(12, 100)
    offs = torch.tensor([0, 40, 100])

    def fn(u):
        return timestamp_loss_torch(x, y, tau, pol, u, v, H, W, offs, tau_refs=(0.0, 1.0))

    results = []
    for f in (fn, torch.compile(fn, backend="aot_eager", fullgraph=True)):
        uu = u.clone().requires_grad_(True)
        out = f(uu)
        out.backward()
        results.append((out.detach(), uu.grad))
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-14, atol=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_twin_equals_numba():
    arrays = _random(11, 3000)
    offs = torch.tensor([0, 1000, 3000])
    (ln, un, _), = _both(arrays, offs)[:1]
    x, y, tau, pol, u, v = (a.cuda() for a in arrays)
    u.requires_grad_(True)
    losses = timestamp_loss(x, y, tau, pol, u, v, H, W, offs.cuda(), reduction="none")  # auto: torch on CUDA
    losses.sum().backward()
    np.testing.assert_allclose(losses.detach().cpu().numpy(), ln, rtol=RTOL)
    np.testing.assert_allclose(u.grad.cpu().numpy(), un, rtol=RTOL, atol=RTOL * np.abs(un).max())


def test_times_in_seconds_as_tau_are_refused_by_both_backends():
    """As cmax.loss_kernels.timestamp_loss: absolute seconds given as tau warped every event off the image, a loss
    of exactly 0 and a zero gradient on either backend; a tau more than a window's length outside [0, 1] is refused,
    on the numba backend per sample (its op's checks), on the torch one over the batch."""
    n = 50
    g = torch.Generator().manual_seed(0)
    x, y = torch.rand(n, generator=g, dtype=torch.float64) * 9, torch.rand(n, generator=g, dtype=torch.float64) * 7
    pol = torch.randint(0, 2, (n,), generator=g)
    u, v = torch.full((n,), 2.0, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)
    t = 1.5e9 + torch.linspace(0.0, 0.03, n, dtype=torch.float64)
    for backend in ("numba", "torch"):
        with pytest.raises(ValueError, match=r"^timestamp loss: tau holds values in \[1\.5e\+09, 1\.5e\+09\]: it is "
                                             r"the window's normalised time"):
            timestamp_loss(x, y, t, pol, u, v, 8, 10, backend=backend)
        with pytest.raises(ValueError, match=r"^timestamp loss: tau holds values in \[0, 30000\]"):
            timestamp_loss(x, y, (t - t[0]) * 1e6, pol, u, v, 8, 10, backend=backend)
        assert float(timestamp_loss(x, y, torch.linspace(-1.0, 2.0, n, dtype=torch.float64), pol, u, v, 8, 10,
                                    backend=backend)) > 0
