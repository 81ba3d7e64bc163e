"""Temporal smoothing of the egomotion solvers' per-window linear velocities (a sequence-level option).

Each window is solved on its own events, so the translation direction of a window with little
parallax is noisy (a few degrees indoors, where a window moves the camera by 1-5 cm). The camera's
velocity changes slowly against the window spacing (0.125 s at dt = 4 frames of 32 Hz), so a weighted
mean over neighbouring windows has less noise than any one of them:

    v_smooth(k) = sum_j g(t_j - t_k) v(j) / sum_j g(t_j - t_k),   g(d) = exp(-d^2 / (2 sigma^2)),

over the windows ``j`` whose status is ``ok`` and whose velocity is finite, within 3 sigma of window
``k``'s centre ``t_k``. Monocular velocities (unit directions) are renormalised to unit length. Only
the ``ok`` windows change; the angular velocity is left alone (it changes faster: smoothing it raised
ARRE in the measurements of ``benchmarks/README.md``), and so are the dense flow and the depth (each
window's own solve).

:func:`smooth_result_velocities` applies it to a result file (``cmax solve --smooth-velocity SIGMA``):
``linear_velocity`` becomes the smoothed one, and the solver's own per-window velocities are kept as
``linear_velocity_per_window`` (a second call smooths those again, not the smoothed ones), and the
sigma in the attribute ``post_processing``, which a ``--resume`` of the run does not compare.

**Refined from the mean** (``refine``; ``cmax solve --smooth-velocity SIGMA --smooth-refine``, the stereo
method): the mean is then only a start. Each ``ok`` window's motion is refined again on its own timestamp
loss, its matched depth held fixed, from its own rotation and its neighbours' mean velocity
(:meth:`cmax.stereo.StereoEgomotionSolver.refine_window`), and the answer is kept where its loss is at most
``max_loss_increase`` (2 %) above the window's own solution's. Each window's motion is then again a minimum
of its own loss, and its flow is that motion's, but the neighbours choose which of the loss's nearly
equal minima (the direction is poorly determined by one window) it ends in. The rotation, the loss and the
flow of the refined windows change too; the solver's own are kept as ``angular_velocity_per_window`` and
``loss_after_per_window`` (the flow is overwritten), and ``smoothing_refined`` (K,) says which windows took
the refined motion (1), kept their own (0) or were not ``ok`` (-1). Applying it again with the same
settings (a resume) changes nothing. Measured on the 12 stereo cases of
``benchmarks/stereo_depth.py`` (``benchmarks/README.md``): better than each window's own answer in all 12.
"""

from __future__ import annotations

import os
import pickle
import signal
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import interrupts
from ._arrays import flag
from .driver import POST_PROCESSING_KEY
from .events import _number
from .result_file import read_result, update_result

__all__ = ["LOSS_RAW_KEY", "RAW_KEY", "REFINED_KEY", "ROTATION_RAW_KEY", "smooth_result_velocities",
           "smooth_velocities"]

RAW_KEY = "linear_velocity_per_window"
"""Result-file key of the solver's own per-window linear velocities, beside the smoothed ones."""

ROTATION_RAW_KEY = "angular_velocity_per_window"
"""With ``refine``: the solver's own per-window angular velocities (the refinement changes them)."""

LOSS_RAW_KEY = "loss_after_per_window"
"""With ``refine``: the solver's own per-window ``loss_after``."""

REFINED_KEY = "smoothing_refined"
"""With ``refine``: per window 1 (the refined motion kept), 0 (its own kept) or -1 (not ``ok``)."""


def smooth_velocities(t_s, velocity, ok, sigma_s: float, *, unit: bool = False) -> np.ndarray:
    """Gaussian-weighted means (module docstring) of ``velocity`` (K, 3) over the windows centred at
    ``t_s`` (K,) seconds; ``ok`` (K,) bool selects the windows that take part and change; ``unit``: the
    means renormalised to unit length (monocular directions). Returns a new (K, 3) float64 array.

    ``ok`` holds bools (or 0 / 1): 0.5 or NaN, or the string "False", were taken as True. Complex ``t_s`` or
    ``velocity`` are a ValueError (their imaginary parts were dropped)."""
    raw = {"t_s": np.asarray(t_s), "velocity": np.asarray(velocity), "ok": np.asarray(ok)}
    for name, a in raw.items():
        if a.dtype.kind not in ("biuf" if name == "ok" else "iuf"):
            raise ValueError(f"{name} must hold {'bools' if name == 'ok' else 'real numbers'}, got {a.dtype} values")
    if raw["ok"].dtype != np.bool_ and not np.all((raw["ok"] == 0) | (raw["ok"] == 1)):
        raise ValueError(f"ok must hold bools (or 0 / 1), got values {np.unique(raw['ok'])[:6].tolist()}")
    t = raw["t_s"].astype(np.float64).reshape(-1)
    v = raw["velocity"].astype(np.float64)
    ok = raw["ok"].astype(bool).reshape(-1)
    if v.shape != (t.size, 3) or ok.shape != t.shape:
        raise ValueError(f"need t_s (K,), velocity (K, 3) and ok (K,), got {t.shape}, {v.shape}, {ok.shape}")
    sigma = _number(sigma_s, "sigma_s")  # (a string or None reached numpy's isfinite)
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma_s must be a positive number of seconds, got {sigma_s}")
    sigma_s = sigma
    flag("unit", unit, ValueError)  # (the text "False" renormalised metric velocities to unit length)
    use = ok & np.all(np.isfinite(v), axis=1) & np.isfinite(t)
    out = v.copy()
    idx = np.flatnonzero(use)
    for k in idx:
        d = t[idx] - t[k]
        near = np.abs(d) <= 3.0 * sigma_s
        w = np.exp(-0.5 * (d[near] / sigma_s) ** 2)
        mean = w @ v[idx[near]] / w.sum()
        if unit:
            norm = np.linalg.norm(mean)
            mean = mean / norm if norm > 0 else v[k]
        out[k] = mean
    return out


_WORKER_REFINE = None


def _init_refine_worker(pickled: bytes) -> None:
    # unpickled here, so that the worker opens its own files (an HDF5 handle must not cross a fork)
    global _WORKER_REFINE
    _WORKER_REFINE = pickle.loads(pickled)
    # SIGTERM ends the worker (not the command line's handler it inherited: as cmax.driver's workers)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _attempt(refine, k: int, omega, velocity):
    """``(k, answer, None)`` or ``(k, None, error text)``: one window refined."""
    try:
        return k, refine(k, omega, velocity), None
    except Exception as exc:  # reported by the caller, which keeps the window's own answer
        if interrupts.carries(exc):  # a Ctrl-C inside a compiled kernel stops the pass (and the file stays)
            raise KeyboardInterrupt from exc
        return k, None, f"{type(exc).__name__}: {exc}"


def _refine_one(k: int, omega, velocity):
    return _attempt(_WORKER_REFINE, k, omega, velocity)  # in a worker process


def _refined_answers(refine, ks, omega, mean, jobs: int):
    """``(k, answer or None, error text or None)`` for the windows ``ks`` in order, on ``jobs`` processes
    (``refine`` must pickle: each worker gets a copy)."""
    if jobs <= 1 or len(ks) <= 1:
        for k in ks:
            yield _attempt(refine, int(k), omega[k], mean[k])
        return
    from concurrent.futures import ProcessPoolExecutor

    from .driver import _mp_context

    with ProcessPoolExecutor(min(int(jobs), len(ks)), mp_context=_mp_context(), initializer=_init_refine_worker,
                             initargs=(pickle.dumps(refine),)) as pool:
        yield from pool.map(_refine_one, [int(k) for k in ks], [omega[k] for k in ks], [mean[k] for k in ks])


def smooth_result_velocities(path: str | os.PathLike, sigma_s: float, *, unit: bool | None = None, refine=None,
                             max_loss_increase: float = 0.02, progress: bool = False, jobs: int = 1) -> Path:
    """Smooth the ``linear_velocity`` of the result file ``path`` in place (atomically, without reading its
    flow or depth: :func:`cmax.result_file.update_result`; module docstring).

    The windows' centres are ``(t0_s + t1_s) / 2``; ``unit`` (default: from the file's
    ``linear_velocity_unit`` attribute, a monocular "unit vector") renormalises. The sigma is recorded in
    the attribute ``post_processing`` (``{"velocity_smoothing_sigma_s": sigma}``) once applied.

    ``refine``: None, or ``refine(k, omega, velocity) -> (w, v, loss_after, flow) | None`` (rad/s, m/s) that
    refines window ``k`` from that start (:meth:`cmax.stereo.StereoEgomotionSolver.refine_window`): each
    ``ok`` window is refined from its own rotation and the mean velocity, and the answer kept where its
    ``loss_after`` is at most ``max_loss_increase`` (relative) above the window's own (module docstring);
    ``progress``: a bar over those windows; ``jobs``: that many windows refined at once, in processes
    (``refine`` must then pickle). Recorded as ``velocity_smoothing_refined``
    and ``velocity_smoothing_max_loss_increase`` in ``post_processing``; a file already refined with the
    same settings is left as it is (a resume of a finished run). The refined windows' flows are written as
    they come; a window whose ``refine`` raises keeps its own answer (a RuntimeWarning names it).

    Raises ValueError for a file without ``linear_velocity`` (the rotation and patch methods, or a run in
    which no window was solved), ``refine`` on unit (monocular) velocities, and a file already refined
    from its neighbours' mean with other settings, or smoothed without ``refine`` after that (its
    rotations and flows were changed: solve it again)."""
    path = Path(path)
    # (before the file is read, and as real numbers: True was a tolerance of 100 %, inf took any refined answer,
    # a string reached the comparison's raw TypeError, and a None sigma float()'s, neither naming its argument)
    sigma_s = _number(sigma_s, "sigma_s")
    if not (np.isfinite(sigma_s) and sigma_s > 0):
        raise ValueError(f"sigma_s must be a positive number of seconds, got {sigma_s}")
    max_loss_increase = _number(max_loss_increase, "max_loss_increase")
    if not (np.isfinite(max_loss_increase) and max_loss_increase >= 0):
        raise ValueError(f"max_loss_increase must be a finite number >= 0, got {max_loss_increase}")
    if unit is not None and not isinstance(unit, (bool, np.bool_)):
        raise ValueError(f"unit must be True, False or None (the file's linear_velocity_unit), got {unit!r}")
    keys = ("linear_velocity", "angular_velocity_rad_per_s", RAW_KEY)
    result = read_result(path, load_flow=False, extras=keys)
    raw = result.extras.get(RAW_KEY, result.extras.get("linear_velocity"))
    if raw is None:
        raise ValueError(f"{path}: no linear_velocity to smooth (the rotation and patch methods have none, and "
                         "an egomotion run has none where no window was solved)")
    if unit is None:
        unit = str(result.attrs.get("linear_velocity_unit", "")).startswith("unit vector")
    if refine is not None and unit:
        raise ValueError(f"{path}: refining from the neighbours' mean needs metric velocities (the stereo method); "
                         "these are unit directions")
    old = result.attrs.get(POST_PROCESSING_KEY, {})
    settings = {"velocity_smoothing_sigma_s": float(sigma_s)}
    if refine is not None:
        settings.update(velocity_smoothing_refined=True, velocity_smoothing_max_loss_increase=float(max_loss_increase))
    if old.get("velocity_smoothing_refined"):
        if refine is not None and all(old.get(key) == value for key, value in settings.items()):
            return path  # done already with these settings (a resume of a finished run): nothing changes
        raise ValueError(f"{path}: its windows were already refined from their neighbours' mean velocity (sigma "
                         f"{old.get('velocity_smoothing_sigma_s')} s), which changed their rotations and flows; "
                         "solve it again (--overwrite) to smooth it otherwise")
    t_mid = 0.5 * (np.asarray(result.t0_s) + np.asarray(result.t1_s))
    smoothed = smooth_velocities(t_mid, raw, result.ok, sigma_s, unit=unit)
    post = {**old, **settings}
    extras = {RAW_KEY: np.asarray(raw, dtype=np.float64), "linear_velocity": smoothed}
    if refine is None:
        return update_result(path, extras, {POST_PROCESSING_KEY: post})
    omega = np.array(result.extras["angular_velocity_rad_per_s"], dtype=np.float64)
    velocity = np.array(raw, dtype=np.float64)
    loss_own = np.asarray(result.loss_after, dtype=np.float64)
    flags = np.where(result.ok, 0, -1).astype(np.int8)
    extras.update({ROTATION_RAW_KEY: omega.copy(), LOSS_RAW_KEY: loss_own.copy(), "linear_velocity": velocity,
                   "angular_velocity_rad_per_s": omega, REFINED_KEY: flags})

    def rows():  # refined windows' flow and loss, written as they come (a few windows' flows in memory)
        ks = np.flatnonzero(result.ok)
        answers = _refined_answers(refine, ks, extras[ROTATION_RAW_KEY], smoothed, jobs)
        for k, out, error in tqdm(answers, total=len(ks), disable=not progress, desc="refine from neighbours",
                                  unit="window", dynamic_ncols=True):
            interrupts.check()  # a Ctrl-C lost on the way stops the pass before the file is replaced
            if error is not None:  # one window never stops the pass: it keeps its own answer
                warnings.warn(f"{path}: window {k}: the refinement from the neighbours' mean failed ({error}); "
                              "it keeps its own answer", RuntimeWarning, stacklevel=2)
                continue
            if out is None or not out[2] <= loss_own[k] * (1.0 + max_loss_increase):
                continue
            omega[k], velocity[k], flags[k] = out[0], out[1], 1
            yield "flow_px_per_s", int(k), out[3]
            yield "loss_after", int(k), float(out[2])

    return update_result(path, extras, {POST_PROCESSING_KEY: post}, rows=rows())
