"""The ``Robot`` type: a Pinocchio model plus a joint friction law, with batched ground truth."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from penndyn.errors import DataError, RobotError
from penndyn.robots._friction import JointFriction


def as_states(x: object, dof: int, name: str) -> tuple[np.ndarray, bool]:
    """Return ``x`` as a float64 array of shape (B, dof) and whether it was a single state.

    A single state of shape (dof,) becomes a batch of one; the caller squeezes the
    result back. Non-finite values and wrong shapes raise ``DataError``.
    """
    arr = np.asarray(x, dtype=np.float64)
    single = arr.ndim == 1
    if single:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dof:
        raise DataError(
            f"{name} must have shape (dof,) or (batch, dof) with dof={dof}, got {np.shape(x)}"
        )
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{name} contains NaN or inf")
    return arr, single


@dataclass(frozen=True, eq=False)
class Robot:
    """A rigid-body arm with joint friction: the ground truth of penndyn.

    ``model`` is the Pinocchio model (constants), usable directly by anyone who wants
    to check a number. Every method takes batches of shape (B, dof) (a single state of
    shape (dof,) is a batch of one and returns shape (dof,)) and works in SI units:
    q in rad, qd in rad/s, qdd in rad/s^2, torques in N m.

    The equation of motion is ``tau_m + tau_f = H(q) qdd + c(q, qd) + g(q)`` with the
    friction torque ``tau_f`` acting on the joints (``friction_law``: viscous, Coulomb
    and Stribeck terms; an array of viscous coefficients beta (N m s/rad) is accepted
    and means ``tau_f = -beta * qd``) and ``tau_m`` the motor torque.
    """

    name: str
    model: pin.Model
    friction_law: JointFriction
    description: str = ""
    workspace: pin.ModelPool = field(init=False, repr=False)
    workspace_no_gravity: pin.ModelPool = field(init=False, repr=False)
    _data: pin.Data = field(init=False, repr=False)

    def __post_init__(self) -> None:
        model = self.model
        if model.nq != model.nv:
            raise RobotError(
                f"robot {self.name!r} has nq={model.nq} != nv={model.nv}: penndyn supports "
                "revolute and prismatic joints with limits only (no continuous, spherical or "
                "floating joints); lock or replace those joints"
            )
        if model.nv == 0:
            raise RobotError(f"robot {self.name!r} has no moving joints")
        law = self.friction_law
        if not isinstance(law, JointFriction):
            beta = np.asarray(law, dtype=np.float64)
            if beta.ndim > 1 or beta.size not in (1, model.nv):
                raise RobotError(
                    f"friction of {self.name!r} needs one value or {model.nv} (one per joint), "
                    f"got {beta.size}"
                )
            try:
                law = JointFriction.make(model.nv, viscous=beta)
            except RobotError as exc:
                raise RobotError(f"{self.name!r}: {exc}") from None
        elif law.dof != model.nv:
            raise RobotError(
                f"friction law of {self.name!r} has {law.dof} joints, the robot {model.nv}")
        object.__setattr__(self, "friction_law", law)
        no_gravity = pin.Model(model)
        no_gravity.gravity = pin.Motion.Zero()
        object.__setattr__(self, "workspace", pin.ModelPool(model, 1))
        object.__setattr__(self, "workspace_no_gravity", pin.ModelPool(no_gravity, 1))
        object.__setattr__(self, "_data", model.createData())

    # -- constants -------------------------------------------------------------------
    @property
    def dof(self) -> int:
        """Number of joints."""
        return int(self.model.nv)

    @property
    def lower_limits(self) -> np.ndarray:
        """Lower joint position limits (rad)."""
        return np.array(self.model.lowerPositionLimit, dtype=np.float64)

    @property
    def upper_limits(self) -> np.ndarray:
        """Upper joint position limits (rad)."""
        return np.array(self.model.upperPositionLimit, dtype=np.float64)

    @property
    def joint_names(self) -> list[str]:
        """Names of the moving joints, base to tip."""
        return [str(self.model.names[i]) for i in range(1, self.model.njoints)]

    @property
    def friction_coefficients(self) -> np.ndarray:
        """The viscous friction coefficients beta (N m s/rad), one per joint."""
        beta = np.array(self.friction_law.viscous, dtype=np.float64)
        beta.setflags(write=False)
        return beta

    def with_friction(self, friction: float | np.ndarray | JointFriction) -> Robot:
        """The same robot with another friction law (or viscous coefficients beta,
        N m s/rad)."""
        if not isinstance(friction, JointFriction):
            friction = np.asarray(friction, float)
        return Robot(self.name, self.model, friction, self.description)

    # -- ground truth, batched over rows --------------------------------------------
    def rigid_body_torque(self, q: object, qd: object, qdd: object) -> np.ndarray:
        """``H(q) qdd + c(q, qd) + g(q)`` (N m) by Pinocchio's RNEA, friction excluded."""
        q2, single = as_states(q, self.dof, "q")
        qd2, _ = as_states(qd, self.dof, "qd")
        qdd2, _ = as_states(qdd, self.dof, "qdd")
        _same_batch(q2, qd2, qdd2)
        return _out(rnea(self, q2, qd2, qdd2), single)

    def mass_matrix(self, q: object) -> np.ndarray:
        """Joint-space inertia matrix H(q) (kg m^2), shape (B, dof, dof), by CRBA."""
        q2, single = as_states(q, self.dof, "q")
        out = np.empty((q2.shape[0], self.dof, self.dof))
        for i, qi in enumerate(q2):
            h = pin.crba(self.model, self._data, qi)
            out[i] = np.triu(h) + np.triu(h, 1).T
        return out[0] if single else out

    def coriolis(self, q: object, qd: object) -> np.ndarray:
        """Coriolis and centripetal torque c(q, qd) = C(q, qd) qd (N m)."""
        q2, single = as_states(q, self.dof, "q")
        qd2, _ = as_states(qd, self.dof, "qd")
        _same_batch(q2, qd2)
        return _out(rnea(self, q2, qd2, np.zeros_like(q2), gravity=False), single)

    def gravity(self, q: object) -> np.ndarray:
        """Gravity torque g(q) (N m)."""
        q2, single = as_states(q, self.dof, "q")
        zeros = np.zeros_like(q2)
        return _out(rnea(self, q2, zeros, zeros), single)

    def inertia_torque(self, q: object, qdd: object) -> np.ndarray:
        """Inertia torque H(q) qdd (N m)."""
        q2, single = as_states(q, self.dof, "q")
        qdd2, _ = as_states(qdd, self.dof, "qdd")
        _same_batch(q2, qdd2)
        return _out(rnea(self, q2, np.zeros_like(q2), qdd2, gravity=False), single)

    def friction(self, qd: object) -> np.ndarray:
        """Friction torque on the joints, tau_f(qd) (N m) by ``friction_law``."""
        qd2, single = as_states(qd, self.dof, "qd")
        return _out(self.friction_law.torque(qd2), single)

    def inverse_dynamics(self, q: object, qd: object, qdd: object) -> np.ndarray:
        """Motor torque tau_m (N m) that produces qdd, friction included: rnea - tau_f."""
        q2, single = as_states(q, self.dof, "q")
        qd2, _ = as_states(qd, self.dof, "qd")
        qdd2, _ = as_states(qdd, self.dof, "qdd")
        _same_batch(q2, qd2, qdd2)
        tau = rnea(self, q2, qd2, qdd2) - self.friction_law.torque(qd2)
        return _out(tau, single)

    def forward_dynamics(self, q: object, qd: object, tau_m: object) -> np.ndarray:
        """Joint acceleration qdd (rad/s^2) under motor torque tau_m, friction included (ABA)."""
        q2, single = as_states(q, self.dof, "q")
        qd2, _ = as_states(qd, self.dof, "qd")
        tau2, _ = as_states(tau_m, self.dof, "tau_m")
        _same_batch(q2, qd2, tau2)
        return _out(aba(self, q2, qd2, tau2 + self.friction_law.torque(qd2)), single)


# -- batched kernels, Pinocchio style: free functions over the model, unchecked --------
def rnea(robot: Robot, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
         gravity: bool = True) -> np.ndarray:
    """H(q) qdd + c(q, qd) (+ g(q) with ``gravity``) (N m) by Pinocchio's RNEA, friction
    excluded. Unchecked: q, qd, qdd must be float64 arrays (B, dof); the checked,
    single-state form is ``Robot.rigid_body_torque``. For the simulator's inner loop."""
    pool = robot.workspace if gravity else robot.workspace_no_gravity
    out = pin.rneaInParallel(1, pool, q.T, qd.T, qdd.T)
    return out.reshape(q.shape[1], q.shape[0]).T  # a batch of one comes back 1-D


def aba(robot: Robot, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """qdd (rad/s^2) under the joint torque ``tau`` (N m: motor torque plus friction) by
    Pinocchio's ABA. Unchecked, like ``rnea``; the checked form is
    ``Robot.forward_dynamics``."""
    out = pin.abaInParallel(1, robot.workspace, q.T, qd.T, tau.T)
    return out.reshape(q.shape[1], q.shape[0]).T


def _same_batch(*arrays: np.ndarray) -> None:
    sizes = {a.shape[0] for a in arrays}
    if len(sizes) != 1:
        raise DataError(f"inputs have different batch sizes: {sorted(sizes)}")


def _out(x: np.ndarray, single: bool) -> np.ndarray:
    x = np.ascontiguousarray(x)
    return x[0] if single else x
