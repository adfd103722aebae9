"""The ``penndyn`` command line: a thin layer over the library.

Errors that penndyn raises on purpose print one line and exit with status 2.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from penndyn.cli._commands import build_parser
from penndyn.errors import PenndynError


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "handler"):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except PenndynError as exc:
        print(f"penndyn: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("penndyn: interrupted", file=sys.stderr)
        return 130


__all__ = ["main"]
