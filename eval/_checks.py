"""Argument checks shared by eval's metrics, ground-truth readers and writers, figures and tables: one place
per kind of input (a real-valued array, a bool flag), each raising the caller's own error class and naming the
argument (``cmax.events._number`` is the check of one real number)."""

from __future__ import annotations

from cmax._arrays import flag, real_array  # noqa: F401  (re-exported: the checks live with cmax's)
