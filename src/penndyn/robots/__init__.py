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
from penndyn.robots._chain import (
    chain_model,
    gravity_regressor,
    inertial_parameters,
    kinematic_chain,
    torque_regressor,
)
from penndyn.robots._friction import JointFriction
from penndyn.robots._presets import (
    DEFAULT_ROBOT,
    PRESETS,
    TABLE1_MAGNITUDES,
    Magnitudes,
    magnitudes,
    table1_scale,
)
from penndyn.robots._robot import Robot, aba, rnea

__all__ = [
    "aba",
    "rnea",
    "DEFAULT_ROBOT",
    "JointFriction",
    "PRESETS",
    "REAL_ROBOTS",
    "TABLE1_MAGNITUDES",
    "Magnitudes",
    "Robot",
    "chain_model",
    "cylinder_inertia",
    "from_urdf",
    "gravity_regressor",
    "inertial_parameters",
    "kinematic_chain",
    "known_names",
    "load",
    "load_real",
    "magnitudes",
    "real_robots_available",
    "serial_arm",
    "table1_scale",
    "torque_regressor",
]


def known_names() -> list[str]:
    """Names that ``load`` accepts besides URDF paths."""
    return [*PRESETS, *REAL_ROBOTS]


def load(
    name: str | os.PathLike[str],
    friction: float | Sequence[float] | JointFriction | str | None = None,
    chain: str | None = None,
) -> Robot:
    """A robot by preset name (``robot-a`` ... ``robot-g``, ``robot-friction``,
    ``robot-coulomb``,
    ``robot-5dof``, ``robot-7dof``), real arm (``panda``, ``ur5``) or URDF path.

    ``friction`` overrides the robot's friction: a ``JointFriction`` law, viscous
    coefficients beta (N m s/rad), or a specification as ``JointFriction.parse`` reads
    it (``"viscous=1 coulomb=0.3,0.3,0.1"``). ``chain`` (URDF only): the arm to take out
    of a larger robot, ``BASE_LINK:TIP_LINK`` or joint names (see ``from_urdf``).
    """
    key = os.fspath(name)
    if chain is not None and (key in PRESETS or key in REAL_ROBOTS):
        raise RobotError(f"a chain is taken out of a URDF, not of the robot {key!r}")
    if key in PRESETS:
        robot = PRESETS[key]()
    elif key in REAL_ROBOTS:
        robot = load_real(key)
    elif key.lower().endswith(".urdf") or Path(key).is_file():
        robot = from_urdf(key, chain=chain)
    else:
        robot = None
    if robot is not None:
        if isinstance(friction, str):
            friction = JointFriction.parse(friction, robot.dof)
        return robot if friction is None else robot.with_friction(friction)
    raise RobotError(
        f"unknown robot {key!r}; known: {', '.join(known_names())}, or a path to a .urdf file"
    )
