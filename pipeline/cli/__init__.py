"""The ``dogmflow`` command line: it only parses and dispatches.

Each area registers its subcommands (``add_commands``); each command calls its stage function and
prints the result. Known input errors (a missing file, a bad config key, an unreadable checkpoint,
a full disk) end as one ``error:`` line naming the path and a non-zero exit; ``-v`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import logging
import sys

from . import data, evaluate, lss, model, online, orchestrate, view

#: The areas, in the order ``dogmflow --help`` lists their commands.
AREAS = (data, orchestrate, lss, model, evaluate, online, view)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dogmflow", description="DOGM scene forecasting: from raw driving logs to a trained predictor."
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging, tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for area in AREAS:
        area.add_commands(sub)
    return parser


def error_line(exc: BaseException) -> str | None:
    """The one-line report of a known input or environment error, or None for a bug."""
    from dogmflow.datasets.errors import DatasetError

    if isinstance(exc, OSError) and not isinstance(exc, FileNotFoundError | NotADirectoryError):
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror or exc}"
    if isinstance(exc, DatasetError | ValueError | FileNotFoundError | NotADirectoryError):
        lines = str(exc).strip().splitlines()
        if len(lines) > 1 and lines[0].startswith("Caught ") and "worker" in lines[0]:
            # torch's DataLoader re-raises a worker's error with its traceback: the last line is
            # "<module>.<Type>: <the message>"
            return lines[-1].split(": ", 1)[-1]
        return lines[0] if lines else type(exc).__name__
    return None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return int(args.func(args) or 0)
    except Exception as exc:
        line = error_line(exc)
        if line is None or args.verbose:
            raise
        print(f"error: {line}", file=sys.stderr)
        return 2
