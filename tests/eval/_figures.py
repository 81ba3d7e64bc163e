"""Shared by the figure tests: the figures a module saves, kept for their tests to read."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def saved_figures(monkeypatch, module) -> dict:
    """The figures ``module.save_figure_png`` saves from now on (the PNGs are still written), by file name: each
    one's axes, which keep their images, titles, legends and colour bars after the figure is saved."""
    saved = {}
    real = module.save_figure_png

    def spy(fig, path, dpi=110):
        saved[Path(path).name] = fig.axes
        return real(fig, path, dpi)

    monkeypatch.setattr(module, "save_figure_png", spy)
    return saved


def image_values(ax) -> np.ndarray:
    """The values an axes' first image shows, float, NaN where masked."""
    return np.ma.filled(ax.images[0].get_array().astype(float), np.nan)


def solve_figure_sources(monkeypatch) -> dict:
    """The event sources ``cmax solve --figure`` draws and measures from now on: ``{"figure": source,
    "contrast": source}``, as :mod:`eval.figures_solve`'s ``save_solve_figure`` and ``contrast_gains`` are given
    them (both still run)."""
    import eval.figures_solve as figures_solve

    seen = {}
    draw, gains = figures_solve.save_solve_figure, figures_solve.contrast_gains

    def figure(path, source, result, **kwargs):
        seen["figure"] = source
        return draw(path, source, result, **kwargs)

    def contrast(source, result, **kwargs):
        seen["contrast"] = source
        return gains(source, result, **kwargs)

    monkeypatch.setattr(figures_solve, "save_solve_figure", figure)
    monkeypatch.setattr(figures_solve, "contrast_gains", contrast)
    return seen
