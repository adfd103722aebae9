"""A digital controller in the loop: sample, compute, hold.

``simulate_sampled`` runs computed torque as a microcontroller does: at each control
period it reads the state, computes the torque (through any callable: the true model, a
numpy snapshot, firmware in a simulator), and holds it constant over the period (a
zero-order hold) while ``solve_ivp`` integrates the plant, friction included.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

from penndyn._checks import number
from penndyn.errors import SimulationError
from penndyn.progress import Progress, Task
from penndyn.robots import Robot, aba
from penndyn.sim._simulate import Gains
from penndyn.sim._trajectories import Trajectory

#: Faster than this (rad/s) the loop is unstable, not tracking.
MAX_SPEED = 1e3
#: The torque of one control period from (q, qd, qdd_command), each (1, n) as an
#: ``InverseDynamics`` takes them, in N m.
PeriodTorque = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass
class SampledRun:
    """One closed-loop run: per control period k, t (s), q and q_ref (rad), the torque
    held (N m); the tracking RMS error (rad) overall and per joint; wall time (s)."""

    t: np.ndarray
    q: np.ndarray
    q_ref: np.ndarray
    tau: np.ndarray
    tracking_rms_rad: float
    tracking_rms_per_joint_rad: list[float]
    wall_seconds: float
    extra: dict[str, Any] = field(default_factory=dict)


def simulate_sampled(robot: Robot, reference: Trajectory, seconds: float, rate: float,
                     torque: PeriodTorque, gains: Gains | None = None, rtol: float = 1e-6,
                     atol: float = 1e-8, progress: bool | Progress = False) -> SampledRun:
    """Computed torque sampled at ``rate`` Hz with a zero-order hold, for ``seconds``.

    At t_k = k / rate: e = q_ref - q, command = qdd_ref + kp e + kd (qd_ref - qd),
    tau_k = torque(q, qd, command); then the plant qdd = ABA(q, qd, tau_k + tau_f(qd))
    is integrated to t_{k+1} by RK45 (tolerances tighter than ode45's: the hold, not the
    integrator, should be what a run measures). The robot starts on the reference.
    ``progress`` (see ``penndyn.progress``): task ``closed loop``, in control periods.
    """
    number("seconds", seconds, low=0, low_open=True)
    number("rate", rate, low=0, low_open=True)
    steps = int(round(seconds * rate))
    if steps < 2:
        raise SimulationError(f"{seconds:g} s at {rate:g} Hz is fewer than 2 control periods")
    gains = gains or Gains()
    n = robot.dof
    period = 1.0 / rate
    kp, kd = np.asarray(gains.kp, float), np.asarray(gains.kd, float)
    t = np.arange(steps) * period
    q_ref, qd_ref, qdd_ref = reference.evaluate(t)
    q, qd = q_ref[0].copy(), qd_ref[0].copy()
    out_q, out_tau = np.empty((steps, n)), np.empty((steps, n))
    started = time.perf_counter()
    every = max(1, steps // 100)  # about 100 events a run
    with Task(progress, "closed loop", steps, "period") as task:
        for k in range(steps):
            if k % every == 0:
                task.step(k)
            command = qdd_ref[k] + kp * (q_ref[k] - q) + kd * (qd_ref[k] - qd)
            tau = np.asarray(torque(q[None], qd[None], command[None]), dtype=float).reshape(n)
            if not np.all(np.isfinite(tau)):
                raise SimulationError(
                    f"the controller's torque is NaN or inf at t = {t[k]:.4g} s")
            out_q[k], out_tau[k] = q, tau
            q, qd = _hold(robot, q, qd, tau, t[k], period, rtol, atol)
        task.step(steps)
    error = q_ref - out_q
    return SampledRun(t, out_q, q_ref, out_tau, float(np.sqrt(np.mean(error**2))),
                      np.sqrt(np.mean(error**2, axis=0)).tolist(),
                      time.perf_counter() - started)


def _hold(robot: Robot, q, qd, tau, t0: float, period: float, rtol: float, atol: float):
    """The plant's state one period after t0 (s) under the held torque ``tau`` (N m)."""
    n = robot.dof
    friction = robot.friction_law.torque

    def rhs(_t, x):
        qq, vv = x[:n][None], x[n:][None]
        return np.concatenate([x[n:], aba(robot, qq, vv, tau[None] + friction(vv))[0]])

    sol = solve_ivp(rhs, (t0, t0 + period), np.concatenate([q, qd]), rtol=rtol, atol=atol)
    if not sol.success:
        raise SimulationError(f"the plant's integration failed at t = {t0:.4g} s: "
                              f"{sol.message}")
    q, qd = sol.y[:n, -1], sol.y[n:, -1]
    if not np.all(np.abs(qd) < MAX_SPEED):
        raise SimulationError(f"the loop went unstable at t = {t0 + period:.4g} s "
                              f"(|qd| > {MAX_SPEED:g} rad/s): the controller's torque does "
                              "not fit this robot")
    return q, qd
