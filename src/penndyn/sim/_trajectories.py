"""Reference trajectories: smooth sums of sinusoids, and via points with holds."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from penndyn.errors import SimulationError
from penndyn.robots import Robot


class Trajectory(Protocol):
    """A reference motion: ``evaluate(t)`` gives q (rad), qd (rad/s), qdd (rad/s^2)."""

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference at times t (s, shape (T,)); each output has shape (T, dof)."""
        ...


@dataclass(frozen=True)
class SinusoidTrajectory:
    """q(t) = center + sum_k a_k sin(w_k t + phi_k), per joint.

    center: (dof,) rad; amplitudes: (dof, K) rad; frequencies: (dof, K) rad/s;
    phases: (dof, K) rad.
    """

    center: np.ndarray
    amplitudes: np.ndarray
    frequencies: np.ndarray
    phases: np.ndarray

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float).reshape(-1, 1, 1)
        arg = self.frequencies * t + self.phases  # (T, dof, K)
        s, c = np.sin(arg), np.cos(arg)
        a, w = self.amplitudes, self.frequencies
        q = self.center + (a * s).sum(axis=-1)
        qd = (a * w * c).sum(axis=-1)
        qdd = -(a * w * w * s).sum(axis=-1)
        return q, qd, qdd

    @staticmethod
    def random(
        robot: Robot,
        rng: np.random.Generator,
        terms: int = 3,
        max_frequency_hz: float = 0.4,
        fill: float = 0.8,
    ) -> SinusoidTrajectory:
        """A random smooth trajectory that stays within ``fill`` of each joint's range.

        The centre is drawn in the middle half of the range and the amplitudes sum to at
        most ``fill`` times the distance from the centre to the nearer limit, so the
        reference never leaves the limits.
        """
        if not 0 < fill <= 1 or terms < 1 or max_frequency_hz <= 0:
            raise SimulationError("need 0 < fill <= 1, terms >= 1 and max_frequency_hz > 0")
        lo, hi = robot.lower_limits, robot.upper_limits
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        center = mid + rng.uniform(-0.25, 0.25, robot.dof) * half
        room = fill * np.minimum(center - lo, hi - center)
        weights = rng.uniform(0.2, 1.0, (robot.dof, terms))
        amplitudes = room[:, None] * weights / weights.sum(axis=1, keepdims=True)
        amplitudes *= rng.uniform(0.6, 1.0, (robot.dof, 1))
        frequencies = 2 * np.pi * rng.uniform(0.05, max_frequency_hz, (robot.dof, terms))
        phases = rng.uniform(0, 2 * np.pi, (robot.dof, terms))
        return SinusoidTrajectory(center, amplitudes, frequencies, phases)


@dataclass(frozen=True)
class ViaPointTrajectory:
    """Hold at each pose, then move to the next with a quintic (rest-to-rest) blend.

    poses: (P, dof) rad; hold: seconds at rest at each pose; move: seconds per move.
    Holds give static samples (qd = 0, qdd = 0). After the last pose it holds forever.
    """

    poses: np.ndarray
    hold: float = 1.0
    move: float = 1.5

    def __post_init__(self) -> None:
        if self.hold < 0 or self.move <= 0 or np.ndim(self.poses) != 2 or len(self.poses) < 1:
            raise SimulationError("via points need poses (P, dof), hold >= 0 and move > 0")

    def evaluate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        period = self.hold + self.move
        last = len(self.poses) - 1
        k = np.clip(np.floor(t / period).astype(int), 0, last)
        tau = np.clip((t - k * period - self.hold) / self.move, 0.0, 1.0)
        tau = np.where(k >= last, 0.0, tau)[:, None]
        start = self.poses[k]
        delta = self.poses[np.minimum(k + 1, last)] - start
        # Quintic rest-to-rest profile s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5.
        s = tau**3 * (10 - 15 * tau + 6 * tau**2)
        ds = 30 * tau**2 * (1 - tau) ** 2 / self.move
        dds = 60 * tau * (1 - tau) * (1 - 2 * tau) / self.move**2
        return start + s * delta, ds * delta, dds * delta

    @staticmethod
    def random(
        robot: Robot,
        rng: np.random.Generator,
        seconds: float,
        hold: float = 1.0,
        move: float = 1.5,
        fill: float = 0.8,
        step: float | None = None,
    ) -> ViaPointTrajectory:
        """Random poses within ``fill`` of the joint ranges, enough to cover ``seconds``.

        With ``step`` (rad) the poses are a random walk: each joint moves by at most
        ``step`` from one pose to the next (reflected at the bounds), which allows short
        moves and so many static poses per second; otherwise every pose is drawn
        uniformly.
        """
        lo, hi = robot.lower_limits, robot.upper_limits
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        low, high = mid - fill * half, mid + fill * half
        count = int(np.ceil(seconds / (hold + move))) + 1
        if step is None:
            poses = rng.uniform(low, high, (count, robot.dof))
        else:
            if not (np.isfinite(step) and step > 0):
                raise SimulationError(f"step must be finite and > 0 rad, got {step}")
            # a step beyond the widest range reaches every pose already
            step = min(float(step), float(np.max(high - low)))
            poses = np.empty((count, robot.dof))
            poses[0] = rng.uniform(low, high)
            for k in range(1, count):
                nxt = poses[k - 1] + rng.uniform(-step, step, robot.dof)
                nxt = np.where(nxt > high, 2 * high - nxt, nxt)
                poses[k] = np.clip(np.where(nxt < low, 2 * low - nxt, nxt), low, high)
        return ViaPointTrajectory(poses, hold, move)
