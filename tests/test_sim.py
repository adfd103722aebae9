"""Closed-loop simulation: exact labels, tracking, static samples, trajectories."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from penndyn import robots, sim
from penndyn.errors import SimulationError


def test_labels_satisfy_the_equation_of_motion_on_every_sample(friction_robot, friction_data):
    robot, d = friction_robot, friction_data
    model, data = robot.model, robot.model.createData()
    ref = np.array([pin.rnea(model, data, *s) for s in zip(d.q, d.qd, d.qdd, strict=True)])
    scale = np.abs(ref).max()
    assert np.max(np.abs(d.tau_m + d.tau_f - ref)) / scale < 1e-10
    assert np.max(np.abs(d.H_qdd + d.c + d.g - ref)) / scale < 1e-10
    gravity = np.array([pin.computeGeneralizedGravity(model, data, q) for q in d.q])
    assert np.max(np.abs(d.g - gravity)) / np.abs(gravity).max() < 1e-12
    h_qdd = []
    for q, a in zip(d.q[::50], d.qdd[::50], strict=True):
        upper = pin.crba(model, data, q)  # Pinocchio fills the upper triangle
        h_qdd.append((np.triu(upper) + np.triu(upper, 1).T) @ a)
    assert np.allclose(d.H_qdd[::50], h_qdd, rtol=1e-10, atol=1e-12)
    assert np.array_equal(d.tau_f, -robot.friction_coefficients * d.qd)
    # Friction torque is a real part of the data: several N m.
    assert np.abs(d.tau_f).max() > 2.0 and np.abs(d.g).max() > 5.0


def test_controller_tracks_its_reference(friction_robot, friction_data, robot_a):
    # Friction unknown to the controller leaves a small error (reported in metadata).
    assert friction_data.metadata["tracking_rms_rad"] < 0.02
    refs = sim.random_trajectories(robot_a, 1, 5.0, "sinusoid", seed=1)
    d = sim.simulate(robot_a, refs, 5.0, rate=200.0)
    assert d.metadata["tracking_rms_rad"] < 1e-4  # no friction: only integration error
    # Without feedforward the same gains track far worse: the model matters.
    zero = sim.simulate(robot_a, refs, 5.0, rate=200.0, controller_model=lambda q, qd, a: a * 0)
    assert zero.metadata["tracking_rms_rad"] > 100 * d.metadata["tracking_rms_rad"]


def test_via_points_give_static_samples_where_tau_m_is_gravity(friction_data):
    static = friction_data.static(speed_tol=1e-3, accel_tol=1e-2)
    assert len(static) > 0.15 * len(friction_data)
    assert np.max(np.abs(static.tau_m - static.g)) < 0.01


def test_sinusoids_stay_inside_limits_and_derivatives_match(friction_robot):
    rng = np.random.default_rng(0)
    tr = sim.SinusoidTrajectory.random(friction_robot, rng)
    t = np.linspace(0, 60, 60001)
    q, qd, qdd = tr.evaluate(t)
    assert np.all(q > friction_robot.lower_limits) and np.all(q < friction_robot.upper_limits)
    dt = t[1] - t[0]
    assert np.allclose(np.gradient(q, dt, axis=0)[1:-1], qd[1:-1], atol=1e-4)
    assert np.allclose(np.gradient(qd, dt, axis=0)[1:-1], qdd[1:-1], atol=1e-3)


def test_via_point_trajectory_is_smooth_and_holds(friction_robot):
    rng = np.random.default_rng(1)
    tr = sim.ViaPointTrajectory.random(friction_robot, rng, seconds=10.0, hold=1.0, move=1.5)
    t = np.linspace(0, 10, 100001)
    q, qd, qdd = tr.evaluate(t)
    dt = t[1] - t[0]
    assert np.allclose(np.gradient(q, dt, axis=0)[1:-1], qd[1:-1], atol=1e-3)
    assert np.allclose(np.gradient(qd, dt, axis=0)[1:-1], qdd[1:-1], atol=1e-2)
    hold = (t % 2.5) < 1.0
    assert np.all(qd[hold] == 0) and np.all(qdd[hold] == 0)
    assert np.allclose(q[t == 0][0], tr.poses[0]) and np.allclose(q[t == 2.5][0], tr.poses[1])


def test_noise_touches_measurements_only(robot_a):
    refs = sim.random_trajectories(robot_a, 1, 4.0, "sinusoid", seed=2)
    clean = sim.simulate(robot_a, refs, 4.0, rate=500.0, seed=5)
    noise = sim.Noise(q=1e-3, tau_m=0.02)
    noisy = sim.simulate(robot_a, refs, 4.0, rate=500.0, seed=5, noise=noise)
    assert np.std(noisy.q - clean.q) == pytest.approx(1e-3, rel=0.1)
    assert np.std(noisy.tau_m - clean.tau_m) == pytest.approx(0.02, rel=0.1)
    assert np.array_equal(noisy.qd, clean.qd) and np.array_equal(noisy.g, clean.g)
    assert noisy.metadata["generator"]["noise"]["q"] == 1e-3


def test_batched_and_single_integration_agree(robot_a):
    refs = sim.random_trajectories(robot_a, 3, 3.0, "mixed", seed=4)
    together = sim.simulate(robot_a, refs, 3.0, rate=100.0, batch=3, rtol=1e-8, atol=1e-10)
    alone = sim.simulate(robot_a, refs, 3.0, rate=100.0, batch=1, rtol=1e-8, atol=1e-10)
    assert np.array_equal(together.trajectory, alone.trajectory)
    assert np.allclose(together.q, alone.q, atol=1e-7)
    assert np.allclose(together.tau_m, alone.tau_m, rtol=1e-5, atol=1e-8)


def test_seeded_runs_repeat(robot_a):
    a = sim.simulate(robot_a, sim.random_trajectories(robot_a, 2, 2.0, seed=9), 2.0, rate=100.0)
    b = sim.simulate(robot_a, sim.random_trajectories(robot_a, 2, 2.0, seed=9), 2.0, rate=100.0)
    assert np.array_equal(a.q, b.q) and np.array_equal(a.tau_m, b.tau_m)


def test_more_joints():
    robot = robots.load("robot-7dof")
    d = sim.simulate(robot, sim.random_trajectories(robot, 1, 3.0, "sinusoid"), 3.0, rate=100.0)
    assert d.q.shape == (300, 7)
    assert d.metadata["tracking_rms_rad"] < 0.01


def test_bad_settings(robot_a):
    refs = sim.random_trajectories(robot_a, 1, 1.0)
    with pytest.raises(SimulationError, match="> 0"):
        sim.simulate(robot_a, refs, -1.0)
    with pytest.raises(SimulationError, match="fewer than 2"):
        sim.simulate(robot_a, refs, 0.001, rate=100.0)
    with pytest.raises(SimulationError, match="no trajectories"):
        sim.simulate(robot_a, [], 1.0)
    with pytest.raises(SimulationError, match="kind"):
        sim.random_trajectories(robot_a, 1, 1.0, kind="zigzag")


def test_sampled_loop_with_the_true_model_tracks_and_its_hold_error_shrinks_with_rate():
    """simulate_sampled: computed torque with the exact inverse dynamics (friction
    included), held over each period; the tracking error is the zero-order hold's, so
    it shrinks as the rate grows (about 1/rate), and a NaN torque is one clear error."""
    from penndyn.control import true_dynamics
    from penndyn.sim import random_trajectories, simulate_sampled

    robot = robots.load("robot-friction")
    ref = random_trajectories(robot, 1, 2.0, "sinusoid", seed=4)[0]
    rms = [simulate_sampled(robot, ref, 2.0, rate, true_dynamics(robot)).tracking_rms_rad
           for rate in (100.0, 400.0)]
    assert rms[1] < rms[0] / 2.5 and rms[1] < 1e-4
    run = simulate_sampled(robot, ref, 0.5, 100.0, true_dynamics(robot))
    assert run.q.shape == (50, robot.dof) and run.tau.shape == (50, robot.dof)
    np.testing.assert_allclose(run.q[0], ref.evaluate(np.zeros(1))[0][0])
    with pytest.raises(SimulationError, match="NaN or inf"):
        simulate_sampled(robot, ref, 0.5, 100.0, lambda q, qd, a: np.full_like(q, np.nan))
