"""The ``penndyn`` command line: a thin layer over the library.

Errors that penndyn raises on purpose print one line and exit with status 2; errors of
the environment (a full disk, a read-only or missing folder) print one line and exit 1.
A closed pipe (``penndyn robots | head``) ends quietly.
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Sequence

from penndyn.cli._commands import build_parser
from penndyn.errors import PenndynError, PenndynWarning


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status."""
    parser = build_parser()
    previous = warnings.showwarning
    warnings.showwarning = _one_line_warning
    try:
        args = parser.parse_args(argv)
        if not hasattr(args, "handler"):
            parser.print_help()
            return 2
        return int(args.handler(args) or 0)
    except PenndynError as exc:
        print(f"penndyn: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # the reader went away (``| head``): stop quietly; point stdout at nothing so
        # that the interpreter's final flush does not complain either
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except OSError as exc:
        where = f" {exc.filename}" if exc.filename else ""
        print(f"penndyn: cannot use{where}: {_reason(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("penndyn: interrupted", file=sys.stderr)
        return 130
    finally:
        warnings.showwarning = previous


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    """penndyn's own warnings as one line each; others as Python shows them."""
    if issubclass(category, PenndynWarning):
        print(f"penndyn: warning: {' '.join(str(message).split())}", file=sys.stderr)
    else:
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


def _reason(exc: OSError) -> str:
    """Why: a folder to be made where a file of that name stands says so (mkdir's own
    reason, "File exists", hides it)."""
    if (isinstance(exc, FileExistsError) and exc.filename
            and os.path.lexists(exc.filename) and not os.path.isdir(exc.filename)):
        return "it is a file, and a folder is needed there"
    if isinstance(exc, NotADirectoryError):
        return "a part of this path is a file, not a folder"
    return str(exc.strerror or exc)


__all__ = ["main"]
