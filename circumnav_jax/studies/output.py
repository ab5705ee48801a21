"""The studies' one output helper: headless matplotlib figures (PNG) and ``results.json``.

Every study writes, beside its summary, PNG figures (:func:`save`) and ``results.json``
(:func:`write_results`); its report module writes ``report.md`` from the same summary.
"""

from __future__ import annotations

import json
import os

__all__ = ["pyplot", "save", "write_results"]


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, out_dir: str, name: str, dpi: int = 110) -> str:
    """tight_layout, write ``out_dir/name``, close the figure; returns ``name``."""
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, name), dpi=dpi)
    pyplot().close(fig)
    return name


def write_results(out_dir: str, summary: dict, default=None) -> str:
    """Write ``summary`` to ``out_dir/results.json`` (indented; ``default`` converts what JSON
    cannot hold); returns the path."""
    path = os.path.join(out_dir, "results.json")
    with open(path, "w") as fh:
        json.dump(summary, fh, indent=2, default=default)
    return path
