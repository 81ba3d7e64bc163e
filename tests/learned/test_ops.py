"""learned.ops: the custom torch op over the numba timestamp-loss kernel.

Value and gradient against cmax directly (and the naive definition), float64 gradcheck (inputs chosen
so that no warped event crosses a pixel boundary within the finite-difference steps: checked),
torch.library.opcheck, batching / reductions, torch.compile, bad input.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from cmax.loss_kernels import timestamp_loss as cmax_loss
from learned.ops import (
    NumbaTimestampLoss,
    batched_timestamp_loss_op,
    concat_samples,
    offsets_from_sizes,
    timestamp_loss_op,
)
from tests import naive

H, W = 6, 7
REFS = (0.0, 1.0)


def _window(seed: int, n: int, margin: float = 1.5, flow: float = 1.5):
    """Random events (some warped outside the image), float64 tensors; pol int64 0/1."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-margin, W - 1 + margin, n)
    y = rng.uniform(-margin, H - 1 + margin, n)
    tau = rng.random(n)
    pol = rng.integers(0, 2, n)
    u = rng.normal(0.0, flow, n)
    v = rng.normal(0.0, flow, n)
    return [torch.tensor(a) for a in (x, y, tau, pol, u, v)]


def _min_boundary_distance(x, y, tau, u, v, refs) -> float:
    """The smallest distance of any warped coordinate to an integer (a pixel boundary of k_b)."""
    d = np.inf
    for tr in refs:
        for c in (x + (tr - tau) * u, y + (tr - tau) * v):
            c = c.detach().numpy()
            d = min(d, float(np.abs(c - np.round(c)).min()))
    return d


def _smooth_window(seed: int, n: int, refs, min_dist: float = 1e-3):
    """A window whose warped coordinates all lie at least ``min_dist`` from a pixel boundary."""
    rng = np.random.default_rng(seed)
    for _ in range(1000):
        arrays = _window(int(rng.integers(1 << 30)), n)
        if _min_boundary_distance(*arrays[:3], *arrays[4:], refs) > min_dist:
            return arrays
    raise AssertionError("no smooth window found")


@pytest.mark.parametrize("normalize", [True, False])
@pytest.mark.parametrize("refs", [(0.0,), (0.0, 1.0), (0.0, 0.3, 1.0)])
def test_value_and_gradient_equal_cmax(normalize, refs):
    x, y, tau, pol, u, v = _window(1, 80)
    u.requires_grad_(True)
    v.requires_grad_(True)
    loss = timestamp_loss_op(x, y, tau, pol, u, v, H, W, refs, 1e-9, normalize)
    loss.backward()
    want, gu, gv = cmax_loss(x.numpy(), y.numpy(), tau.numpy(), pol.numpy(), u.detach().numpy(),
                             v.detach().numpy(), (H, W), refs, 1e-9, normalize)
    assert loss.dtype == torch.float64 and loss.shape == ()
    assert loss.item() == want
    np.testing.assert_array_equal(u.grad.numpy(), gu)
    np.testing.assert_array_equal(v.grad.numpy(), gv)
    ref = naive.timestamp_loss(x.numpy(), y.numpy(), tau.numpy(), pol.numpy(), u.detach().numpy(),
                               v.detach().numpy(), H, W, refs, 1e-9, normalize)
    assert loss.item() == pytest.approx(ref, rel=1e-10)
    assert abs(gu).max() > 1e-3  # a real gradient


@pytest.mark.parametrize("reduction", ["mean", "sum", "none"])
def test_batched_equals_per_sample(reduction):
    sizes = [40, 0, 1, 25]
    parts = [_window(10 + k, n) for k, n in enumerate(sizes)]
    x, y, tau, pol, u, v = (torch.cat(c) for c in zip(*parts, strict=True))
    u.requires_grad_(True)
    v.requires_grad_(True)
    offs = offsets_from_sizes(sizes)
    assert offs.tolist() == [0, 40, 40, 41, 66]
    cols, offs2 = concat_samples(parts)
    assert offs2.tolist() == offs.tolist() and all(torch.equal(a, b) for a, b in zip(cols, (x, y, tau, pol, u, v),
                                                                                    strict=True))
    out = batched_timestamp_loss_op(x, y, tau, pol, u, v, offs, H, W, reduction=reduction)
    weights = torch.tensor([1.0, 2.0, 3.0, 4.0], dtype=torch.float64)
    (out * weights).sum().backward() if reduction == "none" else out.backward()
    per, gus, gvs = [], [], []
    for part in parts:
        a = [t.numpy() for t in part]
        val, gu, gv = cmax_loss(*a, (H, W)) if len(a[0]) else (0.0, np.zeros(0), np.zeros(0))
        per.append(val)
        gus.append(gu)
        gvs.append(gv)
    scale = {"mean": np.full(4, 0.25), "sum": np.ones(4), "none": weights.numpy()}[reduction]
    want = {"mean": np.mean(per), "sum": np.sum(per), "none": np.array(per)}[reduction]
    np.testing.assert_allclose(out.detach().numpy(), want, rtol=1e-14)
    np.testing.assert_allclose(u.grad.numpy(), np.concatenate([s * g for s, g in zip(scale, gus, strict=True)]),
                               rtol=1e-14, atol=0)
    np.testing.assert_allclose(v.grad.numpy(), np.concatenate([s * g for s, g in zip(scale, gvs, strict=True)]),
                               rtol=1e-14, atol=0)
    assert per[1] == 0.0 and per[0] > 0 and per[3] > 0


@pytest.mark.parametrize("normalize", [True, False])
def test_gradcheck_float64(normalize):
    refs = (0.0, 0.6, 1.0)
    parts = [_smooth_window(s, n, refs) for s, n in ((20, 9), (21, 6))]
    x, y, tau, pol, u, v = (torch.cat(c) for c in zip(*parts, strict=True))
    offs = torch.tensor([0, 9, 15])
    step = 1e-6
    # the finite differences (u, v +- step, warped coordinates move by <= step) cross no pixel boundary
    assert _min_boundary_distance(x, y, tau, u, v, refs) > 100 * step
    # and some weight is dropped outside the image (its gradient too)
    xw = (x + (1.0 - tau) * u).numpy()
    assert ((xw < 0) | (xw > W - 1)).any()
    u.requires_grad_(True)
    v.requires_grad_(True)

    def fn(u, v):
        return batched_timestamp_loss_op(x, y, tau, pol, u, v, offs, H, W, refs, 1e-9, normalize,
                                         reduction="none")

    assert torch.autograd.gradcheck(fn, (u, v), eps=step, atol=1e-7, rtol=1e-6)


def test_gradcheck_detects_a_wrong_gradient():
    """The gradcheck above can fail: the same check on the op with a perturbed backward does."""
    refs = (0.0, 1.0)
    x, y, tau, pol, u, v = _smooth_window(22, 8, refs)
    u.requires_grad_(True)
    v.requires_grad_(True)

    class Wrong(torch.autograd.Function):
        @staticmethod
        def forward(ctx, u, v):
            return timestamp_loss_op(x, y, tau, pol, u, v, H, W, refs)

        @staticmethod
        def backward(ctx, g):
            _, gu, gv = cmax_loss(x.numpy(), y.numpy(), tau.numpy(), pol.numpy(), u.detach().numpy(),
                                  v.detach().numpy(), (H, W), refs)
            return g * torch.tensor(gu) * 1.01, g * torch.tensor(gv)

    assert not torch.autograd.gradcheck(Wrong.apply, (u, v), eps=1e-6, atol=1e-7, rtol=1e-6, raise_exception=False)


def test_opcheck():
    x, y, tau, pol, u, v = _window(30, 50)
    u.requires_grad_(True)
    v.requires_grad_(True)
    op = torch.ops.cmax_learned.timestamp_loss.default
    for offs, refs, norm in (([0, 50], [0.0, 1.0], "touched"), ([0, 20, 20, 50], [0.5], "none"),
                             ([0, 30, 50], [0.0, 1.0], "soft")):
        torch.library.opcheck(op, (x, y, tau, pol, u, v, torch.tensor(offs), H, W, refs, 1e-9, norm))
    torch.library.opcheck(op, (x, y, tau, pol, u.detach(), v.detach(), torch.tensor([0, 50]), H, W, [0.0, 1.0],
                               1e-9, "touched", False))
    torch.library.opcheck(op, (x.float(), y.float(), tau.float(), pol, u.detach().float().requires_grad_(),
                               v.detach().float().requires_grad_(), torch.tensor([0, 50]), H, W, [0.0, 1.0],
                               1e-9, "touched"))
    gu, gv = torch.randn(50, dtype=torch.float64), torch.randn(50, dtype=torch.float64)
    torch.library.opcheck(torch.ops.cmax_learned.scale_segments.default,
                          (torch.tensor([2.0, -1.0, 0.5], dtype=torch.float64), torch.tensor([0, 20, 20, 50]), gu, gv))
    du, dv = torch.ops.cmax_learned.scale_segments(torch.tensor([2.0, 0.5]), torch.tensor([0, 20, 50]), gu, gv)
    torch.testing.assert_close(du, torch.cat([2.0 * gu[:20], 0.5 * gu[20:]]), rtol=0, atol=0)
    torch.testing.assert_close(dv, torch.cat([2.0 * gv[:20], 0.5 * gv[20:]]), rtol=0, atol=0)


def test_two_float32_calls_before_backward_keep_their_own_gradients():
    """float32 inputs go through per-thread float64 scratch buffers: a second call must not change the
    gradient saved by the first."""
    grads = []
    for seed in (36, 37):
        x, y, tau, pol, u, v = _window(seed, 40)
        u = u.float().requires_grad_(True)
        grads.append((timestamp_loss_op(x.float(), y.float(), tau.float(), pol, u, v.float(), H, W), u))
    for loss, _u in grads:
        loss.backward()
    for seed, (_, u) in zip((36, 37), grads, strict=True):
        x, y, tau, pol, _, v = _window(seed, 40)
        _, gu, _ = cmax_loss(*(a.float().double().numpy() for a in (x, y, tau)), pol.numpy(),
                             u.detach().double().numpy(), v.float().double().numpy(), (H, W))
        np.testing.assert_allclose(u.grad.numpy(), gu, rtol=1e-5, atol=1e-6)


def test_float32_inputs_give_float32_loss_and_gradient():
    x, y, tau, pol, u, v = _window(31, 60)
    u32 = u.float().requires_grad_(True)
    v32 = v.float().requires_grad_(True)
    loss = timestamp_loss_op(x.float(), y.float(), tau.float(), pol, u32, v32, H, W)
    loss.backward()
    assert loss.dtype == torch.float32 and u32.grad.dtype == torch.float32
    want, gu, _ = cmax_loss(x.float().double().numpy(), y.float().double().numpy(), tau.float().double().numpy(),
                            pol.numpy(), u32.detach().double().numpy(), v32.detach().double().numpy(), (H, W))
    assert loss.item() == pytest.approx(want, rel=1e-6)
    np.testing.assert_allclose(u32.grad.numpy(), gu, rtol=1e-5, atol=1e-6)
    # bfloat16 (numpy has no such type): the backward too, not only the forward, in the inputs' dtype
    ub = u.bfloat16().requires_grad_(True)
    vb = v.bfloat16().requires_grad_(True)
    lb = timestamp_loss_op(x.float(), y.float(), tau.float(), pol, ub, vb, H, W)
    lb.backward()
    assert lb.dtype == ub.grad.dtype == vb.grad.dtype == torch.bfloat16
    # against float64 at the same (bfloat16-rounded) flow: only the outputs' rounding differs
    want_b, gu_b, _ = cmax_loss(x.float().double().numpy(), y.float().double().numpy(), tau.float().double().numpy(),
                                pol.numpy(), ub.detach().double().numpy(), vb.detach().double().numpy(), (H, W))
    assert lb.item() == pytest.approx(want_b, rel=1e-2)
    np.testing.assert_allclose(ub.grad.double().numpy(), gu_b, rtol=1e-2, atol=1e-2 * np.abs(gu_b).max())


def test_module_wrapper():
    x, y, tau, pol, u, v = _window(32, 40)
    mod = NumbaTimestampLoss(H, W, tau_refs=(0.0, 0.5, 1.0), normalize=False, reduction="sum")
    assert "reduction='sum'" in repr(mod)
    got = mod(x, y, tau, pol, u, v, [0, 15, 40])
    want = sum(cmax_loss(*(t[s].numpy() for t in (x, y, tau, pol, u, v)), (H, W), (0.0, 0.5, 1.0), 1e-9,
                         False, grad=False) for s in (slice(0, 15), slice(15, 40)))
    assert got.item() == pytest.approx(want, rel=1e-14)


def test_inside_torch_compile():
    """The op traces as one node (fullgraph=True: no graph break) and gives the eager value/gradient."""
    x, y, tau, pol, u, v = _window(33, 70)
    offs = torch.tensor([0, 30, 70])

    def step(u, v):
        return 3.0 * batched_timestamp_loss_op(x, y, tau, pol, u * 1.5, v, offs, H, W) + (u * u).sum()

    results = []
    compiled = torch.compile(step, backend="aot_eager", fullgraph=True)
    for fn in (step, compiled):
        uu = u.clone().requires_grad_(True)
        vv = v.clone().requires_grad_(True)
        out = fn(uu, vv)
        out.backward()
        results.append((out.detach(), uu.grad, vv.grad))
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-14, atol=0)


def test_bad_input():
    x, y, tau, pol, u, v = _window(34, 10)
    scalar = torch.tensor(1.0)
    with pytest.raises(ValueError, match=r"x must be 1-D \(N,\), got shape \(\)"):  # (an IndexError before)
        timestamp_loss_op(scalar, scalar, scalar, torch.tensor(0), scalar, scalar, H, W)
    with pytest.raises(ValueError, match="u holds NaN"):
        timestamp_loss_op(x, y, tau, pol, torch.full_like(u, float("nan")), v, H, W)
    with pytest.raises(ValueError, match="pol must be a channel"):
        timestamp_loss_op(x, y, tau, pol + 1, u, v, H, W)
    with pytest.raises(TypeError, match="pol must be an integer"):
        timestamp_loss_op(x, y, tau, pol.double(), u, v, H, W)
    with pytest.raises(ValueError, match="entries"):
        timestamp_loss_op(x, y[:5], tau, pol, u, v, H, W)
    with pytest.raises(ValueError, match="offsets must rise"):
        batched_timestamp_loss_op(x, y, tau, pol, u, v, [0, 6, 4, 10], H, W)
    with pytest.raises(ValueError, match="offsets must rise"):
        batched_timestamp_loss_op(x, y, tau, pol, u, v, [0, 9], H, W)
    with pytest.raises(ValueError, match="offsets must be whole numbers of events"):
        batched_timestamp_loss_op(x, y, tau, pol, u, v, [0, 4.5, 10], H, W)  # was truncated to 4
    with pytest.raises(ValueError, match="offsets must be whole numbers of events"):
        batched_timestamp_loss_op(x, y, tau, pol, u, v, [0, 16777217.5, 2e7], H, W)  # not rounded first
    with pytest.raises(ValueError, match="offsets must be whole numbers of events"):
        batched_timestamp_loss_op(x, y, tau, pol, u, v, torch.tensor([0.0, float("nan"), 10.0]), H, W)
    with pytest.raises(ValueError, match=r"offsets must be 1-D \(B \+ 1,\), got shape \(2, 2\)"):
        batched_timestamp_loss_op(x, y, tau, pol, u, v, [[0, 4], [4, 10]], H, W)  # was read as three samples
    whole = batched_timestamp_loss_op(x, y, tau, pol, u, v, torch.tensor([0.0, 4.0, 10.0]), H, W)
    assert torch.equal(whole, batched_timestamp_loss_op(x, y, tau, pol, u, v, [0, 4, 10], H, W))
    with pytest.raises(ValueError, match="reduction"):
        NumbaTimestampLoss(H, W, reduction="max")
    with pytest.raises(ValueError, match="image size"):
        timestamp_loss_op(x, y, tau, pol, u, v, 0, W)
    with pytest.raises(ValueError, match="reference time"):
        timestamp_loss_op(x, y, tau, pol, u, v, H, W, tau_refs=())
    with pytest.raises(ValueError, match="sample sizes"):
        offsets_from_sizes([3, -1])
    with pytest.raises(ValueError, match="one length"):
        concat_samples([(x, y), (x, y[:4])])
    with pytest.raises(TypeError, match="sample 1: every entry must be a torch.Tensor, got ndarray"):
        concat_samples([(x, y), (x, y.numpy())])  # (a raw AttributeError before)
    with pytest.raises(ValueError, match="sample 0 has no tensors"):
        concat_samples([()])  # (a raw IndexError before)


@pytest.mark.skipif(os.environ.get("CMAX_TEST_INDUCTOR") != "1",
                    reason="inductor compiles C++ (~30 s cold on 2 cores): set CMAX_TEST_INDUCTOR=1 to run")
def test_inside_torch_compile_inductor():
    x, y, tau, pol, u, v = _window(35, 70)
    offs = torch.tensor([0, 30, 70])

    def step(u, v):
        return 3.0 * batched_timestamp_loss_op(x, y, tau, pol, u * 1.5, v, offs, H, W) + (u * u).sum()

    results = []
    for fn in (step, torch.compile(step, fullgraph=True)):
        uu = u.clone().requires_grad_(True)
        vv = v.clone().requires_grad_(True)
        out = fn(uu, vv)
        out.backward()
        results.append((out.detach(), uu.grad, vv.grad))
    for a, b in zip(*results, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_no_grad_skips_the_gradient_pass_with_the_same_value():
    x, y, tau, pol, u, v = _window(38, 60)
    with_grad = timestamp_loss_op(x, y, tau, pol, u.clone().requires_grad_(True), v, H, W)
    with torch.no_grad():
        plain = timestamp_loss_op(x, y, tau, pol, u.clone().requires_grad_(True), v, H, W)
    also = batched_timestamp_loss_op(x, y, tau, pol, u, v, [0, 25, 60], H, W, reduction="none")
    assert plain.item() == with_grad.item() and not plain.requires_grad
    want = [cmax_loss(*(t[s].numpy() for t in (x, y, tau, pol, u, v)), (H, W), grad=False)
            for s in (slice(0, 25), slice(25, 60))]
    np.testing.assert_array_equal(also.numpy(), want)
    _, gu, gv = torch.ops.cmax_learned.timestamp_loss(x, y, tau, pol, u, v, torch.tensor([0, 60]), H, W,
                                                      [0.0, 1.0], 1e-9, "touched", False)
    assert not gu.any() and not gv.any()


def test_threads_split_samples_without_changing_results():
    from learned.ops import _sample_groups

    sizes = [40, 0, 7, 90, 33, 1, 60, 25, 0]
    samples = [_window(60 + b, n) for b, n in enumerate(sizes)]
    cols, offs = concat_samples(samples)
    x, y, tau, pol, u, v = cols
    results = []
    for threads in (1, 2, 3, 8, 20, None):
        for grad in (True, False):
            uu = u.clone().requires_grad_(grad)
            vv = v.clone().requires_grad_(grad)
            losses = batched_timestamp_loss_op(x, y, tau, pol, uu, vv, offs, H, W, reduction="none",
                                               num_threads=threads)
            if grad:
                (losses * torch.arange(1.0, len(sizes) + 1, dtype=losses.dtype)).sum().backward()
                results.append((losses.detach(), uu.grad, vv.grad))
            else:
                results.append((losses,))
    # every thread count gives the serial result, bit for bit (each sample is one thread's, in order)
    for got in results[2::2]:
        for a, b in zip(got, results[0], strict=True):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
    for got in results[3::2]:
        torch.testing.assert_close(got[0], results[0][0], rtol=0, atol=0)
    want = [cmax_loss(*(t.numpy() for t in s), (H, W), grad=False) if s[0].numel() else 0.0 for s in samples]
    np.testing.assert_allclose(results[0][0].numpy(), want, rtol=1e-14)
    # the split: consecutive runs covering every sample once, at most the thread count, balanced by events
    o = offs.numpy()
    for k in (1, 2, 3, 4, 9, 50):
        groups = _sample_groups(o, k)
        assert [b for g in groups for b in g] == list(range(len(sizes))) and len(groups) <= k
    two = _sample_groups(o, 2)
    assert len(two) == 2 and abs(2 * o[two[0][-1] + 1] - o[-1]) <= 2 * max(sizes)
    with pytest.raises(ValueError, match="num_threads"):
        batched_timestamp_loss_op(x, y, tau, pol, u, v, offs, H, W, num_threads=0)
    with pytest.raises(ValueError, match="num_threads"):
        NumbaTimestampLoss(H, W, num_threads=True)(x, y, tau, pol, u, v, offs)


def test_module_refuses_a_bad_thread_count_where_it_is_given():
    # (was refused only at the first forward, far from the setting)
    for bad in (-3, 0, 2.5, True, "2"):
        with pytest.raises(ValueError, match=f"num_threads must be None or a positive integer, got {bad!r}"):
            NumbaTimestampLoss(H, W, num_threads=bad)
    assert NumbaTimestampLoss(H, W, num_threads=np.int64(2)).num_threads == 2
    assert NumbaTimestampLoss(H, W).num_threads is None


def _loss_in_child(queue):
    x, y, tau, pol, u, v = _window(70, 80)
    queue.put(batched_timestamp_loss_op(x, y, tau, pol, u, v, [0, 30, 50, 80], H, W, reduction="none",
                                        num_threads=3).tolist())


def test_threads_work_in_a_forked_child():
    """The worker pool is made again in a forked child (a DataLoader worker), which has none of its threads."""
    import multiprocessing as mp

    x, y, tau, pol, u, v = _window(70, 80)
    here = batched_timestamp_loss_op(x, y, tau, pol, u, v, [0, 30, 50, 80], H, W, reduction="none",
                                     num_threads=3).tolist()  # the pool exists before the fork
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_loss_in_child, args=(queue,))
    child.start()
    got = queue.get(timeout=60)
    child.join(timeout=60)
    assert child.exitcode == 0 and got == here


def test_a_pool_handed_out_still_takes_work_after_another_call_grows_it():
    """Two threads calling the op with different thread counts: the first is handed the pool, the second
    then needs a larger one. The first's submits must still be taken (the smaller pool was shut down on the
    spot: RuntimeError 'cannot schedule new futures after shutdown', the first thread's loss call failed)."""
    from learned import ops

    small = ops._workers(1)
    grown = ops._workers(ops._pool_state["size"] + 2)
    assert grown is not small
    assert small.submit(lambda: 41 + 1).result(timeout=60) == 42
    x, y, tau, pol, u, v = _window(40, 80)
    serial = batched_timestamp_loss_op(x, y, tau, pol, u, v, [0, 30, 50, 80], H, W, reduction="none",
                                       num_threads=1)
    split = batched_timestamp_loss_op(x, y, tau, pol, u, v, [0, 30, 50, 80], H, W, reduction="none",
                                      num_threads=3)
    assert torch.equal(serial, split)
