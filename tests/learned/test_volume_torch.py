"""learned.volume (torch) against cmax.volume.event_volume and the naive eqs. 1-3."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmax.events import EventsError, EventValuesError, from_arrays
from cmax.volume import event_volume as cmax_volume
from learned.volume import batched_event_volume, event_volume, event_volume_from_events
from tests import naive

H, W = 7, 9


def _events(seed: int, n: int = 60, integer: bool = False, margin: float = 2.0):
    """Random events up to ``margin`` px outside the image, so some weight is dropped."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-margin, W - 1 + margin, n)
    y = rng.uniform(-margin, H - 1 + margin, n)
    if integer:
        x, y = np.round(x), np.round(y)
    t = np.sort(rng.uniform(3.0, 3.04, n))
    p = rng.choice([-1, 1], n)
    return from_arrays(x, y, t, p, None)


def _tensors(ev):
    return tuple(torch.tensor(a) for a in (ev.x, ev.y, ev.t, ev.p))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("integer", [False, True])
@pytest.mark.parametrize("split", [False, True])
@pytest.mark.parametrize("num_bins", [2, 5, 9])
def test_equals_cmax(seed, integer, split, num_bins):
    ev = _events(seed, integer=integer)
    want = cmax_volume(ev, num_bins, (H, W), split_polarity=split)
    got = event_volume_from_events(ev, num_bins, (H, W), split_polarity=split)
    assert got.dtype == torch.float32 and tuple(got.shape) == want.shape
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-6, atol=1e-6)
    ref = naive.event_volume(ev.x, ev.y, ev.t, ev.p, num_bins, H, W, split_polarity=split)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-6, atol=1e-6)
    # not vacuous: weight really falls outside the image, and the volume is not empty
    assert np.abs(ref).sum() > 1.0
    assert ((ev.x < 0) | (ev.x > W - 1) | (ev.y < 0) | (ev.y > H - 1)).any()


def test_window_bounds_drop_weight_outside_the_bins():
    ev = _events(4)
    t0, t1 = float(ev.t[10]), float(ev.t[-10])  # events before t0 / after t1 keep only in-bin weight
    want = cmax_volume(ev, 4, (H, W), t0_s=t0, t1_s=t1, split_polarity=False)
    got = event_volume(*_tensors(ev), 4, H, W, t0_s=t0, t1_s=t1)
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-6, atol=1e-6)
    ref = naive.event_volume(ev.x, ev.y, ev.t, ev.p, 4, H, W, t0=t0, t1=t1)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-6, atol=1e-6)


def test_hand_computed_last_event_and_bilinear_weights():
    # three events at t = 0, 0.5, 1 s, B = 3: t* = 0, 1, 2; the last lands whole in bin 2
    x = torch.tensor([1.0, 2.25, 3.0])
    y = torch.tensor([1.0, 1.0, 2.5])
    t = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
    p = torch.tensor([1, -1, 1], dtype=torch.int8)
    vol = event_volume(x, y, t, p, 3, 4, 5)
    want = np.zeros((3, 4, 5), np.float32)
    want[0, 1, 1] = 1.0
    want[1, 1, 2] = -0.75
    want[1, 1, 3] = -0.25
    want[2, 2, 3] = 0.5
    want[2, 3, 3] = 0.5
    np.testing.assert_array_equal(vol.numpy(), want)
    split = event_volume(x, y, t, p, 3, 4, 5, split_polarity=True)
    assert split.shape == (6, 4, 5)
    np.testing.assert_array_equal(split[:3].numpy(), np.where(want > 0, want, 0))
    np.testing.assert_array_equal(split[3:].numpy(), np.where(want < 0, -want, 0))


def test_batched_equals_per_sample_and_bounds_per_sample():
    evs = [_events(s, n=n) for s, n in ((5, 30), (6, 1), (7, 45))]
    x, y, t, p = (torch.cat(parts) for parts in zip(*(_tensors(e) for e in evs), strict=True))
    offs = [0, 30, 31, 76]
    got = batched_event_volume(x, y, t, p, offs, 5, H, W, split_polarity=True)
    assert tuple(got.shape) == (3, 10, H, W)
    for b, ev in enumerate(evs):
        np.testing.assert_allclose(got[b].numpy(), cmax_volume(ev, 5, (H, W), split_polarity=True),
                                   rtol=1e-6, atol=1e-6)
    t0 = [float(e.t[0]) - 0.01 for e in evs]
    t1 = [float(e.t[-1]) + 0.01 for e in evs]
    got = batched_event_volume(x, y, t, p, offs, 5, H, W, t0_s=t0, t1_s=t1)
    for b, ev in enumerate(evs):
        np.testing.assert_allclose(got[b].numpy(), cmax_volume(ev, 5, (H, W), t0_s=t0[b], t1_s=t1[b]),
                                   rtol=1e-6, atol=1e-6)


def test_single_empty_and_float32_accumulation():
    one = from_arrays([2.5], [3.0], [1.0], [1], None)
    np.testing.assert_array_equal(event_volume_from_events(one, 4, (H, W)).numpy(), cmax_volume(one, 4, (H, W)))
    empty = event_volume(*(torch.zeros(0) for _ in range(3)), torch.zeros(0, dtype=torch.int8), 4, H, W)
    assert tuple(empty.shape) == (4, H, W) and not empty.any()
    ev = _events(8)
    v32 = event_volume(*_tensors(ev), 5, H, W, accumulate_dtype=torch.float32)
    np.testing.assert_allclose(v32.numpy(), cmax_volume(ev, 5, (H, W)), rtol=1e-5, atol=1e-5)


def test_bad_input():
    ev = _events(9, n=5)
    x, y, t, p = _tensors(ev)
    with pytest.raises(EventsError, match="zero_duration"):
        event_volume(x, y, torch.full_like(t, 2.0), p, 4, H, W)
    with pytest.raises(EventsError, match="num_bins"):
        event_volume(x, y, t, p, 1, H, W)
    with pytest.raises(ValueError, match="entries"):
        event_volume(x, y[:3], t, p, 4, H, W)
    with pytest.raises(ValueError, match="offsets"):
        batched_event_volume(x, y, t, p, [0, 2, 4], 4, H, W)
    with pytest.raises(ValueError, match="offsets must be whole numbers of events"):  # (was truncated to 2)
        batched_event_volume(x, y, t, p, [0, 2.5, 5], 4, H, W)
    for dtype in (torch.int64, "float64"):  # (int64: every fractional weight truncated, a volume of zeros)
        with pytest.raises(TypeError, match="accumulate_dtype must be a floating-point torch.dtype"):
            event_volume(x, y, t, p, 4, H, W, accumulate_dtype=dtype)
    with pytest.raises(EventsError, match="sensor_size"):
        event_volume_from_events(ev, 4)
    # non-integer sizes are not truncated, NaN/inf coordinates, times and bounds are not dropped silently
    for args, message in (((x, y, t, p, 2.7, H, W), "num_bins must be an integer, got 2.7"),
                          ((x, y, t, p, 4, H + 0.5, W), "height must be an integer")):
        with pytest.raises(EventsError, match=message):
            event_volume(*args)
    for name in ("x", "t", "p"):
        arrays = {"x": x, "y": y, "t": t, "p": p.to(torch.float64)}
        arrays[name] = arrays[name].clone()
        arrays[name][2] = float("nan")
        with pytest.raises(EventsError, match=f"{name} hold"):
            event_volume(*arrays.values(), 4, H, W)
    with pytest.raises(EventsError, match="window bounds must be finite"):
        event_volume(x, y, t, p, 4, H, W, t0_s=float(t[0]), t1_s=float("inf"))


def test_times_that_go_back_within_a_sample_are_refused():
    """A sample's default bounds are its first and last events' times: unsorted, the events outside them were
    dropped without a word (4 events made a volume of weight 2). Now refused, naming the sample and how far the
    times go back; samples' times going back from one to the next are no such step."""
    x, y, p = torch.tensor([1.0, 2.0, 3.0, 4.0]), torch.ones(4), torch.ones(4, dtype=torch.int64)
    t = torch.tensor([0.1, 0.3, 0.0, 0.2], dtype=torch.float64)
    with pytest.raises(EventValuesError, match=r"t: sample 0's times are not sorted: t\[1\]=0\.3 > t\[2\]=0\.0 "
                                               r"\(1 of 3 steps go back in time, by at most 0\.3 s; sort the events"):
        event_volume(x, y, t, p, 3, H, W)
    # two sorted samples, the second starting before the first ends, and an empty one between them: accepted
    sorted_t = torch.tensor([0.2, 0.3, 0.0, 0.1], dtype=torch.float64)
    got = batched_event_volume(x, y, sorted_t, p, [0, 2, 2, 4], 3, H, W)
    assert float(got.sum()) == pytest.approx(4.0)
    jitter = sorted_t.clone()
    jitter[3] = -1e-6  # (1 us before the sample's first event)
    with pytest.raises(EventValuesError, match=r"sample 2's times are not sorted: t\[2\]=0\.0 > t\[3\]=-1e-06"):
        batched_event_volume(x, y, jitter, p, [0, 2, 2, 4], 3, H, W)


def test_polarity_encodings_agree_with_cmax():
    """{-1, +1}, {0, 1} and bool polarities give the one signed volume (0 was weight 0 before: a volume of
    the positive events alone)."""
    ev = _events(3)
    x, y, t, p = _tensors(ev)
    want = event_volume(x, y, t, p, 5, H, W)
    np.testing.assert_allclose(want.numpy(), cmax_volume(ev, 5, (H, W)), rtol=1e-6, atol=1e-6)
    for enc in ((p > 0).to(torch.int64), p > 0, (p > 0).to(torch.float32)):
        assert torch.equal(event_volume(x, y, t, enc, 5, H, W), want)
    assert (p < 0).any() and (p > 0).any()


def test_float32_times_of_an_absolute_clock_are_refused():
    """torch.tensor of a list of times is float32: at 1.5e9 s its values are 128 s apart, so a 30 ms window's events
    fell on one time (zero_duration) or, straddling a multiple of 64 s, into a window of 128 s whose bins each hold
    the events of 43 s, silently; float32 window bounds too. Both are refused as cmax.events.from_arrays refuses
    such times, float32 times of a short relative clock are taken (warned of above 1 us apart) and float64 ones as
    before."""
    import warnings

    t = 1.5e9 + 63.99 + np.linspace(0.0, 0.03, 5)
    zeros, ones = torch.zeros(5), torch.ones(5)
    with pytest.raises(EventsError, match=r"^t: times stored as torch\.float32 are 128 s apart at t = 1\.5e\+09; pass "
                                          r"them as float64 seconds .* \(the windows' event timing is lost\)$"):
        event_volume(zeros, zeros, torch.tensor(t.tolist()), ones, 3, 4, 4)
    for b0, b1 in ((torch.tensor(t[0]).float(), torch.tensor(t[-1]).float()), (np.float32(t[0]), np.float32(t[-1])),
                   (np.array([t[0]], np.float32), np.array([t[-1]], np.float32))):
        with pytest.raises(EventsError, match=r"^window bounds: times stored as torch\.float32 are 128 s apart"):
            event_volume(zeros, zeros, torch.tensor(t), ones, 3, 4, 4, t0_s=b0, t1_s=b1)
    torch.testing.assert_close(event_volume(zeros, zeros, torch.tensor(t), ones, 3, 4, 4, t0_s=np.float64(t[0]),
                                            t1_s=np.array(t[-1])),
                               event_volume(zeros, zeros, torch.tensor(t), ones, 3, 4, 4))
    with pytest.warns(UserWarning, match=r"^t: times stored as torch\.float32 are 7\.63e-06 s apart at t = 100\.03"):
        event_volume(zeros, zeros, torch.tensor(t - 1.5e9 + 36.01, dtype=torch.float32), ones, 3, 4, 4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rel = event_volume(zeros, zeros, torch.tensor(t - t[0], dtype=torch.float32), ones, 3, 4, 4)
        absolute = event_volume(zeros, zeros, torch.tensor(t), ones, 3, 4, 4)
    torch.testing.assert_close(rel, absolute)


def test_bounds_that_leave_every_event_outside_the_bins_are_refused():
    """As cmax.volume.event_volume: bounds in microseconds for events in seconds gave an all-zero volume, unsaid.
    A batch names its first such window; bounds that keep an event within a bin of the window are taken."""
    t = torch.tensor([10.0, 10.01, 10.02, 20.0, 20.01, 20.02], dtype=torch.float64)
    x = y = torch.zeros(6)
    p = torch.ones(6)
    with pytest.raises(EventsError, match=r"^window 0: its events span \[10\.0, 10\.02\] s, every one more than a bin "
                                          r"outside the bounds t0_s, t1_s = \[10000000\.0, 10020000\.0\] s"):
        event_volume(x[:3], y[:3], t[:3], p[:3], 3, 4, 4, t0_s=1e7, t1_s=1.002e7)
    with pytest.raises(EventsError, match=r"^window 1: its events span \[20\.0, 20\.02\] s"):
        batched_event_volume(x, y, t, p, [0, 3, 6], 3, 4, 4, t0_s=[10.0, 30.0], t1_s=[10.02, 30.02])
    vol = batched_event_volume(x, y, t, p, [0, 3, 6], 3, 4, 4, t0_s=[10.0, 20.015], t1_s=[10.02, 20.035])
    assert float(vol[1].abs().sum()) > 0


def test_a_window_between_one_and_two_bins_outside_its_bounds_is_refused():
    """The rule's edge is one bin (an event a bin or more away from the bounds has no weight): events that end
    1.5 bins before t0_s (or start 1.5 bins after t1_s) are refused, 0.5 bins before is taken (mutant: the
    edge at two bins)."""
    t = torch.tensor([10.0, 10.01, 10.02], dtype=torch.float64)
    x = y = torch.zeros(3)
    p = torch.ones(3)
    # 3 bins over [t0_s, t0_s + 0.02]: a bin is 0.01 s
    with pytest.raises(EventsError, match=r"^window 0: its events span"):
        event_volume(x, y, t, p, 3, 4, 4, t0_s=10.035, t1_s=10.055)
    with pytest.raises(EventsError, match=r"^window 0: its events span"):
        event_volume(x, y, t, p, 3, 4, 4, t0_s=9.965, t1_s=9.985)
    assert float(event_volume(x, y, t, p, 3, 4, 4, t0_s=10.025, t1_s=10.045).abs().sum()) > 0
    assert float(event_volume(x, y, t, p, 3, 4, 4, t0_s=9.975, t1_s=9.995).abs().sum()) > 0
