"""The ``circumnav`` entry point (``circumnav = "circumnav_jax.cli.main:main"``;
``python -m circumnav_jax.cli.main ...``). The subcommands: :mod:`circumnav_jax.cli.parser`
(arguments) and :mod:`circumnav_jax.cli.commands` (what they run)."""

from __future__ import annotations

import sys

from circumnav_jax.cli.parser import build_parser

__all__ = ["main"]


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ValueError as e:
        print(f"circumnav: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
