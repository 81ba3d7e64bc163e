"""Flicker filter: drop the events of pixels that fire periodically (lamps on mains power).

A flickering light makes its pixels fire ON events on every rising half period and OFF events on
every falling one, phase-locked to the flicker. A pixel's polarity-weighted phasor at frequency f,

    c(q) = | sum_{i at q} p_i exp(-2 pi i f t_i) | / n(q)          (p_i in {-1, +1})

is then close to 1 (ON and OFF events half a period apart add up), whereas events caused by motion
have unrelated phases and ``c ~ 1 / sqrt(n)``. Pixels with at least ``min_events`` events and
``c >= min_coherence`` are flagged; their events are removed. The motion-compensation loss has no
model for such events (they sit still and fire all the time; the paper names this as future work).

The frequency is known (``frequency_hz``, e.g. 100 or 120 Hz) or detected
(:func:`detect_flicker_frequency`): the candidate maximising the summed phasor magnitude over the
busiest pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._solver_wrapper import ForwardsSolverTraits
from .events import Events, _number, check_events

__all__ = ["FlickerFiltered", "detect_flicker_frequency", "flicker_coherence", "flicker_pixels",
           "remove_flicker"]


def _pixel_index(events: Events) -> tuple[np.ndarray, int, tuple[int, int]]:
    check_events(events)  # (a raw array: an AttributeError, no attribute 'sensor_size')
    if events.sensor_size is None:
        raise ValueError("the flicker filter needs events with a sensor size")
    h, w = events.sensor_size
    xi = np.clip(np.round(events.x).astype(np.int64), 0, w - 1)
    yi = np.clip(np.round(events.y).astype(np.int64), 0, h - 1)
    return yi * w + xi, h * w, (h, w)


def _frequency(frequency_hz) -> float:
    """``frequency_hz`` as a float: a TypeError unless a real number (a string or None reached numpy's isfinite,
    True was 1 Hz), a ValueError unless a finite positive one."""
    f = _number(frequency_hz, "frequency_hz")
    if not (np.isfinite(f) and f > 0):
        raise ValueError(f"frequency_hz must be a positive number, got {frequency_hz!r}")
    return f


def flicker_coherence(events: Events, frequency_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel phasor coherence ``c`` (H, W) float64 in [0, 1] at ``frequency_hz`` and event counts (H, W)."""
    frequency_hz = _frequency(frequency_hz)
    idx, npix, shape = _pixel_index(events)
    t = events.t - (events.t[0] if len(events) else 0.0)
    phase = 2.0 * np.pi * frequency_hz * t
    p = events.p.astype(np.float64)
    re = np.bincount(idx, p * np.cos(phase), minlength=npix)
    im = np.bincount(idx, p * np.sin(phase), minlength=npix)
    n = np.bincount(idx, minlength=npix)
    c = np.hypot(re, im) / np.maximum(n, 1)
    return c.reshape(shape), n.reshape(shape)


def _thresholds(min_events, min_coherence, *min_periods) -> None:
    """:func:`flicker_pixels`' thresholds: a TypeError unless real numbers, a ValueError out of range (without
    ``min_periods``: the other two, :func:`remove_flicker`'s)."""
    given = {"min_events": min_events, "min_coherence": min_coherence}
    given.update(("min_periods", p) for p in min_periods)
    # (real numbers, NaN refused: a NaN min_events or min_periods flagged no pixel, unsaid)
    v = {name: _number(value, name) for name, value in given.items()}
    if not (v["min_events"] >= 2 and 0 < v["min_coherence"] <= 1 and v.get("min_periods", 0.0) >= 0):
        raise ValueError("min_events must be >= 2, min_coherence in (0, 1], min_periods >= 0, got "
                         + ", ".join(f"{name}={value!r}" for name, value in given.items()))


def flicker_pixels(events: Events, frequency_hz: float, min_events: int = 4,
                   min_coherence: float = 0.6, min_periods: float = 1.5) -> np.ndarray:
    """(H, W) bool mask of pixels firing periodically at ``frequency_hz``: at least ``min_events``
    events, at least two of each polarity, spread over at least ``min_periods`` flicker periods, with
    phasor coherence >= ``min_coherence`` (see the module docstring). The polarity and span tests keep
    an edge passing a pixel (a burst of one polarity, coherent at any low frequency) out."""
    _thresholds(min_events, min_coherence, min_periods)
    c, n = flicker_coherence(events, frequency_hz)
    idx, npix, shape = _pixel_index(events)
    on = np.bincount(idx, events.p > 0, minlength=npix).reshape(shape)
    first = np.full(npix, np.inf)
    last = np.full(npix, -np.inf)
    np.minimum.at(first, idx, events.t)
    np.maximum.at(last, idx, events.t)
    span = (last - first).reshape(shape)
    return ((n >= min_events) & (c >= min_coherence) & (on >= 2) & (n - on >= 2)
            & (span >= min_periods / float(frequency_hz)))


def detect_flicker_frequency(events: Events, candidates_hz=None, busiest_fraction: float = 0.02,
                             max_events: int = 20000) -> tuple[float, float]:
    """(frequency in Hz, score) of the candidate (default 50-300 Hz in 1 Hz steps) that maximises the
    summed phasor magnitude over the busiest ``busiest_fraction`` of the pixels with events (at most
    ``max_events`` of their events), relative to the number of events (score in [0, 1])."""
    cands = np.arange(50.0, 301.0) if candidates_hz is None else np.asarray(candidates_hz, np.float64).ravel()
    if cands.size == 0 or np.any(~((cands > 0) & np.isfinite(cands))):  # (inf: a NaN score, never picked)
        raise ValueError("candidates_hz must be positive frequencies")
    fraction = _number(busiest_fraction, "busiest_fraction")
    if not 0 < fraction <= 1:  # (0 or less took one pixel, NaN was int()'s error)
        raise ValueError(f"busiest_fraction must be in (0, 1], got {busiest_fraction!r}")
    max_events = _number(max_events, "max_events", integer=True)
    if max_events < 1:  # (numpy's "zero-size array to reduction operation" before)
        raise ValueError(f"max_events must be >= 1, got {max_events!r}")
    check_events(events)  # (before len(): an empty raw array had no flicker, unsaid)
    if len(events) == 0:
        return float("nan"), 0.0
    idx, npix, _ = _pixel_index(events)
    n = np.bincount(idx, minlength=npix)
    active = np.flatnonzero(n)
    k = max(1, int(np.ceil(fraction * active.size)))
    busy = active[np.argsort(n[active])[-k:]]
    sel = np.flatnonzero(np.isin(idx, busy))[:max_events]
    _, local = np.unique(idx[sel], return_inverse=True)
    t = events.t[sel] - events.t[0]
    p = events.p[sel].astype(np.float64)
    m = int(local.max()) + 1
    best, best_score = float(cands[0]), -1.0
    for f in cands:
        ph = 2.0 * np.pi * f * t
        re = np.bincount(local, p * np.cos(ph), minlength=m)
        im = np.bincount(local, p * np.sin(ph), minlength=m)
        score = float(np.hypot(re, im).sum() / sel.size)
        if score > best_score:
            best, best_score = float(f), score
    return best, best_score


def remove_flicker(events: Events, frequency_hz: float | None = None, min_events: int = 4,
                   min_coherence: float = 0.6, min_detection_score: float = 0.75):
    """(events without the flickering pixels' events, (H, W) mask, frequency used or NaN).

    ``frequency_hz=None`` detects it (:func:`detect_flicker_frequency`); when the detection's score
    is below ``min_detection_score`` nothing is removed.
    """
    check_events(events)
    threshold = _number(min_detection_score, "min_detection_score")
    if np.isnan(threshold):  # (no score is below NaN: whatever was detected was removed)
        raise ValueError("min_detection_score must be a number, got nan")
    # (checked before the returns of an empty window and of a score below min_detection_score too: bad settings
    # were taken there, refused only at the first window whose flicker was looked at)
    if frequency_hz is not None:
        _frequency(frequency_hz)
    _thresholds(min_events, min_coherence)
    if len(events) == 0:
        h, w = events.sensor_size or (0, 0)
        return events, np.zeros((h, w), bool), float("nan")
    if frequency_hz is None:
        frequency_hz, score = detect_flicker_frequency(events)
        if score < threshold:
            return events, np.zeros(events.sensor_size, bool), float("nan")
    mask = flicker_pixels(events, frequency_hz, min_events, min_coherence)
    idx, _, _ = _pixel_index(events)
    keep = ~mask.ravel()[idx]
    return _subset(events, keep), mask, float(frequency_hz)


def _subset(events: Events, keep: np.ndarray) -> Events:
    from .events import from_arrays

    return from_arrays(events.x[keep], events.y[keep], events.t[keep], events.p[keep], events.sensor_size,
                       time_unit="s")


@dataclass(frozen=True)
class FlickerFiltered(ForwardsSolverTraits):
    """A solver (``solve(events, t0_s, t1_s, sensor_size)``) whose windows are flicker-filtered first.

    The result gains ``flicker_pixels`` (number of pixels removed) in its extras when it has an
    ``extras`` dict field. The settings are :func:`remove_flicker`'s, checked when the wrapper is made.
    """

    solver: object
    frequency_hz: float | None = None
    min_events: int = 4
    min_coherence: float = 0.6

    def __post_init__(self) -> None:
        # (checked only per window before: a run with a bad setting went on, each window flagged "error:
        # ValueError: ..." by the driver, which never stops a run for one window)
        if not callable(self.solver):
            raise TypeError(f"FlickerFiltered.solver must be a solver (callable), got {type(self.solver).__name__}")
        if self.frequency_hz is not None:
            _frequency(self.frequency_hz)
        _thresholds(self.min_events, self.min_coherence)

    def kept(self, events: Events) -> Events:
        """The events the wrapped solver is given of ``events``: those of the pixels not found flickering."""
        return remove_flicker(events, self.frequency_hz, self.min_events, self.min_coherence)[0]

    def __call__(self, events: Events, t0_s: float, t1_s: float, sensor_size=None, **kwargs):
        kept, mask, _ = remove_flicker(events, self.frequency_hz, self.min_events, self.min_coherence)
        result = self.solver(kept, t0_s, t1_s, sensor_size, **kwargs)
        extras = getattr(result, "extras", None)
        if isinstance(extras, dict):
            extras["flicker_pixels"] = np.int64(mask.sum())
        return result
