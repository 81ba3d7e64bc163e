"""The stereo solver's matched depth refers to ``reference_t0_s`` (a window solved on a longer span)."""

import numpy as np
import pytest

from cmax.camera import PinholeCamera
from cmax.events import from_arrays
from cmax.stereo import StereoEgomotionSolver
from tests.cmax.test_egomotion import CAM, SHAPE

RIGHT = PinholeCamera(CAM.fx, CAM.fy, CAM.cx, CAM.cy, SHAPE, baseline_m=1.0)
U = 20.0  # px per window: the whole scene moves right
EDGE = 100.0  # column of the depth edge at the window's start: disparity 6 px left of it, 12 px right


def _moving_edge(seed=0, n=6000, steps=8):
    """Left and right events of dots that move by ``U`` px over the window [0, 1) s, with a depth edge
    that moves with them: a dot at column x (at time 0) has disparity 6 px if x < EDGE, else 12 px."""
    rng = np.random.default_rng(seed)
    h, w = SHAPE
    x0 = rng.uniform(10.0, w - 40.0, n)
    y0 = rng.uniform(10.0, h - 10.0, n)
    p = rng.integers(0, 2, n)
    d = np.where(x0 < EDGE, 6.0, 12.0)
    tau = (np.arange(steps) + 0.5) / steps
    t = np.repeat(tau[None], n, 0).ravel()
    order = np.argsort(t, kind="stable")

    def events(shift):
        x = np.rint((x0 - shift)[:, None] + U * tau[None]).ravel()
        y = np.rint(np.repeat(y0[:, None], steps, 1)).ravel()
        keep = (x >= 0) & (x < w)
        o = order[keep[order]]
        return from_arrays(x[o].astype(np.int64), y[o].astype(np.int64), t[o], np.repeat(p, steps)[o], SHAPE,
                           time_unit="s")

    return events(0.0), events(d)


@pytest.mark.parametrize("tau_ref", [0.0, 1.0])
def test_matched_depth_is_that_of_the_reference_time(tau_ref):
    left, right = _moving_edge()
    solver = StereoEgomotionSolver(CAM, RIGHT, None)
    flow = np.zeros((2, *SHAPE))
    flow[0] = U  # px per second over the 1 s window
    inverse_depth, _, _, _ = solver._match_depth(left, right, 0.0, 1.0, flow, tau_ref)
    near, far = 12.0 / CAM.fx, 6.0 / CAM.fx  # 1/m at the baseline of 1 m
    edge = EDGE + U * tau_ref  # where the edge is at the reference time
    rows = slice(20, SHAPE[0] - 20)
    left_of = np.median(inverse_depth[rows, int(edge) - 14:int(edge) - 4])
    right_of = np.median(inverse_depth[rows, int(edge) + 4:int(edge) + 14])
    assert left_of == pytest.approx(far, rel=0.1) and right_of == pytest.approx(near, rel=0.1)


def test_solve_passes_the_reference_time_and_checks_it():
    left, right = _moving_edge()
    solver = StereoEgomotionSolver(CAM, RIGHT, right)
    seen = []
    original = solver._match_depth

    def spy(*args):
        seen.append(args[-1])
        return original(*args)

    solver._match_depth = spy
    assert solver.solve(left, 0.0, 1.0, reference_t0_s=0.25).status == "ok"
    solver(left, 0.0, 1.0, SHAPE)  # the driver's call without a reference: the window's start
    assert seen == [pytest.approx(0.25), 0.0]  # the normalised time of the reference, then of the start
    assert StereoEgomotionSolver.takes_reference_time
    with pytest.raises(ValueError, match="reference_t0_s"):
        solver.solve(left, 0.0, 1.0, reference_t0_s=1.5)


def test_right_events_outside_the_window_are_refused_before_the_solve():
    """A caller's right_events were used as given: the whole right recording passed for the window [0, 1)
    was matched and scored with times far outside it (the refinement alone, after the monocular solve
    and the matching, refused them; without it, or with the "scale" method, nothing did)."""
    from cmax.events import EventsError

    left, right = _moving_edge(n=200, steps=2)
    later = from_arrays(right.x, right.y, right.t + 5.0, right.p, SHAPE)
    for method in ("matching", "scale"):
        solver = StereoEgomotionSolver(CAM, RIGHT, None, depth_method=method, refine_motion=False)

        def no_solve(*args, **kwargs):
            raise AssertionError("the monocular solve ran")

        solver.mono.solve = no_solve
        with pytest.raises(EventsError, match=r"right_events: the events span \[5.25, 5.75\] s, outside the window"):
            solver.solve(left, 0.0, 1.0, right_events=later)
        with pytest.raises(TypeError, match="right_events must be a cmax.events.Events"):
            solver.solve(left, 0.0, 1.0, right_events=np.zeros((4, 4)))


def test_a_window_ending_before_its_start_is_not_blamed_on_reference_t0_s():
    """Without a reference_t0_s, an inverted window was refused as "reference_t0_s None is outside the window"
    (an argument the caller never gave); the monocular solve flags it zero_duration, and so does the stereo
    solve now. refine_window says the window's bounds are wrong."""
    ev = from_arrays([1.0, 2.0], [1.0, 2.0], [0.6, 0.7], [1, -1], SHAPE, time_unit="s")
    solver = StereoEgomotionSolver(CAM, RIGHT, ev)
    assert solver.solve(ev, 1.0, 0.5).status == "zero_duration"
    with pytest.raises(ValueError, match=r"reference_t0_s 2.0 is outside the window \[0.5, 1.0\]"):
        solver.solve(ev, 0.5, 1.0, reference_t0_s=2.0)
    with pytest.raises(ValueError, match=r"refine_window: the window \[1.0, 1.0\] must end after it starts"):
        solver.refine_window(ev, 1.0, 1.0, np.zeros(SHAPE), np.zeros(3), np.zeros(3))


def test_a_reference_time_that_is_no_number_is_a_type_error():
    """float() read reference_t0_s given as the text "0.25" as a time, and True as 1 s (inside the window [0, 1]: no
    error); it is read as the window's bounds are, before any solve."""
    ev = from_arrays([1.0, 2.0], [1.0, 2.0], [0.6, 0.7], [1, -1], SHAPE, time_unit="s")
    solver = StereoEgomotionSolver(CAM, RIGHT, ev)

    def no_solve(*args, **kwargs):
        raise AssertionError("the monocular solve ran")

    solver.mono.solve = no_solve
    for bad, shown in (("0.25", r"'0\.25' \(str\)"), (True, r"True \(bool\)")):
        with pytest.raises(TypeError, match=rf"^reference_t0_s must be a real number, got {shown}$"):
            solver.solve(ev, 0.0, 1.0, reference_t0_s=bad)
