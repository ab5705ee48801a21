"""Commands on recorded data: importing your own flight, exporting flight logs (filled in by issue 21)."""

from __future__ import annotations

__all__ = ["add_parsers"]


def add_parsers(sub) -> None:
    """Register this module's subcommands on the ``circumnav`` subparsers ``sub``."""
