"""Who is whose neighbour: the static index tables of an N-agent swarm (all-to-all).

Agent i keeps M = N - 1 neighbour slots; slot m holds agent ``neighbour_table(N)[i, m]``.
The UWB links are the unordered pairs of :func:`link_table`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["neighbour_table", "link_table"]


def neighbour_table(n: int) -> np.ndarray:
    """(N, N-1): row i lists the other agents j != i in increasing order (static)."""
    return np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int32)


def link_table(n: int):
    """Unordered links (L, 2) with i < j, and (N, N-1) the link index of (i, nbr[i, m])."""
    links = [(i, j) for i in range(n) for j in range(i + 1, n)]
    index = {pair: k for k, pair in enumerate(links)}
    nbr = neighbour_table(n)
    of = np.array([[index[(min(i, j), max(i, j))] for j in nbr[i]] for i in range(n)], dtype=np.int32)
    return np.array(links, dtype=np.int32).reshape(-1, 2), of
