"""Result tables in the paper's layout (Markdown or LaTeX), with optional published reference rows.

Flow table (Zhu et al. 2019, Table 1 layout): methods as rows, grouped by dt (1 frame, then 4 frames);
sequences as columns (outdoor_day1, indoor_flying1, indoor_flying2, indoor_flying3), each with
AEE (px) and % outlier. Egomotion table: ARPE (deg) and ARRE (rad) per sequence. Depth table: mean
depth error (m) at 10/20/30 m per sequence. Published rows (MVSEC.md section 6) are added with
``include_published=True`` and marked "(published)".

Evaluation folders: :func:`load_results` reads every ``metrics.json`` under the given folders. The
fields it uses (written by the evaluation runner)::

    {"method": str, "sequence": str, "dt": 1 | 4,
     "protocol": {"name": str, ...},                       # FlowProtocol.to_dict()
     "sequence_metrics": {"aee": float, "outlier_pct": float, ...},
     "egomotion": {"arpe_deg": float, "arre_rad": float, "arre_norm": "angle" | "frobenius"},  # optional
     "rotation": {"arre_rad": float, ...},                 # instead (a rotation-only result): ARPE "-"
     "depth": {"10": float, "20": float, "30": float},      # optional, metres (null: no frame scored, "-")
     "depth_details": {"per_threshold": {"10": {"n_frames": int, ...}, ...},  # optional: windows scored
                       "skipped": {"nonfinite_prediction_10m": int, ...}}}

``method`` defaults to the folder name holding the file; ``sequence_metrics`` may be absent in an
egomotion- or depth-only file. A method's egomotion files must state one ``arre_norm`` (or all none): its
row's ARRE cells are captioned in one norm, and two are refused naming both files rather than converted (a
number in the table is the file's own).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cmax.atomic import write_text_atomic as _write_text_atomic
from cmax.events import _number
from eval._checks import flag

__all__ = [
    "DEPTH_SEQUENCES",
    "DEPTH_THRESHOLDS",
    "EGOMOTION_SEQUENCES",
    "FLOW_SEQUENCES",
    "PUBLISHED_DEPTH",
    "PUBLISHED_EGOMOTION",
    "PUBLISHED_FLOW",
    "DepthRow",
    "EgomotionRow",
    "FlowRow",
    "Results",
    "TableError",
    "DSEC_FLOW_PROTOCOL",
    "depth_table",
    "dsec_flow_table",
    "egomotion_table",
    "find_dsec_flow_scores",
    "is_dsec_flow_scores",
    "flow_table",
    "check_metrics_format",
    "load_results",
    "results_tables",
    "tables_from_dirs",
    "write_text_atomic",
]

FLOW_SEQUENCES = ("outdoor_day1", "indoor_flying1", "indoor_flying2", "indoor_flying3")
EGOMOTION_SEQUENCES = ("outdoor_day1",)
DEPTH_SEQUENCES = ("outdoor_day1", "outdoor_night1", "outdoor_night2", "outdoor_night3")
DEPTH_THRESHOLDS = (10, 20, 30)


class TableError(ValueError):
    """Results that cannot be tabulated (conflicting entries, mixed protocols, unreadable files)."""


@dataclass
class FlowRow:
    """One method's flow figures: ``results[(sequence, dt)] = (aee_px, outlier_pct)``; ``coverage[(sequence,
    dt)] = (windows scored, windows evaluated)`` where the metrics file says."""

    method: str
    results: dict = field(default_factory=dict)
    published: bool = False
    protocol: str | None = None
    coverage: dict = field(default_factory=dict)
    section: dict = field(default_factory=dict)  # {sequence: the part of it scored (_section_label)}
    data_file: dict = field(default_factory=dict)  # {sequence: the data file its evaluation read (files/data)}
    windows: dict = field(default_factory=dict)  # {cell key: the windows its figures average (_windows_note)}
    not_scored: dict = field(default_factory=dict)  # {cell key: why an evaluation scored no window (its statuses)}


@dataclass
class EgomotionRow:
    """``results[sequence] = (arpe_deg, arre_rad)``; ``arre_norm`` states the ARRE norm (None: not stated);
    ``coverage[sequence] = (windows scored, windows evaluated)`` where the metrics file says; ``dt[sequence]`` the
    frames its windows span (where the metrics file says)."""

    method: str
    results: dict = field(default_factory=dict)
    published: bool = False
    arre_norm: str | None = None
    coverage: dict = field(default_factory=dict)
    section: dict = field(default_factory=dict)  # {sequence: the part of it scored (_section_label)}
    data_file: dict = field(default_factory=dict)  # {sequence: the data file its evaluation read (files/data)}
    windows: dict = field(default_factory=dict)  # {cell key: the windows its figures average (_windows_note)}
    not_scored: dict = field(default_factory=dict)  # {cell key: why an evaluation scored no window (its statuses)}
    dt: dict = field(default_factory=dict)


#: what :func:`_coverage_note` says is left out of a cell, by default (the flow and egomotion cells)
_LEFT_OUT = "a flagged window, or one the metric cannot score, is left out; scored / evaluated"


def _coverage_note(partial: list[str], left_out: str = _LEFT_OUT) -> str:
    """The caption's sentence on cells that average over fewer windows than were evaluated; ``left_out`` says
    which windows a cell leaves out and what the counts are."""
    if not partial:
        return ""
    return f" Cells over part of the windows ({left_out}): " + "; ".join(partial) + "."


@dataclass
class DepthRow:
    """``results[sequence] = {threshold_m: mean_error_m}``; ``coverage[sequence] = {threshold_m: (windows scored,
    windows evaluated)}`` where the metrics file says; ``dt[sequence]`` the frames its windows span (where it says)."""

    method: str
    results: dict = field(default_factory=dict)
    published: bool = False
    skipped: dict = field(default_factory=dict)  # {sequence: {threshold: frames left out (non-finite prediction)}}
    coverage: dict = field(default_factory=dict)
    section: dict = field(default_factory=dict)  # {sequence: the part of it scored (_section_label)}
    data_file: dict = field(default_factory=dict)  # {sequence: the data file its evaluation read (files/data)}
    windows: dict = field(default_factory=dict)  # {cell key: the windows its figures average (_windows_note)}
    not_scored: dict = field(default_factory=dict)  # {cell key: why an evaluation scored no window (its statuses)}
    dt: dict = field(default_factory=dict)


_FLOW_PUB = {
    "Zhu et al. 2019": {
        1: (0.32, 0.0, 0.58, 0.0, 1.02, 4.0, 0.87, 3.0),
        4: (1.30, 9.7, 2.18, 24.2, 3.85, 46.8, 3.18, 47.8),
    },
    "EV-FlowNet": {
        1: (0.49, 0.2, 1.03, 2.2, 1.72, 15.1, 1.53, 11.9),
        4: (1.23, 7.3, 2.25, 24.7, 4.05, 45.3, 3.45, 39.7),
    },
}
PUBLISHED_FLOW: tuple[FlowRow, ...] = tuple(
    FlowRow(method, {(seq, dt): (vals[2 * i], vals[2 * i + 1])
                     for dt, vals in by_dt.items() for i, seq in enumerate(FLOW_SEQUENCES)}, published=True)
    for method, by_dt in _FLOW_PUB.items()
)
PUBLISHED_EGOMOTION: tuple[EgomotionRow, ...] = (
    EgomotionRow("Zhu et al. 2019", {"outdoor_day1": (7.74, 0.00867)}, published=True),
    EgomotionRow("SFMLearner", {"outdoor_day1": (16.27, 0.00939)}, published=True),
)
PUBLISHED_DEPTH: tuple[DepthRow, ...] = (
    DepthRow("Zhu et al. 2019", {
        "outdoor_day1": {10: 2.72, 20: 3.84, 30: 4.40},
        "outdoor_night1": {10: 3.13, 20: 4.02, 30: 4.89},
        "outdoor_night2": {10: 2.19, 20: 3.15, 30: 3.92},
        "outdoor_night3": {10: 2.86, 20: 4.46, 30: 5.05},
    }, published=True),
)


# ------------------------------------------------------------------------------------- rendering

def _real(value, where: str) -> float:
    """``value`` as a float; a TableError naming ``where`` unless it is one real number: a bool was shown as 1.00,
    a numeric string as its number, a complex number was float()'s bare TypeError, numpy's one its real part."""
    try:
        return _number(value, where)
    except TypeError as exc:
        raise TableError(str(exc)) from None


def _cell(value, digits: int, where: str) -> str:
    """A figure with ``digits`` decimals; "-" for a missing (None) or non-finite one (a float32 NaN was "nan"); one
    above 0 that rounds to 0 as "<0.05" (at 1 decimal: a 0.0008 % outlier share was "0.0", a method's exact 0.0
    beside it), said in the caption (:func:`_render`)."""
    if value is None:
        return "-"
    v = _real(value, where)
    if not math.isfinite(v):
        return "-"
    text = f"{v:.{digits}f}"
    if v != 0 and float(text) == 0:
        return ("<" if v > 0 else ">-") + f"{5 * 10.0 ** -(digits + 1):.{digits + 1}f}"
    return text


_LATEX = {"\\": r"\textbackslash{}", "_": r"\_", "%": r"\%", "&": r"\&", "#": r"\#", "$": r"\$",
          "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "\n": " ", "\r": " "}


def _latex_escape(text: str) -> str:
    """``text`` as LaTeX prints it (a ``~`` was a space and a ``^`` an error outside math mode)."""
    return "".join(_LATEX.get(c, c) for c in text)


def _markdown_cell(text: str) -> str:
    """``text`` as one cell of a Markdown table row: a ``|`` in a method's or sequence's name ended the cell there
    (the row then had a cell too many) and a line break ended the row."""
    return " ".join(text.replace("\\", "\\\\").replace("|", "\\|").split())


def _frames(dt) -> str:
    return f"dt = {dt} frame" + ("s" if dt != 1 else "")


def _dt_note(rows, sequences) -> str:
    """The caption's sentence on the windows (dt) of an egomotion or depth table's cells, which (unlike the flow
    table's) have no block per dt: one dt for all; else each sequence's, where its cells agree; else each cell's
    (a table of dt = 1 and dt = 4 windows side by side said neither)."""
    by_seq: dict[str, dict[str, list[str]]] = {}  # {sequence: {dt said: [method, ...]}}
    for r in rows:
        if r.published:
            continue
        for seq in sequences:
            if seq in r.results:
                said = _frames(r.dt[seq]) if seq in r.dt else "dt not stated"
                by_seq.setdefault(seq, {}).setdefault(said, []).append(r.method)
    if not by_seq:
        return ""
    said_all = {said for cells in by_seq.values() for said in cells}
    if len(said_all) == 1 and "dt not stated" not in said_all:
        return f" Windows of {next(iter(said_all))}."
    if all(len(cells) == 1 for cells in by_seq.values()):
        seqs: dict[str, list[str]] = {}
        for seq, cells in by_seq.items():
            seqs.setdefault(next(iter(cells)), []).append(seq)
        parts = [f"{said} ({', '.join(s)})" for said, s in seqs.items()]
        return " Windows of different lengths: " + "; ".join(parts) + "."
    parts = [f"{seq}: " + "; ".join(f"{said} ({', '.join(m)})" for said, m in cells.items())
             for seq, cells in by_seq.items()]
    return " Windows of different lengths: " + " | ".join(parts) + "."


def _section_label(section) -> str:
    """What a metrics file's ``section`` says was scored of its sequence: ``None`` every window (a sequence without
    an evaluated section, or ``cmax evaluate --all-windows``), else the evaluated section
    (:data:`eval.protocols.EVALUATED_SECTIONS`)."""
    if section is None:
        return "every window"
    if not isinstance(section, dict):
        raise TypeError(f"section must be an object or null, not {type(section).__name__}")
    kind, start, stop = section.get("kind"), section.get("start"), section.get("stop")
    if kind == "gt_frames":
        return f"the evaluated section, GT frames {start:g}:{'' if stop is None else f'{stop:g}'}"
    if kind == "seconds_after_first_event":
        return f"the evaluated section, {start:g}-{stop:g} s after the first event"
    lo, hi = section.get("t_start_s"), section.get("t_end_s")
    return "the evaluated section" + (f", {lo:.2f}-{hi:.2f} s" if lo is not None and hi is not None else "")


def _section_note(rows, sequences, keys) -> str:
    """The caption's sentence on the part of each sequence its cells score (every window, or the evaluated
    section): one phrase per sequence where all its cells agree, else each method's. ``keys(row, seq)``: the
    row's result keys of that column."""
    said = []
    for seq in sequences:
        by_label: dict[str, list[str]] = {}
        for r in rows:
            if not r.published and any(k in r.results for k in keys(r, seq)) and seq in r.section:
                by_label.setdefault(r.section[seq], []).append(r.method)
        if len(by_label) == 1:
            said.append(f"{seq}: {next(iter(by_label))}")
        elif by_label:
            said.append(f"{seq}: " + "; ".join(f"{label} ({', '.join(m)})" for label, m in by_label.items()))
    return " Scored: " + " | ".join(said) + "." if said else ""


class _Dashes:
    """Why each "-" cell of a table is one: :meth:`note` words it for the caption (a "-" was said nowhere: a method
    not evaluated on a sequence, an evaluation that scored no window, a rotation-only result's ARPE all looked
    alike)."""

    NOT_EVALUATED = "no evaluation of that method on that sequence among the files"

    def __init__(self):
        self.why: dict[str, list[str]] = {}

    def add(self, text: str, why: str, where: str) -> str:
        if text == "-":
            self.why.setdefault(why, [])
            if where not in self.why[why]:
                self.why[why].append(where)
        return text

    def note(self) -> str:
        if not self.why:
            return ""
        parts = [self.NOT_EVALUATED if why == self.NOT_EVALUATED else f"{why} ({'; '.join(where)})"
                 for why, where in self.why.items()]
        return " A '-' cell: " + "; ".join(parts) + "."


def _data_files_note(rows, sequences, keys) -> str:
    """The caption's sentence on a sequence whose cells were evaluated on different data files (two simulated
    runs of one name, a file re-made or renamed with ``--sequence``): each file and its methods. Nothing where each
    sequence's cells share one file (or the metrics files do not say)."""
    said = []
    for seq in sequences:
        by_file: dict[str, list[str]] = {}
        for r in rows:
            if not r.published and any(k in r.results or k in r.not_scored for k in keys(r, seq)) \
                    and seq in r.data_file:
                by_file.setdefault(r.data_file[seq], []).append(r.method)
        if len(by_file) > 1:
            said.append(f"{seq}: " + "; ".join(f"{f} ({', '.join(m)})" for f, m in by_file.items()))
    return (" Cells of one sequence evaluated on different data files (not one recording): " + " | ".join(said)
            + ".") if said else ""


def _windows_note(columns: list[tuple[str, dict[str, str]]]) -> str:
    """The caption's sentence on the windows each cell averages: ``columns`` = ``[(column, {method: count}), ...]``
    (a count as the caption says it; a method whose file does not say: "not stated"). A column's count is said
    once where its cells agree, else with each method's."""
    said = []
    for column, counts in columns:
        if not counts:
            continue
        by_count: dict[str, list[str]] = {}
        for method, count in counts.items():
            by_count.setdefault(count, []).append(method)
        if len(by_count) == 1:
            said.append(f"{column}: {next(iter(by_count))}")
        else:
            said.append(f"{column}: " + "; ".join(f"{c} ({', '.join(m)})" for c, m in by_count.items()))
    return " Windows per cell: " + " | ".join(said) + "." if said else ""


def _label(method: str, published: bool) -> str:
    return f"{method} (published)" if flag(f"{method}: published", published, TableError) else method


def _render(groups: list[tuple[str, int]], subs: list[str], blocks: list[tuple[str | None, list[list[str]]]],
            fmt: str, caption: str | None) -> str:
    """groups: top header (label, span) over the value columns; subs: one label per value column;
    blocks: (block title or None, rows of [method, values...])."""
    marks = sorted({v for _, rows in blocks for row in rows for v in row[1:] if v[:1] in "<>"})
    if marks:
        caption = (caption or "") + (f" A {' / '.join(repr(m) for m in marks)} cell: a figure that is not 0 but "
                                     "rounds to 0 at its column's precision.")
    if fmt == "markdown":
        titled = any(title is not None for title, _ in blocks)
        head = (["Block"] if titled else []) + ["Method"]
        cols = []
        col = 0
        for label, span in groups:
            for s in subs[col:col + span]:
                cols.append(f"{label} {s}".strip())
            col += span
        lines = ["| " + " | ".join(map(_markdown_cell, head + cols)) + " |", "|" + "---|" * (len(head) + len(cols))]
        for title, rows in blocks:
            for row in rows:
                lead = [title] if titled else []
                lines.append("| " + " | ".join(map(_markdown_cell, lead + row)) + " |")
        text = "\n".join(lines)
        return (text + f"\n\n{caption}" if caption else text) + "\n"
    if fmt == "latex":
        ncols = 1 + len(subs)
        lines = [r"% needs \usepackage{booktabs} (\toprule, \midrule, \cmidrule, \bottomrule)",
                 r"\begin{tabular}{l" + "c" * len(subs) + "}", r"\toprule"]
        top = [""]
        rules = []
        col = 2
        for label, span in groups:
            name = _latex_escape(label)
            top.append(rf"\multicolumn{{{span}}}{{c}}{{{name}}}" if span > 1 else name)
            rules.append(rf"\cmidrule(lr){{{col}-{col + span - 1}}}")
            col += span
        if any(label for label, _ in groups):
            lines.append(" & ".join(top) + r" \\")
            lines.append(" ".join(rules))
        lines.append(" & ".join(["Method"] + [_latex_escape(s) for s in subs]) + r" \\")
        for title, rows in blocks:
            lines.append(r"\midrule")
            if title is not None:
                lines.append(rf"\multicolumn{{{ncols}}}{{l}}{{{_latex_escape(title)}}} \\")
            for row in rows:
                values = [v.replace("<", "$<$").replace(">", "$>$") for v in row[1:]]  # (text mode: "<" is "¡")
                lines.append(" & ".join([_latex_escape(row[0])] + values) + r" \\")
        lines += [r"\bottomrule", r"\end{tabular}"]
        if caption:  # (a comment: a line break in a name would end it)
            lines.append("% " + " ".join(caption.split()))
        return "\n".join(lines) + "\n"
    raise TableError(f"unknown table format {fmt!r}; use 'markdown' or 'latex'")


def flow_table(rows: Iterable[FlowRow], fmt: str = "markdown", include_published: bool = False, *,
               sequences: Sequence[str] = FLOW_SEQUENCES, dts: Sequence[int] = (1, 4),
               aee_digits: int = 2, outlier_digits: int = 1) -> str:
    """The paper's flow table: a block per dt, a row per method, AEE and % outlier per sequence.

    Args:
        rows: :class:`FlowRow` results (for example from :func:`load_results`).
        fmt: "markdown" or "latex".
        include_published: append the rows of :data:`PUBLISHED_FLOW`, marked "(published)".
        sequences, dts: columns and row blocks. Missing figures are shown as "-"; a method without
            any figure for a dt has no row in that block.
    """
    rows = list(rows) + (list(PUBLISHED_FLOW) if flag("include_published", include_published, TableError) else [])
    protocols = sorted({r.protocol for r in rows if r.protocol})
    blocks = []
    partial: list[str] = []
    counts: dict[tuple, dict[str, str]] = {(seq, int(dt)): {} for dt in dts for seq in sequences}
    dashes = _Dashes()
    for dt in dts:
        body = []
        for r in rows:
            if not any((seq, int(dt)) in r.results or (seq, int(dt)) in r.not_scored for seq in sequences):
                continue  # no figures for this dt: no row in its block
            cells = [_label(r.method, r.published)]
            for seq in sequences:
                aee, out = r.results.get((seq, int(dt)), (None, None))
                if not r.published and (seq, int(dt)) in r.results:
                    n = r.windows.get((seq, int(dt)))
                    counts[(seq, int(dt))][r.method] = "not stated" if n is None else str(n)
                where = f"{r.method}, {seq}, dt = {dt}"
                why = (r.not_scored[(seq, int(dt))] if (seq, int(dt)) in r.not_scored else "no window scored"
                       if (seq, int(dt)) in r.results else _Dashes.NOT_EVALUATED)
                cells += [dashes.add(_cell(aee, aee_digits, f"{where}: AEE"), why, where),
                          dashes.add(_cell(out, outlier_digits, f"{where}: % outlier"), why, where)]
                n, total = r.coverage.get((seq, int(dt)), (0, 0))
                if aee is not None and n < total:
                    partial.append(f"{r.method}, {seq}, dt = {dt}: {n} / {total}")
            body.append(cells)
        blocks.append((_frames(dt), body))
    caption = ("AEE in pixels, over the pixels with at least one event and a nonzero GT flow; % outlier per the "
               "protocol (standard: the full frame, minus the car hood outdoors, share of pixels with EE > 3 px; "
               "evflownet: EV-FlowNet's central 256 x 256 crop, 1 - share with EE < 3 px).")
    if protocols:
        caption += " Protocol: " + ", ".join(protocols) + "."
    # (only where one is shown, as the egomotion and depth tables say theirs: under columns none of them has a
    # figure in, the published rows have no row in any block, and the caption still named them)
    if any(r.published and any((seq, int(dt)) in r.results for seq in sequences for dt in dts) for r in rows):
        caption += (" Published rows: as reported in Zhu et al. 2019 (CVPR), the optical flow table (EV-FlowNet's "
                    "row as given there), under their own evaluation (EV-FlowNet's: the central 256 x 256 crop), not "
                    "necessarily this table's protocol.")
    caption += _section_note(rows, sequences, lambda r, seq: [(seq, int(dt)) for dt in dts])
    caption += _data_files_note(rows, sequences, lambda r, seq: [(seq, int(dt)) for dt in dts])
    caption += _windows_note([(f"{seq}, {_frames(dt)}", c) for (seq, dt), c in counts.items()])
    caption += _coverage_note(partial) + dashes.note()
    return _render([(s, 2) for s in sequences], ["AEE", "% Outlier"] * len(sequences), blocks, fmt, caption)


def egomotion_table(rows: Iterable[EgomotionRow], fmt: str = "markdown", include_published: bool = False, *,
                    sequences: Sequence[str] = EGOMOTION_SEQUENCES) -> str:
    """ARPE (deg) and ARRE (rad) per sequence, a row per method; ARRE norms are stated in the caption."""
    published = [r for r in (PUBLISHED_EGOMOTION if flag("include_published", include_published, TableError) else ())
                 if any(seq in r.results for seq in sequences)]  # (a row of "-" said nothing: as the flow table's)
    # a method without a figure in the columns has no row, as in the flow table (its results are for other
    # sequences: cmax tables says which)
    rows = [r for r in rows if any(seq in r.results for seq in sequences)] + published
    body = []
    partial: list[str] = []
    counts: dict[str, dict[str, str]] = {seq: {} for seq in sequences}
    dashes = _Dashes()
    for r in rows:
        cells = [_label(r.method, r.published)]
        for seq in sequences:
            arpe, arre = r.results.get(seq, (None, None))
            where = f"{r.method}, {seq}"
            held = seq in r.results
            why_arpe = (_Dashes.NOT_EVALUATED if not held else "ARPE of a rotation-only result (no translation)"
                        if arpe is None else "ARPE: no window with a predicted and a GT translation")
            why_arre = "no window scored" if held else _Dashes.NOT_EVALUATED
            if not r.published and seq in r.results:
                n_arpe, n_arre = r.windows.get(seq, (None, None))
                counts[seq][r.method] = ("not stated" if n_arre is None else str(n_arre) if n_arpe in (None, n_arre)
                                         else f"{n_arpe} (ARPE), {n_arre} (ARRE)")
            cells += [dashes.add(_cell(arpe, 2, f"{where}: ARPE"), why_arpe, where),
                      dashes.add(_cell(arre, 5, f"{where}: ARRE"), why_arre, where)]
            n, total = r.coverage.get(seq, (0, 0))
            if (arpe is not None or arre is not None) and n < total:
                partial.append(f"{r.method}, {seq}: {n} / {total}")
        body.append(cells)
    norms = sorted({f"{r.method}: {r.arre_norm}" for r in rows if r.arre_norm})
    caption = "ARPE in degrees, ARRE in radians." + _dt_note(rows, sequences)
    if norms:
        caption += (" ARRE norm (angle = rotation angle, frobenius = sqrt(2) x angle): "
                    + "; ".join(norms) + ".")
    if published:
        caption += (" Published rows: as reported in Zhu et al. 2019 (CVPR), the egomotion table (outdoor_day1; "
                    "SFMLearner as trained and evaluated there), under their own evaluation; the ARRE norm there "
                    "is ||logm(R_pred^T R_gt)||_2, not stated further.")
    caption += _section_note(rows, sequences, lambda r, seq: [seq])
    caption += _data_files_note(rows, sequences, lambda r, seq: [seq])
    caption += _windows_note(list(counts.items()))
    caption += _coverage_note(partial) + dashes.note()
    return _render([(s, 2) for s in sequences], ["ARPE (deg)", "ARRE (rad)"] * len(sequences),
                   [(None, body)], fmt, caption)


def depth_table(rows: Iterable[DepthRow], fmt: str = "markdown", include_published: bool = False, *,
                sequences: Sequence[str] = DEPTH_SEQUENCES,
                thresholds: Sequence[int] = DEPTH_THRESHOLDS) -> str:
    """Mean depth error (m) at each threshold per sequence, a row per method; the caption names the frames a
    non-finite prediction left out and, as the flow's and egomotion's, the cells over fewer windows than were
    evaluated (:attr:`DepthRow.coverage`)."""
    published = [r for r in (PUBLISHED_DEPTH if flag("include_published", include_published, TableError) else ())
                 if any(seq in r.results for seq in sequences)]  # (a row of "-" said nothing: as the flow table's)
    rows = [r for r in rows if any(seq in r.results for seq in sequences)] + published  # (as the egomotion table's)
    body, partial, gaps = [], [], []
    counts: dict[str, dict[str, str]] = {seq: {} for seq in sequences}
    dashes = _Dashes()
    for r in rows:
        cells = [_label(r.method, r.published)]
        for seq in sequences:
            by_thr = r.results.get(seq, {})
            where = f"{r.method}, {seq}"
            if not r.published and seq in r.results:
                n = {c: r.windows.get(seq, {}).get(c) for c in thresholds}
                counts[seq][r.method] = ("not stated" if None in n.values() else str(n[thresholds[0]])
                                         if len(set(n.values())) == 1
                                         else ", ".join(f"{k} at {c} m" for c, k in n.items()))
            cells += [dashes.add(_cell(by_thr.get(c), 2, f"{where}: depth error at {c} m"),
                                 "no frame scored at the threshold" if seq in r.results else _Dashes.NOT_EVALUATED,
                                 f"{where}, {c} m" if seq in r.results else where) for c in thresholds]
            left_out = {c: n for c, n in r.skipped.get(seq, {}).items() if n and c in thresholds}
            if left_out:
                partial.append(f"{r.method}, {seq}: " + ", ".join(f"{n} at {c} m" for c, n in sorted(left_out.items())))
            # the thresholds of a figure over fewer windows than were evaluated, grouped by their counts
            short: dict[tuple, list] = {}
            for c in thresholds:
                n, total = r.coverage.get(seq, {}).get(c, (0, 0))
                if by_thr.get(c) is not None and n < total:
                    short.setdefault((n, total), []).append(str(c))
            if short:
                gaps.append(f"{r.method}, {seq}: " + ", ".join(f"{n} / {total} at {', '.join(cs)} m"
                                                              for (n, total), cs in short.items()))
        body.append(cells)
    caption = ("Average depth error in metres over pixels with events and GT below the threshold."
               + _dt_note(rows, sequences))
    if published:
        caption += (" Published rows: as reported in Zhu et al. 2019 (CVPR), the depth table, under their own "
                    "evaluation.")
    if partial:
        caption += (" Frames left out of a cell because the prediction is not finite (NaN or -inf; an infinite "
                    "depth is scored at the 30 m cap since 2026-12-15, left out before) on "
                    "a pixel it scores: " + "; ".join(partial) + ".")
    caption += _section_note(rows, sequences, lambda r, seq: [seq])
    caption += _data_files_note(rows, sequences, lambda r, seq: [seq])
    caption += _windows_note(list(counts.items()))
    caption += _coverage_note(gaps, "a flagged window, one without a GT depth frame near its start or without "
                                    "events, one without an event pixel of GT depth below the threshold, or one "
                                    "whose prediction is not finite there, is left out; scored / evaluated")
    caption += dashes.note()
    return _render([(s, len(thresholds)) for s in sequences], [f"{c} m" for c in thresholds] * len(sequences),
                   [(None, body)], fmt, caption)


# ---------------------------------------------------------------------------------- loading

@dataclass
class Results:
    """Rows gathered from evaluation folders."""

    flow: list[FlowRow]
    egomotion: list[EgomotionRow]
    depth: list[DepthRow]


#: how to keep two evaluations of one method, sequence and dt apart (the duplicate-row errors)
_RENAME = ("; give the evaluations different method names (`cmax evaluate --method NAME`, "
           "the metrics file's 'method'), or pass only one of them")


def _protocol_label(protocol, named: dict | None = None) -> str | None:
    """A metrics file's flow protocol as the tables name it: its ``name`` where its settings are that preset's
    (:data:`eval.protocols.PROTOCOLS`) or not recorded (a file written by hand), else the name and the settings
    that differ. ``get_protocol(name, **overrides)`` keeps the preset's name: a "standard" without the event mask
    was tabulated as "standard", beside (and never refused as mixed with) the preset's. A name of no preset
    (``cmax evaluate --protocol-set``'s ``standard+event_mask=uint8``, or a ``name=`` of the user's) is the
    label of the settings it is first seen with in ``named`` ({name: settings}, filled as the files are read);
    under other settings it is named with those that differ from them."""
    from eval.protocols import PROTOCOLS

    if not isinstance(protocol, dict) or not protocol.get("name"):
        return None
    name = str(protocol["name"])
    preset = PROTOCOLS.get(name)
    settings = {k: v for k, v in protocol.items() if k != "name"}
    if preset is None:
        ref = settings if named is None else named.setdefault(name, settings)
    else:
        ref = json.loads(json.dumps(preset.to_dict()))
    changed = {k: v for k, v in settings.items() if ref.get(k, v) != v}
    if not changed:
        return name
    return f"{name} ({'changed' if preset is not None else 'other settings'}: " + ", ".join(
        f"{k}={v!r}" for k, v in sorted(changed.items())) + ")"


def _norm_said(norm) -> str:
    """How a metrics file's ``arre_norm`` is named in a message."""
    return f"ARRE norm {norm!r}" if norm is not None else "no ARRE norm"


def _windows_evaluated(data: dict) -> int | None:
    """The windows a metrics file's evaluation went over (its flow figures' count, scored or not), less those
    outside the sequence's evaluated section (``section``: the protocol leaves them out, they are no gap in a
    cell). A window the result flagged is counted ``pred_not_ok`` wherever it lies, so the windows inside the
    section are counted from ``windows`` and ``section``; without them, ``n_windows_total`` less the
    ``outside_section`` count. (All of ``n_windows_total`` was the count: a result solved over the whole of
    indoor_flying1, every window inside the section scored, was said to be over part of its windows.)"""
    sec = data.get("section")
    windows = data.get("windows")
    if isinstance(sec, dict) and isinstance(windows, list):
        lo, hi = sec.get("t_start_s"), sec.get("t_end_s")
        try:
            return sum(1 for w in windows if lo <= w["t0_s"] and w["t1_s"] <= hi)
        except (KeyError, TypeError):  # (a file written by hand: the counts below)
            pass
    for key in ("sequence_metrics", "flow_not_evaluated"):
        m = data.get(key) or {}
        total = m.get("n_windows_total")
        if total is not None:
            outside = (m.get("status_counts") or {}).get("outside_section", 0) if isinstance(sec, dict) else 0
            return int(total) - int(outside)
    return None


def check_metrics_format(path, data: dict, *, reader: str = "these tables read", verb: str = "tabulate",
                         hint: str = "; pass folders of cmax evaluate outputs") -> None:
    """TableError naming ``path`` where its ``format`` is not ``cmax evaluate``'s (another tool's metrics.json,
    found by the recursive search) or its ``format_version`` is newer than the one ``reader`` reads (or is no
    positive integer). A file without them (written by hand) is read as the current version. ``reader``,
    ``verb`` and ``hint`` word the message for another command than cmax tables (``cmax info`` uses it)."""
    from cmax.result_file import format_version_problem
    from eval.evaluate import METRICS_FORMAT, METRICS_VERSION

    fmt = data.get("format")
    if fmt is not None and fmt != METRICS_FORMAT:
        raise TableError(f"{path}: format {fmt!r} is not a cmax evaluation's ({METRICS_FORMAT!r}){hint}")
    if "format_version" not in data:
        return
    problem = format_version_problem(path, data["format_version"], METRICS_VERSION, reader=reader,
                                     newer="written by a newer cmax evaluate",
                                     action=f"{verb} it with that cmax, or a later one")
    if problem:
        raise TableError(problem)


def load_results(dirs: Iterable, *, allow_mixed_protocols: bool = False) -> Results:
    """Gather :class:`FlowRow` / :class:`EgomotionRow` / :class:`DepthRow` from every ``metrics.json``
    found (recursively) under ``dirs``; rows keep the order in which methods are first seen.

    Raises:
        TableError: no metrics.json found, an unreadable file, another ``format`` or a newer
            ``format_version`` than :func:`eval.evaluate.evaluate_flow` writes, a missing field, the same
            (method, sequence, dt) twice, or flow results under different protocols (unless allowed).
    """
    allow_mixed_protocols = flag("allow_mixed_protocols", allow_mixed_protocols, TableError)  # ("no" allowed them)
    files: list[Path] = []
    for d in dirs:
        d = Path(d)
        if d.is_file() and d.name == "metrics.json":
            files.append(d)
        elif d.is_dir():
            found = sorted(d.rglob("metrics.json"))
            if not found:
                raise TableError(f"{d}: no metrics.json found")
            files += found
        else:
            raise TableError(f"{d}: not a folder or a metrics.json file")
    flow: dict[str, FlowRow] = {}
    # (keyed by (method, dt): a method's dt = 1 and dt = 4 results of one sequence are two rows, see _rows_by_method)
    ego: dict[tuple, EgomotionRow] = {}
    depth: dict[tuple, DepthRow] = {}
    seen: dict[tuple, Path] = {}
    protocols: dict[str, Path] = {}
    named_protocols: dict[str, dict] = {}  # (a protocol name of no preset: the settings it was first read with)
    method_norm: dict[str, str | None] = {}  # (the ARRE norm each method's first egomotion file states)
    norm_from: dict[str, Path] = {}  # (the file each egomotion row's ARRE norm was first read from)
    section_from: dict[str, dict[str, Path]] = {}  # {sequence: {part scored: the first file that scored it}}
    for path in files:
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:  # (ValueError: not JSON, or not UTF-8 text at all)
            raise TableError(f"{path}: cannot read ({exc})") from exc
        if not isinstance(data, dict):
            raise TableError(f"{path}: top level must be an object")
        check_metrics_format(path, data)
        try:
            method = str(data.get("method") or path.parent.name)
            if "sequence" not in data:
                raise TableError(f"{path}: missing key 'sequence'")
            seq = str(data["sequence"])
            section = _section_label(data.get("section"))
            section_from.setdefault(seq, {}).setdefault(section, path)
            data_file = (data.get("files") or {}).get("data")
            if "sequence_metrics" in data:
                if "dt" not in data:
                    raise TableError(f"{path}: missing key 'dt'")
                dt = _number(data["dt"], "dt", integer=True)  # (int() read 1.5 frames, or "1")
                m = data["sequence_metrics"]
                for key in ("aee", "outlier_pct"):
                    if key not in m:
                        raise TableError(f"{path}: missing key 'sequence_metrics/{key}'")
                key = ("flow", method, seq, dt)
                if key in seen:
                    raise TableError(f"{path}: {method} / {seq} / dt={dt} already given by {seen[key]}{_RENAME}")
                seen[key] = path
                proto = _protocol_label(data.get("protocol"), named_protocols)
                if proto:
                    protocols.setdefault(proto, path)
                row = flow.setdefault(method, FlowRow(method, protocol=proto))
                row.section[seq] = section
                if data_file is not None:
                    row.data_file[seq] = str(data_file)
                if row.protocol != proto and not allow_mixed_protocols:
                    raise TableError(f"{path}: method {method} mixes protocols {row.protocol!r} and {proto!r}")
                row.results[(seq, dt)] = (_real(m["aee"], f"{path}: sequence_metrics/aee"),
                                          _real(m["outlier_pct"], f"{path}: sequence_metrics/outlier_pct"))
                if "n_windows" in m:
                    row.windows[(seq, dt)] = int(m["n_windows"])
                if "n_windows" in m and "n_windows_total" in m:
                    row.coverage[(seq, dt)] = (int(m["n_windows"]), _windows_evaluated(data))
            elif isinstance(data.get("flow_not_evaluated"), dict) and "dt" in data:
                # an evaluation that scored no window (every one flagged, or none in the section): its row's
                # cells are "-", and the caption says why (it had no row at all, or a "-" like a missing file)
                dt = _number(data["dt"], "dt", integer=True)
                key = ("flow", method, seq, dt)
                if key in seen:
                    raise TableError(f"{path}: {method} / {seq} / dt={dt} already given by {seen[key]}{_RENAME}")
                seen[key] = path
                counts = data["flow_not_evaluated"].get("status_counts") or {}
                proto = _protocol_label(data.get("protocol"), named_protocols)
                row = flow.setdefault(method, FlowRow(method, protocol=proto))
                row.section[seq] = section
                if data_file is not None:
                    row.data_file[seq] = str(data_file)
                row.not_scored[(seq, dt)] = "evaluated, no window scored" + (
                    " (" + ", ".join(f"{k} {n}" for k, n in sorted(counts.items())) + ")" if counts else "")
            # a rotation-only result (no linear velocity) gives its row an ARRE and no ARPE
            rotation_only = "egomotion" not in data and (data.get("rotation") or {}).get("arre_rad") is not None
            if "egomotion" in data or rotation_only:
                e = data["egomotion"] if not rotation_only else data["rotation"]
                ego_dt = None if data.get("dt") is None else _number(data["dt"], "dt", integer=True)
                key = ("ego", method, seq, ego_dt)
                if key in seen:
                    raise TableError(f"{path}: egomotion of {method} / {seq}"
                                     + ("" if ego_dt is None else f" / dt={ego_dt}")
                                     + f" already given by {seen[key]}{_RENAME}")
                seen[key] = path
                norm = e.get("arre_norm")
                row_e = ego.setdefault((method, ego_dt), EgomotionRow(method, arre_norm=norm))
                row_e.section[seq] = section
                if data_file is not None:
                    row_e.data_file[seq] = str(data_file)
                # a row's ARRE cells share the one norm its caption states (that of the first file read was
                # stated for all: a later file's frobenius ARRE, sqrt(2) x the angle, was labelled an angle)
                first = norm_from.setdefault(method, path)
                first_norm = method_norm.setdefault(method, norm)  # (a method's rows at each dt may be one row)
                if norm != first_norm:
                    raise TableError(f"{path}: egomotion of {method} / {seq} states {_norm_said(norm)}, while "
                                     f"{first} states {_norm_said(first_norm)}; a row's ARRE is in one norm "
                                     "(a frobenius ARRE is sqrt(2) x the angle's): re-evaluate both with one cmax "
                                     "evaluate (it writes 'angle'), state the norm in the metrics file's "
                                     "egomotion/arre_norm, or give the evaluations different method names "
                                     "(`cmax evaluate --method NAME`)")
                name = "rotation" if rotation_only else "egomotion"
                if data.get("dt") is not None:
                    row_e.dt[seq] = _number(data["dt"], "dt", integer=True)
                row_e.results[seq] = (None if rotation_only else _real(e["arpe_deg"], f"{path}: {name}/arpe_deg"),
                                      _real(e["arre_rad"], f"{path}: {name}/arre_rad"))
                if "n_windows" in e:
                    row_e.windows[seq] = (None if rotation_only else int(e.get("arpe_n_windows", e["n_windows"])),
                                          int(e["n_windows"]))
                total = _windows_evaluated(data)
                if "n_windows" in e and total is not None:
                    # the ARPE of a cell may be over fewer windows than its ARRE (those with a translation)
                    scored = int(e["arpe_n_windows"] if "arpe_n_windows" in e and not rotation_only
                                 else e["n_windows"])
                    row_e.coverage[seq] = (scored, total)
            if "depth" in data:
                depth_dt = None if data.get("dt") is None else _number(data["dt"], "dt", integer=True)
                key = ("depth", method, seq, depth_dt)
                if key in seen:
                    raise TableError(f"{path}: depth of {method} / {seq}"
                                     + ("" if depth_dt is None else f" / dt={depth_dt}")
                                     + f" already given by {seen[key]}{_RENAME}")
                seen[key] = path
                row_d = depth.setdefault((method, depth_dt), DepthRow(method))
                row_d.section[seq] = section
                if data_file is not None:
                    row_d.data_file[seq] = str(data_file)
                if data.get("dt") is not None:
                    row_d.dt[seq] = _number(data["dt"], "dt", integer=True)
                # (null: no frame scored at that threshold, as cmax evaluate writes a NaN; shown as "-")
                row_d.results[seq] = {int(float(c)): float("nan") if v is None else _real(v, f"{path}: depth/{c}")
                                      for c, v in data["depth"].items()}
                skipped = (data.get("depth_details") or {}).get("skipped") or {}
                row_d.skipped[seq] = {int(k[len("nonfinite_prediction_"):-1]): int(n) for k, n in skipped.items()
                                      if k.startswith("nonfinite_prediction_") and k.endswith("m")}
                # the windows each threshold's figure averages (cmax evaluate's per_threshold n_frames) of those
                # evaluated, as the flow's and egomotion's cells (a file without the counts: no note)
                per_thr = (data.get("depth_details") or {}).get("per_threshold") or {}
                row_d.windows[seq] = {int(float(c)): int(v["n_frames"]) for c, v in per_thr.items()
                                      if v.get("n_frames") is not None}
                total = _windows_evaluated(data)
                if total is not None:
                    row_d.coverage[seq] = {int(float(c)): (int(v["n_frames"]), total) for c, v in per_thr.items()
                                           if v.get("n_frames") is not None}
        except TableError:
            raise
        except (AttributeError, KeyError, TypeError, ValueError) as exc:  # a field of the wrong kind
            raise TableError(f"{path}: bad or missing field ({type(exc).__name__}: {exc})") from exc
    if len(protocols) > 1 and not allow_mixed_protocols:
        where = ", ".join(f"{p} ({f})" for p, f in protocols.items())
        raise TableError(f"flow results use different protocols: {where}; evaluate with one protocol "
                         "or pass allow_mixed_protocols (`cmax tables --allow-mixed-protocols`)")
    mixed = {seq: parts for seq, parts in section_from.items() if len(parts) > 1}
    if mixed and not allow_mixed_protocols:
        seq, parts = next(iter(mixed.items()))
        where = " and ".join(f"{label} in {f}" for label, f in parts.items())
        raise TableError(f"{seq} is scored over {where}: a table's cells of one sequence score the same windows; "
                         "evaluate them alike (cmax evaluate with or without --all-windows) or pass "
                         "allow_mixed_protocols (`cmax tables --allow-mixed-protocols`; the caption then says "
                         "which method scored which)")
    return Results(list(flow.values()), _rows_by_method(ego), _rows_by_method(depth))


def _rows_by_method(parts: dict) -> list:
    """The egomotion or depth rows of ``parts`` ({(method, dt): row}): one row per method where its results at each
    dt are of different sequences (the demo's stereo row: dt = 1 on one drive, dt = 4 on the others; the caption
    states each sequence's dt), else a row per dt, labelled ``METHOD (dt = N)``: a method's dt = 1 and dt = 4
    results of one sequence (they were refused as given twice)."""
    by_method: dict[str, list] = {}
    for (method, dt), row in parts.items():
        by_method.setdefault(method, []).append((dt, row))
    rows = []
    for method, items in by_method.items():
        seqs = [set(row.results) for _, row in items]
        if len(items) > 1 and sum(len(s) for s in seqs) != len(set().union(*seqs)):
            for dt, row in items:
                row.method = f"{method} (dt = {'?' if dt is None else dt})"
                rows.append(row)
            continue
        first = items[0][1]
        for _, row in items[1:]:
            for f in dataclasses.fields(row):
                if isinstance(getattr(row, f.name), dict):
                    getattr(first, f.name).update(getattr(row, f.name))
        rows.append(first)
    return rows


def tables_from_dirs(dirs: Iterable, fmt: str = "markdown", include_published: bool = False, *,
                     allow_mixed_protocols: bool = False) -> str:
    """Everything ``cmax tables DIR [DIR ...]`` prints: the flow table, then the egomotion and depth
    tables when any folder holds such results (published rows optional)."""
    return results_tables(load_results(dirs, allow_mixed_protocols=allow_mixed_protocols), fmt, include_published)


def results_tables(res: Results, fmt: str = "markdown", include_published: bool = False,
                   sequences: Sequence[str] | None = None) -> str:
    """The flow table, then the egomotion and depth tables where ``res`` holds such results, with the
    paper's columns or, given ``sequences`` (e.g. simulated ones), those sequences as the columns of
    all three (``cmax tables --sequences``, the demo's tables)."""
    cols = {} if sequences is None else {"sequences": tuple(sequences)}
    include_published = flag("include_published", include_published, TableError)
    parts = []
    if res.flow or include_published:
        parts.append(flow_table(res.flow, fmt, include_published, **cols))
    # (a table none of whose rows has a figure in its columns would be its header alone: cmax tables notes the
    # results the columns leave out)
    def shown(rows, published, default) -> bool:
        seqs = cols.get("sequences", default)
        return any(seq in r.results for r in rows + (list(published) if include_published else []) for seq in seqs)

    if res.egomotion and shown(res.egomotion, PUBLISHED_EGOMOTION, EGOMOTION_SEQUENCES):
        parts.append(egomotion_table(res.egomotion, fmt, include_published, **cols))
    if res.depth and shown(res.depth, PUBLISHED_DEPTH, DEPTH_SEQUENCES):
        parts.append(depth_table(res.depth, fmt, include_published, **cols))
    return "\n".join(parts)


def write_text_atomic(path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (see :mod:`cmax.atomic`)."""
    return _write_text_atomic(path, text)


# ------------------------------------------------------------------------------- DSEC optical flow

#: The ``protocol`` of :func:`eval.dsec_flow.evaluate_dsec_flow`'s score files.
DSEC_FLOW_PROTOCOL = "dsec_forward"
_DSEC_COLUMNS = (("epe_px", "EPE", 3), ("1pe_percent", "1PE", 2), ("3pe_percent", "3PE", 2), ("ae_deg", "AE", 2))


def is_dsec_flow_scores(path) -> bool:
    """Whether ``path`` is a JSON file of ``cmax evaluate-dsec-flow --out`` (its ``protocol``)."""
    path = Path(path)
    if not (path.is_file() and path.suffix.lower() == ".json"):
        return False
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("protocol") == DSEC_FLOW_PROTOCOL


def find_dsec_flow_scores(paths: Iterable) -> list[Path]:
    """The DSEC score files among ``paths`` (files) and under them (folders, searched recursively)."""
    found: list[Path] = []
    for p in map(Path, paths):
        candidates = [p] if p.is_file() else sorted(p.rglob("*.json")) if p.is_dir() else []
        found += [c for c in candidates if c.name != "metrics.json" and is_dsec_flow_scores(c)]
    return found


def dsec_flow_table(files: Iterable, fmt: str = "markdown") -> str:
    """DSEC's optical-flow figures of score files (``cmax evaluate-dsec-flow --out``): a row per method, per
    sequence the pooled EPE (px), 1PE and 3PE (%) and AE (deg). A TableError naming the file where one lacks a
    figure, or where two hold the same method and sequence."""
    rows: dict[str, dict[str, dict]] = {}
    seen: dict[tuple, Path] = {}
    partial = []
    scored_of: dict[tuple, int] = {}  # {(method, sequence): windows its figures pool}
    for path in map(Path, files):
        try:
            data = json.loads(path.read_text())
            method, seq, pooled = str(data["method"]), str(data["sequence"]), data["pooled"]
            figures = {key: _real(pooled[key], f"{path}: pooled {key}") for key, _, _ in _DSEC_COLUMNS}
            scored, total = int(data["n_scored"]), int(data["n_gt_windows"])
        except (OSError, ValueError) as exc:
            raise TableError(f"{path}: cannot read ({exc})") from exc
        except (KeyError, TypeError) as exc:
            raise TableError(f"{path}: not a DSEC score file of cmax evaluate-dsec-flow (missing {exc})") from exc
        if (method, seq) in seen:
            raise TableError(f"{path}: {method} on {seq} is also in {seen[(method, seq)]}")
        seen[(method, seq)] = path
        rows.setdefault(method, {})[seq] = figures
        scored_of[(method, seq)] = scored
        if scored < total:
            partial.append(f"{method}, {seq}: {scored} / {total}")
    if not rows:
        raise TableError("no DSEC score file (cmax evaluate-dsec-flow --out SCORES.json)")
    sequences = sorted({seq for r in rows.values() for seq in r})
    body = []
    dashes = _Dashes()
    for method, by_seq in rows.items():
        cells = [method]
        for seq in sequences:
            f = by_seq.get(seq, {})
            why = "no window scored" if seq in by_seq else _Dashes.NOT_EVALUATED
            cells += [dashes.add(_cell(f.get(key), digits, f"{method}, {seq}: {label}"), why, f"{method}, {seq}")
                      for key, label, digits in _DSEC_COLUMNS]
        body.append(cells)
    caption = ("DSEC optical flow (forward, the rectified left event camera): EPE in pixels, 1PE / 3PE the share "
               "of valid GT pixels with an endpoint error above 1 / 3 px, AE in degrees; pooled over every valid "
               "pixel of the scored windows (cmax evaluate-dsec-flow).")
    caption += _windows_note([(seq, {m: str(scored_of[(m, seq)]) for m in rows if (m, seq) in scored_of})
                              for seq in sequences])
    if partial:
        caption += " Windows scored of the GT's: " + "; ".join(partial) + "."
    caption += dashes.note()
    return _render([(seq, len(_DSEC_COLUMNS)) for seq in sequences], [label for _, label, _ in _DSEC_COLUMNS]
                   * len(sequences), [(None, body)], fmt, caption)
