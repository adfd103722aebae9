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


def chain_model(rows, gravity) -> pin.Model:
    """A Pinocchio model of a kinematic chain's ``rows`` (``kinematic_chain``'s layout)
    and base ``gravity`` (m/s^2), its links massless: what ``torque_regressor`` needs
    where only the rows are known (a chain model read back from its folder)."""
    model = pin.Model()
    parent = 0
    for i, row in enumerate(rows):
        placement = pin.SE3(np.array(row[:9], dtype=float).reshape(3, 3),
                            np.array(row[9:12], dtype=float))
        joint = pin.JointModelRevoluteUnaligned(np.array(row[12:15], dtype=float))
        parent = model.addJoint(parent, joint, placement, f"joint_{i + 1}")
        model.appendBodyToJoint(parent, pin.Inertia.Zero(), pin.SE3.Identity())
    model.gravity = pin.Motion(np.array(gravity, dtype=float), np.zeros(3))
    return model


def torque_regressor(model: pin.Model, q, qd, qdd, dtype=np.float64,
                     gravity: bool = True) -> np.ndarray:
    """Y (B, n, 10 n) with Y theta the rigid-body torque (N m) at each of B states:
    Pinocchio's joint torque regressor, theta each link's inertial parameters in
    ``inertial_parameters``' layout. ``gravity=False``: as if the base did not
    accelerate (Y of H qdd + c only). Written sample by sample into one array of
    ``dtype``, so memory is that array's, float32 halving it."""
    q, qd, qdd = (np.ascontiguousarray(a, dtype=np.float64) for a in (q, qd, qdd))
    if not gravity:
        model = model.copy()
        model.gravity = pin.Motion.Zero()
    data = model.createData()
    out = np.empty((len(q), model.nv, 10 * (model.njoints - 1)), dtype=dtype)
    regressor = pin.computeJointTorqueRegressor
    for i in range(len(q)):
        out[i] = regressor(model, data, q[i], qd[i], qdd[i])
    return out


def gravity_regressor(model: pin.Model, q, dtype=np.float64) -> np.ndarray:
    """Yg (B, n, 4 n) with Yg theta_g = g(q) (N m): the columns of ``torque_regressor``
    at rest that gravity reaches, each link's mass and first moment m c (kg, kg m; the
    rotational inertia does not enter g)."""
    q = np.ascontiguousarray(q, dtype=np.float64)
    data = model.createData()
    zero = np.zeros(model.nv)
    links = model.njoints - 1
    columns = (10 * np.arange(links)[:, None] + np.arange(4)).ravel()
    out = np.empty((len(q), model.nv, 4 * links), dtype=dtype)
    regressor = pin.computeJointTorqueRegressor
    for i in range(len(q)):
        out[i] = regressor(model, data, q[i], zero, zero)[:, columns]
    return out
