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
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .driver import POST_PROCESSING_KEY
from .result_file import read_result, update_result

__all__ = ["RAW_KEY", "smooth_result_velocities", "smooth_velocities"]

RAW_KEY = "linear_velocity_per_window"
"""Result-file key of the solver's own per-window linear velocities, beside the smoothed ones."""


def smooth_velocities(t_s, velocity, ok, sigma_s: float, *, unit: bool = False) -> np.ndarray:
    """Gaussian-weighted means (module docstring) of ``velocity`` (K, 3) over the windows centred at
    ``t_s`` (K,) seconds; ``ok`` (K,) bool selects the windows that take part and change; ``unit``: the
    means renormalised to unit length (monocular directions). Returns a new (K, 3) float64 array."""
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    v = np.asarray(velocity, dtype=np.float64)
    ok = np.asarray(ok, dtype=bool).reshape(-1)
    if v.shape != (t.size, 3) or ok.shape != t.shape:
        raise ValueError(f"need t_s (K,), velocity (K, 3) and ok (K,), got {t.shape}, {v.shape}, {ok.shape}")
    if not (np.isfinite(sigma_s) and sigma_s > 0):
        raise ValueError(f"sigma_s must be a positive number of seconds, got {sigma_s}")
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


def smooth_result_velocities(path: str | os.PathLike, sigma_s: float, *, unit: bool | None = None) -> Path:
    """Smooth the ``linear_velocity`` of the result file ``path`` in place (atomically, without reading its
    flow or depth: :func:`cmax.result_file.update_result`; module docstring).

    The windows' centres are ``(t0_s + t1_s) / 2``; ``unit`` (default: from the file's
    ``linear_velocity_unit`` attribute, a monocular "unit vector") renormalises. The sigma is recorded in
    the attribute ``post_processing`` (``{"velocity_smoothing_sigma_s": sigma}``) once applied. Raises
    ValueError for a file without ``linear_velocity`` (the rotation and patch methods, or a run in which
    no window was solved)."""
    path = Path(path)
    result = read_result(path, load_flow=False, extras=("linear_velocity", RAW_KEY))
    raw = result.extras.get(RAW_KEY, result.extras.get("linear_velocity"))
    if raw is None:
        raise ValueError(f"{path}: no linear_velocity to smooth (the rotation and patch methods have none, and "
                         "an egomotion run has none where no window was solved)")
    if unit is None:
        unit = str(result.attrs.get("linear_velocity_unit", "")).startswith("unit vector")
    t_mid = 0.5 * (np.asarray(result.t0_s) + np.asarray(result.t1_s))
    smoothed = smooth_velocities(t_mid, raw, result.ok, sigma_s, unit=unit)
    post = {**result.attrs.get(POST_PROCESSING_KEY, {}), "velocity_smoothing_sigma_s": float(sigma_s)}
    return update_result(path, {RAW_KEY: np.asarray(raw, dtype=np.float64), "linear_velocity": smoothed},
                         {POST_PROCESSING_KEY: post})
