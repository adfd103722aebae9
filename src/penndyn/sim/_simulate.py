"""Closed-loop simulation: computed-torque control of a robot with friction it does not know."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy.integrate import solve_ivp

from penndyn._checks import number
from penndyn.data import Dataset
from penndyn.errors import SimulationError
from penndyn.progress import Progress, Task
from penndyn.robots import Robot, aba, rnea
from penndyn.sim._trajectories import SinusoidTrajectory, Trajectory, ViaPointTrajectory

#: The controller's model of the dynamics: (q, qd, qdd_command) -> torque (N m), batched.
InverseDynamics = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Gains:
    """PD gains of the computed-torque controller: kp (1/s^2) and kd (1/s) per joint."""

    kp: float | tuple[float, ...] = 900.0
    kd: float | tuple[float, ...] = 60.0


@dataclass(frozen=True)
class Noise:
    """Standard deviations of Gaussian measurement noise added to the stored signals.

    q in rad, qd in rad/s, qdd in rad/s^2, tau_m in N m. The ground-truth latent terms
    are computed at the true state and carry no noise.
    """

    q: float = 0.0
    qd: float = 0.0
    qdd: float = 0.0
    tau_m: float = 0.0

    @property
    def any(self) -> bool:
        return any(v > 0 for v in asdict(self).values())


def computed_torque(
    inverse_dynamics: InverseDynamics,
    gains: Gains,
    q: np.ndarray,
    qd: np.ndarray,
    q_ref: np.ndarray,
    qd_ref: np.ndarray,
    qdd_ref: np.ndarray,
) -> np.ndarray:
    """Computed-torque law tau = ID(q, qd, qdd_ref + kp (q_ref - q) + kd (qd_ref - qd)).

    Arrays are batches (B, dof); returns the motor torque (N m).
    """
    command = qdd_ref + np.asarray(gains.kp) * (q_ref - q) + np.asarray(gains.kd) * (qd_ref - qd)
    return inverse_dynamics(q, qd, command)


def rigid_body_model(robot: Robot) -> InverseDynamics:
    """The controller's default model: the robot's exact rigid-body dynamics, no friction."""
    return lambda q, qd, qdd: rnea(robot, q, qd, qdd)


#: The most samples one call simulates (all trajectories together), and the longest
#: reference (s): beyond them a typo, not an experiment.
MAX_SAMPLES = 1e8
MAX_SECONDS = 1e6


#: Via points for many static poses (TS-PENN's step 1): short random-walk moves
#: (``step`` rad, ``move`` s) between short holds (``hold`` s), as fig8, the NAS
#: benchmark and the search's default data use them.
MANY_STATIC_POSES = {"hold": 0.4, "move": 0.5, "step": 0.5}


def random_trajectories(
    robot: Robot,
    count: int,
    seconds: float,
    kind: str = "mixed",
    seed: int = 0,
    hold: float = 1.0,
    move: float = 1.5,
    step: float | None = None,
) -> list[Trajectory]:
    """``count`` random references: ``sinusoid``, ``via`` (via points with holds), or
    ``mixed`` (alternating, starting with via points so that static samples exist).

    ``hold``, ``move`` (s) and ``step`` (rad) shape the via points (see
    ``ViaPointTrajectory.random``).
    """
    if kind not in ("sinusoid", "via", "mixed"):
        raise SimulationError(f"unknown trajectory kind {kind!r}; use sinusoid, via or mixed")
    if not (isinstance(count, int | np.integer) and count >= 1):
        raise SimulationError(f"need at least one trajectory, got {count!r}")
    number("seconds", seconds, low=0, low_open=True, high=MAX_SECONDS)
    number("hold", hold, low=0, high=MAX_SECONDS)
    number("move", move, low=0, low_open=True, high=MAX_SECONDS)
    if step is not None:
        number("step", step, low=0, low_open=True)
    rng = np.random.default_rng(seed)
    out: list[Trajectory] = []
    for i in range(count):
        use_via = kind == "via" or (kind == "mixed" and i % 2 == 0)
        if use_via:
            out.append(ViaPointTrajectory.random(robot, rng, seconds, hold, move, step=step))
        else:
            out.append(SinusoidTrajectory.random(robot, rng))
    return out


def simulate(
    robot: Robot,
    trajectories: Sequence[Trajectory],
    seconds: float,
    rate: float = 1000.0,
    gains: Gains = Gains(),
    noise: Noise = Noise(),
    rtol: float = 1e-3,
    atol: float = 1e-6,
    method: str = "RK45",
    seed: int = 0,
    batch: int = 8,
    progress: bool | Progress = False,
    controller_model: InverseDynamics | None = None,
    metadata: dict | None = None,
) -> Dataset:
    """Simulate ``robot`` tracking each trajectory for ``seconds`` under computed torque.

    The controller uses ``controller_model`` (by default the exact rigid-body dynamics
    without friction: it does not know the friction); the plant integrates the forward
    dynamics with friction by ``scipy.integrate.solve_ivp`` (RK45 with MATLAB ode45's
    default tolerances rtol=1e-3, atol=1e-6 unless told otherwise). Up to ``batch``
    trajectories are integrated together as one system with Pinocchio's batched RNEA
    and ABA. Samples are taken at ``rate`` Hz from the solver's dense output; the labels
    (tau_m, qdd and the latent terms H qdd, c, g, tau_f) are computed exactly at the
    sample states, so ``tau_m + tau_f = H qdd + c + g`` holds on every sample.
    ``progress`` (see ``penndyn.progress``): task ``simulate ROBOT``, in simulated
    seconds over all trajectories, no ``info``.

    Returns a ``Dataset`` with one trajectory id per reference.
    """
    _check_inputs(trajectories, seconds, rate, gains, rtol, atol, batch)
    model = controller_model or rigid_body_model(robot)
    rng = np.random.default_rng(seed)
    t_samples = np.arange(int(round(seconds * rate))) / rate
    parts = []
    started = time.perf_counter()
    stats = {"rhs_evaluations": 0}
    with Task(progress, f"simulate {robot.name}", round(seconds * len(trajectories), 3),
              "sim s") as task:
        for first in range(0, len(trajectories), batch):
            group = list(trajectories[first : first + batch])
            q, qd, ref = _integrate(
                robot, model, gains, group, t_samples, rtol, atol, method, task, stats
            )
            task.step(round(seconds * (first + len(group)), 3))
            for j, (qj, qdj, refj) in enumerate(zip(q, qd, ref, strict=True)):
                parts.append(_labels(robot, model, gains, t_samples, qj, qdj, refj, first + j))
    wall = time.perf_counter() - started
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    tracking = data.pop("tracking_error")
    if noise.any:
        for key in ("q", "qd", "qdd", "tau_m"):
            data[key] = data[key] + getattr(noise, key) * rng.standard_normal(data[key].shape)
    meta = {**_metadata(robot, trajectories, seconds, rate, gains, noise, rtol, atol,
                        method, seed, tracking, wall, stats), **(metadata or {})}
    return Dataset(**data, metadata=meta)


def _check_inputs(trajectories, seconds, rate, gains, rtol, atol, batch) -> None:
    """A one-line SimulationError for anything ``simulate`` cannot run."""
    if not np.isfinite(seconds) or seconds <= 0 or not np.isfinite(rate) or rate <= 0:
        raise SimulationError(f"seconds and rate must be > 0, got {seconds} s at {rate} Hz")
    if seconds * rate * max(len(trajectories), 1) > MAX_SAMPLES:
        raise SimulationError(
            f"{len(trajectories)} x {seconds:g} s at {rate:g} Hz is "
            f"{seconds * rate * len(trajectories):.3g} samples, more than {MAX_SAMPLES:.0e}: "
            "lower --rate or --seconds")
    if seconds * rate < 2:
        raise SimulationError(f"{seconds} s at {rate} Hz gives fewer than 2 samples")
    if not trajectories:
        raise SimulationError("no trajectories to simulate")
    if batch < 1:
        raise SimulationError(f"batch must be >= 1, got {batch}")
    for name, gain in (("kp", gains.kp), ("kd", gains.kd)):
        values = np.asarray(gain, dtype=float)
        if not np.all(np.isfinite(values)) or np.any(values < 0):
            raise SimulationError(f"gain {name} must be finite and >= 0, got {gain}")
    if not (np.isfinite(rtol) and np.isfinite(atol) and rtol > 0 and atol > 0):
        raise SimulationError(f"rtol and atol must be finite and > 0, got {rtol}, {atol}")


def _metadata(robot, trajectories, seconds, rate, gains, noise, rtol, atol, method, seed,
              tracking, wall, stats) -> dict:
    """What a simulated data set records about how it was made."""
    return {
        "robot": robot.name,
        "dof": robot.dof,
        "rate_hz": rate,
        "seconds_per_trajectory": seconds,
        "trajectories": len(trajectories),
        "friction_coefficients": robot.friction_coefficients.tolist(),
        "friction": robot.friction_law.to_dict(),
        "generator": {
            "simulator": "penndyn.sim.simulate",
            "controller": "computed torque (no friction model)",
            "gains": {"kp": gains.kp, "kd": gains.kd},
            "integrator": method,
            "rtol": rtol,
            "atol": atol,
            "noise": asdict(noise),
            "seed": seed,
            "trajectory_kinds": [type(tr).__name__ for tr in trajectories],
            "via_hold_move_s": [[tr.hold, tr.move] for tr in trajectories
                                if isinstance(tr, ViaPointTrajectory)],
        },
        "tracking_rms_rad": float(np.sqrt(np.mean(tracking**2))),
        "tracking_rms_per_joint_rad": np.sqrt(np.mean(tracking**2, axis=0)).tolist(),
        "wall_seconds": wall,
        "solver": stats,
    }


#: Right-hand-side evaluations allowed per simulated second (and at least MIN_...): the
#: default runs need 100 to 600; a closed loop made stiff by huge gains or friction would
#: step for ever.
EVALUATIONS_PER_SECOND = 20_000
MIN_EVALUATIONS = 100_000


class _Stiff(Exception):
    """Raised inside the right-hand side to stop an integration that cannot end."""


def _integrate(robot, model, gains, group, t_samples, rtol, atol, method, task, stats):
    """Integrate a group of trajectories as one ODE; returns states at the sample times."""
    k, n = len(group), robot.dof
    refs0 = [tr.evaluate(np.zeros(1)) for tr in group]
    x0 = np.concatenate([np.concatenate([r[0][0], r[1][0]]) for r in refs0])
    friction = robot.friction_law.torque
    q_ref = np.empty((k, n))
    qd_ref = np.empty((k, n))
    qdd_ref = np.empty((k, n))
    start = task.done  # simulated seconds of the groups before this one
    shown = [0.0]
    budget = max(MIN_EVALUATIONS, EVALUATIONS_PER_SECOND * float(t_samples[-1]))
    calls = [0]

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        calls[0] += 1
        # every 32nd call: cheap beside the dynamics; NaN fails the comparison too
        if calls[0] % 32 == 0 and (calls[0] > budget or not np.abs(x).max() <= 1e6):
            raise _Stiff(t)
        state = x.reshape(k, 2, n)
        q, qd = state[:, 0], state[:, 1]
        tt = np.array([t])
        for i, tr in enumerate(group):
            q_ref[i], qd_ref[i], qdd_ref[i] = (a[0] for a in tr.evaluate(tt))
        tau = computed_torque(model, gains, q, qd, q_ref, qd_ref, qdd_ref)
        qdd = aba(robot, q, qd, tau + friction(qd))
        if t - shown[0] > 0.05:
            shown[0] = t
            task.step(round(start + t * k, 3))
        out = np.empty_like(state)
        out[:, 0] = qd
        out[:, 1] = qdd
        return out.reshape(-1)

    try:
        sol = solve_ivp(
            rhs, (0.0, float(t_samples[-1])), x0, method=method, t_eval=t_samples,
            rtol=rtol, atol=atol,
        )
    except _Stiff as stop:
        raise SimulationError(
            f"the integration stopped at t = {stop.args[0]:.3g} s: it diverged (a state beyond "
            f"1e6 rad or rad/s) or needed more than {budget:.0f} evaluations of the dynamics, "
            f"{EVALUATIONS_PER_SECOND} per simulated second (typical runs need 100 to 600): "
            "the gains kp, kd or the friction are too large, or rtol/atol too tight") from None
    if sol.status != 0 or not np.all(np.isfinite(sol.y)):
        raise SimulationError(f"integration failed: {sol.message}")
    stats["rhs_evaluations"] += int(sol.nfev)
    y = sol.y.T.reshape(len(t_samples), k, 2, n)
    refs = [tr.evaluate(t_samples) for tr in group]
    return y[:, :, 0].transpose(1, 0, 2), y[:, :, 1].transpose(1, 0, 2), refs


def _labels(robot, model, gains, t, q, qd, ref, trajectory_id):
    """Exact labels at the sample states (batched over samples)."""
    q = np.ascontiguousarray(q)
    qd = np.ascontiguousarray(qd)
    tau_m = computed_torque(model, gains, q, qd, *ref)
    tau_f = robot.friction_law.torque(qd)
    qdd = aba(robot, q, qd, tau_m + tau_f)
    zeros = np.zeros_like(q)
    g = rnea(robot, q, zeros, zeros)
    c = rnea(robot, q, qd, zeros, gravity=False)
    h_qdd = rnea(robot, q, zeros, qdd, gravity=False)
    return {
        "t": t.copy(),
        "q": q,
        "qd": qd,
        "qdd": qdd,
        "tau_m": tau_m,
        "H_qdd": h_qdd,
        "c": c,
        "g": g,
        "tau_f": tau_f,
        "trajectory": np.full(t.shape, trajectory_id, dtype=np.int64),
        "tracking_error": ref[0] - q,
    }
