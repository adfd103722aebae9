"""The kinematic chain of a robot as plain numbers, for models that know the kinematics."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from penndyn.errors import RobotError
from penndyn.robots._robot import Robot


def kinematic_chain(robot: Robot) -> tuple[tuple[tuple[float, ...], ...], tuple[float, ...]]:
    """Each joint's fixed placement in its parent's frame and its axis, and gravity.

    Returns ``(rows, gravity)``: one row of 15 numbers per joint, the rotation R0
    (row-major, 9), the translation p (m, 3) and the unit rotation axis a (3, in the
    joint's frame), so that a point x of link i is ``R0 Rot(a, q_i) x + p`` in link
    i - 1's frame (link -1 is the base); ``gravity`` is the base frame's gravity
    acceleration (m/s^2). Only serial chains of revolute joints have such a chain.
    """
    model = robot.model
    parents = list(model.parents)[1:]
    if parents != list(range(model.njoints - 1)):
        raise RobotError(f"robot {robot.name!r} is not a serial chain (joint parents "
                         f"{parents}); the chain mass model needs one")
    data = model.createData()
    pin.forwardKinematics(model, data, pin.neutral(model))
    rows = []
    for i in range(1, model.njoints):
        subspace = np.asarray(data.joints[i].S).reshape(6, -1)
        axis = subspace[3:, 0]
        if subspace.shape[1] != 1 or np.linalg.norm(subspace[:3, 0]) > 1e-12 \
                or not np.isclose(np.linalg.norm(axis), 1.0):
            raise RobotError(f"joint {model.names[i]!r} of {robot.name!r} is "
                             f"{model.joints[i].shortname()}, not a revolute joint; the chain "
                             "mass model handles revolute joints only")
        placement = model.jointPlacements[i]
        rows.append(tuple(float(v) for v in (*placement.rotation.ravel(),
                                             *placement.translation, *axis)))
    return tuple(rows), tuple(float(v) for v in model.gravity.linear)


def inertial_parameters(robot: Robot) -> np.ndarray:
    """The links' inertial parameters (n, 10) in the joint frames: mass (kg), first
    moment m c (kg m, 3) and the rotational inertia about the frame's origin (kg m^2;
    xx, xy, yy, xz, yz, zz), the order of Pinocchio's ``Inertia.toDynamicParameters``."""
    return np.array([robot.model.inertias[i].toDynamicParameters()
                     for i in range(1, robot.model.njoints)])
