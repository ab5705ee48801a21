"""Plot helpers shared by the study reports (headless matplotlib, PNG files)."""

from __future__ import annotations

import os

__all__ = ["pyplot", "save"]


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
