"""Seeding that leaves the caller's random state alone.

Library functions that seed torch's global generator (weights are drawn from it when a
module is built) run inside ``torch.random.fork_rng``: within, the same seed gives the
same draws as before, and on return the global generator is as the caller left it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

import torch

F = TypeVar("F", bound=Callable)


def keeps_global_rng(fn: F) -> F:
    """``fn`` run inside ``torch.random.fork_rng``: it may seed torch's global generator;
    its caller's generator is restored when it returns or raises."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with torch.random.fork_rng(devices=[]):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
