"""cmax.volume.event_volume against the naive eqs. 1-3, the last-event bin, split polarity, threads."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from cmax.events import EventsError, from_arrays
from cmax.volume import event_volume
from tests import naive

H, W = 7, 9


def _random_events(seed: int, n: int = 40, integer: bool = False, margin: float = 2.0, sensor=None):
    """Random events, up to ``margin`` px outside the image (sensor_size None), so weight falls out."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-margin, W - 1 + margin, n)
    y = rng.uniform(-margin, H - 1 + margin, n)
    if integer:
        x, y = np.round(x), np.round(y)
    t = np.sort(rng.uniform(10.0, 10.05, n))
    p = rng.choice([-1, 1], n)
    return from_arrays(x, y, t, p, sensor)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("integer", [False, True])
@pytest.mark.parametrize("num_bins", [2, 5])
def test_matches_naive(seed, integer, num_bins):
    ev = _random_events(seed, integer=integer)
    got = event_volume(ev, num_bins, (H, W))
    want = naive.event_volume(ev.x, ev.y, ev.t, ev.p, num_bins, H, W)
    assert got.shape == (num_bins, H, W) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    # the comparison is not vacuous: events really fall partly outside, and the volume is not empty
    assert np.abs(want).sum() > 1.0
    assert ((ev.x < 0) | (ev.x > W - 1) | (ev.y < 0) | (ev.y > H - 1)).any()


def test_weight_outside_is_dropped_not_wrapped():
    # one event half a pixel left of column 0 on row 3: half its weight on (3, 0), nothing on column W-1
    ev = from_arrays([-0.5, 4.0], [3.0, 2.0], [0.0, 1.0], [1, 1])
    vol = event_volume(ev, 2, (H, W))
    assert vol[0, 3, 0] == pytest.approx(0.5)
    assert vol[:, :, W - 1].sum() == 0.0 and vol[:, H - 1, :].sum() == 0.0
    assert vol.sum() == pytest.approx(1.5)
    # entirely outside: no weight at all
    ev = from_arrays([-1.0, W + 0.0, 3.0], [2.0, 2.0, -1.0], [0.0, 0.5, 1.0], [1, 1, 1])
    assert event_volume(ev, 3, (H, W)).sum() == 0.0


def test_total_weight_of_interior_events():
    # bilinear in x, y and t: every event inside the image (and the window) deposits exactly p_i in total
    rng = np.random.default_rng(5)
    n = 60
    ev = from_arrays(rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n), np.sort(rng.uniform(0, 1, n)),
                     rng.choice([-1, 1], n))
    vol = event_volume(ev, 4, (H, W))
    assert vol.sum() == pytest.approx(float(ev.p.sum()), abs=1e-4)


@pytest.mark.parametrize("t0, t1, num_bins", [(0.1, 0.1 + 0.05, 8), (3.7, 3.75, 8), (3.7, 3.7 + 1 / 30, 4),
                                              (0.0, 0.05, 9), (1589163147.368868, 1589163147.418868, 5)])
def test_last_event_lands_whole_in_last_bin(t0, t1, num_bins):
    # integer coordinates; the last event sits alone on its pixel: all of p_i is in bin B-1, nothing in B-2
    # (t0, t1, B) = (0.1, 0.15000000000000002, 8) gives t* = 6.999999999999999, not 7, if computed as
    # (t - t0) * ((B - 1) / (t1 - t0)): a 1e-16 sliver then lands in bin B-2
    rng = np.random.default_rng(0)
    n = 20
    x = rng.integers(0, 4, n).astype(float)
    y = rng.integers(0, H, n).astype(float)
    t = np.sort(rng.uniform(t0, t1, n))
    t[0], t[-1] = t0, t1
    x[-1], y[-1] = 7.0, 3.0
    p = rng.choice([-1, 1], n)
    p[-1] = -1
    ev = from_arrays(x, y, t, p)
    vol = event_volume(ev, num_bins, (H, W))
    assert vol[num_bins - 1, 3, 7] == -1.0
    assert np.all(vol[: num_bins - 1, 3, 7] == 0.0)
    # the first event likewise sits wholly in bin 0
    vol0 = event_volume(ev.slice_index(0, 1), num_bins, (H, W))
    assert vol0[0, int(y[0]), int(x[0])] == float(p[0]) and np.abs(vol0).sum() == 1.0
    # explicit bounds equal to the first/last event times give the same volume
    np.testing.assert_array_equal(event_volume(ev, num_bins, (H, W), t0_s=t0, t1_s=t1), vol)


def test_explicit_window_bounds_match_naive():
    # events outside [t0, t1] keep only the weight that falls inside the bins
    ev = _random_events(7, n=50)
    t0, t1 = 10.01, 10.04
    got = event_volume(ev, 4, (H, W), t0_s=t0, t1_s=t1)
    want = naive.event_volume(ev.x, ev.y, ev.t, ev.p, 4, H, W, t0=t0, t1=t1)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    assert ((ev.t < t0) | (ev.t > t1)).any()


@pytest.mark.parametrize("seed", [0, 1])
def test_split_polarity(seed):
    ev = _random_events(seed, n=50)
    b = 3
    got = event_volume(ev, b, (H, W), split_polarity=True)
    want = naive.event_volume(ev.x, ev.y, ev.t, ev.p, b, H, W, split_polarity=True)
    assert got.shape == (2 * b, H, W)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    assert got.min() >= 0.0
    # positive channels are the volume of positive events only; difference of channels = signed volume
    pos = ev.slice_index(0, len(ev))
    only_pos = from_arrays(pos.x[pos.p > 0], pos.y[pos.p > 0], pos.t[pos.p > 0], pos.p[pos.p > 0])
    vol_pos = event_volume(only_pos, b, (H, W), t0_s=float(ev.t[0]), t1_s=float(ev.t[-1]))
    np.testing.assert_allclose(got[:b], vol_pos, atol=1e-6)
    np.testing.assert_allclose(got[:b] - got[b:], event_volume(ev, b, (H, W)), atol=1e-5)


@pytest.mark.parametrize("split", [False, True])
def test_two_threads_equal_one(split):
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has a single thread here: num_threads=2 would be clipped to 1")
    ev = _random_events(11, n=1001)  # odd count: the chunks are unequal
    one = event_volume(ev, 5, (H, W), split_polarity=split, num_threads=1)
    two = event_volume(ev, 5, (H, W), split_polarity=split, num_threads=2)
    np.testing.assert_allclose(two, one, rtol=1e-6, atol=1e-6)
    assert np.abs(one).sum() > 10


def test_uses_events_sensor_size_and_small_cases():
    ev = from_arrays([0.0, 2.0], [1.0, 0.0], [0.0, 1.0], [1, -1], sensor_size=(2, 3))
    vol = event_volume(ev, 2)
    want = np.zeros((2, 2, 3), np.float32)
    want[0, 1, 0] = 1.0
    want[1, 0, 2] = -1.0
    np.testing.assert_array_equal(vol, want)
    # empty: zeros; one event: bin 0
    empty = ev.slice_index(0, 0)
    assert event_volume(empty, 3).shape == (3, 2, 3) and event_volume(empty, 3).sum() == 0.0
    assert event_volume(empty, 3, split_polarity=True).shape == (6, 2, 3)
    single = event_volume(ev.slice_index(1, 2), 3)
    assert single[0, 0, 2] == -1.0 and np.abs(single).sum() == 1.0


def test_bad_input():
    ev = from_arrays([0.0, 1.0], [0.0, 1.0], [0.0, 1.0], [1, 1])
    with pytest.raises(EventsError, match="num_bins"):
        event_volume(ev, 1, (H, W))
    with pytest.raises(EventsError, match="sensor_size unknown"):
        event_volume(ev, 3)
    with pytest.raises(EventsError, match="does not match"):
        event_volume(from_arrays([0.0], [0.0], [0.0], [1], (4, 4)), 3, (5, 5))
    same_t = from_arrays([0.0, 1.0], [0.0, 1.0], [2.0, 2.0], [1, 1])
    with pytest.raises(EventsError, match="zero_duration"):
        event_volume(same_t, 3, (H, W))
    with pytest.raises(EventsError, match="zero_duration"):
        event_volume(ev, 3, (H, W), t0_s=1.0, t1_s=1.0)
    with pytest.raises(EventsError, match="window bounds must be finite"):
        event_volume(ev, 3, (H, W), t0_s=-np.inf)  # an all-zero volume before
    with pytest.raises(EventsError, match="num_bins must be an integer >= 2"):
        event_volume(ev, 2.7, (H, W))  # 2 bins before
    with pytest.raises(ValueError, match="num_threads must be an integer >= 1"):
        event_volume(ev, 3, (H, W), num_threads=2.5)
    with pytest.raises(EventsError, match="sensor_size must be"):
        event_volume(ev, 3, (-5, 8))
    with pytest.raises(ValueError, match="num_threads"):
        event_volume(ev, 3, (H, W), num_threads=0)
    # window bounds that are no real numbers (float() took "0" as 0 s, True as 1 s; an array was numpy's error)
    for bad in ("0", True, np.array([0.0, 1.0]), 1j):
        with pytest.raises(TypeError, match="t0_s must be a real number"):
            event_volume(ev, 3, (H, W), t0_s=bad)
        with pytest.raises(TypeError, match="t1_s must be a real number"):
            event_volume(ev, 3, (H, W), t1_s=bad)
        with pytest.raises(TypeError, match="t0_s must be a real number"):  # (an empty window's zeros took them)
            event_volume(ev.slice_index(0, 0), 3, (H, W), t0_s=bad, t1_s=1.0)


@pytest.mark.parametrize("integer", [False, True])
def test_many_blocks_match_naive(integer):
    # more events than one block of the kernel (2048), not a multiple of it; integer coordinates take the
    # fast two-add path, non-integer ones (and those outside the image) the general splat, interleaved
    rng = np.random.default_rng(21)
    n = 5000
    x = rng.uniform(-1.5, W + 0.5, n)
    y = rng.uniform(-1.5, H + 0.5, n)
    if integer:
        r = rng.random(n) < 0.9  # 90 % on integer coordinates, the rest not
        x[r], y[r] = np.round(x[r]), np.round(y[r])
    t = np.sort(rng.uniform(0.0, 0.05, n))
    p = rng.choice([-1, 1], n)
    ev = from_arrays(x, y, t, p)
    for split in (False, True):
        got = event_volume(ev, 5, (H, W), split_polarity=split)
        want = naive.event_volume(ev.x, ev.y, ev.t, ev.p, 5, H, W, split_polarity=split)
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-5)
    assert np.abs(event_volume(ev, 5, (H, W))).sum() > 100


def test_events_that_are_not_events_are_named():
    """A structured or (N, 4) array passed as events was an AttributeError ('no attribute sensor_size')."""
    raw = np.zeros(3, dtype=[("x", "u2"), ("y", "u2"), ("t", "i8"), ("p", "i1")])
    with pytest.raises(TypeError, match="events must be a cmax.events.Events, got ndarray .convert it with"):
        event_volume(raw, 3, (H, W))


def test_a_volume_beyond_any_memory_is_named():
    """2**62 bins of a 4 x 4 sensor made the kernel's int64 volume size wrap round to 0 values, then written
    out of bounds (a segfault where events fall in later bins); a merely huge one was numba's MemoryError naming
    no argument."""
    ev = from_arrays([0.0, 1.0], [0.0, 1.0], [0.0, 1.0], [1, -1], (4, 4))
    with pytest.raises(EventsError, match=r"num_bins=4611686018427387904 on the 4x4 sensor_size .* beyond any memory"):
        event_volume(ev, 2**62)
    with pytest.raises(EventsError, match=r"split_polarity: twice the channels.*beyond any memory"):
        event_volume(ev, 2**61, split_polarity=True)
    with pytest.raises(EventsError, match="beyond any memory"):  # (numpy's "array is too big" before)
        event_volume(ev.slice_index(0, 0), 2**62)
    with pytest.raises(MemoryError, match=r"num_bins=1000000000000000 on the 4x4 sensor_size .* not enough memory"):
        event_volume(ev, 10**15)
    # (an empty window's zero volume: numpy's "Unable to allocate 56.8 PiB", naming no argument)
    with pytest.raises(MemoryError, match=r"num_bins=1000000000000000 on the 4x4 sensor_size .* not enough memory"):
        event_volume(ev.slice_index(0, 0), 10**15)


def test_bounds_that_leave_every_event_outside_the_bins_are_refused():
    """Bounds in microseconds for events in seconds (or on another clock) left every event more than a bin outside
    [t0, t1]: an all-zero volume, without a word. They are refused; bounds a partial window away still give a volume
    of what falls inside (an event less than a bin outside keeps its weight there)."""
    ev = _random_events(7, n=50)
    t0, t1 = float(ev.t[0]), float(ev.t[-1])
    for b0, b1 in ((t0 * 1e6, t1 * 1e6), (t1 + 1.0, t1 + 2.0), (t0 - 2.0, t0 - 1.0)):
        with pytest.raises(EventsError, match=r"^the events span \[.*\] s, every one more than a bin outside the "
                                              r"bounds t0_s, t1_s = \[.*\] s: the volume would be all zero"):
            event_volume(ev, 3, (H, W), t0_s=b0, t1_s=b1)
    span = t1 - t0
    # the last event half a bin before t0: its weight reaches bin 0
    vol = event_volume(ev, 3, (H, W), t0_s=t1 + 0.25 * span, t1_s=t1 + 1.25 * span)
    assert np.abs(vol).sum() > 0
    want = naive.event_volume(ev.x, ev.y, ev.t, ev.p, 3, H, W, t0=t1 + 0.25 * span, t1=t1 + 1.25 * span)
    np.testing.assert_allclose(vol, want, rtol=1e-6, atol=1e-6)


def test_events_whole_in_one_coordinate_only_match_naive():
    """The kernel's two-add path is for events whole in both x and y; an event whole in x but not in y (or the
    reverse: a rectified or warped event can be either) is bilinear in the other, through the general splat. The
    random windows above have events whole in both or in neither, so a fast path that checked x alone passed."""
    rng = np.random.default_rng(8)
    n = 200
    x = rng.uniform(0, W - 1, n)
    y = rng.uniform(0, H - 1, n)
    half = np.arange(n) < n // 2
    x[half] = np.round(x[half])  # whole x, fractional y
    y[~half] = np.round(y[~half])  # fractional x, whole y
    ev = from_arrays(x, y, np.sort(rng.uniform(0.0, 0.05, n)), rng.choice([-1, 1], n))
    assert np.all(ev.y[half] != np.round(ev.y[half])) and np.all(ev.x[~half] != np.round(ev.x[~half]))
    for split in (False, True):
        got = event_volume(ev, 4, (H, W), split_polarity=split)
        want = naive.event_volume(ev.x, ev.y, ev.t, ev.p, 4, H, W, split_polarity=split)
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


def test_the_refusal_of_bounds_is_one_bin_spacing_exactly():
    """The bounds are refused where every event lies a whole bin spacing (t1 - t0) / (B - 1) or more outside them:
    there its weight in the first or last bin is 0. An event 0.9 of a spacing after t1 keeps 0.1 of its weight in
    the last bin, and is no refusal."""
    x, y = [2.0, 3.0, 4.0], [1.0, 2.0, 3.0]
    p = [1, -1, 1]
    t0, t1, bins = 0.0, 4.0, 5  # a spacing of 1 s
    for t in ([5.0, 5.0, 5.5], [-2.0, -1.5, -1.0]):  # a whole spacing (or more) after t1, before t0
        with pytest.raises(EventsError, match="every one more than a bin outside the bounds"):
            event_volume(from_arrays(x, y, t, p), bins, (H, W), t0_s=t0, t1_s=t1)
    for t in ([4.9, 4.9, 4.95], [-0.95, -0.9, -0.9]):
        ev = from_arrays(x, y, t, p)
        vol = event_volume(ev, bins, (H, W), t0_s=t0, t1_s=t1)
        want = naive.event_volume(ev.x, ev.y, ev.t, ev.p, bins, H, W, t0=t0, t1=t1)
        np.testing.assert_allclose(vol, want, rtol=1e-6, atol=1e-7)
        assert np.abs(vol).sum() > 0.1


@pytest.mark.parametrize("split", [False, True])
def test_events_whole_on_pixels_outside_explicit_bounds_match_naive(split):
    """Events on integer coordinates take the two-add path only with t* in [0, B - 1): one less than a bin before
    t0 (t* in (-1, 0)) keeps only its weight in bin 0. With split_polarity a negative event's bin -1 is the
    positive channels' last bin in the flat buffer: the path must not take it there."""
    rng = np.random.default_rng(13)
    n = 120
    x = rng.integers(0, W, n).astype(float)
    y = rng.integers(0, H, n).astype(float)
    t = np.sort(rng.uniform(-0.2, 1.2, n))  # bins 0.25 s apart on [0, 1]: events before t0 and after t1
    ev = from_arrays(x, y, t, rng.choice([-1, 1], n))
    assert np.any((ev.t < 0) & (ev.p < 0)) and np.any(ev.t > 1)
    got = event_volume(ev, 5, (H, W), t0_s=0.0, t1_s=1.0, split_polarity=split)
    want = naive.event_volume(ev.x, ev.y, ev.t, ev.p, 5, H, W, t0=0.0, t1=1.0, split_polarity=split)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
