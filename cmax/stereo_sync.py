"""Is the right camera's clock the left camera's? The time offset of a stereo pair's event streams, from
the correlation of their event rates.

Both cameras of a stereo rig see the same scene at the same moments, so their event rates rise and fall
together. Binned (:data:`BIN_S`), smoothed (two boxes of :data:`SMOOTH_S`, which also damp the
periodic content of lights flickering at 100-120 Hz, or of a renderer's sub-steps, that keeps the
correlation high at every multiple of their period) and with the slow trend removed (a :data:`TREND_S` moving average),
the two rates are compared at every lag within ``max_lag_s``: the lag of the highest normalised
correlation is the right camera's offset (right time = left time + offset). Up to
:data:`MAX_SEGMENTS` stretches of :data:`SEGMENT_S` spread over the time both cameras cover are used,
their correlations pooled, so a long file costs a few seconds of events, not all of them.

:func:`check_stereo_sync` raises :class:`cmax.mvsec.MvsecFormatError` when the offset is clearly beyond a
tolerance: the correlation at the estimated lag is high (at least :data:`MIN_CORRELATION`, more on a short
recording, :attr:`StereoOffset.required_correlation`) and higher by
:data:`MARGIN` than anywhere within the tolerance. An inconclusive estimate (a scene without rate
changes, too short a recording) passes. The streams' first and last events are compared separately
(``learned.stereo_dataset.check_stereo_file``); a stream shifted by less than that check's tolerance
keeps its span but not its clock, which only this check sees.

Measured with ``python benchmarks/stereo_sync.py`` on the simulator's sequences, the right stream shifted by
-50 to +80 ms (2026-12-14; ``benchmarks/README.md``, "Stereo synchronisation check"). On the eight
full-scale 2-3 s sequences of ``benchmarks/stereo_depth.py`` (seeds 1-4) and the half-scale drive s23, the
estimate is within 2 ms of the shift indoors and within 15 ms on the drives. On shorter (1.5-2 s) half and
quarter-scale drives an unshifted pair reads +18 to +23 ms with a broad peak: the drives' event rates are
not the same function of time in both cameras: their views differ by the baseline (with the cameras 1 mm
apart the same drive reads +0 ms at a correlation of 0.97; likely because, going forward, a point near one
side of the image leaves the two views about b / tan(half field of view) of travel apart, 16 ms at 8 m/s).
Hence the default tolerance of 40 ms, at which no unshifted or 20 ms-shifted pair was refused, a shift of
±50 ms was refused in 15 of 18 cases on the nine longer sequences (5 of 16 on eight short ones, most of them
inconclusive), and +80 ms on all nine. A real single-camera recording split in two (33 events per ms, 2.4 s)
was inconclusive at every shift: its halves' rates hardly correlate after the filters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .mvsec import MvsecData, MvsecFormatError

__all__ = ["StereoOffset", "check_stereo_sync", "estimate_stereo_offset", "event_span", "sync_note", "SYNC_TOLERANCE_S"]

BIN_S = 1e-3
SMOOTH_S = 0.01
TREND_S = 0.25
SEGMENT_S = 2.0
MAX_SEGMENTS = 4
MIN_CORE_S = 0.5
MIN_EVENTS = 2000
MAX_LAG_S = 0.15
SYNC_TOLERANCE_S = 0.04
"""Default tolerance of :func:`check_stereo_sync` [s]."""
MIN_CORRELATION = 0.3
NOISE_SIGMAS = 4.0
MARGIN = 0.1


@dataclass(frozen=True)
class StereoOffset:
    """The estimate of :func:`estimate_stereo_offset`.

    Attributes:
        offset_s: right time minus left time of the same moment [s] (a multiple of ``lags_s``' step).
        correlation: the pooled normalised correlation at ``offset_s`` (1: the same rate profile).
        lags_s: (L,) the lags compared [s]; correlations: (L,) the correlation at each.
        seconds: the left camera's time the estimate used [s]; segments: how many stretches.
    """

    offset_s: float
    correlation: float
    lags_s: np.ndarray
    correlations: np.ndarray
    seconds: float
    segments: int

    @property
    def required_correlation(self) -> float:
        """The correlation a conclusive estimate needs: :data:`MIN_CORRELATION`, or :data:`NOISE_SIGMAS`
        times the spread of the correlation of unrelated rates over this many seconds (about
        ``1 / sqrt(seconds / (2 SMOOTH_S))``, the smoothed rate having about one independent value per two
        box widths) where that is more: short recordings correlate by chance."""
        return max(MIN_CORRELATION, NOISE_SIGMAS / np.sqrt(max(self.seconds, BIN_S) / (2 * SMOOTH_S)))

    def best_within(self, tolerance_s: float) -> float:
        """The highest correlation at a lag of at most ``tolerance_s`` (-inf when there is none)."""
        near = np.abs(self.lags_s) <= tolerance_s + 0.5 * BIN_S
        return float(self.correlations[near].max()) if near.any() else -np.inf


def _rate(t: np.ndarray, t0: float, nbins: int) -> np.ndarray:
    """Event counts of ``t`` in ``nbins`` bins of :data:`BIN_S` from ``t0``, smoothed and detrended."""
    idx = np.floor((t - t0) / BIN_S).astype(np.int64)
    idx = idx[(idx >= 0) & (idx < nbins)]
    h = np.bincount(idx, minlength=nbins).astype(np.float64)
    box = np.ones(max(1, round(SMOOTH_S / BIN_S)))
    box /= box.size
    h = np.convolve(np.convolve(h, box, "same"), box, "same")
    trend = np.ones(max(3, round(TREND_S / BIN_S) | 1))
    trend /= trend.size
    return h - np.convolve(h, trend, "same")


def _times(data: MvsecData, a: float, b: float) -> np.ndarray:
    return data.events_array(data.search_time(a), data.search_time(b))[:, 2]


def event_span(data: MvsecData) -> tuple[float, float]:
    """The times [s] of a camera's first and last events (two rows read)."""
    n = data.num_events
    return float(data.events_array(0, 1)[0, 2]), float(data.events_array(n - 1, n)[0, 2])


def estimate_stereo_offset(left: MvsecData, right: MvsecData, max_lag_s: float = MAX_LAG_S) -> StereoOffset | None:
    """The right camera's time offset from the left's by the correlation of their event rates (module
    docstring), or None when the cameras share too little time (under ``2 max_lag_s`` + :data:`MIN_CORE_S`
    (0.5 s) + the filters' edges (2 x 145 ms): about 1.09 s at the defaults) or too few events (under
    2,000 on either side in the stretches used)."""
    if not (max_lag_s > 0 and math.isfinite(max_lag_s)):  # (inf was round()'s OverflowError)
        raise ValueError(f"max_lag_s must be a finite number > 0 of seconds, got {max_lag_s}")
    if left.num_events < 2 or right.num_events < 2:
        return None
    (l0, l1), (r0, r1) = event_span(left), event_span(right)
    a, b = max(l0, r0), min(l1, r1)
    m = round(max_lag_s / BIN_S)
    edge = round(TREND_S / BIN_S) // 2 + 2 * round(SMOOTH_S / BIN_S)  # filter edges, trimmed away
    pad = (m + edge) * BIN_S
    core_s = min(SEGMENT_S, (b - a) - 2 * pad)
    if core_s < MIN_CORE_S:
        return None
    count = int(min(MAX_SEGMENTS, max(1, (b - a) // (core_s + 2 * pad))))
    starts = a + pad + np.linspace(0.0, (b - a) - 2 * pad - core_s, count)
    ncore = round(core_s / BIN_S)
    nbins = ncore + 2 * (m + edge)
    num = np.zeros(2 * m + 1)
    den_l = 0.0
    den_r = np.zeros(2 * m + 1)
    n_left = n_right = 0
    for s in starts:
        t0 = s - pad
        tl, tr = _times(left, t0, t0 + nbins * BIN_S), _times(right, t0, t0 + nbins * BIN_S)
        n_left += tl.size
        n_right += tr.size
        xl = _rate(tl, t0, nbins)[edge + m: edge + m + ncore]
        xr = _rate(tr, t0, nbins)[edge: nbins - edge]  # ncore + 2 m bins: lag k reads xr[m + k:][:ncore]
        num += np.correlate(xr, xl, "valid")
        den_l += float(xl @ xl)
        c2 = np.concatenate([[0.0], np.cumsum(xr * xr)])
        den_r += c2[ncore:] - c2[:-ncore]
    if n_left < MIN_EVENTS or n_right < MIN_EVENTS:
        return None
    den = np.sqrt(den_l * den_r)
    corr = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
    lags = (np.arange(2 * m + 1) - m) * BIN_S
    i = int(np.argmax(corr))
    return StereoOffset(float(lags[i]), float(corr[i]), lags, corr, float(count * ncore * BIN_S), count)


def check_stereo_sync(left: MvsecData, right: MvsecData, tolerance_s: float = SYNC_TOLERANCE_S,
                      max_lag_s: float = MAX_LAG_S) -> StereoOffset | None:
    """:func:`estimate_stereo_offset`, raising where the cameras are clearly not synchronised.

    Raises:
        cmax.mvsec.MvsecFormatError (naming both files and keys, the offset and the correlations): the
            estimated offset exceeds ``tolerance_s`` and its correlation is at least
            :attr:`StereoOffset.required_correlation` and :data:`MARGIN` above the best within the
            tolerance. ValueError: a tolerance that is not > 0 (``inf`` turns the check off).
    """
    if not tolerance_s > 0:
        raise ValueError(f"the stereo synchronisation tolerance must be > 0 s (inf: no check), got {tolerance_s}")
    if np.isinf(tolerance_s):
        return None
    est = estimate_stereo_offset(left, right, max_lag_s)
    if est is None or abs(est.offset_s) <= tolerance_s:
        return est
    near = est.best_within(tolerance_s)
    if est.correlation >= est.required_correlation and est.correlation - near >= MARGIN:
        raise MvsecFormatError(
            f"{right.path}: davis/right/events: its event rate matches {left.path}: davis/left/events' at an "
            f"offset of {est.offset_s * 1e3:+.0f} ms (right time = left time + offset; correlation "
            f"{est.correlation:.2f} there, at most {near:.2f} within {tolerance_s * 1e3:g} ms; "
            f"{est.segments} stretch(es), {est.seconds:.1f} s): the cameras' clocks are not synchronised "
            "(shift one stream's times, or raise the tolerance)")
    return est


def sync_note(est: StereoOffset | None, tolerance_s: float = SYNC_TOLERANCE_S) -> str:
    """One line on what :func:`check_stereo_sync` found, for a pair it let through: not checked (``est``
    None: too short, too few events, or the check off), inconclusive, or the offset within the tolerance."""
    if est is None:
        return "the cameras' clocks were not checked (too little shared time or too few events, or the check off)"
    if est.correlation < est.required_correlation:
        return (f"the cameras' clocks could not be checked: their event rates correlate at most "
                f"{est.correlation:.2f}, under the {est.required_correlation:.2f} a conclusive estimate needs "
                f"over {est.seconds:.1f} s")
    return (f"the cameras' event rates agree within {tolerance_s * 1e3:g} ms (estimated offset "
            f"{est.offset_s * 1e3:+.0f} ms, correlation {est.correlation:.2f})")
