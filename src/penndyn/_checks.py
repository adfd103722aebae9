"""Validation at the boundary, shared by the Python API and the command line.

``number`` checks one scalar setting (finite, in range, an integer where one is needed);
``states`` checks the arrays a model or a controller is given (shape, joint count,
finiteness). Both raise ``PenndynError`` subclasses with one-line messages in the style
of scikit-learn's ("q has 5 joints, the model expects 3").
"""

from __future__ import annotations

import math
import numbers
import os
from pathlib import Path
from typing import Any

import numpy as np

from penndyn.errors import DataError, PenndynError


def number(name: str, value: Any, *, low: float | None = None, high: float | None = None,
           low_open: bool = False, integer: bool = False) -> float | int:
    """``value`` as a finite float (or int with ``integer``) in [low, high] (low excluded
    with ``low_open``); a PenndynError naming ``name`` otherwise."""
    kind = "an integer" if integer else "a number"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise PenndynError(f"{name} must be {kind}, got {value!r}")
    if integer and not float(value).is_integer():
        raise PenndynError(f"{name} must be {kind}, got {value!r}")
    x = int(value) if integer else float(value)
    if not math.isfinite(x):
        raise PenndynError(f"{name} must be finite, got {value!r}")
    if low is not None and (x <= low if low_open else x < low):
        raise PenndynError(f"{name} must be {'>' if low_open else '>='} {low:g}, got {x:g}")
    if high is not None and x > high:
        raise PenndynError(f"{name} must be <= {high:g}, got {x:g}")
    return x


def output_file(path: str | os.PathLike[str]) -> Path:
    """``path`` as a file penndyn may write: not a folder, and under a folder (not under
    a file), checked before any work; a PenndynError saying which otherwise."""
    target = Path(path)
    if target.is_dir():
        raise PenndynError(f"{target} is a folder; give a file name")
    parent = target.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise PenndynError(f"{target}: {parent} is not a folder")
    return target


def states(dof: int | None, what: str = "the model", **arrays: Any) -> tuple[np.ndarray, ...]:
    """The named state arrays (q, qd, qdd, ...) as float64 (B, n): one row per sample,
    each with ``dof`` joints (when given) and the same number of rows, all finite. A
    single state (n,) is taken as one row."""
    out, rows = [], None
    for name, value in arrays.items():
        try:
            a = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise DataError(f"{name} must be an array of numbers") from None
        if a.ndim == 1:
            a = a[None, :]
        if a.ndim != 2:
            raise DataError(f"{name} must have shape (samples, joints), got {a.shape}")
        if dof is not None and a.shape[1] != dof:
            raise DataError(f"{name} has {a.shape[1]} joints, {what} expects {dof}")
        if rows is not None and a.shape[0] != rows:
            raise DataError(f"{name} has {a.shape[0]} rows, {next(iter(arrays))} has {rows}")
        rows = a.shape[0]
        if not np.all(np.isfinite(a)):
            raise DataError(f"{name} contains NaN or inf")
        out.append(a)
    return tuple(out)
