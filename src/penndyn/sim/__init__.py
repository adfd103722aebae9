"""Closed-loop simulation that makes data sets the way a real controlled robot would.

>>> from penndyn import robots, sim
>>> arm = robots.load("robot-a")
>>> refs = sim.random_trajectories(arm, count=2, seconds=5.0, seed=1)
>>> data = sim.simulate(arm, refs, seconds=5.0, rate=200.0)
>>> data.q.shape
(2000, 3)
"""

from penndyn.sim._sampled import PeriodTorque, SampledRun, simulate_sampled
from penndyn.sim._simulate import (
    MANY_STATIC_POSES,
    Gains,
    InverseDynamics,
    Noise,
    computed_torque,
    random_trajectories,
    rigid_body_model,
    simulate,
)
from penndyn.sim._trajectories import SinusoidTrajectory, Trajectory, ViaPointTrajectory

__all__ = [
    "Gains",
    "InverseDynamics",
    "MANY_STATIC_POSES",
    "Noise",
    "PeriodTorque",
    "SampledRun",
    "SinusoidTrajectory",
    "Trajectory",
    "ViaPointTrajectory",
    "computed_torque",
    "random_trajectories",
    "rigid_body_model",
    "simulate",
    "simulate_sampled",
]
