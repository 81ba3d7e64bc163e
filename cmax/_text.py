"""Text tables of timed rows (IMU samples, camera poses): one reader, its errors naming the file and line."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["line_tokens", "read_timed_rows", "token_lines"]


def line_tokens(line: str) -> list[str]:
    """The values of one line of the text layouts read here (events, IMU samples, poses, calib.txt): separated by
    whitespace or commas, ``#`` starting a comment."""
    return line.split("#", 1)[0].replace(",", " ").split()


def token_lines(path: str | os.PathLike, error: type[Exception]) -> list[tuple[int, list[str], str]]:
    """``(line number, values, line)`` of each line of a text file that holds values (:func:`line_tokens`; a UTF-8
    byte-order mark, which some Windows editors write, skipped). ``error`` naming the file where the path is not a
    regular file (a folder, a named pipe: reading one waits for a writer, for ever) or cannot be read."""
    path = Path(path)
    if path.exists() and not path.is_file():
        raise error(f"{path}: not a regular file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read ({exc})") from exc
    out = []
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line_tokens(line)
        if tokens:
            out.append((number, tokens, line))
    return out


def read_timed_rows(path: str | os.PathLike, layout: str, what: str, error: type[Exception],
                    min_rows: int = 2) -> tuple[np.ndarray, list[int]]:
    """``(rows, line numbers)``: the rows of a text file of one ``layout`` per line (e.g. ``"t ax ay az gx gy
    gz"``: as many values as it has names, the first a time in seconds), values separated by whitespace or
    commas, ``#`` starting a comment, as a (N, values) float64 array, and each row's line number (for the
    callers' own checks' errors). ``error`` (naming the file and line, and ``what`` a row is) where a line holds
    another number of values or text, a value is NaN/inf, the times do not strictly increase, or there are
    fewer than ``min_rows`` rows; where the path is not a regular file (a folder, a named pipe) or cannot be
    read."""
    path = Path(path)
    n = len(layout.split())
    rows, lines = [], []
    for number, tokens, line in token_lines(path, error):
        if len(tokens) != n:
            raise error(f"{path}: line {number}: expected one {what} '{layout}' ({n} values), got {len(tokens)}: "
                        f"{line.strip()[:80]!r}")
        try:
            rows.append([float(v) for v in tokens])
        except ValueError:
            raise error(f"{path}: line {number}: not numbers: {line.strip()[:80]!r}") from None
        lines.append(number)
    if len(rows) < min_rows:
        raise error(f"{path}: {len(rows)} {what}(s); at least {min_rows} are needed (around each window)")
    a = np.array(rows)
    bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
    if bad.size:
        raise error(f"{path}: line {lines[bad[0]]}: holds NaN/inf")
    steps = np.flatnonzero(~(np.diff(a[:, 0]) > 0))
    if steps.size:
        i = int(steps[0])
        raise error(f"{path}: line {lines[i + 1]}: time {float(a[i + 1, 0])!r} is not after the one before it "
                    f"({float(a[i, 0])!r}): the times must be strictly increasing")  # (float: numpy's repr)
    return a, lines
