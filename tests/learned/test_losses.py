"""learned.losses: smoothness vs cmax.smoothness, event sampling by hand, gradcheck, true flow < zero flow."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmax.smoothness import charbonnier_smoothness
from cmax.synthetic import make_window
from learned.egodepth_geometry import upsample_disparity
from learned.losses import (
    charbonnier_smoothness_torch,
    flow_loss,
    sample_flow_at_events,
    teacher_loss,
    upsample_flow,
)
from learned.ops import NonFiniteInputError
from learned.torch_loss import timestamp_loss


@pytest.mark.parametrize("shape", [(2, 5, 7), (2, 1, 4), (3, 6, 1)])
@pytest.mark.parametrize("eps", [1e-3, 0.5])
def test_smoothness_equals_cmax(shape, eps):
    rng = np.random.default_rng(0)
    f = rng.normal(size=shape)
    want, want_grad = charbonnier_smoothness(f, eps=eps)
    ft = torch.tensor(f, requires_grad=True)
    got = charbonnier_smoothness_torch(ft, eps=eps)
    got.backward()
    assert got.item() == pytest.approx(want, rel=1e-12)
    np.testing.assert_allclose(ft.grad.numpy(), want_grad, rtol=1e-10, atol=1e-12)
    c, h, w = shape
    terms = 2 * c * (h * (w - 1) + (h - 1) * w)
    mean = charbonnier_smoothness_torch(torch.tensor(f), eps=eps, normalize=True)
    assert mean.item() == pytest.approx(want / terms, rel=1e-12)


def test_smoothness_batched():
    f = torch.randn(3, 2, 4, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    got = charbonnier_smoothness_torch(f)
    assert got.shape == (3,)
    for b in range(3):
        assert got[b].item() == pytest.approx(charbonnier_smoothness(f[b].numpy())[0], rel=1e-12)


def test_sampling_hand_case():
    # sample 0: a 2 x 3 field (H = 2, W = 3); sample 1: another; pixel centres at integer coordinates
    flow = torch.zeros(2, 2, 2, 3, dtype=torch.float64)
    flow[0, 0] = torch.tensor([[1.0, 2.0, 4.0], [8.0, 16.0, 32.0]])
    flow[0, 1] = -flow[0, 0]
    flow[1, 0] = torch.tensor([[0.0, 10.0, 20.0], [30.0, 40.0, 50.0]])
    x = torch.tensor([0.25, 2.0, 1.0, 0.5, 2.0])
    y = torch.tensor([0.5, 1.0, 0.0, 1.0, 0.0])
    offsets = torch.tensor([0, 3, 5])
    got = sample_flow_at_events(flow, x, y, offsets)
    # (0.25, 0.5) in sample 0: 0.75*0.5*1 + 0.25*0.5*2 + 0.75*0.5*8 + 0.25*0.5*16
    e0 = 0.75 * 0.5 * 1 + 0.25 * 0.5 * 2 + 0.75 * 0.5 * 8 + 0.25 * 0.5 * 16
    want_u = torch.tensor([e0, 32.0, 2.0, 0.5 * 30 + 0.5 * 40, 20.0], dtype=torch.float64)
    torch.testing.assert_close(got[:, 0], want_u)
    torch.testing.assert_close(got[:3, 1], -want_u[:3])
    torch.testing.assert_close(got[3:, 1], torch.zeros(2, dtype=torch.float64))
    # outside the image: the border value
    out = sample_flow_at_events(flow[:1], torch.tensor([-3.0, 7.0]), torch.tensor([0.0, 1.0]), [0, 2])
    torch.testing.assert_close(out[:, 0], torch.tensor([1.0, 32.0], dtype=torch.float64))


def test_sampling_bad_offsets():
    flow = torch.zeros(2, 2, 4, 4)
    with pytest.raises(ValueError, match="offsets"):
        sample_flow_at_events(flow, torch.zeros(3), torch.zeros(3), [0, 3])
    with pytest.raises(ValueError, match="offsets must be whole numbers of events"):  # (was truncated to 1)
        sample_flow_at_events(flow, torch.zeros(3), torch.zeros(3), [0, 1.5, 3])
    batch = {"x": torch.zeros(3), "y": torch.zeros(3), "tau": torch.zeros(3), "pol": torch.zeros(3, dtype=torch.int64),
             "offsets": [0, 1.5, 3], "teacher": flow}
    with pytest.raises(ValueError, match="offsets must be whole numbers of events"):
        flow_loss([flow], batch, 5)
    with pytest.raises(ValueError, match="offsets must be whole numbers of events"):
        teacher_loss([flow], batch, 5)
    # sizes are not truncated (5.5 bins read as 5, a 1.5 px margin as 1), nor a teacher term of 1 bin (0 px per
    # window) or of no flow (an IndexError) computed
    batch["offsets"] = [0, 1, 3]
    with pytest.raises(ValueError, match="num_bins must be an integer >= 2, got 5.5"):
        flow_loss([flow], batch, 5.5)
    with pytest.raises(ValueError, match="canvas_margin_px must be an integer >= 0, got 1.5"):
        flow_loss([flow], batch, 5, canvas_margin_px=1.5)
    with pytest.raises(ValueError, match="num_bins must be an integer >= 2, got 1"):
        teacher_loss([flow], batch, 1)
    with pytest.raises(ValueError, match="teacher_loss needs at least one flow"):
        teacher_loss([], batch, 5)


def test_sampling_bad_positions():
    flow = torch.zeros(1, 2, 4, 4)
    with pytest.raises(ValueError, match=r"x and y must be \(N,\) of one shape, got \(3,\) and \(2,\)"):
        sample_flow_at_events(flow, torch.zeros(3), torch.zeros(2), [0, 3])  # (a raw torch.stack error before)
    with pytest.raises(TypeError, match="x must be a torch.Tensor, got ndarray"):
        sample_flow_at_events(flow, np.zeros(3), torch.zeros(3), [0, 3])
    for bad in (float("nan"), float("inf")):  # (sampled as some pixel's flow before)
        with pytest.raises(NonFiniteInputError, match="y holds NaN/inf"):
            sample_flow_at_events(flow, torch.zeros(3), torch.tensor([0.0, bad, 1.0]), [0, 3])


def test_upsample_scales_values():
    flow = torch.zeros(1, 2, 4, 5)
    flow[:, 0], flow[:, 1] = 1.5, -2.0
    up = upsample_flow(flow, (16, 20))
    assert up.shape == (1, 2, 16, 20)
    torch.testing.assert_close(up[0, 0], torch.full((16, 20), 6.0))
    torch.testing.assert_close(up[0, 1], torch.full((16, 20), -8.0))
    # a linear ramp stays a ramp at pixel centres (align_corners=False): centre of coarse col k -> 4k + 1.5
    ramp = torch.arange(5.0).view(1, 1, 1, 5).expand(1, 2, 4, 5).contiguous()
    up = upsample_flow(ramp, (16, 20))
    torch.testing.assert_close(up[0, 0, 0, 5:15], 4 * ((torch.arange(5.0, 15.0) - 1.5) / 4))


def test_upsample_refuses_a_size_that_is_no_two_positive_integers():
    flow = torch.zeros(1, 2, 4, 5)
    # (int() truncated 64.7 to 64, took "16" as 16 and True as 1)
    for bad in ((64.7, 20), (16, "20"), (True, 20), (0, 20), (16,), 16, (16, 20, 1), (16.0, 20)):
        with pytest.raises(ValueError, match=r"size must be \(H, W\), two integers >= 1, got "):
            upsample_flow(flow, bad)
        with pytest.raises(ValueError, match=r"size must be \(H, W\), two integers >= 1, got "):
            upsample_disparity(flow[:, :1], bad)
    assert upsample_flow(flow, (np.int64(16), 20)).shape == (1, 2, 16, 20)
    assert upsample_flow(flow, torch.Size([4, 5])) is flow


def _tiny_batch(seed: int, h: int, w: int, sizes=(9, 7)):
    rng = np.random.default_rng(seed)
    n = sum(sizes)
    x = torch.tensor(rng.uniform(0.3, w - 1.3, n))
    y = torch.tensor(rng.uniform(0.3, h - 1.3, n))
    tau = torch.tensor(np.concatenate([np.sort(rng.uniform(0, 1, s)) for s in sizes]))
    pol = torch.tensor(rng.integers(0, 2, n))
    offsets = torch.tensor(np.concatenate([[0], np.cumsum(sizes)]))
    return {"x": x, "y": y, "tau": tau, "pol": pol, "offsets": offsets}


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_gradcheck_sampling_and_loss(backend):
    h, w = 4, 6
    batch = _tiny_batch(0, h, w)
    gen = torch.Generator().manual_seed(0)
    coarse = (0.3 * torch.randn(2, 2, 2, 3, generator=gen, dtype=torch.float64)).requires_grad_()
    fine = (0.3 * torch.randn(2, 2, h, w, generator=gen, dtype=torch.float64)).requires_grad_()

    def fn(a, b):
        return flow_loss([a, b], batch, num_bins=3, backend=backend)["loss"]

    assert torch.autograd.gradcheck(fn, (coarse, fine), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_backends_agree_and_terms():
    h, w = 8, 12
    batch = _tiny_batch(1, h, w, sizes=(20, 0, 13))
    gen = torch.Generator().manual_seed(1)
    flows = [torch.randn(3, 2, h // 2, w // 2, generator=gen, dtype=torch.float64),
             torch.randn(3, 2, h, w, generator=gen, dtype=torch.float64)]
    a = flow_loss(flows, batch, num_bins=5, backend="numba", lambda_smooth=0.5)
    b = flow_loss(flows, batch, num_bins=5, backend="torch", lambda_smooth=0.5)
    assert set(a) == {"loss", "timestamp", "smooth", "timestamp_0", "timestamp_1", "smooth_0", "smooth_1"}
    for k in a:
        assert a[k].item() == pytest.approx(b[k].item(), rel=1e-9)
    assert a["loss"].item() == pytest.approx(a["timestamp"].item() + a["smooth"].item())
    assert a["smooth"].item() == pytest.approx(0.5 * (a["smooth_0"].item() + a["smooth_1"].item()))
    # the finest scale's term is the timestamp loss of the sampled flow times (B - 1)
    uv = sample_flow_at_events(flows[1], batch["x"], batch["y"], batch["offsets"]) * 4
    direct = timestamp_loss(batch["x"], batch["y"], batch["tau"], batch["pol"], uv[:, 0].contiguous(),
                            uv[:, 1].contiguous(), h, w, batch["offsets"], backend="torch")
    assert a["timestamp_1"].item() == pytest.approx(direct.item(), rel=1e-9)
    with pytest.raises(ValueError, match="num_bins"):
        flow_loss(flows, batch)
    with pytest.raises(KeyError, match="tau"):
        flow_loss(flows, {k: v for k, v in batch.items() if k != "tau"}, num_bins=5)


def test_true_flow_beats_zero_flow():
    h, w, nb = 64, 80, 9
    win = make_window("translation", (h, w), flow=(8.0, -5.0), seed=0, max_events=4000)
    ev = win.events
    t0, t1 = float(ev.t[0]), float(ev.t[-1])
    batch = {"x": torch.tensor(ev.x), "y": torch.tensor(ev.y),
             "tau": torch.tensor((ev.t - t0) / (t1 - t0)), "pol": torch.tensor((ev.p <= 0).astype(np.int64)),
             "offsets": torch.tensor([0, len(ev)])}
    per_window = np.array([8.0, -5.0]) * (t1 - t0) / (win.t1_s - win.t0_s)  # px over [t0, t1]
    true_flows, zero_flows = [], []
    for s in (8, 4, 2, 1):
        f = torch.zeros(1, 2, h // s, w // s, dtype=torch.float64)
        zero_flows.append(f.clone())
        f[:, 0], f[:, 1] = per_window[0] / (nb - 1) / s, per_window[1] / (nb - 1) / s
        true_flows.append(f)
    good = flow_loss(true_flows, batch, num_bins=nb)
    zero = flow_loss(zero_flows, batch, num_bins=nb)
    for s in range(4):
        assert good[f"timestamp_{s}"] < zero[f"timestamp_{s}"]
        assert good[f"timestamp_{s}"].item() == pytest.approx(good["timestamp_3"].item(), rel=1e-5)
    assert good["loss"] < zero["loss"]


def _translation_batch(h=64, w=80, flow=(8.0, -5.0), seed=0, n=4000):
    win = make_window("translation", (h, w), flow=flow, seed=seed, max_events=n)
    ev = win.events
    t0, t1 = float(ev.t[0]), float(ev.t[-1])
    batch = {"x": torch.tensor(ev.x), "y": torch.tensor(ev.y),
             "tau": torch.tensor((ev.t - t0) / (t1 - t0)), "pol": torch.tensor((ev.p <= 0).astype(np.int64)),
             "offsets": torch.tensor([0, len(ev)])}
    per_window = np.array(flow) * (t1 - t0) / (win.t1_s - win.t0_s)
    return batch, per_window


def _constant(h, w, uv, nb=9):
    f = torch.zeros(1, 2, h, w, dtype=torch.float64)
    f[:, 0], f[:, 1] = uv[0] / (nb - 1), uv[1] / (nb - 1)
    return f


def test_soft_count_leaves_the_zero_flow_trap():
    # raw events on integer pixels: the plain sum is lower at zero flow than a small step towards the true
    # flow (the trap a gradient method cannot leave); with the soft count the step lowers the loss, and the
    # true flow is the lowest of the flows along the way
    h, w = 64, 80
    batch, uv = _translation_batch(h, w)
    assert torch.equal(batch["x"], torch.round(batch["x"]))

    def loss(scale, normalize):
        return flow_loss([_constant(h, w, uv * scale)], batch, num_bins=9, lambda_smooth=0.0, eps=0.01,
                         normalize=normalize, canvas_margin_px=16)["timestamp"].item()

    assert loss(0.0, "none") < loss(0.05, "none")
    assert loss(0.05, "soft") < loss(0.0, "soft")
    assert loss(1.0, "soft") < min(loss(s, "soft") for s in (0.0, 0.05, 0.25, 0.5, 0.8, 1.25))


def test_zero_flow_normalisation_reads_as_a_fraction_of_zero_flow():
    h, w = 64, 80
    batch, uv = _translation_batch(h, w)
    at = {s: flow_loss([_constant(h, w, uv * s)], batch, num_bins=9, lambda_smooth=0.0, eps=0.05,
                       normalize="zero_flow")["timestamp"].item() for s in (0.0, 1.0)}
    plain = {s: flow_loss([_constant(h, w, uv * s)], batch, num_bins=9, lambda_smooth=0.0, eps=0.05,
                          normalize="none")["timestamp"].item() for s in (0.0, 1.0)}
    assert at[0.0] == pytest.approx(1.0)
    assert at[1.0] == pytest.approx(plain[1.0] / plain[0.0], rel=1e-9)
    with pytest.raises(ValueError, match="normalize must be"):
        flow_loss([_constant(h, w, uv)], batch, num_bins=9, normalize="median")


def test_canvas_margin_stops_push_out():
    # without a margin, events warped out of the image are dropped and lower the loss; with a margin wider
    # than the push they stay counted
    h, w = 64, 80
    batch, _ = _translation_batch(h, w)

    def loss(flow, margin):
        return flow_loss([flow], batch, num_bins=9, lambda_smooth=0.0, eps=0.01, normalize="none",
                         canvas_margin_px=margin)["timestamp"].item()

    zero = _constant(h, w, (0.0, 0.0))
    small_push = _constant(h, w, (-12.0, 0.0))
    assert loss(small_push, 0) < loss(small_push, 16)  # events leaving the image are dropped only without it
    assert loss(zero, 16) == pytest.approx(loss(zero, 0))  # nothing leaves: the margin changes nothing


def test_teacher_loss():
    from learned.losses import teacher_loss

    h, w, nb = 32, 48, 5
    rng = np.random.default_rng(3)
    n = 300
    batch = {"x": torch.tensor(rng.uniform(0, w - 1, n)), "y": torch.tensor(rng.uniform(0, h - 1, n)),
             "offsets": torch.tensor([0, 120, n])}
    teacher = torch.tensor(rng.normal(0, 2, (2, 2, h, w)))
    batch["teacher"] = teacher
    exact = [torch.nn.functional.avg_pool2d(teacher, 2) / 2 / (nb - 1), teacher / (nb - 1)]
    # coarse flows are compared after upsampling: only the finest equals the teacher exactly
    fine_only = teacher_loss([teacher / (nb - 1)], batch, nb)
    assert fine_only.item() == pytest.approx(1e-2, rel=1e-6)  # sqrt(0 + eps^2)
    off = teacher_loss([teacher / (nb - 1) + 0.25], batch, nb)  # every component 1 px (0.25 x (nb - 1)) off
    assert off.item() == pytest.approx(np.sqrt(1.0 + 1e-4), rel=1e-6)
    # several flows: the mean over them (mutant: their sum)
    both = teacher_loss([teacher / (nb - 1) + 0.25, teacher / (nb - 1)], batch, nb)
    assert both.item() == pytest.approx((np.sqrt(1.0 + 1e-4) + 1e-2) / 2, rel=1e-6)
    flows = [e.clone().requires_grad_(True) for e in exact]
    teacher_loss(flows, batch, nb).backward()
    assert all(f.grad is not None and torch.isfinite(f.grad).all() for f in flows)
    with pytest.raises(KeyError, match="teacher"):
        teacher_loss(flows, {k: v for k, v in batch.items() if k != "teacher"}, nb)
    with pytest.raises(ValueError, match="teacher has shape"):
        teacher_loss([torch.zeros(2, 2, h, w + 16)], batch, nb)


def test_upsample_scales_each_component_by_its_own_axis():
    # (mutant: dx and dy scaled by each other's ratio; a square ratio, as above, cannot tell them apart)
    flow = torch.zeros(1, 2, 4, 5, dtype=torch.float64)
    flow[:, 0], flow[:, 1] = 1.5, -2.0
    up = upsample_flow(flow, (8, 20))  # H x 2, W x 4
    torch.testing.assert_close(up[0, 0], torch.full((8, 20), 6.0, dtype=torch.float64))
    torch.testing.assert_close(up[0, 1], torch.full((8, 20), -4.0, dtype=torch.float64))


def test_scale_weights_weigh_both_terms_of_each_scale():
    h, w = 8, 12
    batch = _tiny_batch(2, h, w, sizes=(15, 11))
    gen = torch.Generator().manual_seed(2)
    flows = [torch.randn(2, 2, h // 2, w // 2, generator=gen, dtype=torch.float64),
             torch.randn(2, 2, h, w, generator=gen, dtype=torch.float64)]
    plain = flow_loss(flows, batch, num_bins=5, lambda_smooth=0.5, backend="torch")
    got = flow_loss(flows, batch, num_bins=5, lambda_smooth=0.5, scale_weights=(2.0, 0.25), backend="torch")
    for k in ("timestamp_0", "timestamp_1", "smooth_0", "smooth_1"):  # the per-scale terms are unweighted
        assert got[k].item() == pytest.approx(plain[k].item(), rel=1e-12)
    want_time = 2.0 * plain["timestamp_0"].item() + 0.25 * plain["timestamp_1"].item()
    want_smooth = 0.5 * (2.0 * plain["smooth_0"].item() + 0.25 * plain["smooth_1"].item())
    assert got["timestamp"].item() == pytest.approx(want_time, rel=1e-12)
    assert got["smooth"].item() == pytest.approx(want_smooth, rel=1e-12)
    assert got["loss"].item() == pytest.approx(want_time + want_smooth, rel=1e-12)


def test_canvas_margin_is_a_padded_image_on_every_side():
    # flow_loss with a margin m is the timestamp loss of the events moved by (m, m) on an (H + 2m) x (W + 2m)
    # image: checked for pushes out of each of the four sides (mutant: the margin added to one side of the
    # height only, which a push along x alone cannot see)
    h, w, m = 64, 80, 16
    batch, _ = _translation_batch(h, w)
    for push in ((-12.0, 0.0), (12.0, 0.0), (0.0, -12.0), (0.0, 12.0)):
        flow = _constant(h, w, push)
        got = flow_loss([flow], batch, num_bins=9, lambda_smooth=0.0, eps=0.01, normalize="none",
                        canvas_margin_px=m, backend="torch")["timestamp"].item()
        u = torch.full(batch["x"].shape, push[0], dtype=torch.float64)  # (the flow's dtype, as flow_loss's)
        v = torch.full(batch["x"].shape, push[1], dtype=torch.float64)
        want = timestamp_loss(batch["x"] + m, batch["y"] + m, batch["tau"], batch["pol"], u, v, h + 2 * m, w + 2 * m,
                              batch["offsets"], eps=0.01, normalize="none", backend="torch").item()
        assert got == pytest.approx(want, rel=1e-9), push
        no_margin = flow_loss([flow], batch, num_bins=9, lambda_smooth=0.0, eps=0.01, normalize="none",
                              backend="torch")["timestamp"].item()
        assert no_margin < got, push  # (the push drops events off the unpadded image)
