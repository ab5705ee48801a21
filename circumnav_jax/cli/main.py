"""The ``circumnav`` entry point (``circumnav = "circumnav_jax.cli.main:main"``;
``python -m circumnav_jax.cli.main ...``). The subcommands: :mod:`circumnav_jax.cli.parser`
(arguments) and :mod:`circumnav_jax.cli.commands` (what they run).

Errors end in one line on stderr naming what is wrong, never a traceback, and an exit status:

- 2, usage: a bad option or value (argparse, or a ``ValueError`` from a configuration check),
  a missing or unreadable input file;
- 1, runtime failure: a missing optional dependency (with the extra that provides it), an
  unreachable Dask scheduler or other I/O failure, a floating-point error, an unexpected
  exception (its traceback only with ``CIRCUMNAV_DEBUG=1``);
- 130, interrupted (Ctrl-C).

With ``--json`` the error is also printed on stdout as one JSON object
``{"error": message, "kind": ..., "exit_code": n}``, so a caller that parses stdout always
gets JSON.
"""

from __future__ import annotations

import json
import os
import sys

from circumnav_jax.cli.parser import build_parser

__all__ = ["main", "classify_error"]

EXTRAS = {
    "filterpy": "bench", "distributed": "dist", "dask": "dist", "serial": "px4", "pymavlink": "px4",
    "pyulog": "ulog", "nbclient": "notebooks", "nbformat": "notebooks", "ipykernel": "notebooks",
    "pyarrow": "logs",
}
"""The optional extra (``pip install "circumnav-jax[EXTRA]"``) that provides each optional module."""


def classify_error(e: BaseException) -> tuple[str, str, int]:
    """(kind, one-line message, exit status) of an exception raised by a command."""
    if isinstance(e, KeyboardInterrupt):
        return "interrupted", "interrupted", 130
    if isinstance(e, ModuleNotFoundError):
        top = (e.name or "").split(".")[0]
        hint = f': pip install "circumnav-jax[{EXTRAS[top]}]"' if top in EXTRAS else ""
        return "missing_dependency", f"missing optional dependency {top or e}{hint}", 1
    if isinstance(e, (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)):
        if e.filename is None:  # raised with its own message
            return "file", str(e), 2
        return "file", f"cannot read {e.filename}: {e.strerror or e}", 2
    if isinstance(e, ValueError):  # configuration checks (json.JSONDecodeError is one too)
        return "usage", str(e), 2
    if isinstance(e, ArithmeticError):
        return "floating_point", f"floating-point failure ({type(e).__name__}): {e}", 1
    if isinstance(e, (OSError, TimeoutError)):  # sockets, schedulers, disks
        return "io", f"{type(e).__name__}: {e}", 1
    return "internal", f"{type(e).__name__}: {e} (CIRCUMNAV_DEBUG=1 shows the traceback)", 1


def _report(kind: str, message: str, code: int, as_json: bool) -> int:
    message = " ".join(str(message).split())  # one line
    print(f"circumnav: error: {message}", file=sys.stderr)
    if as_json:
        json.dump({"error": message, "kind": kind, "exit_code": code}, sys.stdout)
        sys.stdout.write("\n")
    return code


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    as_json = "--json" in argv
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help, --version (0) or a usage error (2, already printed as one line)
        code = e.code if isinstance(e.code, int) else 2
        if code and as_json:
            json.dump({"error": "usage error (see stderr)", "kind": "usage", "exit_code": code}, sys.stdout)
            sys.stdout.write("\n")
        return code
    try:
        return args.func(args)
    except BaseException as e:  # noqa: BLE001 - every failure becomes one line and a status
        if isinstance(e, SystemExit):
            raise
        if os.environ.get("CIRCUMNAV_DEBUG") == "1":
            raise
        kind, message, code = classify_error(e)
        return _report(kind, message, code, as_json)


if __name__ == "__main__":
    sys.exit(main())
