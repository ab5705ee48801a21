"""The studies' one output helper: matplotlib figures (PNG) and ``results.json``.

Report modules build :class:`matplotlib.figure.Figure` objects (:func:`figure`: no pyplot, no
backend switching, so they draw headless and show inline in a notebook alike) and return them
by PNG name; :func:`save` writes one, :func:`save_all` a name -> Figure mapping.
Every study writes, beside its summary, those PNGs and ``results.json`` (:func:`write_results`);
its report module writes ``report.md`` from the same summary.
"""

from __future__ import annotations

import json
import os
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = ["figure", "save", "save_all", "write_results"]


def figure(figsize, nrows: int = 1, ncols: int = 1, dpi: int = 110, layout: str | None = "tight", **subplots):
    """A new ``Figure(figsize, dpi, layout)`` and ``fig.subplots(nrows, ncols, **subplots)``: ``(fig, axes)``.

    ``layout="tight"`` lays it out at every draw (saved or shown); None for figures whose colour
    bar spans several axes."""
    from matplotlib.figure import Figure  # here: importing a study needs no matplotlib

    fig = Figure(figsize=figsize, dpi=dpi, layout=layout)
    return fig, fig.subplots(nrows, ncols, **subplots)


def save(fig: Figure, out_dir: str, name: str, dpi: int | None = None) -> str:
    """Write ``fig`` to ``out_dir/name`` (at ``dpi``, default the figure's own); returns ``name``."""
    fig.savefig(os.path.join(out_dir, name), dpi=dpi or fig.dpi)
    return name


def save_all(figures: dict, out_dir: str) -> list[str]:
    """:func:`save` every ``{name: Figure}`` under its name; returns the names in order."""
    return [save(fig, out_dir, name) for name, fig in figures.items()]


def write_results(out_dir: str, summary: dict, default=None) -> str:
    """Write ``summary`` to ``out_dir/results.json`` (indented; ``default`` converts what JSON
    cannot hold); returns the path."""
    path = os.path.join(out_dir, "results.json")
    with open(path, "w") as fh:
        json.dump(summary, fh, indent=2, default=default)
    return path
