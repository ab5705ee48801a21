"""What every ``circumnav`` command module shares: argument types and the ``--json`` printer.

A leaf of ``cli/`` (imports nothing of it), so the parser and each command module can use it
without an import circle.
"""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["positive_int", "print_json"]


def positive_int(v: str) -> int:
    """argparse type: an integer >= 1."""
    i = int(v)
    if i < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {v}")
    return i


def print_json(obj) -> None:
    """One JSON object on stdout (numpy scalars as floats), newline-terminated."""
    json.dump(obj, sys.stdout, indent=2, default=float)
    sys.stdout.write("\n")
