"""Small helpers of the runtime's loop (:mod:`.runtime`): real-time scheduling of the process
and the percentiles of its statistics."""

from __future__ import annotations

import os

import numpy as np

__all__ = ["_pct", "_realtime"]


def _pct(xs, q):
    return float(np.percentile(xs, q)) if len(xs) else float("nan")


def _realtime(priority):
    """SCHED_FIFO at ``priority`` for this process (Linux; needs CAP_SYS_NICE or root):
    (scheduler description, None) or ("SCHED_OTHER", why not)."""
    if priority is None:
        return "SCHED_OTHER", None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return f"SCHED_FIFO {int(priority)}", None
    except (AttributeError, OSError, PermissionError) as e:
        return "SCHED_OTHER", f"SCHED_FIFO {priority} refused ({e}); running with the default scheduler"
