"""Robot models on Pinocchio: presets, a serial-arm builder, URDF and real arms.

>>> from penndyn import robots
>>> arm = robots.load("robot-a")
>>> arm.dof, arm.mass_matrix([0.0, 0.5, -0.3]).shape
(3, (3, 3))
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from penndyn.errors import RobotError
from penndyn.robots._build import (
    REAL_ROBOTS,
    cylinder_inertia,
    from_urdf,
    load_real,
    real_robots_available,
    serial_arm,
)
from penndyn.robots._presets import (
    DEFAULT_ROBOT,
    PRESETS,
    TABLE1_MAGNITUDES,
    Magnitudes,
    magnitudes,
    table1_scale,
)
from penndyn.robots._robot import Robot

__all__ = [
    "DEFAULT_ROBOT",
    "PRESETS",
    "REAL_ROBOTS",
    "TABLE1_MAGNITUDES",
    "Magnitudes",
    "Robot",
    "cylinder_inertia",
    "from_urdf",
    "known_names",
    "load",
    "load_real",
    "magnitudes",
    "real_robots_available",
    "serial_arm",
    "table1_scale",
]


def known_names() -> list[str]:
    """Names that ``load`` accepts besides URDF paths."""
    return [*PRESETS, *REAL_ROBOTS]


def load(
    name: str | os.PathLike[str], friction: float | Sequence[float] | None = None
) -> Robot:
    """A robot by preset name (``robot-a`` ... ``robot-g``, ``robot-friction``,
    ``robot-5dof``, ``robot-7dof``), real arm (``panda``, ``ur5``) or URDF path.

    ``friction`` overrides the viscous friction coefficients beta (N m s/rad).
    """
    key = os.fspath(name)
    if key in PRESETS:
        robot = PRESETS[key]()
        return robot if friction is None else robot.with_friction(friction)
    if key in REAL_ROBOTS:
        return load_real(key, friction)
    if key.lower().endswith(".urdf") or Path(key).is_file():
        return from_urdf(key, friction)
    raise RobotError(
        f"unknown robot {key!r}; known: {', '.join(known_names())}, or a path to a .urdf file"
    )
