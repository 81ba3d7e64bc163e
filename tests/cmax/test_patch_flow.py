"""The patch-flow solver on scenes with known motion, the real recording, and bad input."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from cmax.events import EventsError, from_arrays, load_npz
from cmax.loss_kernels import timestamp_images
from cmax.objectives import iwe
from cmax.patch_flow import PatchFlowConfig, PatchFlowSolver, patches_at_flow_bound, solve_patch_flow
from cmax.patch_model import PatchGrid
from cmax.patch_scores import affine_patch_scores, constant_patch_scores, patch_scores
from cmax.synthetic import make_window

SHAPE = (260, 346)
DATA = Path(__file__).resolve().parents[1] / "data" / "davis346_sample.npz"


def relative_aee(result, window) -> float:
    """Mean endpoint error at pixels with events, relative to the mean GT flow magnitude."""
    gt = window.flow_px_per_s
    m = np.isfinite(gt[0])
    err = np.linalg.norm(result.flow_px_per_s - gt, axis=0)[m].mean()
    return float(err / np.linalg.norm(gt, axis=0)[m].mean())


@pytest.fixture(scope="module")
def solver():
    return PatchFlowSolver(SHAPE)


@pytest.fixture(scope="module")
def windows():
    return {scene: make_window(scene, SHAPE, max_events=30000, seed=3)
            for scene in ("translation", "piecewise", "rotation", "object", "static")}


def test_translation_from_zero_start_on_integer_coordinates(solver, windows):
    win = windows["translation"]
    # raw sensor events: integer pixel centres, where the paper's loss is discontinuous at zero flow
    assert np.all(win.events.x == np.round(win.events.x))
    result = solver.solve(win.events, win.t0_s, win.t1_s)
    assert result.status == "ok"
    assert relative_aee(result, win) <= 0.05
    assert result.loss_after < 0.7 * result.loss_before


def test_coarse_search_with_refinement(windows):
    win = windows["piecewise"]
    config = PatchFlowConfig(search_steps=5, search_refine_rounds=1)
    result = PatchFlowSolver(SHAPE, config).solve(win.events, win.t0_s, win.t1_s)
    assert relative_aee(result, win) <= 0.09  # measured 4.9 % (default search: 6.0 %)


def test_zero_motion_gives_zero_flow(solver, windows):
    win = windows["static"]
    result = solver.solve(win.events, win.t0_s, win.t1_s)
    assert result.status == "ok"
    displacement = np.abs(result.flow_px_per_s).max() * (win.t1_s - win.t0_s)
    assert displacement < 0.05


def test_no_motion_exit_skips_the_finer_levels_only_where_there_is_no_motion(windows):
    # static scene: the 32 px level ends about 14 % above zero flow, so the final level is skipped and the
    # answer is the one the full solve gives (no motion); a moving scene is not affected
    on, off = PatchFlowSolver(SHAPE), PatchFlowSolver(SHAPE, PatchFlowConfig(no_motion_exit_ratio=0.0))
    win = windows["static"]
    fast, full = on.solve(win.events, win.t0_s, win.t1_s), off.solve(win.events, win.t0_s, win.t1_s)
    assert not np.any(fast.flow_px_per_s) and not np.any(full.flow_px_per_s)
    assert fast.loss_after == fast.loss_before == full.loss_before
    assert fast.evaluations < full.evaluations and fast.iterations < full.iterations
    win = windows["translation"]
    a, b = on.solve(win.events, win.t0_s, win.t1_s), off.solve(win.events, win.t0_s, win.t1_s)
    assert np.array_equal(a.flow_px_per_s, b.flow_px_per_s) and a.evaluations == b.evaluations


# Issue targets: piecewise and rotational flow <= 5 %, an object over a background <= 10 %.
# Measured with the default configuration (seeds 3 and 7): piecewise 4.9 / 5.4 %, rotation 4.8 / 3.3 %,
# object 5.7 / 7.0 %; mean over seeds 0-7 (benchmarks/bench_solver.py --accuracy): translation 1.5 %,
# piecewise 4.8 %, rotation 3.8 %, object 6.5 % (before the boundary refinement, the border
# extrapolation, the affine output and 10 final iterations: 1.6 / 5.5 / 6.1 / 8.3 %; another dither
# seed moves these means by about 0.2). The bounds are seed 3's figures plus about one point.
@pytest.mark.parametrize("scene,bound", [("piecewise", 0.06), ("rotation", 0.06), ("object", 0.07)])
def test_multi_motion_scenes_regression_bounds(solver, windows, scene, bound):
    win = windows[scene]
    result = solver.solve(win.events, win.t0_s, win.t1_s)
    assert result.status == "ok"
    assert relative_aee(result, win) <= bound
    assert result.loss_after < result.loss_before


def test_result_units_and_shapes(solver, windows):
    win = windows["translation"]
    events = win.events
    # the same window stretched to 40 ms: flow in px/s scales by 1 / duration
    slow = from_arrays(events.x, events.y, events.t * 0.04, events.p, SHAPE)
    result = solver.solve(slow, 0.0, 0.04)
    assert result.flow_px_per_s.shape == (2,) + SHAPE
    assert result.flow_px_per_s.dtype == np.float32
    gh, gw = PatchGrid(SHAPE, 16).grid_shape
    assert result.patch_flow_px_per_s.shape == (2, gh, gw)
    median = np.median(result.flow_px_per_s.reshape(2, -1), axis=1) * 0.04
    np.testing.assert_allclose(median, [8.0, -5.0], atol=0.4)
    assert result.iterations > 0 and result.evaluations > result.iterations


def test_deterministic(windows):
    win = windows["piecewise"]
    a = solve_patch_flow(win.events, win.t0_s, win.t1_s, SHAPE)
    b = solve_patch_flow(win.events, win.t0_s, win.t1_s, SHAPE)
    np.testing.assert_array_equal(a.flow_px_per_s, b.flow_px_per_s)
    assert a.loss_after == b.loss_after


@pytest.mark.parametrize("kwargs,bound", [({"model": "constant"}, 0.15), ({"tau_refs": (0.0, 0.5, 1.0)}, 0.12)])
def test_piecewise_constant_model_and_multi_reference(windows, kwargs, bound):
    win = windows["rotation"]
    result = PatchFlowSolver(SHAPE, PatchFlowConfig(**kwargs)).solve(win.events, win.t0_s, win.t1_s)
    assert result.status == "ok"
    assert relative_aee(result, win) <= bound


def test_flagged_windows(solver, windows):
    events = windows["translation"].events
    few = events.slice_index(0, 50)
    assert solver.solve(few, 0.0, 1.0).status == "too_few_events"
    assert solver.solve(events, 0.5, 0.5).status == "zero_duration"
    same_time = from_arrays(events.x[:500], events.y[:500], np.full(500, 0.25), events.p[:500], SHAPE)
    flagged = solver.solve(same_time, 0.25, 0.25 + 1e-3)
    assert flagged.status == "zero_duration"
    assert np.all(flagged.flow_px_per_s == 0) and np.isnan(flagged.loss_after)


def test_sensor_size_mismatch_is_an_error(windows):
    with pytest.raises(ValueError, match="sensor size"):
        PatchFlowSolver((100, 100)).solve(windows["translation"].events, 0.0, 1.0)
    # found before the window's other checks: a window too small to solve is refused the same way
    with pytest.raises(ValueError, match="sensor size"):
        PatchFlowSolver((100, 100)).solve(windows["translation"].events.slice_index(0, 5), 0.0, 1.0)


def test_a_window_that_is_not_the_events_is_an_error(solver, windows):
    """Events outside the window, non-finite bounds, or (without a sensor size) coordinates off the solver's
    sensor: an error naming it, not an "ok" answer from the wrong data (a loss of 1e5 before)."""
    events = windows["translation"].events
    with pytest.raises(EventsError, match=r"outside the window \[10.0, 11.0\] s"):
        solver.solve(events, 10.0, 11.0)
    for t0, t1 in ((-np.inf, 1.0), (0.0, np.inf), (np.nan, 1.0)):
        with pytest.raises(EventsError, match="window bounds must be finite"):
            solver.solve(events, t0, t1)
    loose = from_arrays(events.x * 10, events.y * 10, events.t, events.p)  # no sensor size
    with pytest.raises(EventsError, match="lie outside the solver's"):
        solver.solve(loose, 0.0, 1.0)
    # a boundary event a little outside (an index convention) is within the 5 % slack
    assert solver.solve(events, 0.0, 0.98).status == "ok"


def test_one_event_is_never_solved():
    # min_events / min_pixels at 0 (off) or 1 let a window of one event be solved as "ok" before
    one = from_arrays([10.0], [20.0], [0.004], [1], sensor_size=SHAPE)
    two = from_arrays([10.0, 13.0], [20.0, 20.0], [0.002, 0.008], [1, 1], sensor_size=SHAPE)
    for min_events, min_pixels in ((0, 0), (1, 1), (1, 0)):
        solver = PatchFlowSolver(SHAPE, PatchFlowConfig(min_events=min_events, min_pixels=min_pixels))
        assert solver.solve(one, 0.0, 0.01).status == "too_few_events"
        assert solver.solve(two, 0.0, 0.01).status != "too_few_events"


@pytest.mark.parametrize("kwargs", [
    {"model": "spline"}, {"patch_size": 0}, {"level_scales": (0.5, 1.0)}, {"level_scales": (0, 0.25, 0.5, 1)},
    {"tau_refs": ()}, {"max_iter": (10,)}, {"eps": -1.0}, {"smooth_eps": 0.0}, {"canvas_margin_px": -1},
    {"final_min_diff_px": -1.0}, {"propagation_min_diff_px": -0.5}, {"final_context_rings": -1},
    {"no_motion_exit_ratio": -1.0}, {"tau_refs": (np.nan,)}, {"canvas_margin_px": np.nan}, {"ftol": -1.0},
    {"min_events": -5}, {"search_steps": -3}, {"min_pixels": np.nan},
])
def test_config_validation(kwargs):
    with pytest.raises(ValueError):
        PatchFlowConfig(**kwargs)


@pytest.mark.parametrize("kwargs, message", [
    ({"search_range_px": np.nan}, "search_range_px must hold finite numbers"),
    ({"search_steps": 3.5}, "search_steps must hold integers, got 3.5"),
    ({"dither": (0.7, 0.7, np.inf, 0.7)}, "dither must hold finite numbers"),
    ({"level_max_events": (0, 0, 2000.5, 0)}, "level_max_events must hold integers"),
    ({"patch_size": True}, "patch_size must hold ints"),
    ({"eps": "0.05"}, "eps must hold floats"),
])
def test_config_fields_hold_their_declared_types(kwargs, message):
    """A NaN or a fractional count is refused when the config is made, naming the field (it failed in the
    solve before: "xw holds NaN/inf", which blamed the events, or a TypeError in linspace)."""
    with pytest.raises(ValueError, match=f"PatchFlowConfig.{message}"):
        PatchFlowConfig(**kwargs)
    from cmax.egomotion import EgomotionConfig
    if "search" in message:
        with pytest.raises(ValueError, match=f"EgomotionConfig.{message}"):
            EgomotionConfig(**kwargs)
    assert PatchFlowConfig(search_steps=np.int64(5), eps=np.float64(0.1)).search_steps == 5
    # a list or an array for a tuple field is kept as the tuple (a list met `+ tuple` later: a TypeError)
    c = PatchFlowConfig(dither=[0.5, 0.5, 0.5, 0.5], level_scales=np.array([0.125, 0.25, 0.5, 1.0]))
    assert c.dither == (0.5,) * 4 and c.level_scales == (0.125, 0.25, 0.5, 1.0)
    assert PatchFlowConfig(tau_refs=np.array([0.0, 1.0])).tau_refs == (0.0, 1.0)


@pytest.mark.parametrize("kwargs, message", [
    ({"search_refine_rounds": -1}, r"search_refine_rounds must be >= 0, got -1"),  # (ran no round, as 0)
    ({"propagation_rounds": -2}, r"propagation_rounds must be >= 0, got -2"),  # (ran no round, as 0)
    ({"affine_max_residual_px": -1.0}, r"affine_max_residual_px must be >= 0, got -1.0"),  # (off, as 0)
    ({"tau_refs": (0.0, 2.5)}, r"tau_refs must hold times in \[0, 1\].*got \(0.0, 2.5\)"),
    ({"tau_refs": (-1.0,)}, r"tau_refs must hold times in \[0, 1\]"),
    ({"dither": (1e9, 0.7, 0.5, 0.5)}, r"dither must hold amplitudes in \[0, canvas_margin_px = 48\]"),
    ({"dither": (0.7, 0.7, 0.5, 20.0), "canvas_margin_px": 16, "search_range_px": 16.0},
     r"dither must hold amplitudes in \[0, canvas_margin_px = 16\]"),
])
def test_config_refuses_settings_the_solve_took_as_others(kwargs, message):
    """Accepted before, each did something else without a word: a negative number of rounds ran none (as 0), a
    negative affine_max_residual_px turned the affine output off (as 0), a reference time outside the window
    warped events past the canvas margin (whose bound on the flow keeps them on it only for times in [0, 1]),
    and a dither of 1e9 px put every event off the canvas (status "ok", zero flow). The bounds themselves hold."""
    with pytest.raises(ValueError, match=f"PatchFlowConfig.{message}"):
        PatchFlowConfig(**kwargs)
    c = PatchFlowConfig(search_refine_rounds=0, propagation_rounds=0, affine_max_residual_px=0.0,
                        tau_refs=(0.0, 0.5, 1.0), dither=(48.0, 0.0, 0.5, 0.5))
    assert c.tau_refs == (0.0, 0.5, 1.0) and c.dither[0] == 48.0


@pytest.mark.parametrize("name, bound, why", [
    ("search_refine_rounds", 64, "each halves the step"),  # (ran for ever)
    ("propagation_rounds", 1000, "rounds over every patch"),  # (ran for ever)
    ("final_context_rings", 1000, "rings of patches"),  # (ran for ever)
    ("canvas_margin_px", 2048, "pixels of padding"),  # (numpy's "Maximum allowed dimension exceeded")
    ("search_steps", 101, "flows per axis of the search grid"),  # (a bare isfinite TypeError; 2**63: IndexError)
    ("min_events", 10 ** 12, "events: more than any window holds"),  # (a bare isfinite TypeError)
    ("search_max_events", 10 ** 12, "events"),  # (taken; the result file's attribute failed after the solve)
    ("propagation_max_events", 10 ** 12, "events"),
    ("search_min_events", 10 ** 12, "events"),
    ("min_pixels", 10 ** 12, "distinct pixels"),
    ("patch_size", 65536, "pixels: wider than any sensor"),
    ("refine_block_px", 65536, "pixels"),
    ("dither_seed", 2 ** 63 - 1, "the largest integer a result file's attribute holds"),
])
def test_config_integers_have_upper_bounds(name, bound, why, tmp_path):
    """An integer field of 10**30 (a typo) was taken: the search refinement, the propagation and the context
    rings looped for ever, a canvas margin was numpy's "Maximum allowed dimension exceeded", and others a bare
    numpy TypeError or the result file's attribute failing after the whole solve. The bound itself is taken."""
    import h5py

    for bad in (bound + 1, 10 ** 30):
        with pytest.raises(ValueError, match=rf"PatchFlowConfig.{name} must be at most {bound} \({why}"):
            PatchFlowConfig(**{name: bad})
    extra = {"search_range_px": 24.0} if name == "canvas_margin_px" else {}
    c = PatchFlowConfig(**{name: bound}, **extra)
    assert getattr(c, name) == bound
    with h5py.File(tmp_path / "attrs.h5", "w") as f:  # (what a result file records)
        for key, value in c.to_attrs().items():
            f.attrs[key] = value
        assert f.attrs[name] == bound


def test_config_tuple_and_float_fields_are_bounded_too():
    for kwargs, message in (
            ({"max_iter": (20, 20, 100001, 10)}, r"max_iter must be at most 100000 \(L-BFGS iterations"),
            ({"level_max_events": (4000, 10 ** 30, 0, 0)}, r"level_max_events must be at most 1000000000000"),
            ({"coarse_patch_sizes": (64, 10 ** 30)}, r"coarse_patch_sizes must be at most 65536"),
            ({"search_levels": (2, 2 ** 63)}, r"search_levels must be at most 9223372036854775807"),
            ({"propagation_rounds": 2 ** 63}, r"propagation_rounds must be at most 1000 \(rounds"),
            ({"ftol": 10 ** 30}, r"ftol must be at most 9223372036854775807"),  # (a bare isfinite TypeError)
            ({"dither_seed": -1}, r"dither_seed must be an integer >= 0"),  # (numpy's bare error in the solve)
    ):
        with pytest.raises(ValueError, match=f"PatchFlowConfig.{message}"):
            PatchFlowConfig(**kwargs)
    assert PatchFlowConfig(max_iter=(100000,) * 4, ftol=1e30).max_iter == (100000,) * 4


def test_config_search_levels_must_name_patch_levels():
    """An entry of search_levels that is no patch level (0, the global level, or past the final grid) was
    silently ignored: a user who asked for a searched level got none. Each entry must be 1 .. levels - 1."""
    for levels, bad in (((5,), [5]), ((2, 0), [0]), ((4,), [4]), ((-1, 3), [-1])):
        with pytest.raises(ValueError, match=rf"search_levels {re.escape(str(levels))} holds "
                                             rf"{re.escape(str(bad))}, not a patch level: with 2 coarse grid\(s\) "
                                             r"the patch levels are 1 \(the first, always searched\) to 3"):
            PatchFlowConfig(search_levels=levels)
    assert PatchFlowConfig(search_levels=(1, 2, 3)).search_levels == (1, 2, 3)
    with pytest.raises(ValueError, match=r"holds \[2\], not a patch level: with 0 coarse grid\(s\) the patch "
                                         r"levels are 1 .* to 1"):
        PatchFlowConfig(coarse_patch_sizes=(), level_scales=(0.25, 1.0), max_iter=(20, 10), level_max_events=(0, 0),
                        dither=(0.7, 0.7))
    PatchFlowConfig(coarse_patch_sizes=(), level_scales=(0.25, 1.0), max_iter=(20, 10), level_max_events=(0, 0),
                    dither=(0.7, 0.7), search_levels=())


@pytest.mark.parametrize("name, bad, message", [
    ("search_max_events", -5, "must be >= 0"),  # (taken as 0: every event scored)
    ("propagation_max_events", -1, "must be >= 0"),
    ("search_min_events", -3, "must be >= 0"),
    ("affine_max_loss_increase", -0.5, "must be >= 0"),
    ("min_improvement", -1.0, r"must be a fraction in \[0, 1\]"),  # (a loss above zero flow's was motion)
    ("min_improvement", 2.0, r"must be a fraction in \[0, 1\]"),  # (every window: no motion)
    ("search_min_gain", -1.0, r"must be a fraction in \[0, 1\]"),  # (patches switched to worse flows)
    ("refine_min_gain", -0.1, r"must be a fraction in \[0, 1\]"),
    ("border_extrapolation", "False", "must be True or False"),  # (a non-empty string: True)
])
def test_config_values_taken_as_something_else_are_refused(name, bad, message):
    """Each of these was accepted and meant something else in the solve: a negative event count all events or
    no minimum, a negative min_improvement a solution worse than zero flow reported as motion (one above 1: no
    motion for every window), a negative gain a switch to a flow that scores worse, the string "False" True."""
    with pytest.raises(ValueError, match=rf"PatchFlowConfig.{name} {message}, got {re.escape(repr(bad))}"):
        PatchFlowConfig(**{name: bad})
    edge = {"border_extrapolation": np.False_} if name == "border_extrapolation" else {name: type(bad)(0)}
    assert getattr(PatchFlowConfig(**edge), name) == list(edge.values())[0]


def test_patches_at_flow_bound_counts_either_component_per_window():
    rng = np.random.default_rng(3)
    f = rng.uniform(-40.0, 40.0, (3, 2, 4, 5))  # px per s
    t0, t1 = np.array([0.0, 1.0, 2.0]), np.array([0.5, 1.1, 2.2])  # px per window: f times 0.5, 0.1, 0.2
    f[0, 0, 1, 2] = 20.0  # 10 px per window: at a 10 px bound (u)
    f[0, 1, 3, 4] = -25.0  # -12.5: beyond it (v)
    f[2, 1, 0, 0] = 50.0 - 0.001  # 9.9998 px: within 1e-3 of it
    f[1] = np.nan  # a flagged window's fill
    naive = [sum(max(abs(f[k, 0, i, j]), abs(f[k, 1, i, j])) * (t1[k] - t0[k]) >= 10.0 - 1e-3
                 for i in range(4) for j in range(5)) for k in range(3)]
    got = patches_at_flow_bound(f.astype(np.float32), t0, t1, 10.0)
    assert got.tolist() == naive and got[1] == 0 and got[0] >= 2 and got[2] >= 1
    with pytest.raises(ValueError, match=r"must be \(K, 2, gh, gw\), got shape \(3, 4, 5\)"):
        patches_at_flow_bound(f[:, 0], t0, t1, 10.0)
    with pytest.raises(ValueError, match=r"one time per window \(3\), got \(2,\)"):
        patches_at_flow_bound(f, t0[:2], t1[:2], 10.0)


def test_a_flow_past_the_bound_is_clipped_to_it_and_counted():
    """A translation of 8 px per window under a 6 px bound: the solver clips it at the bound, and
    :func:`patches_at_flow_bound` finds those patches (the 8 px flow itself is not reachable)."""
    win = make_window("translation", SHAPE, flow=(8.0, -1.0), max_events=20000, seed=2)
    c = PatchFlowConfig(canvas_margin_px=6, search_range_px=4.0)
    r = PatchFlowSolver(SHAPE, c).solve(win.events, win.t0_s, win.t1_s)
    assert r.status == "ok"
    per_window = r.patch_flow_px_per_s * (win.t1_s - win.t0_s)
    assert np.abs(per_window).max() <= 6 + 1e-3
    at = patches_at_flow_bound(r.patch_flow_px_per_s[None], [win.t0_s], [win.t1_s], 6.0)
    assert at[0] > per_window[0].size // 2  # most patches pressed against it
    wide = PatchFlowSolver(SHAPE).solve(win.events, win.t0_s, win.t1_s)
    assert patches_at_flow_bound(wide.patch_flow_px_per_s[None], [win.t0_s], [win.t1_s], 48.0)[0] == 0


def test_config_attrs_are_plain():
    attrs = PatchFlowConfig().to_attrs()
    assert attrs["patch_size"] == 16 and isinstance(attrs["level_scales"], list)


def test_patch_scores_sum_to_the_middle_reference_loss():
    rng = np.random.default_rng(1)
    n, shape = 400, (30, 40)
    x, y = rng.uniform(2, 37, n), rng.uniform(2, 27, n)
    tau = rng.uniform(0, 1, n)
    pol = rng.integers(0, 2, n)
    u, v = rng.normal(0, 2, (3, n)), rng.normal(0, 2, (3, n))
    owner = rng.integers(0, 5, n)
    scores = patch_scores(x, y, tau, pol, u, v, owner, 5, shape, 0.02)
    for k in range(3):
        s1, t_img = timestamp_images(x, y, tau, pol, u[k], v[k], 0.5, shape, eps=0.02)
        # each touched cell's T^2 is shared out exactly among the events that reached it
        np.testing.assert_allclose(scores[k].sum(), (t_img[s1 > 0] ** 2).sum(), rtol=1e-12)
        # a patch's score depends on its own events only where cells are not shared: the score of
        # patch 0 with its events alone equals its score in the full set when the others are far away
    far = owner != 0
    x2 = np.where(far, x + 100.0, x)
    alone = patch_scores(x[~far], y[~far], tau[~far], pol[~far], u[:, ~far], v[:, ~far], owner[~far], 5,
                         (30, 200), 0.02)
    mixed = patch_scores(x2, y, tau, pol, u, v, owner, 5, (30, 200), 0.02)
    np.testing.assert_allclose(alone[:, 0], mixed[:, 0], rtol=1e-12)

    # what the kernels would index their buffers with unchecked is refused, by all three (a channel or an
    # owner of 10**8 was a segfault; a shorter tau, garbage scores)
    flows = np.zeros((2, 2))
    calls = {"patch": lambda *a: patch_scores(*a[:4], u, v, a[4], 5, shape, 0.02),
             "constant": lambda *a: constant_patch_scores(*a[:4], flows, a[4], 5, shape, 0.02),
             "affine": lambda *a: affine_patch_scores(*a[:4], u[0], v[0], u, v, [0.0, 1.0], 1.0, a[4], 5, shape,
                                                      0.02)}
    for name, call in calls.items():
        assert np.all(np.isfinite(call(x, y, tau, pol, owner))), name
        for args, message in (((x, y, tau, np.full(n, 10**8), owner), "pol must hold channel indices 0 or 1"),
                              ((x, y, tau, -np.ones(n, int), owner), "pol must hold channel indices 0 or 1"),
                              ((x, y, tau, pol, np.full(n, 10**9)), r"owner must be patch indices in \[0, 5\)"),
                              ((x, y, tau, pol, owner[:-1]), "one length"),
                              ((x, y, tau[:-1], pol, owner), "one length"),
                              ((np.full(n, np.nan), y, tau, pol, owner), "must be finite")):
            with pytest.raises(ValueError, match=message):
                call(*args)


@pytest.mark.parametrize("model", ["constant", "bilinear"])
def test_patch_model_vjp_is_the_transpose(model):
    rng = np.random.default_rng(2)
    grid = PatchGrid((50, 70), 16, model)
    gh, gw = grid.grid_shape
    x, y = rng.uniform(-0.5, 69.5, 300), rng.uniform(-0.5, 49.5, 300)
    sampler = grid.sampler(x, y)
    params = rng.normal(size=(2, gh, gw))
    gu, gv = rng.normal(size=300), rng.normal(size=300)
    u, v = sampler.flow(params)
    lhs = float(gu @ u + gv @ v)
    rhs = float((sampler.vjp(gu, gv) * params.reshape(2, -1)).sum())
    assert lhs == pytest.approx(rhs, rel=1e-12)
    if model == "constant":  # every event takes its own patch's flow
        px = np.clip(np.floor(x / 16).astype(int), 0, gw - 1)
        py = np.clip(np.floor(y / 16).astype(int), 0, gh - 1)
        np.testing.assert_array_equal(u, params[0, py, px])
    dense = grid.dense(params)
    assert dense.shape == (2, 50, 70)
    np.testing.assert_allclose(dense[:, 20, 33], [f[0] for f in grid.sampler([33.0], [20.0]).flow(params)])


@pytest.mark.parametrize("model", ["constant", "bilinear"])
def test_patch_sampler_points_of_two_shapes_are_refused(model):
    """The bilinear kernel read y[i] for every x[i]: a shorter y was read past its end (whatever lay in memory
    there gave the flow), and the constant model broadcast a scalar y. 2-D points are taken flat by both
    models (the constant one made a sampler whose flow was a numba TypingError)."""
    grid = PatchGrid((40, 50), 8, model)
    with pytest.raises(ValueError, match=r"x and y must have one shape, got \(10,\) and \(1,\)"):
        grid.sampler(np.arange(10.0), np.array([3.0]))
    with pytest.raises(ValueError, match=r"x and y must have one shape, got \(10,\) and \(\)"):
        grid.sampler(np.arange(10.0), 3.0)
    yy, xx = np.mgrid[0:6, 0:7] * 6.5
    params = np.random.default_rng(0).normal(size=(2,) + grid.grid_shape)
    u, v = grid.sampler(xx, yy).flow(params)
    u1, v1 = grid.sampler(xx.ravel(), yy.ravel()).flow(params)
    assert u.shape == (42,)
    np.testing.assert_array_equal(u, u1)
    np.testing.assert_array_equal(v, v1)


@pytest.mark.parametrize("model", ["constant", "bilinear"])
def test_patch_sampler_vjp_needs_one_gradient_per_point(model):
    """The scatter kernel read grad_u[i] and grad_v[i] for every point without bounds checks: shorter
    gradients were read past their end (a gradient of whatever lay in memory), a longer one cut short."""
    sampler = PatchGrid((40, 50), 8, model).sampler(np.linspace(0, 49, 10), np.linspace(0, 39, 10))
    for gu, gv, shapes in ((np.ones(3), np.ones(10), r"\(3,\) and \(10,\)"),
                           (np.ones(10), np.ones(12), r"\(10,\) and \(12,\)"),
                           (1.0, np.ones(10), r"\(\) and \(10,\)")):
        with pytest.raises(ValueError, match=rf"one value per point \(10\), got {shapes}"):
            sampler.vjp(gu, gv)
    assert sampler.vjp(np.ones(10), np.zeros(10))[0].sum() == pytest.approx(10.0)


def test_patch_grid_keeps_its_patch_size_as_a_float():
    """A 0-d array for patch_size passed the check and was kept: the grid was then unhashable, and dense()
    (its pixel sampler is cached per grid) raised "unhashable type: 'numpy.ndarray'"."""
    params = np.random.default_rng(1).normal(size=(2, 3, 4))
    want = PatchGrid((40, 50), 16.0, "bilinear").dense(params)
    for size in (np.array(16.0), np.int64(16), 16):
        grid = PatchGrid((40, 50), size, "bilinear")
        assert type(grid.patch_size) is float and grid.patch_size == 16.0
        np.testing.assert_array_equal(grid.dense(params), want)


def test_bilinear_model_interpolates_between_centres():
    grid = PatchGrid((32, 32), 16, "bilinear")
    params = np.zeros((2, 2, 2))
    params[0, :, 1] = 1.0  # right column of patches moves by 1
    u, _ = grid.sampler(np.array([7.5, 15.5, 23.5]), np.array([7.5, 7.5, 7.5])).flow(params)
    np.testing.assert_allclose(u, [0.0, 0.5, 1.0])


def test_real_recording_lowers_the_loss_and_sharpens(solver):
    events = load_npz(DATA, sensor_size=SHAPE)
    t_start = float(events.t[0])
    contrast = []
    for k in range(0, 60, 6):  # ten of the 30 ms windows spread over the recording
        t0, t1 = t_start + 0.03 * k, t_start + 0.03 * (k + 1)
        window = events.slice_time(t0, t1)
        result = solver.solve(window, t0, t1)
        assert result.status == "ok"
        assert result.loss_after < result.loss_before
        tau = (window.t - t0) / (t1 - t0)
        iy, ix = window.y.astype(int), window.x.astype(int)
        u = result.flow_px_per_s[0, iy, ix] * (t1 - t0)
        v = result.flow_px_per_s[1, iy, ix] * (t1 - t0)
        # contrast of the Gaussian-smoothed image of warped events (sigma 1 px, as usual in CMax):
        # unsmoothed, integer-coordinate events at zero flow are artificially peaked
        before = gaussian_filter(iwe(window.x, window.y, tau, 0 * u, 0 * v, 0.5, SHAPE), 1.0)
        after = gaussian_filter(iwe(window.x, window.y, tau, u, v, 0.5, SHAPE), 1.0)
        contrast.append(after.var() / before.var())
    # measured over all 79 windows: loss lower on 76 (by 9-21 %; on three the solution gains under
    # min_improvement and is reported as no motion), smoothed contrast higher on 70 of 79, never lower
    # than 0.984 of the zero-flow contrast (after the speed work: 71 of 79, 0.980; before it: loss lower on
    # all 79 by 5-21 %, contrast higher on 75, never below 0.978)
    assert min(contrast) > 0.98
    assert np.median(contrast) > 1.0


def test_constant_patch_scores_equal_patch_scores_of_constant_fields():
    rng = np.random.default_rng(4)
    n, shape = 500, (30, 40)
    x, y = rng.uniform(-1, 41, n), rng.uniform(-1, 31, n)
    tau, pol, owner = rng.uniform(0, 1, n), rng.integers(0, 2, n), rng.integers(0, 6, n)
    flows = rng.normal(0, 3, (5, 2))
    ones = np.ones(n)
    expected = patch_scores(x, y, tau, pol, flows[:, :1] * ones, flows[:, 1:] * ones, owner, 6, shape, 0.05)
    got = constant_patch_scores(x, y, tau, pol, flows, owner, 6, shape, 0.05)
    np.testing.assert_array_equal(got, expected)
    assert got.shape == (5, 6) and np.all(got.sum(axis=1) > 0)
    with pytest.raises(ValueError, match="flows must be"):
        constant_patch_scores(x, y, tau, pol, np.zeros((2, 3)), owner, 6, shape, 0.05)


def test_affine_patch_scores_equal_patch_scores_of_the_family():
    rng = np.random.default_rng(5)
    n, shape = 400, (30, 40)
    x, y = rng.uniform(-1, 41, n), rng.uniform(-1, 31, n)
    tau, pol, owner = rng.uniform(0, 1, n), rng.integers(0, 2, n), rng.integers(0, 4, n)
    bu, bv = rng.normal(0, 1, n), rng.normal(0, 1, n)
    du, dv = rng.normal(0, 2, (3, n)), rng.normal(0, 2, (3, n))
    coefs = np.array([0.0, 0.5, 2.0])
    got = affine_patch_scores(x, y, tau, pol, bu, bv, du, dv, coefs, 0.5, owner, 4, shape, 0.05)
    assert got.shape == (3, 3, 4)
    for d in range(3):
        u = (bu[None] + coefs[:, None] * du[d][None]) * 0.5
        v = (bv[None] + coefs[:, None] * dv[d][None]) * 0.5
        np.testing.assert_array_equal(got[d], patch_scores(x, y, tau, pol, u, v, owner, 4, shape, 0.05))
    with pytest.raises(ValueError, match="dir_u"):
        affine_patch_scores(x, y, tau, pol, bu, bv, du[:, :10], dv, coefs, 0.5, owner, 4, shape, 0.05)


@pytest.mark.parametrize("shape,size", [((260, 346), 16.0), ((50, 70), 32.0), ((20, 20), 64.0)])
def test_bilinear_sampler_matches_its_numpy_definition(shape, size):
    rng = np.random.default_rng(6)
    grid = PatchGrid(shape, size, "bilinear")
    gh, gw = grid.grid_shape
    x = np.concatenate([rng.uniform(-3, shape[1] + 3, 500), [0.0, shape[1] - 1.0]])
    y = np.concatenate([rng.uniform(-3, shape[0] + 3, 500), [shape[0] - 1.0, 0.0]])
    x0, x1, fx = grid._axis_weights(x, gw)
    y0, y1, fy = grid._axis_weights(y, gh)
    sampler = grid.sampler(x, y)
    np.testing.assert_array_equal(sampler.idx, np.stack([y0 * gw + x0, y0 * gw + x1, y1 * gw + x0, y1 * gw + x1], 1))
    expected = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    np.testing.assert_array_equal(sampler.wts, expected)
    np.testing.assert_allclose(sampler.wts.sum(axis=1), 1.0)


def test_final_level_moves_only_the_patches_at_motion_boundaries(windows):
    win = windows["piecewise"]
    ev = win.events
    solver = PatchFlowSolver(SHAPE)
    grid = PatchGrid(SHAPE, 16.0, "bilinear")
    tau = (ev.t - win.t0_s) / (win.t1_s - win.t0_s)
    pol = (ev.p <= 0).astype(np.int64)
    level = solver._make_level(grid, 1.0, ev.x.astype(np.float64), ev.y.astype(np.float64), tau, pol, None)
    level.index = 3
    gh, gw = grid.grid_shape
    # a field with one vertical motion boundary between patch columns 9 and 10
    params = np.zeros((2, gh, gw))
    params[:, :, :10] = np.array([8.0, -5.0])[:, None, None]
    params[:, :, 10:] = np.array([-6.0, 4.0])[:, None, None]
    out, iterations = solver._minimize_boundaries(level, params, [0])
    moved = np.any(out != params, axis=0)
    assert iterations > 0 and moved.any()
    # active: columns 9 and 10 (the boundary) and their neighbours 8 and 11; nothing else moves
    assert not moved[:, :8].any() and not moved[:, 12:].any()
    assert moved[:, 9:11].any()
    # a smooth field has no boundary: nothing to do
    smooth, iterations = solver._minimize_boundaries(level, np.broadcast_to(params[:, :, :1], params.shape).copy(), [0])
    assert iterations == 0 and np.all(smooth == params[:, :, :1])


def test_boundary_refinement_changes_only_the_dense_output_and_helps(windows):
    # seed 3, measured: piecewise 6.1 -> 4.9 %, object 7.6 -> 5.7 % with the refinement (blocks of 8 px)
    for scene in ("piecewise", "object"):
        win = windows[scene]
        on = PatchFlowSolver(SHAPE).solve(win.events, win.t0_s, win.t1_s)
        off = PatchFlowSolver(SHAPE, PatchFlowConfig(refine_block_px=0)).solve(win.events, win.t0_s, win.t1_s)
        np.testing.assert_array_equal(on.patch_flow_px_per_s, off.patch_flow_px_per_s)
        assert on.loss_after == off.loss_after
        assert relative_aee(on, win) < relative_aee(off, win) - 0.005
        # blocks changed only where the four patch centres around them differ (near the boundary)
        changed = np.any(on.flow_px_per_s != off.flow_px_per_s, axis=0)
        assert changed.any() and changed.mean() < 0.2
    # a smooth field (one translation) is not refined
    win = windows["translation"]
    on = PatchFlowSolver(SHAPE).solve(win.events, win.t0_s, win.t1_s)
    off = PatchFlowSolver(SHAPE, PatchFlowConfig(refine_block_px=0)).solve(win.events, win.t0_s, win.t1_s)
    np.testing.assert_array_equal(on.flow_px_per_s, off.flow_px_per_s)
    with pytest.raises(ValueError, match="refine_block_px"):
        PatchFlowConfig(refine_block_px=-1)
    from cmax.patch_flow import _refine_block

    # the block never straddles a row or column of patch centres: a divisor of half the patch size
    assert _refine_block(PatchFlowConfig()) == 8
    assert _refine_block(PatchFlowConfig(patch_size=8)) == 4
    assert _refine_block(PatchFlowConfig(patch_size=24)) == 4
    assert _refine_block(PatchFlowConfig(patch_size=15)) == 0
    assert _refine_block(PatchFlowConfig(refine_block_px=0)) == 0


def test_border_extrapolation_of_the_dense_field():
    from cmax.patch_flow import _dense_extrapolated, _field_on

    rng = np.random.default_rng(0)
    for size in (16.0, 32.0):
        grid = PatchGrid(SHAPE, size, "bilinear")
        gh, gw = grid.grid_shape
        ys, xs = np.arange(SHAPE[0], dtype=float), np.arange(SHAPE[1], dtype=float)
        cy = (np.arange(gh) + 0.5) * size - 0.5
        cx = (np.arange(gw) + 0.5) * size - 0.5
        # a linear field (a rotation) is reproduced exactly up to the image border
        lin = np.stack([-0.08 * (cy[:, None] - 130.0) + 0.0 * cx, 0.08 * (cx[None, :] - 172.5) + 0.0 * cy[:, None]])
        yy, xx = np.meshgrid(ys, xs, indexing="ij")
        want = np.stack([-0.08 * (yy - 130.0), 0.08 * (xx - 172.5)])
        np.testing.assert_allclose(_dense_extrapolated(grid, lin), want, atol=1e-12)
        np.testing.assert_allclose(_field_on(grid, lin, ys, xs), want, atol=1e-12)
        # between the outermost centres it is the clamped model; noise (slopes of both signs) is held
        noise = rng.normal(size=(2, gh, gw))
        dense = _dense_extrapolated(grid, noise)
        np.testing.assert_allclose(dense, _field_on(grid, noise, ys, xs), atol=1e-12)
        plain = grid.dense(noise)
        inside = (slice(None), slice(int(np.ceil(cy[0])), int(cy[-1]) + 1), slice(int(np.ceil(cx[0])), int(cx[-1]) + 1))
        np.testing.assert_allclose(dense[inside], plain[inside], atol=1e-12)
        zig = np.zeros((2, gh, gw))
        zig[:, :, ::2] = 1.0  # the outermost slopes disagree in sign: nothing is extrapolated
        zig[:, ::2, :] += 1.0
        np.testing.assert_allclose(_dense_extrapolated(grid, zig), grid.dense(zig), atol=1e-12)


def test_affine_output_where_the_patch_flows_are_affine(windows):
    # seed 3, measured: rotation 6.3 -> 4.8 % (translation 1.1 -> 1.0 %) with the affine dense output;
    # the piecewise scene's patch flows are not affine: its output is unchanged
    for scene, gain in (("rotation", 0.01), ("translation", 0.0), ("piecewise", None)):
        win = windows[scene]
        on = PatchFlowSolver(SHAPE).solve(win.events, win.t0_s, win.t1_s)
        off = PatchFlowSolver(SHAPE, PatchFlowConfig(affine_max_residual_px=0.0)).solve(win.events, win.t0_s,
                                                                                          win.t1_s)
        np.testing.assert_array_equal(on.patch_flow_px_per_s, off.patch_flow_px_per_s)
        if gain is None:
            np.testing.assert_array_equal(on.flow_px_per_s, off.flow_px_per_s)
            continue
        assert relative_aee(on, win) < relative_aee(off, win) - gain
        # an affine field: constant second differences
        f = on.flow_px_per_s.astype(np.float64)
        assert np.abs(np.diff(f, 2, axis=2)).max() < 1e-3 and np.abs(np.diff(f, 2, axis=1)).max() < 1e-3


@pytest.mark.parametrize("shape", [(2, 9, 11), (2, 1, 5), (2, 5, 1), (2, 1, 1), (3, 4, 6)])
def test_solver_smoothness_kernel_equals_charbonnier_smoothness(shape):
    from cmax.patch_flow import _smoothness_into
    from cmax.smoothness import charbonnier_smoothness

    rng = np.random.default_rng(5)
    field = rng.normal(scale=3.0, size=shape)
    start = rng.normal(size=shape)
    grad = start.copy()
    value = _smoothness_into(field, 0.05, 0.003 / 99, grad)
    expected, expected_grad = charbonnier_smoothness(field, 0.05, 0.003 / 99)
    assert value == pytest.approx(expected, rel=1e-13, abs=1e-300)
    np.testing.assert_allclose(grad, start + expected_grad, rtol=0, atol=1e-14)


def test_zero_motion_with_sub_pixel_coordinates_gives_zero_flow(windows):
    """Rectified events are not on integer pixel centres, where zero flow is a strict minimum of the loss:
    on the static scene with each event moved by up to 0.5 px, the solution of seed 0 lowers the loss by
    6.7 % with a spurious ~13 px flow that blurs the image. min_sharpening reports no motion instead."""
    win = make_window("static", SHAPE, max_events=30000, seed=0)
    e = win.events
    rng = np.random.default_rng(0)
    sub = from_arrays(e.x + rng.uniform(-0.5, 0.5, e.x.shape).astype(np.float32),
                      e.y + rng.uniform(-0.5, 0.5, e.y.shape).astype(np.float32), e.t, e.p, sensor_size=SHAPE)
    result = PatchFlowSolver(SHAPE).solve(sub, win.t0_s, win.t1_s)
    assert result.status == "ok"
    assert np.abs(result.flow_px_per_s).max() * (win.t1_s - win.t0_s) < 0.05
    off = PatchFlowSolver(SHAPE, PatchFlowConfig(min_sharpening=0.0)).solve(sub, win.t0_s, win.t1_s)
    assert np.abs(off.flow_px_per_s).max() * (win.t1_s - win.t0_s) > 5.0  # the check is what removes it
    # a moving scene sharpens by far more than the threshold, so its solution is kept
    moving = windows["translation"]
    kept = PatchFlowSolver(SHAPE).solve(moving.events, moving.t0_s, moving.t1_s)
    assert relative_aee(kept, moving) <= 0.05


def test_sharpening_ratio_equals_the_half_resolution_image_of_warped_events():
    from cmax.patch_flow import _sharpening

    rng = np.random.default_rng(9)
    n, h, w = 3000, 31, 40
    x, y = rng.uniform(-2, w + 1, n), rng.uniform(-2, h + 1, n)
    tau, u, v = rng.uniform(0, 1, n), rng.normal(0, 4, n), rng.normal(0, 4, n)
    half = ((h + 1) // 2, (w + 1) // 2)
    xs, ys = (x + 0.5) / 2 - 0.5, (y + 0.5) / 2 - 0.5
    want = iwe(xs, ys, tau, u / 2, v / 2, 0.5, half).var() / iwe(xs, ys, tau, 0 * u, 0 * v, 0.5, half).var()
    assert _sharpening(x, y, tau, u, v, h, w) == pytest.approx(want, rel=1e-10)
    with pytest.raises(ValueError, match="min_sharpening"):
        PatchFlowConfig(min_sharpening=-1.0)


def test_patch_index_takes_points_beyond_the_grid_to_the_nearest_patch():
    """Rectified events reach half a pixel past the border (and raw ones sit on it): each point's patch is
    the one whose square holds it, clipped to the grid (a negative index once failed the 6-DoF start)."""
    grid = PatchGrid((40, 50), 16)  # 3 x 4 patches, the last row and column partial
    x = np.array([-0.5, 0.0, 15.99, 16.0, 49.0, 49.4, 70.0])
    y = np.array([-0.4, 0.0, 0.0, 16.0, 39.0, 39.4, -3.0])
    np.testing.assert_array_equal(grid.patch_index(x, y), [0, 0, 0, 5, 11, 11, 3])
    # against a naive loop over the patches' squares for points inside the image
    rng = np.random.default_rng(0)
    px, py = rng.uniform(0, 49, 200), rng.uniform(0, 39, 200)
    naive = [next(i * 4 + j for i in range(3) for j in range(4)
                  if 16 * i <= b < 16 * (i + 1) and 16 * j <= a < 16 * (j + 1)) for a, b in zip(px, py, strict=True)]
    np.testing.assert_array_equal(grid.patch_index(px, py), naive)


def test_a_sensor_size_that_is_not_two_whole_numbers_is_refused():
    """(60.7, 80) was truncated to a 60 x 80 solver (and a third entry ignored)."""
    for size in ((60.7, 80), (60, 80, 3), (0, 80), (float("nan"), 80)):
        with pytest.raises(ValueError, match="sensor size must be positive: two whole numbers"):
            PatchFlowSolver(size)
    assert PatchFlowSolver((60.0, np.int64(80))).shape == (60, 80)


def test_events_that_are_not_events_are_named():
    """An (N, 4) array passed as the window was an AttributeError ('no attribute sensor_size')."""
    with pytest.raises(TypeError, match="events must be a cmax.events.Events, got ndarray"):
        PatchFlowSolver((6, 8)).solve(np.zeros((5, 4)), 0.0, 1.0)


def test_patch_grid_refuses_a_shape_or_patch_size_that_is_none():
    """A patch_size of 1e-9 asked for 10**10 x 10**10 patches (a MemoryError or a hang), True was 1 px, "16" a raw
    comparison error; a shape of 10.5 rows a grid for 11 whose dense field would not reshape."""
    for bad in (1e-9, 0.5, 0, -16, np.inf, np.nan):
        with pytest.raises(ValueError, match=f"patch_size must be a finite number of pixels >= 1, got {bad!r}"):
            PatchGrid((40, 50), bad)
    for bad in (True, "16", None):
        with pytest.raises(TypeError, match="patch_size must be a real number"):
            PatchGrid((40, 50), bad)
    for bad in ((10.5, 50), (0, 50), (40,), 40, "40x50", (40, 50, 1), (True, 50)):
        with pytest.raises(ValueError, match=r"shape must be \(H, W\), two positive whole numbers, got "):
            PatchGrid(bad, 16)
    grid = PatchGrid(np.array([40, 50]), 16)  # an array serves, kept as a tuple of ints (hashable)
    assert grid.shape == (40, 50) and grid.grid_shape == (3, 4) and grid == PatchGrid((40, 50), 16.0)
    assert grid.dense(np.ones((2, 3, 4))).shape == (2, 40, 50)
    assert PatchGrid((40, 50), 1).grid_shape == (40, 50)


def _with_hot_pixel(win, share, seed=0):
    """``win``'s events plus a pixel none of them is on firing at random times, ``share`` of the result's events."""
    e = win.events
    h, w = e.sensor_size
    taken = np.zeros(h * w, bool)
    taken[e.y.astype(np.int64) * w + e.x.astype(np.int64)] = True
    pixel = int(np.flatnonzero(~taken)[0])
    n = int(round(len(e) * share / (1 - share)))
    t = np.concatenate([e.t, np.random.default_rng(seed).uniform(win.t0_s, win.t1_s, n)])
    order = np.argsort(t, kind="stable")
    x = np.concatenate([e.x, np.full(n, pixel % w, np.float32)])[order]
    y = np.concatenate([e.y, np.full(n, pixel // w, np.float32)])[order]
    p = np.concatenate([e.p, np.ones(n, np.int8)])[order]
    return from_arrays(x, y, t[order], p, sensor_size=(h, w))


def test_a_hot_pixel_does_not_hide_the_motion():
    """A pixel firing regardless of the scene dominated the loss: with 10 % of the window's events on it the
    solver returned zero flow ("ok": no motion explained the events better). Its events are dropped first
    (``hot_pixel_factor``), so the window's flow is that of the window without it."""
    win = make_window("translation", SHAPE, flow=(3.0, -1.0), max_events=15000, seed=2)
    clean = PatchFlowSolver(SHAPE).solve(win.events, win.t0_s, win.t1_s)
    assert np.median(clean.flow_px_per_s[0]) * (win.t1_s - win.t0_s) > 2.0
    hot = _with_hot_pixel(win, 0.1)
    result = PatchFlowSolver(SHAPE).solve(hot, win.t0_s, win.t1_s)
    assert result.status == "ok" and result.num_events == len(hot)
    np.testing.assert_array_equal(result.flow_px_per_s, clean.flow_px_per_s)
    off = PatchFlowSolver(SHAPE, PatchFlowConfig(hot_pixel_factor=0.0)).solve(hot, win.t0_s, win.t1_s)
    assert np.all(off.flow_px_per_s == 0)  # what the filter prevents
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="hot_pixel_factor"):
            PatchFlowConfig(hot_pixel_factor=bad)


def test_a_window_on_exactly_min_pixels_pixels_is_solved():
    """``min_pixels``: at least that many distinct pixels; a window on exactly that many is solved."""
    xs = np.repeat([3.0, 9.0, 15.0, 21.0, 27.0], 4)
    ev = from_arrays(xs, np.full(xs.size, 20.0), np.linspace(0.001, 0.009, xs.size), np.tile([1, -1], 10),
                     sensor_size=SHAPE)
    for min_pixels, status in ((5, "ok"), (6, "too_few_pixels")):
        solver = PatchFlowSolver(SHAPE, PatchFlowConfig(min_events=2, min_pixels=min_pixels))
        assert solver.solve(ev, 0.0, 0.01).status == status


def test_a_boundary_block_switches_only_for_its_gain(windows):
    """``refine_min_gain``: a block takes a patch centre's flow only where that lowers its score by that fraction;
    at 1 (a score below zero) no block switches and the dense field is the unrefined one."""
    win = windows["piecewise"]
    off = PatchFlowSolver(SHAPE, PatchFlowConfig(refine_block_px=0)).solve(win.events, win.t0_s, win.t1_s)
    full = PatchFlowSolver(SHAPE, PatchFlowConfig(refine_min_gain=1.0)).solve(win.events, win.t0_s, win.t1_s)
    np.testing.assert_array_equal(full.flow_px_per_s, off.flow_px_per_s)
    some = PatchFlowSolver(SHAPE, PatchFlowConfig(refine_min_gain=0.0)).solve(win.events, win.t0_s, win.t1_s)
    assert np.any(some.flow_px_per_s != off.flow_px_per_s)
