"""Errors that penndyn raises for bad input.

Every error names the bad thing and, where there is one, the fix. The command line
prints the message on one line and exits with status 2; any other exception is a bug.
"""

from __future__ import annotations


class PenndynError(Exception):
    """Base class of every error penndyn raises on purpose."""


class PenndynWarning(UserWarning):
    """Input that penndyn uses but that will likely give a poor result (far too little
    data, a joint that never moves, a URDF its parser half read); the command line
    prints each as one line, ``penndyn: warning: ...``."""


class RobotError(PenndynError):
    """An unknown robot name, a bad URDF, or robot parameters that make no sense."""


class DataError(PenndynError):
    """A data set or log that is malformed: NaN, wrong shapes, bad time stamps, missing columns."""


class SimulationError(PenndynError):
    """Simulation settings that cannot work, or an integration that failed."""
