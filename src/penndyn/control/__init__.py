"""Closed-loop use of a learned model (paper Fig. 1): computed torque with the model's
dynamics drives the simulated robot, compared with the true model and PD alone."""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from penndyn._checks import number
from penndyn.errors import DataError
from penndyn.models import LagrangianModel, NumpyTorque
from penndyn.robots import Robot, magnitudes, rnea
from penndyn.sim import Gains, InverseDynamics, computed_torque, random_trajectories, simulate


def model_dynamics(model: LagrangianModel) -> InverseDynamics:
    """The controller's dynamics from a trained model (float64 snapshot):
    (q, qd, qdd_command) -> H qdd + c + g - f; numpy for the network mass model, the
    model itself in float64 for the chain."""
    if model.config.mass_model == "network":
        return NumpyTorque(model)
    snapshot = copy.deepcopy(model).double().eval()

    def torque(q, qd, qdd):
        with torch.no_grad():
            x = [torch.as_tensor(np.atleast_2d(v), dtype=torch.float64) for v in (q, qd, qdd)]
            tau = snapshot.torque(*x).numpy()
        return tau[0] if np.ndim(q) == 1 else tau
    return torque


def true_dynamics(robot: Robot) -> InverseDynamics:
    """The exact inverse dynamics, friction included (the best any model can do)."""
    friction = robot.friction_law.torque
    return lambda q, qd, a: rnea(robot, q, qd, a) - friction(qd)


def pd_dynamics(robot: Robot) -> InverseDynamics:
    """PD alone: tau = H0 (qdd_ref + kp e + kd e_dot) with H0 the diagonal of H averaged
    over the joint range, so the gains are in the right units; no gravity, Coriolis or
    friction model."""
    rng = np.random.default_rng(0)
    q = rng.uniform(robot.lower_limits, robot.upper_limits, (500, robot.dof))
    h0 = np.mean(np.diagonal(robot.mass_matrix(q), axis1=1, axis2=2), axis=0)
    return lambda q, qd, a: h0 * a


def step_time_us(
    dynamics: InverseDynamics, dof: int, gains: Gains | None = None, repeats: int = 2000
) -> float:
    """Median time (microseconds) of one controller step for a single state."""
    gains = gains or Gains()
    rng = np.random.default_rng(1)
    x = [rng.normal(size=(1, dof)) for _ in range(5)]
    for _ in range(50):
        computed_torque(dynamics, gains, *x[:2], *x[2:])
    samples = []
    for _ in range(max(1, repeats // 100)):
        t0 = time.perf_counter()
        for _ in range(100):
            computed_torque(dynamics, gains, *x[:2], *x[2:])
        samples.append((time.perf_counter() - t0) / 100 * 1e6)
    return float(np.median(samples))


def compare_tracking(
    robot: Robot,
    models: Mapping[str, LagrangianModel],
    seconds: float = 50.0,
    seed: int = 12345,
    gains: Gains | None = None,
    rate: float = 200.0,
    dynamics: Callable[[LagrangianModel], InverseDynamics] = model_dynamics,
) -> dict[str, Any]:
    """Tracking RMS error (rad) along one unseen trajectory (sinusoids, ``seed``) for the
    true model, PD alone and each model, with the time of one controller step (us).

    dynamics: how a model becomes the controller's inverse dynamics: ``model_dynamics``
    (the float64 numpy snapshot) or, say, ``embedded.host_dynamics`` (its generated C
    built for this machine)."""
    gains = gains or Gains()
    number("seconds", seconds, low=0, low_open=True)
    number("rate", rate, low=0, low_open=True)
    for name, m in models.items():
        if m.config.dof != robot.dof:
            raise DataError(f"model {name!r} has {m.config.dof} joints, {robot.name} has "
                            f"{robot.dof}")
    reference = random_trajectories(robot, 1, seconds, "sinusoid", seed=seed)
    controllers: dict[str, InverseDynamics] = {
        "true model": true_dynamics(robot),
        "PD alone": pd_dynamics(robot),
    }
    controllers.update({name: dynamics(m) for name, m in models.items()})
    rows = {}
    for name, dyn in controllers.items():
        d = simulate(robot, reference, seconds, rate, gains=gains, controller_model=dyn)
        rows[name] = {
            "tracking_rms_rad": d.metadata["tracking_rms_rad"],
            "tracking_rms_per_joint_rad": d.metadata["tracking_rms_per_joint_rad"],
            "step_us": step_time_us(dyn, robot.dof, gains),
        }
    return {"robot": robot.name, "seconds": seconds, "seed": seed, "results": rows,
            "mean_abs_H": magnitudes(robot).mass_matrix}


__all__ = ["compare_tracking", "model_dynamics", "pd_dynamics", "step_time_us", "true_dynamics"]
