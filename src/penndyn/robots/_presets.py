"""Built-in robots: the paper's seven 3-DoF arms, two friction arms (viscous; viscous,
Coulomb and Stribeck), 5- and 7-DoF arms.

Table I presets (``robot-a`` ... ``robot-g``). ``robot-a`` is the paper's arm: link
lengths 0.1 m, link masses 0.175, 0.15, 0.125 kg (radius 0.025 m; the paper gives no
radius). Its mean |H_ij| measures 0.00071, 1.41 times below the paper's 0.001: with a
yaw joint and two pitch joints, H_12 = H_13 = 0, and the paper does not give the rest
of its geometry. Robots b to g are geometrically similar copies at constant density:
every length (and the radius) is scaled by ``s`` and every mass by ``s**3``. All
entries of H(q) then scale exactly by ``s**5`` (mass times length squared), so
``s = (M / M_a) ** (1 / 5)``, where M is the paper's row "magnitude" (mean |H_ij|) and
M_a is robot-a's measured magnitude. Gravity scales by ``s**4``. The Table I arms have
no friction unless asked for.

The other arms carry reflected motor inertia (``armature``), as geared arms do; without
it the yaw joint of an upright arm has almost no inertia and a controller that does not
know the friction could not track.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from penndyn.robots._build import serial_arm
from penndyn.robots._friction import JointFriction
from penndyn.robots._robot import Robot

#: The paper's Table I row "magnitude" (mean |H_ij|) for robot-a ... robot-g.
TABLE1_MAGNITUDES: dict[str, float] = {
    "robot-a": 0.001,
    "robot-b": 0.044,
    "robot-c": 0.02,
    "robot-d": 0.09,
    "robot-e": 0.41,
    "robot-f": 1.78,
    "robot-g": 8.0,
}

_A_LENGTHS = (0.1, 0.1, 0.1)
_A_MASSES = (0.175, 0.15, 0.125)
_A_RADIUS = 0.025


@dataclass(frozen=True)
class Magnitudes:
    """Average magnitudes over joint positions drawn uniformly within the limits."""

    mass_matrix: float  #: mean |H_ij| (kg m^2)
    gravity: float  #: mean |g_i| (N m)


def magnitudes(robot: Robot, samples: int = 2000, seed: int = 0) -> Magnitudes:
    """Mean |H_ij| and mean |g_i| over ``samples`` uniform joint positions (seeded)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.lower_limits, robot.upper_limits, size=(samples, robot.dof))
    return Magnitudes(
        float(np.mean(np.abs(robot.mass_matrix(q)))), float(np.mean(np.abs(robot.gravity(q))))
    )


def _robot_a() -> Robot:
    return serial_arm(
        "robot-a", _A_LENGTHS, _A_MASSES, _A_RADIUS,
        description="paper Table I robot-a: links 0.1 m, 0.175/0.15/0.125 kg",
    )


@functools.cache
def _robot_a_magnitude() -> float:
    return magnitudes(_robot_a()).mass_matrix


def table1_scale(name: str) -> float:
    """Length scale s of a Table I preset relative to robot-a (masses scale by s**3)."""
    return (TABLE1_MAGNITUDES[name] / _robot_a_magnitude()) ** 0.2


def _table1(name: str) -> Callable[[], Robot]:
    def build() -> Robot:
        if name == "robot-a":
            return _robot_a()
        s = table1_scale(name)
        return serial_arm(
            name,
            [s * v for v in _A_LENGTHS],
            [s**3 * m for m in _A_MASSES],
            s * _A_RADIUS,
            description=f"robot-a scaled by s={s:.3g} in length, s^3 in mass "
            f"(target magnitude {TABLE1_MAGNITUDES[name]})",
        )

    return build


def _robot_friction() -> Robot:
    return serial_arm(
        "robot-friction",
        lengths=(0.35, 0.35, 0.3),
        masses=(3.0, 2.5, 2.0),
        radius=0.04,
        friction=(2.5, 2.5, 1.5),
        armature=(0.5, 0.3, 0.2),
        description="3-DoF geared arm with strong viscous friction (paper Fig. 5): g and "
        "tau_f of several N m",
    )


#: robot-coulomb's friction law: robot-friction's viscous terms plus Coulomb friction of
#: 3-4 % of each joint's peak torque in its default data (16, 24, 9 N m), Stribeck
#: friction half as large again at rest, smoothed over 5 mrad/s.
COULOMB_FRICTION = JointFriction.make(
    3, viscous=(2.5, 2.5, 1.5), coulomb=(0.6, 0.8, 0.3), stribeck=(0.3, 0.4, 0.15),
    coulomb_velocity=0.005, stribeck_velocity=0.1,
)


def _robot_coulomb() -> Robot:
    arm = _robot_friction()
    return Robot(
        "robot-coulomb", arm.model, COULOMB_FRICTION,
        description="robot-friction with Coulomb and Stribeck friction beside the viscous: "
        "dry friction of 3-4 % of the peak torque, a sign change at rest",
    )


def _robot_5dof() -> Robot:
    return serial_arm(
        "robot-5dof",
        lengths=(0.2, 0.25, 0.2, 0.1, 0.08),
        masses=(1.5, 1.2, 0.9, 0.5, 0.3),
        radius=0.03,
        axes="zyyzy",
        friction=0.05,
        armature=0.02,
        description="5-DoF arm (yaw, pitch, pitch, roll, pitch)",
    )


def _robot_7dof() -> Robot:
    return serial_arm(
        "robot-7dof",
        lengths=(0.2, 0.2, 0.2, 0.2, 0.15, 0.1, 0.08),
        masses=(2.0, 1.8, 1.5, 1.2, 0.8, 0.5, 0.3),
        radius=0.035,
        axes="zyzyzyz",
        friction=0.05,
        armature=0.02,
        description="7-DoF arm with alternating yaw and pitch joints (like a KUKA iiwa)",
    )


PRESETS: dict[str, Callable[[], Robot]] = {
    **{name: _table1(name) for name in TABLE1_MAGNITUDES},
    "robot-friction": _robot_friction,
    "robot-coulomb": _robot_coulomb,
    "robot-5dof": _robot_5dof,
    "robot-7dof": _robot_7dof,
}

#: The robot that ``penndyn run`` and the command line use when none is named.
DEFAULT_ROBOT = "robot-friction"
