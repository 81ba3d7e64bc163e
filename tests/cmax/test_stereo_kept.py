"""The stereo solver's kept-or-not rules between a refined motion and the monocular one, on stubbed steps.

The monocular solve, the matching and the refinement are replaced by stubs returning chosen answers, so that
the rules themselves are checked at their bounds: a refined motion is kept where its loss is at most
``refine_max_loss_increase`` above the monocular ``loss_after``; a ``no_motion`` window becomes ``ok`` only
where the refinement from rest lowers the loss by more than ``min_improvement``.
"""

import numpy as np

from cmax.camera import PinholeCamera
from cmax.egomotion import EgomotionResult
from cmax.events import from_arrays
from cmax.stereo import NO_MOTION_DEPTH, StereoEgomotionSolver

SHAPE = (24, 32)
LEFT = PinholeCamera(40.0, 40.0, 15.5, 11.5, SHAPE)
RIGHT = PinholeCamera(40.0, 40.0, 15.5, 11.5, SHAPE, baseline_m=0.5)


def _events(seed):
    rng = np.random.default_rng(seed)
    n = 400
    return from_arrays(rng.integers(0, SHAPE[1], n), rng.integers(0, SHAPE[0], n), np.sort(rng.uniform(0, 1, n)),
                       rng.choice([-1, 1], n), SHAPE, time_unit="s")


def _solver(mono_status, refined_loss, **kwargs):
    """A solver whose monocular answer (loss 1.0 before, 0.5 after where ok), match (inverse depth 0.1 1/m
    everywhere) and refinement (``(w, v, refined_loss)``) are the given ones."""
    solver = StereoEgomotionSolver(LEFT, RIGHT, _events(1), **kwargs)
    ok = mono_status == "ok"
    mono = EgomotionResult(0.0, 1.0, np.zeros((2, *SHAPE), np.float32), np.zeros(3),
                           np.array([1.0, 0.0, 0.0]) if ok else np.zeros(3), np.ones(SHAPE, np.float32), 1.0,
                           0.5 if ok else 1.0, 3, 5, 0.0, mono_status, 400)
    rho = np.full(SHAPE, 0.1)
    disparity = rho * LEFT.fx * RIGHT.baseline_m
    real_mono = solver.mono

    class Mono:  # the monocular solver, its answer stubbed (its dense flow model is the real one's)
        def solve(self, events, t0_s, t1_s, **kwargs):
            return mono

        def _dense(self):
            return real_mono._dense()

    solver._match_depth = lambda *a, **k: (rho, disparity, np.ones(SHAPE, bool), {})
    solver._refine_motion = lambda *a, **k: (np.array([0.0, 0.1, 0.0]), np.array([2.0, 0.0, 0.0]), refined_loss)
    solver.mono = Mono()
    return solver


def _solve(solver):
    return solver.solve(_events(0), 0.0, 1.0, right_events=_events(1))


def test_a_refined_motion_is_kept_up_to_the_loss_tolerance():
    bound = 0.5 * (1.0 + 0.01)
    for loss, kept in ((0.4, True), (0.5 * (1.0 + 0.005), True), (bound, True), (np.nextafter(bound, 1.0), False)):
        r = _solve(_solver("ok", loss))
        assert r.status == "ok" and r.metric
        assert r.extras["stereo_motion_refined"] == int(kept), loss
        if kept:
            assert r.loss_after == loss and r.linear_velocity.tolist() == [2.0, 0.0, 0.0]
        else:  # the monocular motion, scaled by the matched speed (inverse depth 1 / 0.1 = 10 m/s)
            assert r.loss_after == 0.5 and r.linear_velocity.tolist() == [10.0, 0.0, 0.0]
            assert np.all(r.flow_px_per_s == 0)


def test_a_no_motion_window_moves_only_for_more_than_min_improvement():
    bound = 1.0 * (1.0 - 0.02)
    for loss, moved in ((0.5, True), (np.nextafter(bound, 0.0), True), (bound, False), (0.99, False)):
        r = _solve(_solver("no_motion", loss))
        assert r.extras["stereo_motion_refined"] == int(moved), loss
        if moved:
            assert r.status == "ok" and r.loss_after == loss and r.linear_velocity.tolist() == [2.0, 0.0, 0.0]
        else:
            assert r.status == NO_MOTION_DEPTH and r.loss_after == 1.0 and np.all(r.linear_velocity == 0)
