import numpy as np
import pytest

from cmax.events import from_arrays
from cmax.flicker import FlickerFiltered, detect_flicker_frequency, flicker_coherence, flicker_pixels, remove_flicker
from cmax.synthetic import make_window

SHAPE = (120, 160)


def _with_lamp(freq=120.0, seed=0):
    """A moving-texture window (0.1 s) plus a 12 x 12 px lamp firing 2 ON events on each rising half
    period and 2 OFF events on each falling one, at ``freq``, random phase jitter."""
    win = make_window("translation", SHAPE, flow=(4.0, -2.0), duration_s=0.1, seed=seed)
    ev = win.events
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[50:62, 70:82]
    xs, ys, ts, ps = [], [], [], []
    period = 1.0 / freq
    for k in range(int(0.1 / period)):
        for phase, pol in ((0.1, 1), (0.2, 1), (0.6, -1), (0.7, -1)):
            t = (k + phase + rng.uniform(-0.03, 0.03, xx.size)) * period
            xs.append(xx.ravel())
            ys.append(yy.ravel())
            ts.append(t)
            ps.append(np.full(xx.size, pol))
    x = np.concatenate([ev.x, *xs])
    y = np.concatenate([ev.y, *ys])
    t = np.concatenate([ev.t, *ts])
    p = np.concatenate([ev.p, *ps])
    order = np.argsort(t, kind="stable")
    lamp = np.zeros(SHAPE, bool)
    lamp[50:62, 70:82] = True
    return from_arrays(x[order], y[order], np.clip(t[order], 0, 0.0999), p[order], SHAPE, time_unit="s"), lamp, ev


def test_coherence_hand_values():
    # one pixel: ON at t = 0, OFF half a period later -> phasors 1 and -(-1) = 1: coherence 1
    ev = from_arrays([3, 5, 3, 5], [2, 4, 2, 4], [0.0, 0.0, 0.5 / 100, 1.0 / 100], [1, 1, -1, -1], (8, 8),
                     time_unit="s")
    c, n = flicker_coherence(ev, 100.0)
    assert c[2, 3] == pytest.approx(1.0) and n[2, 3] == 2
    assert c[4, 5] == pytest.approx(0.0, abs=1e-12)  # ON and OFF a whole period apart cancel
    assert c[0, 0] == 0 and n[0, 0] == 0


def test_lamp_found_at_known_and_detected_frequency():
    ev, lamp, clean = _with_lamp()
    mask = flicker_pixels(ev, 120.0)
    assert mask[lamp].mean() >= 0.95
    assert mask[~lamp].mean() < 0.005
    f, score = detect_flicker_frequency(ev)
    assert abs(f - 120.0) <= 2.0 and score > 0.75
    kept, m2, f2 = remove_flicker(ev)
    assert f2 == f and len(kept) <= len(ev) - 0.95 * lamp.sum() * 4 * 12
    assert len(kept) >= 0.99 * len(clean) - (lamp.sum() * 4 * 12) * 0.05


def test_no_flicker_removes_nothing_when_detecting():
    win = make_window("translation", SHAPE, flow=(4.0, -2.0), duration_s=0.1, seed=1)
    kept, mask, f = remove_flicker(win.events)
    assert np.isnan(f) and not mask.any() and len(kept) == len(win.events)


def test_filtered_solver_sees_no_lamp_events_and_bad_input():
    ev, lamp, _ = _with_lamp()
    seen = {}

    def solver(events, t0, t1, size):
        seen["n"] = len(events)
        xi, yi = events.x.astype(int), events.y.astype(int)
        seen["lamp"] = int(lamp[yi, xi].sum())
        return None

    FlickerFiltered(solver, 120.0)(ev, 0.0, 0.1, SHAPE)
    assert seen["lamp"] < 0.05 * lamp.sum() * 4 * 12
    with pytest.raises(ValueError, match="positive"):
        flicker_coherence(ev, 0.0)
    with pytest.raises(ValueError, match="sensor size"):
        flicker_coherence(from_arrays([1], [1], [0.0], [1], None, time_unit="s"), 50.0)


def test_the_wrapper_passes_the_reference_time_through():
    """With --min-window-events the driver gives a solver with ``takes_reference_time`` (the stereo
    solver) the window's own start: the flicker wrapper must say so and pass it on."""
    seen = {}

    class Stub:
        takes_reference_time = True

        def __call__(self, events, t0_s, t1_s, sensor_size=None, reference_t0_s=None):
            seen["reference_t0_s"] = reference_t0_s
            return None

    win = make_window("translation", (40, 60), max_events=2000, seed=0)
    wrapped = FlickerFiltered(Stub(), 120.0)
    assert wrapped.takes_reference_time
    wrapped(win.events, win.t0_s, win.t1_s, (40, 60), reference_t0_s=1.25)
    assert seen["reference_t0_s"] == 1.25
    assert not FlickerFiltered(lambda *a: None).takes_reference_time


def test_events_that_are_not_events_are_named():
    """A raw (N, 4) or structured array was an AttributeError ('no attribute sensor_size'), and an empty one
    had no flicker at all."""
    raw = np.zeros((5, 4))
    calls = (lambda e: flicker_coherence(e, 100.0), lambda e: flicker_pixels(e, 100.0),
             detect_flicker_frequency, remove_flicker, lambda e: remove_flicker(e, 100.0),
             lambda e: FlickerFiltered(lambda *a: None, 100.0)(e, 0.0, 1.0))
    for call in calls:
        for bad in (raw, raw[:0]):
            with pytest.raises(TypeError, match="events must be a cmax.events.Events, got ndarray"):
                call(bad)


def test_numbers_that_are_no_numbers_are_named():
    """Strings, None, bools and arrays for the settings reached numpy's or Python's own errors (or were taken:
    True as 1 Hz); NaN thresholds flagged nothing (min_events, min_periods) or removed whatever was detected
    (min_detection_score); a busiest_fraction of 0 or less took one pixel, a max_events of 0 was numpy's
    "zero-size array" error."""
    ev, _, _ = _with_lamp()
    for bad in ("120", None, True, np.array([100.0, 120.0]), 1j):
        with pytest.raises(TypeError, match="frequency_hz must be a real number"):
            flicker_coherence(ev, bad)
        if bad is not None:  # (None: detect it)
            with pytest.raises(TypeError, match="frequency_hz must be a real number"):
                remove_flicker(ev, bad)
    for i, name in enumerate(("min_events", "min_coherence", "min_periods")):
        args = [4, 0.6, 1.5]
        args[i] = "2"
        with pytest.raises(TypeError, match=f"{name} must be a real number"):
            flicker_pixels(ev, 120.0, *args)
        args[i] = np.nan
        with pytest.raises(ValueError, match="min_events must be >= 2"):
            flicker_pixels(ev, 120.0, *args)
    for bad in (0.0, -1.0, np.nan, 1.5):
        with pytest.raises(ValueError, match="busiest_fraction must be in"):
            detect_flicker_frequency(ev, busiest_fraction=bad)
    for bad in (0, -5):
        with pytest.raises(ValueError, match="max_events must be >= 1"):
            detect_flicker_frequency(ev, max_events=bad)
    with pytest.raises(TypeError, match="max_events must be an integer"):
        detect_flicker_frequency(ev, max_events=10.5)
    with pytest.raises(ValueError, match="candidates_hz"):
        detect_flicker_frequency(ev, [np.inf, 120.0])
    with pytest.raises(ValueError, match="min_detection_score must be a number"):
        remove_flicker(ev, min_detection_score=np.nan)
    with pytest.raises(TypeError, match="min_detection_score must be a real number"):
        remove_flicker(ev, min_detection_score="0.75")
    assert flicker_pixels(ev, 120, 4.0).sum() == flicker_pixels(ev, 120.0).sum() > 0  # (whole floats, ints: fine)


def test_bad_settings_are_named_where_no_flicker_is_looked_at():
    """remove_flicker (and the FlickerFiltered wrapper) returned an empty window, or one whose detected flicker
    scored under min_detection_score, before its frequency_hz, min_events and min_coherence were looked at: bad
    settings were taken there, refused only at the first window whose flicker was looked at."""
    ev, _, _ = _with_lamp()
    empty = ev.slice_index(0, 0)
    for bad, error, match in (("120", TypeError, "frequency_hz must be a real number"),
                              (np.nan, ValueError, "frequency_hz must be a positive number")):
        with pytest.raises(error, match=match):
            remove_flicker(empty, bad)
    # an empty window at a given frequency; the lamp's window with its detection (score > 0.75) not trusted
    for events, kwargs in ((empty, {"frequency_hz": 120.0}), (ev, {"min_detection_score": 1.1})):
        for name, bad, error in (("min_events", "4", TypeError), ("min_events", 1, ValueError),
                                 ("min_coherence", np.nan, ValueError), ("min_coherence", None, TypeError)):
            match = f"{name} must be a real number" if error is TypeError else f"min_events must be >= 2.*{name}="
            with pytest.raises(error, match=match):
                remove_flicker(events, **kwargs, **{name: bad})
    with pytest.raises(ValueError, match="min_events must be >= 2"):
        FlickerFiltered(lambda *a: None, 120.0, min_events=1)(empty, 0.0, 0.1)
    kept, mask, f = remove_flicker(empty, 120.0)  # (good settings: still nothing to remove)
    assert len(kept) == 0 and not mask.any() and np.isnan(f)
    assert np.isnan(remove_flicker(ev, min_detection_score=1.1)[2])  # (that window's detection: not trusted)


def test_the_wrapper_refuses_bad_settings_when_made():
    """FlickerFiltered took any settings and checked them per window: in a run the driver flagged every window
    "error: ValueError: ..." (one window's error never stops a run) instead of refusing the run."""
    solver = lambda *a: None  # noqa: E731
    for kwargs, error, match in (({"frequency_hz": -120.0}, ValueError, "frequency_hz must be a positive number"),
                                 ({"frequency_hz": np.nan}, ValueError, "frequency_hz must be a positive number"),
                                 ({"frequency_hz": "120"}, TypeError, "frequency_hz must be a real number"),
                                 ({"min_events": 1}, ValueError, "min_events must be >= 2"),
                                 ({"min_coherence": 0.0}, ValueError, "min_coherence in"),
                                 ({"min_coherence": None}, TypeError, "min_coherence must be a real number")):
        with pytest.raises(error, match=match):
            FlickerFiltered(solver, **kwargs)
    with pytest.raises(TypeError, match="FlickerFiltered.solver must be a solver"):
        FlickerFiltered(None, 120.0)
    assert FlickerFiltered(solver, 120, min_events=2, min_coherence=1.0).frequency_hz == 120


def _pixel_events(pixels, sensor=(8, 8)):
    """Events from ``{(x, y): [(t_s, p), ...]}`` sorted by time."""
    rows = sorted((t, x, y, p) for (x, y), evs in pixels.items() for t, p in evs)
    t, x, y, p = (np.array(c) for c in zip(*rows, strict=True))
    return from_arrays(x, y, t, p, sensor, time_unit="s")


def test_flicker_pixels_thresholds_are_inclusive_and_need_both_polarities():
    """Each of flicker_pixels' tests holds at its bound (>= min_events, >= min_coherence, >= min_periods periods,
    two events of each polarity); a pixel one event short of a polarity is no lamp, however coherent."""
    f = 100.0
    period = 1.0 / f
    # ON at 0 and 1 period, OFF at 0.5 and 1.5 periods: coherence 1, 4 events over exactly 1.5 periods
    lamp = [(0.0, 1), (period, 1), (0.5 * period, -1), (1.5 * period, -1)]
    one_off = [(0.0, 1), (period, 1), (2 * period, 1), (1.5 * period, -1)]  # 3 ON, 1 OFF
    one_on = [(0.0, 1), (0.5 * period, -1), (1.5 * period, -1), (2.5 * period, -1)]  # 1 ON, 3 OFF
    ev = _pixel_events({(1, 1): lamp, (3, 1): one_off, (5, 1): one_on})
    c, n = flicker_coherence(ev, f)
    assert c[1, 1] == 1.0 and n[1, 1] == 4
    mask = flicker_pixels(ev, f, min_events=4, min_coherence=1.0, min_periods=1.5)
    assert mask[1, 1]  # each test exactly at its bound
    assert not mask[1, 3] and not mask[1, 5]  # one event of a polarity: not flickering
    assert mask.sum() == 1
    assert not flicker_pixels(ev, f, min_events=5, min_coherence=1.0, min_periods=1.5)[1, 1]
    assert not flicker_pixels(ev, f, min_events=4, min_coherence=1.0, min_periods=1.6)[1, 1]


def test_detection_ties_go_to_the_first_candidate_and_a_score_at_the_threshold_is_trusted():
    """Candidates scoring alike: the first (the lowest of the default list) is taken; a detection scoring exactly
    min_detection_score is trusted (only a score below it removes nothing)."""
    ev = _pixel_events({(2, 2): [(0.0, 1), (0.0, 1), (0.0, -1), (0.0, 1)]})  # one time: any frequency alike
    assert detect_flicker_frequency(ev, [100.0, 120.0, 150.0]) == (100.0, 0.5)
    ev, lamp, _ = _with_lamp()
    f, score = detect_flicker_frequency(ev)
    kept, mask, f2 = remove_flicker(ev, min_detection_score=score)
    assert f2 == f and mask[lamp].mean() >= 0.95 and len(kept) < len(ev)


def test_detection_uses_the_busiest_fraction_of_the_pixels():
    """The score is over the busiest ``ceil(busiest_fraction * active pixels)`` pixels (at least one): with two
    pixels, 0.02 takes the busier one only, 0.75 takes both."""
    period = 1.0 / 100.0
    busy = [(k * period, 1) for k in range(6)] + [((k + 0.5) * period, -1) for k in range(6)]  # 12, at 100 Hz
    quiet = [(k / 150.0, 1) for k in range(4)] + [((k + 0.5) / 150.0, -1) for k in range(4)]  # 8, at 150 Hz
    both = _pixel_events({(1, 1): busy, (4, 4): quiet})
    busy_only = _pixel_events({(1, 1): busy})
    cands = [100.0, 150.0]
    assert detect_flicker_frequency(both, cands, busiest_fraction=0.02) == detect_flicker_frequency(busy_only, cands)
    assert detect_flicker_frequency(busy_only, cands) == (100.0, 1.0)
    f, score = detect_flicker_frequency(both, cands, busiest_fraction=0.75)
    assert (f, score) == detect_flicker_frequency(both, cands, busiest_fraction=1.0)
    assert score < 1.0  # the quiet pixel's events are counted too
