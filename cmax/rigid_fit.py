"""Rigid motion fitted to a flow field: the start of the 6-DoF solve from the patch-flow solution.

Given displacements ``(du, dv)`` (pixels per window) at points ``(x, y)``, find the angular velocity
``w`` (rad per window), the unit translation direction ``d`` and one inverse depth ``rho_i`` per point
minimising ``sum_i c_i |f_i - rho_i A_i d - B_i w|^2`` (``A``, ``B``: the translational and rotational
bases of :mod:`cmax.motion_models`; ``c_i`` weights).

With one depth per point, ``rho_i`` absorbs the component of the residual along the translational flow
``a_i = A_i d``; what is left is the component perpendicular to it, linear in ``w``. For a given ``d``
the best ``w`` is then a 3 x 3 weighted least-squares solve, and the remaining residual scores ``d``
(the subspace idea of Heeger and Jepson, 1992, written here as a direct search). ``d`` is searched over
a set of directions on the sphere, then refined on ever finer tangent grids around the best; ``d`` and
``-d`` score the same, and the sign is the one that puts most of the weight in front of the camera
(``rho > 0``).

As the start of :class:`cmax.egomotion.EgomotionSolver` (the patch flows of the window as input, then
the timestamp-loss refinement) this took the ARPE of the demo's simulated driving sequence (dt = 4,
``cmax demo``) from 29.6 to 12.0 deg (see
:class:`cmax.egomotion.EgomotionConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ._arrays import real_f64
from .camera import PinholeCamera
from .events import _number
from .motion_models import rotation_basis, translation_basis

__all__ = ["RigidFit", "fit_rigid_to_flow", "sphere_directions"]


@dataclass(frozen=True)
class RigidFit:
    """The fitted motion: ``omega`` (3,) rad per window, ``direction`` (3,) unit vector,
    ``inverse_depth`` (N,) per point (per window at |v| = 1; may be negative where the flow disagrees),
    ``rms`` the weighted RMS residual in pixels."""

    omega: np.ndarray
    direction: np.ndarray
    inverse_depth: np.ndarray
    rms: float


def _count(value, name: str, least: int) -> int:
    """``value`` as an int >= ``least``: a TypeError naming ``name`` unless an integer, a ValueError below it."""
    count = _number(value, name, integer=True)
    if count < least:
        raise ValueError(f"{name} must be >= {least}, got {count}")
    return count


def sphere_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread over the sphere (Fibonacci lattice; deterministic); 26 gives the
    cube's face, edge and corner directions instead. ``n``: an integer >= 1 (0 or less gave no direction, 5.5
    six of a lattice of 5.5, a string numpy's arange error)."""
    n = _count(n, "n", 1)
    if n == 26:
        d = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                      if (a, b, c) != (0, 0, 0)], dtype=np.float64)
        return d / np.linalg.norm(d, axis=1, keepdims=True)
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _tangent_grid(d: np.ndarray, step: float, n: int) -> np.ndarray:
    """(n * n, 3) unit vectors on a square grid of half-width ``step`` (radians) in the tangent plane of
    ``d``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(d, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    g = np.linspace(-step, step, n)
    c = d[None, :] + g[:, None, None] * e1 + g[None, :, None] * e2
    c = c.reshape(-1, 3)
    return c / np.linalg.norm(c, axis=1, keepdims=True)


@njit(cache=True, nogil=True)
def _direction_scores(dirs, au, av, bu, bv, fu, fv, c, out, w_out):
    """For each direction: the weighted squared residual perpendicular to its translational flow after
    the best rotation (written to ``out``), and that rotation (``w_out``)."""
    n = fu.shape[0]
    for k in range(dirs.shape[0]):
        d0, d1, d2 = dirs[k, 0], dirs[k, 1], dirs[k, 2]
        m = np.zeros((3, 3))
        b = np.zeros(3)
        ff = 0.0
        for i in range(n):
            a1 = au[i, 0] * d0 + au[i, 1] * d1 + au[i, 2] * d2
            a2 = av[i, 0] * d0 + av[i, 1] * d1 + av[i, 2] * d2
            s = 1.0 / (np.sqrt(a1 * a1 + a2 * a2) + 1e-12)
            n1 = -a2 * s
            n2 = a1 * s
            rf = n1 * fu[i] + n2 * fv[i]
            r0 = n1 * bu[i, 0] + n2 * bv[i, 0]
            r1 = n1 * bu[i, 1] + n2 * bv[i, 1]
            r2 = n1 * bu[i, 2] + n2 * bv[i, 2]
            ci = c[i]
            m[0, 0] += ci * r0 * r0
            m[0, 1] += ci * r0 * r1
            m[0, 2] += ci * r0 * r2
            m[1, 1] += ci * r1 * r1
            m[1, 2] += ci * r1 * r2
            m[2, 2] += ci * r2 * r2
            b[0] += ci * r0 * rf
            b[1] += ci * r1 * rf
            b[2] += ci * r2 * rf
            ff += ci * rf * rf
        m[1, 0] = m[0, 1]
        m[2, 0] = m[0, 2]
        m[2, 1] = m[1, 2]
        for j in range(3):
            m[j, j] += 1e-12
        w = np.linalg.solve(m, b)
        w_out[k, 0], w_out[k, 1], w_out[k, 2] = w[0], w[1], w[2]
        out[k] = ff - (b[0] * w[0] + b[1] * w[1] + b[2] * w[2])


def fit_rigid_to_flow(camera: PinholeCamera, x, y, du, dv, weights=None, *, num_directions: int = 600,
                      refine_rounds: int = 6, refine_steps: int = 7) -> RigidFit:
    """Rigid motion best matching the displacements ``(du, dv)`` at ``(x, y)`` (see the module docstring).

    Args:
        camera: the (rectified) pinhole camera of the pixel coordinates.
        x, y, du, dv: (N,) pixel coordinates and displacements over the window (pixels), N >= 6.
        weights: (N,) non-negative point weights (default all 1).
        num_directions: directions of the first search (:func:`sphere_directions`).
        refine_rounds, refine_steps: tangent-grid refinements (``refine_steps`` per axis; the half-width
            starts at 2.5 times the first search's spacing and shrinks by 3 each round).

    Raises TypeError for a ``camera`` that is no :class:`cmax.camera.PinholeCamera` and counts that are no
    integers, ValueError for points that are not 1-D of one length, fewer than 6 or not finite, and
    ``num_directions`` < 1, ``refine_rounds`` < 0 or ``refine_steps`` < 2 (they were clipped to those, unsaid).
    """
    num_directions = _count(num_directions, "num_directions", 1)
    refine_rounds = _count(refine_rounds, "refine_rounds", 0)
    refine_steps = _count(refine_steps, "refine_steps", 2)
    if not isinstance(camera, PinholeCamera):  # (an AttributeError inside the motion bases)
        raise TypeError(f"camera must be a cmax.camera.PinholeCamera, got {type(camera).__name__}")
    x, y, fu, fv = (real_f64(a, name) for a, name in ((x, "x"), (y, "y"), (du, "du"), (dv, "dv")))
    n = x.shape[0] if x.ndim == 1 else -1  # (0-d points: an IndexError)
    if n < 0 or any(a.shape != (n,) for a in (y, fu, fv)):
        raise ValueError("x, y, du, dv must be 1-D arrays of one length")
    if n < 6:
        raise ValueError(f"a rigid fit needs at least 6 points, got {n}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):  # (numba's LinAlgError of the 3 x 3 solve)
        raise ValueError("the points x, y must be finite")
    c = np.ones(n) if weights is None else real_f64(weights, "weights")
    if c.shape != (n,) or np.any(c < 0) or not np.all(np.isfinite(c)) or not c.sum() > 0:
        raise ValueError("weights must be (N,) finite, non-negative and not all zero")
    if not (np.all(np.isfinite(fu)) and np.all(np.isfinite(fv))):
        raise ValueError("the displacements must be finite")
    bu, bv = (np.ascontiguousarray(b) for b in rotation_basis(camera, x, y))  # (N, 3)
    au, av = (np.ascontiguousarray(a) for a in translation_basis(camera, x, y))

    def score(dirs: np.ndarray):
        out = np.empty(dirs.shape[0])
        w = np.empty((dirs.shape[0], 3))
        _direction_scores(np.ascontiguousarray(dirs, np.float64), au, av, bu, bv, fu, fv, c, out, w)
        return out, w

    first = sphere_directions(num_directions)
    r, _ = score(first)
    d = first[int(np.argmin(r))]
    step = 2.5 * np.sqrt(4.0 * np.pi / first.shape[0])
    for _ in range(refine_rounds):
        if step == 0.0:  # (underflowed, after about 680 rounds: every later grid is d itself; 10**9 rounds hung)
            break
        cand = _tangent_grid(d, step, refine_steps)
        r, _ = score(cand)
        d = cand[int(np.argmin(r))]
        step /= 3.0
    r, w = score(d[None, :])
    w = w[0]
    a1, a2 = au @ d, av @ d
    ru, rv = fu - bu @ w, fv - bv @ w
    rho = (a1 * ru + a2 * rv) / (a1 * a1 + a2 * a2 + 1e-12)
    if np.sum(c * np.sign(rho)) < 0:  # d and -d fit alike: the points should lie in front of the camera
        d, rho = -d, -rho
    rms = float(np.sqrt(max(float(r[0]), 0.0) / c.sum()))
    return RigidFit(w, d, rho, rms)
