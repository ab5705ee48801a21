"""Field paths into nested NamedTuples: read and replace one leaf, e.g. ("cl", "control", "kp").

Used wherever a parameter is named by where it lives: sweep parameters, tunables and the
tuned-parameter file.
"""

from __future__ import annotations

__all__ = ["field_path"]


def field_path(path: tuple):
    """Getter ``get(tree)`` and setter ``put(tree, value) -> tree`` of the NamedTuple field path ``path``."""

    def get(a):
        for p in path:
            a = getattr(a, p)
        return a

    def put(a, v, p=path):
        if len(p) == 1:
            return a._replace(**{p[0]: v})
        return a._replace(**{p[0]: put(getattr(a, p[0]), v, p[1:])})

    return get, put
