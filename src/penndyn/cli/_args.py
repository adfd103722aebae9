"""Argument types of the command line: every number is checked by ``penndyn._checks``,
the same helper the Python API uses, so a bad value is a one-line usage error (exit 2)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from penndyn._checks import number
from penndyn._checks import output_file as checked_output_file
from penndyn.errors import PenndynError


class UsageError(PenndynError):
    """A command line that argparse refused (an unknown flag, a bad value)."""


class Parser(argparse.ArgumentParser):
    """argparse, with its refusals raised as one-line ``UsageError``s (exit 2 like every
    bad input) instead of a usage dump; ``--help`` still prints the usage."""

    def error(self, message: str):
        raise UsageError(f"{message} (see {self.prog} --help)")


def _parser(convert: Callable[[str], float | int], integer: bool, **bounds
            ) -> Callable[[str], float | int]:
    def parse(text: str) -> float | int:
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{'an integer' if integer else 'a number'} is needed, got {text!r}") from None
        try:
            return number("the value", value, integer=integer, **bounds)
        except PenndynError as exc:
            raise argparse.ArgumentTypeError(str(exc).replace("the value ", "")) from None
    parse.__name__ = "integer" if integer else "number"  # argparse names it in errors
    return parse


def real(low: float | None = None, high: float | None = None, low_open: bool = False
         ) -> Callable[[str], float]:
    """A finite float in [low, high] (low excluded with ``low_open``)."""
    return _parser(float, False, low=low, high=high, low_open=low_open)


def real_or_auto(low: float | None = None) -> Callable[[str], float | str]:
    """``auto`` or a finite float >= low."""
    number = real(low)

    def parse(text: str) -> float | str:
        return "auto" if text == "auto" else number(text)

    parse.__name__ = number.__name__
    return parse


def positive(high: float | None = None) -> Callable[[str], float]:
    """A finite float > 0."""
    return real(0.0, high, low_open=True)


def count(low: int = 1, high: int | None = None) -> Callable[[str], int]:
    """An integer in [low, high]."""
    return _parser(int, True, low=low, high=high)


def output_file(text: str) -> Path:
    """A file to write (``--json FILE``), checked before any work (``_checks.output_file``)."""
    try:
        return checked_output_file(text)
    except PenndynError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
