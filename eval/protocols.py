"""Named evaluation protocols for MVSEC optical flow, and the evaluated sections of each sequence.

Every variant found in public evaluation code (MVSEC.md section 4) is an explicit option of
:class:`FlowProtocol`; two presets are named:

``evflownet`` (EV-FlowNet's evaluation script, but for its uint8-scaled event mask, which is the option
``event_mask="uint8"``, MVSEC.md section 4):
    valid GT = finite and ``norm(gt) > 0``; event mask = at least one event in the window;
    central 256 x 256 crop at offsets x 45, y 2 (frame rows 2..257, columns 45..300); outdoor
    sequences drop rows >= 190 *of the crop* (frame rows >= 192); "% outlier" =
    ``100 * (1 - count(EE < 3) / (n + 1e-5))`` (so EE == 3 counts as an outlier, and the 1e-5 is kept).

``standard`` (later works):
    valid GT = finite and ``norm(gt) > 0``; event mask = at least one event; full frame; outdoor
    sequences drop rows >= 193 *of the full frame*; "% outlier" = ``100 * count(EE > 3) / n``.

Options beyond the presets: ``valid_gt="both_nonzero"`` (both components non-zero);
``event_mask="uint8"`` (EV-FlowNet's uint8-scaled count image: a pixel counts only if
``uint8(count * 255 / max(count)) > 0``, i.e. ``count >= max / 255``, the max over the crop where there is
one, the script's network input); ``event_mask="none"``;
``outlier="ee_gt_3_and_rel"`` (``EE > 3 px and EE > 5 % of |gt|``); ``use_gt_valid_mask`` (also
require the propagation's ``valid_mask``).

Evaluated sections (MVSEC.md section 4): outdoor_day1 seconds 222.4 to 240.4 after the first event;
indoor_flying1/2/3 GT frames 60:1340, 140:1500, 100:1711; outdoor_day2 from GT frame 30.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from cmax.events import _number
from eval._checks import flag

__all__ = [
    "EVALUATED_SECTIONS",
    "EvaluatedSection",
    "FlowProtocol",
    "PROTOCOLS",
    "ProtocolError",
    "get_protocol",
    "is_outdoor",
    "section_time_range",
]

_VALID_GT = ("norm", "both_nonzero")
_EVENT_MASK = ("any", "uint8", "none")
_OUTLIER = ("evflownet", "ee_gt_3", "ee_gt_3_and_rel")
_HOOD_FRAME = ("crop", "frame")


class ProtocolError(ValueError):
    """An unknown protocol name or an inconsistent protocol setting."""


@dataclass(frozen=True)
class FlowProtocol:
    """How flow errors are masked, cropped and counted.

    Attributes:
        name: label recorded with results.
        valid_gt: "norm" (``norm(gt) > 0``) or "both_nonzero" (``gt_x != 0 and gt_y != 0``); non-finite
            GT is always invalid.
        event_mask: "any" (count > 0), "uint8" (EV-FlowNet's uint8-scaled count > 0) or "none".
        crop: (y0, x0, height, width) evaluated region of the full frame, or None for the full frame.
        hood_row: first row dropped for outdoor (car) sequences, or None.
        hood_frame: "crop" (``hood_row`` counts rows of the crop) or "frame" (rows of the full frame).
        outlier: "evflownet" (``1 - count(EE < px) / (n + eps)``), "ee_gt_3" (``EE > px``) or
            "ee_gt_3_and_rel" (``EE > px and EE > rel * |gt|``).
        outlier_px: the pixel threshold (3; finite and > 0, as outlier_rel and outlier_eps are finite and >= 0).
        outlier_rel: relative threshold for "ee_gt_3_and_rel" (0.05).
        outlier_eps: added to n in the "evflownet" denominator (1e-5 in EV-FlowNet's code).
        use_gt_valid_mask: also require the GT propagation's valid mask when one is given.
    """

    name: str
    valid_gt: str = "norm"
    event_mask: str = "any"
    crop: tuple[int, int, int, int] | None = None
    hood_row: int | None = None
    hood_frame: str = "frame"
    outlier: str = "ee_gt_3"
    outlier_px: float = 3.0
    outlier_rel: float = 0.05
    outlier_eps: float = 0.0
    use_gt_valid_mask: bool = False

    def __post_init__(self) -> None:
        for attr, options in (("valid_gt", _VALID_GT), ("event_mask", _EVENT_MASK), ("outlier", _OUTLIER),
                              ("hood_frame", _HOOD_FRAME)):
            if getattr(self, attr) not in options:
                raise ProtocolError(f"{attr}={getattr(self, attr)!r} is not one of {options}")
        # (a string or a bool setting was a bare TypeError of a comparison, or read as a number: crop ("2", "45", ...),
        # outlier_px True as 1 px, use_gt_valid_mask "no" as true)
        for attr in ("outlier_px", "outlier_rel", "outlier_eps"):
            _number(getattr(self, attr), attr)
        object.__setattr__(self, "use_gt_valid_mask",  # (numpy's bool: no JSON)
                           flag("use_gt_valid_mask", self.use_gt_valid_mask, ProtocolError))
        if self.crop is not None:
            if isinstance(self.crop, (str, bytes)) or np.ndim(self.crop) != 1:
                raise ProtocolError(f"crop must be (y0, x0, height, width), got {self.crop!r}")
            if any(isinstance(v, bool) or not _number(v, "crop").is_integer() for v in self.crop):
                raise ProtocolError(f"crop must hold whole pixels, got {self.crop}")
            crop = tuple(int(v) for v in self.crop)
            if len(crop) != 4 or crop[0] < 0 or crop[1] < 0 or crop[2] < 1 or crop[3] < 1:
                raise ProtocolError(f"crop must be (y0, x0, height, width) with non-negative "
                                    f"offsets, got {self.crop}")
            object.__setattr__(self, "crop", crop)
        if self.hood_row is not None:
            if isinstance(self.hood_row, bool) or not _number(self.hood_row, "hood_row").is_integer() \
                    or self.hood_row < 0:
                raise ProtocolError(f"hood_row must be a whole row >= 0, got {self.hood_row}")
            object.__setattr__(self, "hood_row", int(self.hood_row))
        if self.hood_frame == "crop" and self.hood_row is not None and self.crop is None:
            raise ProtocolError("hood_frame='crop' needs a crop")
        # (an infinite threshold passed "> 0": outlier_px=inf, or outlier_rel=inf, scored every window 0 % outliers,
        # outlier_eps=inf 100 %, without a word)
        values = {attr: float(getattr(self, attr)) for attr in ("outlier_px", "outlier_rel", "outlier_eps")}
        bad = [f"{attr}={v!r}" for attr, v in values.items() if not np.isfinite(v)]
        if bad:
            raise ProtocolError(f"outlier thresholds must be finite, got {', '.join(bad)}")
        if not values["outlier_px"] > 0 or not values["outlier_rel"] >= 0 or not values["outlier_eps"] >= 0:
            raise ProtocolError(f"outlier_px must be > 0, outlier_rel and outlier_eps >= 0, got "
                                f"{', '.join(f'{attr}={v!r}' for attr, v in values.items())}")

    def region_mask(self, sensor_size: tuple[int, int], outdoor: bool) -> np.ndarray:
        """(H, W) bool: the evaluated region of the full frame (crop, minus the hood when outdoor)."""
        outdoor = flag("outdoor", outdoor, ProtocolError)  # (the string "no" dropped the car hood's rows)
        h, w = int(sensor_size[0]), int(sensor_size[1])
        mask = np.zeros((h, w), dtype=bool)
        if self.crop is None:
            y0, x0, ch, cw = 0, 0, h, w
        else:
            y0, x0, ch, cw = self.crop
            if y0 + ch > h or x0 + cw > w:
                raise ProtocolError(f"crop {self.crop} (y0, x0, h, w) does not fit a {h}x{w} frame")
        y_end = y0 + ch
        if outdoor and self.hood_row is not None:
            first = y0 + self.hood_row if self.hood_frame == "crop" else self.hood_row
            y_end = min(y_end, first)
        if y_end > y0:
            mask[y0:y_end, x0:x0 + cw] = True
        return mask

    def to_dict(self) -> dict:
        """Plain dict (JSON-ready) of every setting."""
        d = dataclasses.asdict(self)
        d["crop"] = None if self.crop is None else list(self.crop)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> FlowProtocol:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ProtocolError(f"unknown protocol settings {sorted(unknown)}")
        d = dict(d)
        if d.get("crop") is not None:
            d["crop"] = tuple(d["crop"])
        return cls(**d)


PROTOCOLS: dict[str, FlowProtocol] = {
    "evflownet": FlowProtocol(name="evflownet", valid_gt="norm", event_mask="any", crop=(2, 45, 256, 256),
                              hood_row=190, hood_frame="crop", outlier="evflownet", outlier_px=3.0,
                              outlier_eps=1e-5),
    "standard": FlowProtocol(name="standard", valid_gt="norm", event_mask="any", crop=None, hood_row=193,
                             hood_frame="frame", outlier="ee_gt_3", outlier_px=3.0),
}


def get_protocol(name: str, **overrides) -> FlowProtocol:
    """A named preset ("evflownet" or "standard"), with any field overridden (``name`` kept unless given)."""
    if name not in PROTOCOLS:
        raise ProtocolError(f"unknown flow protocol {name!r}; choose one of {sorted(PROTOCOLS)}")
    try:
        return dataclasses.replace(PROTOCOLS[name], **overrides)
    except TypeError as exc:
        raise ProtocolError(f"bad protocol override: {exc}") from exc


def is_outdoor(sequence: str) -> bool:
    """Whether a sequence is a driving one (the car hood is cropped): names starting with 'outdoor'."""
    return str(sequence).startswith("outdoor")


@dataclass(frozen=True)
class EvaluatedSection:
    """The part of a sequence that is evaluated.

    kind "seconds_after_first_event": ``[first_event_t + start, first_event_t + stop]``.
    kind "gt_frames": GT frames ``start:stop`` (Python slice; stop None = to the end), i.e. times
    ``[gt_ts[start], gt_ts[stop]]`` (frame i spans ``gt_ts[i]..gt_ts[i+1]``; stop clipped to the last stamp).
    """

    sequence: str
    kind: str
    start: float
    stop: float | None


EVALUATED_SECTIONS: dict[str, EvaluatedSection] = {
    "outdoor_day1": EvaluatedSection("outdoor_day1", "seconds_after_first_event", 222.4, 240.4),
    "indoor_flying1": EvaluatedSection("indoor_flying1", "gt_frames", 60, 1340),
    "indoor_flying2": EvaluatedSection("indoor_flying2", "gt_frames", 140, 1500),
    "indoor_flying3": EvaluatedSection("indoor_flying3", "gt_frames", 100, 1711),
    "outdoor_day2": EvaluatedSection("outdoor_day2", "gt_frames", 30, None),
}


def section_time_range(section: EvaluatedSection | str, *, first_event_t_s: float | None = None,
                       gt_ts=None) -> tuple[float, float]:
    """(t_start, t_end) in absolute seconds of an evaluated section; a window [t0, t1] is in it when
    ``t_start <= t0`` and ``t1 <= t_end``.

    Args:
        section: an :class:`EvaluatedSection` or a sequence name of :data:`EVALUATED_SECTIONS`.
        first_event_t_s: time of the sequence's first event (for "seconds_after_first_event").
        gt_ts: (F,) GT flow timestamps (for "gt_frames").
    """
    if isinstance(section, str):
        if section not in EVALUATED_SECTIONS:
            raise ProtocolError(f"no evaluated section known for sequence {section!r} "
                                f"(known: {sorted(EVALUATED_SECTIONS)})")
        section = EVALUATED_SECTIONS[section]
    if section.kind == "seconds_after_first_event":
        if first_event_t_s is None:
            raise ProtocolError(f"{section.sequence}: the section is given relative to the first event; "
                                "pass first_event_t_s")
        t = _number(first_event_t_s, "first_event_t_s")
        if not np.isfinite(t):  # (a (nan, nan) section, that no window is in)
            raise ProtocolError(f"{section.sequence}: first_event_t_s must be finite, got {t}")
        return t + float(section.start), t + float(section.stop)
    if section.kind == "gt_frames":
        if gt_ts is None:
            raise ProtocolError(f"{section.sequence}: the section is given in GT frames; pass gt_ts")
        ts = np.asarray(gt_ts, dtype=np.float64)
        # (a NaN stamp gave a (nan, nan) section, decreasing ones an inverted one, a scalar a bare IndexError)
        if ts.ndim != 1:
            raise ProtocolError(f"{section.sequence}: gt_ts must be the (F,) GT timestamps, got shape {ts.shape}")
        if not np.all(np.isfinite(ts)) or np.any(np.diff(ts) <= 0):
            raise ProtocolError(f"{section.sequence}: gt_ts must be finite and strictly increasing")
        start = int(section.start)
        if not 0 <= start < ts.shape[0]:
            raise ProtocolError(f"{section.sequence}: section start frame {start} outside the "
                                f"{ts.shape[0]} GT frames")
        stop = ts.shape[0] - 1 if section.stop is None else min(int(section.stop), ts.shape[0] - 1)
        if stop <= start:
            raise ProtocolError(f"{section.sequence}: empty section {start}:{section.stop} "
                                f"for {ts.shape[0]} GT frames")
        return float(ts[start]), float(ts[stop])
    raise ProtocolError(f"unknown section kind {section.kind!r}")
